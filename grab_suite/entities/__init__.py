"""Composer entities: the capsule hand, the GRAB props and the arena."""

from grab_suite.entities.arena import WORKSPACE_CENTRE, GraspArena
from grab_suite.entities.capsule_hand import (
    CONTACT_SEGMENTS,
    JOINT_NAMES,
    CapsuleHand,
    CapsuleHandObservables,
)
from grab_suite.entities.mocap_wrist import MocapWrist
from grab_suite.entities.props import (
    PROP_SIZES,
    PROP_TYPES,
    Cube,
    Cylinder,
    Decomposition,
    MeshProp,
    NonConvexMeshError,
    Prop,
    Pyramid,
    Sphere,
    make_prop,
)
from grab_suite.entities.skeleton import FINGERS, KEYPOINT_NAMES, SEGMENTS, HandSkeleton

__all__ = [
    "CONTACT_SEGMENTS",
    "FINGERS",
    "JOINT_NAMES",
    "KEYPOINT_NAMES",
    "PROP_SIZES",
    "PROP_TYPES",
    "SEGMENTS",
    "WORKSPACE_CENTRE",
    "CapsuleHand",
    "CapsuleHandObservables",
    "Cube",
    "Cylinder",
    "Decomposition",
    "GraspArena",
    "HandSkeleton",
    "MeshProp",
    "MocapWrist",
    "NonConvexMeshError",
    "Prop",
    "Pyramid",
    "Sphere",
    "make_prop",
]

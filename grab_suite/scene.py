"""A compiled hand + object scene in the wrist frame, for grasp searches.

Grasp synthesis (``grab_suite.synthesis``) and transfer
(``grab_suite.transfer``) work in the wrist frame: the hand's root is fixed at
the origin with identity orientation and the object is a free body. This is
that scene, compiled once per (skeleton, object), with the geom ids and joint
indices the searches need.

The object is a GRAB object name, a prop entity, or a :class:`PropSpec`: a
picklable, hashable copy of any prop's MJCF model. A prop entity can be
attached to one model only, so the generator and the transfer pipeline build
their scenes from a ``PropSpec`` of a user's prop (a fresh copy per scene, in
any worker process) and leave the prop itself free for the task.
"""

from __future__ import annotations

import dataclasses
import hashlib
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence

import mujoco
import numpy as np
from dm_control import mjcf
from lxml import etree

from grab_suite import physics_defaults
from grab_suite.entities import FINGERS, CapsuleHand, GraspArena, HandSkeleton, Prop, make_prop
from grab_suite.entities.kinematics import joint_axes, joint_ranges
from grab_suite.geometry import min_geom_distance

__all__ = ["GraspScene", "PropSpec"]

# Digits written for every float of a prop's MJCF copy: 17 significant digits
# round-trip any IEEE 754 double exactly (IEEE 754-2008, Sec. 5.12.2), so the
# copy compiles to the same model as the original.
_XML_PRECISION = 17


@dataclasses.dataclass(frozen=True)
class PropSpec:
    """A prop's MJCF model as text (plus any asset files): picklable, with a digest.

    Attributes:
      name: The prop's MJCF model name (an episode's ``object_name``).
      xml: The prop's own MJCF model (without the model-wide compiler,
        option, size, visual and statistic sections), every float written
        with 17 digits.
      assets: Asset files the model references (file name -> bytes).
      shape: The prop's ``shape`` label (e.g. ``"cube"``, ``"mesh"``).
      body: Name of the body holding the geometry.
      geom: Name of the collision geom.
    """

    name: str
    xml: str
    assets: Mapping[str, bytes]
    shape: str
    body: str
    geom: str

    @classmethod
    def of(cls, prop: Prop) -> PropSpec:
        """The spec of ``prop`` (which may be attached elsewhere; it is not modified)."""
        if not prop.body.name or not prop.geom.name:
            raise ValueError(
                f"prop {prop.mjcf_model.model!r}: its body and geom need names to be copied"
            )
        return cls(
            name=prop.mjcf_model.model,
            xml=_parsable_xml(prop.mjcf_model.to_xml_string(precision=_XML_PRECISION)),
            assets=dict(prop.mjcf_model.get_assets()),
            shape=prop.shape,
            body=prop.body.name,
            geom=prop.geom.name,
        )

    def digest(self) -> str:
        """SHA-256 of the model text, the assets and the shape label."""
        h = hashlib.sha256()
        for part in (self.name, self.xml, self.shape, self.body, self.geom):
            h.update(part.encode())
            h.update(b"\0")
        for file in sorted(self.assets):
            h.update(file.encode())
            h.update(b"\0")
            h.update(self.assets[file])
        return h.hexdigest()

    def build(self, params: physics_defaults.PhysicsParameters | None = None) -> Prop:
        """A fresh, unattached prop from the spec; ``params``' contact values if given."""
        prop = _PropCopy(self)
        if params is not None:
            physics_defaults.apply_contact(prop.collision_geoms, params)
        return prop


# Model-wide MJCF sections: a prop takes them from the model it is attached to
# (and once attached, its own text shows that model's), so a copy leaves them out.
_MODEL_WIDE = ("compiler", "option", "size", "visual", "statistic")


def _parsable_xml(text: str) -> str:
    """A prop's own MJCF text, which dm_control's parser reads back.

    The model-wide sections (``_MODEL_WIDE``) are dropped, and so is the root
    default class ``"/"``, which dm_control writes but refuses to parse: its
    contents move to the top-level default and references to it are removed
    (they name the default anyway).
    """
    root = ET.fromstring(text)
    for tag in _MODEL_WIDE:
        for element in root.findall(tag):
            root.remove(element)
    for element in root.iter():
        if element.tag != "default" and element.get("class") == "/":
            del element.attrib["class"]
    for default in root.findall("default"):
        for inner in default.findall("default"):
            if inner.get("class") == "/":
                index = list(default).index(inner)
                default.remove(inner)
                default[index:index] = list(inner)
    return ET.tostring(root, encoding="unicode")


class _PropCopy(Prop):
    """A prop rebuilt from a :class:`PropSpec`."""

    def _build(self, spec: PropSpec) -> None:
        try:
            self._mjcf_root = mjcf.from_xml_string(spec.xml, assets=dict(spec.assets))
        except etree.XMLSyntaxError as e:
            # lxml refuses a single text value over 10 MB: a mesh of ~100k vertices.
            reason = " ".join(str(e).split())
            raise ValueError(
                f"prop {spec.name!r}: its MJCF ({len(spec.xml) / 1e6:.0f} MB of text) is too "
                f"large to copy ({reason}); simplify the mesh to a few thousand vertices (e.g. "
                f"trimesh's simplify_quadric_decimation, or its convex hull of fewer points). "
                f"MuJoCo collides with the mesh's convex hull, so detail beyond that is unused."
            ) from e
        self._body = self._mjcf_root.find("body", spec.body)
        self._geom = self._mjcf_root.find("geom", spec.geom)
        self._shape = spec.shape

    @property
    def shape(self) -> str:
        return self._shape


class GraspScene:
    """Hand fixed at the origin (wrist frame), object free; gravity off by default."""

    def __init__(
        self,
        skeleton: HandSkeleton,
        prop: Prop | PropSpec | str,
        *,
        params: physics_defaults.PhysicsParameters = physics_defaults.DEFAULT,
        gravity: Sequence[float] | None = None,
    ) -> None:
        """Compiles the scene.

        Args:
          skeleton: The hand.
          prop: A prop entity (not attached elsewhere), a ``PropSpec`` (a fresh
            copy is built, with ``params``' contact values, as ``make_prop``
            does for a GRAB object) or a GRAB object name.
          params: Physics and contact parameters.
          gravity: Gravity in the wrist frame (m/s^2); zero if None.
        """
        self.hand = CapsuleHand(skeleton, params=params)
        if isinstance(prop, str):
            self.prop = make_prop(prop, params=params)
        elif isinstance(prop, PropSpec):
            self.prop = prop.build(params)
        else:
            self.prop = prop
        arena = GraspArena(params=params)
        arena.attach(self.hand)  # fixed: the wrist is held (the task's weld)
        arena.add_free_entity(self.prop)
        self.physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
        self.physics.model.opt.gravity[:] = np.zeros(3) if gravity is None else gravity
        self.joints = self.physics.bind(self.hand.joints)
        self.actuators = self.physics.bind(self.hand.actuators)
        # The object's collision geoms: one, or a decomposed mesh's pieces.
        self.object_geoms = tuple(
            int(i) for i in self.physics.bind(self.prop.collision_geoms).element_id
        )
        self.object_geom = self.object_geoms[0]
        self.object_body = int(self.physics.bind(self.prop.body).element_id)
        self.finger_geoms = {
            f: [int(self.physics.bind(g).element_id) for g in self.hand.finger_geoms(f)]
            for f in FINGERS
        }
        self.palm_geoms = [
            int(self.physics.bind(g).element_id)
            for g in (self.hand.palm_geom, *self.hand.segment_geoms[::4])
        ]
        self.hand_geoms = [*self.palm_geoms, *(g for f in FINGERS for g in self.finger_geoms[f])]
        self.dofs = np.array(self.joints.dofadr)  # qvel indices of the 20 finger joints
        self.ranges = joint_ranges(skeleton)
        self.axes = joint_axes(skeleton)  # (20, 3), for forward_kinematics
        self.force_limits = self.hand.force_limits

    def finger_of_geom(self, geom: int) -> str | None:
        """The finger a hand geom belongs to, or None for the palm."""
        for finger, geoms in self.finger_geoms.items():
            if geom in geoms:
                return finger
        return None

    def finger_dofs(self, finger: str) -> np.ndarray:
        f = FINGERS.index(finger)
        return self.dofs[4 * f : 4 * f + 4]

    def set_state(self, qpos: np.ndarray, object_pos: np.ndarray, object_quat: np.ndarray) -> None:
        """Finger angles and object pose (wrist frame); velocities zero; then forward.

        The constraint solver's warm start and the clock are cleared too, so
        that what follows does not depend on what the scene simulated before
        (a stand check leaves its last accelerations in ``qacc_warmstart``,
        from which the next ``forward`` would start its solve): a scene reused
        for several grasps answers as a fresh one.
        """
        data = self.physics.data
        data.qvel[:] = 0
        data.qacc_warmstart[:] = 0
        data.time = 0.0
        self.joints.qpos = qpos
        self.prop.set_pose(self.physics, position=object_pos, quaternion=object_quat)
        self.physics.forward()

    def reset(self, gravity: Sequence[float] | None = None) -> None:
        """Back to a freshly compiled scene's state (``mj_resetData``), with ``gravity``.

        For reusing one compiled scene of a hand and an object across grasps:
        what follows answers as it would in a new ``GraspScene``.
        """
        mujoco.mj_resetData(self.physics.model.ptr, self.physics.data.ptr)
        self.physics.model.opt.gravity[:] = np.zeros(3) if gravity is None else gravity

    def place(self, pos: np.ndarray, quat: np.ndarray) -> None:
        self.prop.set_pose(self.physics, position=pos, quaternion=quat)

    def distance(self, qpos: np.ndarray, geoms: Sequence[int]) -> float:
        """Smallest signed distance of ``geoms`` to the object with fingers at ``qpos``."""
        self.joints.qpos = qpos
        self.physics.forward()
        return min_geom_distance(self.physics, geoms, self.object_geoms)

    def kinematic_distance(self, qpos: np.ndarray, geoms: Sequence[int]) -> float:
        """As ``distance``, with kinematics only (faster; no collision or dynamics)."""
        self.joints.qpos = qpos
        mujoco.mj_kinematics(self.physics.model.ptr, self.physics.data.ptr)
        return min_geom_distance(self.physics, geoms, self.object_geoms)

"""A compiled hand + object scene in the wrist frame, for grasp searches.

Grasp synthesis (``grab_suite.data.synthetic``) and transfer
(``grab_suite.transfer``) work in the wrist frame: the hand's root is fixed at
the origin with identity orientation and the object is a free body. This is
that scene, compiled once per (skeleton, object), with the geom ids and joint
indices the searches need.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
from dm_control import mjcf

from grab_suite import physics_defaults
from grab_suite.entities import FINGERS, CapsuleHand, GraspArena, HandSkeleton, Prop, make_prop
from grab_suite.entities.kinematics import joint_ranges
from grab_suite.geometry import min_geom_distance

__all__ = ["GraspScene"]


class GraspScene:
    """Hand fixed at the origin (wrist frame), object free; gravity off by default."""

    def __init__(
        self,
        skeleton: HandSkeleton,
        prop: Prop | str,
        *,
        params: physics_defaults.PhysicsParameters = physics_defaults.DEFAULT,
        gravity: Sequence[float] | None = None,
    ) -> None:
        """Compiles the scene.

        Args:
          skeleton: The hand.
          prop: A prop entity (not attached elsewhere) or a GRAB object name.
          params: Physics and contact parameters.
          gravity: Gravity in the wrist frame (m/s^2); zero if None.
        """
        self.hand = CapsuleHand(skeleton, params=params)
        self.prop = make_prop(prop, params=params) if isinstance(prop, str) else prop
        arena = GraspArena(params=params)
        arena.attach(self.hand)  # fixed: the wrist is held (the task's weld)
        arena.add_free_entity(self.prop)
        self.physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
        self.physics.model.opt.gravity[:] = np.zeros(3) if gravity is None else gravity
        self.joints = self.physics.bind(self.hand.joints)
        self.actuators = self.physics.bind(self.hand.actuators)
        self.object_geom = int(self.physics.bind(self.prop.geom).element_id)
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
        """Finger angles and object pose (wrist frame); velocities zero; then forward."""
        self.physics.data.qvel[:] = 0
        self.joints.qpos = qpos
        self.prop.set_pose(self.physics, position=object_pos, quaternion=object_quat)
        self.physics.forward()

    def place(self, pos: np.ndarray, quat: np.ndarray) -> None:
        self.prop.set_pose(self.physics, position=pos, quaternion=quat)

    def distance(self, qpos: np.ndarray, geoms: Sequence[int]) -> float:
        """Smallest signed distance of ``geoms`` to the object with fingers at ``qpos``."""
        self.joints.qpos = qpos
        self.physics.forward()
        return min_geom_distance(self.physics, geoms, self.object_geom)

    def kinematic_distance(self, qpos: np.ndarray, geoms: Sequence[int]) -> float:
        """As ``distance``, with kinematics only (faster; no collision or dynamics)."""
        self.joints.qpos = qpos
        mujoco.mj_kinematics(self.physics.model.ptr, self.physics.data.ptr)
        return min_geom_distance(self.physics, geoms, self.object_geom)

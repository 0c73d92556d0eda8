"""GraspStability: hold a grasped object with 20 joint forces.

The task receives its entities (arena, hand, prop) and wires them: the hand
is a free entity welded to a mocap wrist target, and the prop is a free
entity placed in the hand. At the start of each episode the grasp is set
(finger angles, object pose, initial joint forces). The agent then commands
the 20 motor torques.

Until the data and transfer issues land, the grasp is the stand-in of
:mod:`grab_suite.tasks.stand_in_grasp` with a still wrist.

Rewards (thesis Sec. 3.10.2):
  constant     R = 1 per control step (Eq. 3.16).
  exponential  R = exp(t) / (F_grasp + 1) (Eq. 3.17), t the episode time in s
               and F_grasp the total hand-object normal contact force in N.

Grasp loss (:class:`GraspLoss`) ends an episode with discount 0.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import mujoco
import numpy as np
from dm_control import composer, mjcf
from dm_control.composer.observation import observable
from dm_env import specs
from grab_suite.tasks.stand_in_grasp import StandInGrasp, close_fingers

from grab_suite import physics_defaults
from grab_suite.entities import CapsuleHand, GraspArena, Prop

__all__ = [
    "DEFAULT_CONTROL_TIMESTEP",
    "REWARDS",
    "GraspLoss",
    "GraspStability",
    "hand_object_normal_force",
]

# Control period in s. The human frictional grip response takes about 100 ms
# (thesis Sec. 1.1); a 10 ms period lets a policy act ten times within it,
# with 10 physics substeps of 1 ms (thesis Sec. 3.11).
DEFAULT_CONTROL_TIMESTEP = 0.01

REWARDS = ("constant", "exponential")

# Stand-in wrist orientation (w, x, y, z): 180 deg about x, so the palm faces
# up and gravity presses the object into it while the fingers close over it.
STAND_IN_WRIST_QUAT = np.array([0.0, 1.0, 0.0, 0.0])

# Stand-in object orientations in the wrist frame (w, x, y, z): a pyramid's
# base and a cylinder's side face the palm (half turns about x).
_STAND_IN_OBJECT_QUATS = {
    "pyramid": np.array([0.0, 1.0, 0.0, 0.0]),
    "cylinder": np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0]),
}

# Jitter of the object's initial position per episode (m, uniform per axis),
# drawn from the task's random state, so that seeds give distinct episodes.
_OBJECT_JITTER = 0.0005


@dataclasses.dataclass(frozen=True)
class GraspLoss:
    """When a grasp counts as lost.

    The object's pose is taken relative to the wrist (the hand's root body)
    and compared with its pose at the start of the episode. The grasp is lost
    as soon as the object has moved more than ``max_displacement`` (m) or
    turned more than ``max_rotation_deg`` (deg).
    """

    max_displacement: float = 0.02
    max_rotation_deg: float = 30.0

    def __post_init__(self) -> None:
        if not (self.max_displacement > 0 and self.max_rotation_deg > 0):
            raise ValueError(f"GraspLoss thresholds must be positive, got {self}")

    def is_lost(self, displacement: float, rotation_rad: float) -> bool:
        return bool(
            displacement > self.max_displacement or rotation_rad > np.radians(self.max_rotation_deg)
        )


def hand_object_normal_force(
    physics: mjcf.Physics, hand_geom_ids: np.ndarray, object_geom_id: int
) -> float:
    """Total normal force (N) of all hand-object contacts, from ``mj_contactForce``."""
    total = 0.0
    wrench = np.zeros(6)
    contacts = physics.data.contact
    for i in range(physics.data.ncon):
        g1, g2 = contacts.geom1[i], contacts.geom2[i]
        if (g1 == object_geom_id and g2 in hand_geom_ids) or (
            g2 == object_geom_id and g1 in hand_geom_ids
        ):
            mujoco.mj_contactForce(physics.model.ptr, physics.data.ptr, i, wrench)
            total += wrench[0]  # contact frame x is the normal
    return total


def _relative_pose(physics: mjcf.Physics, wrist, obj) -> tuple[np.ndarray, np.ndarray]:
    """Object position and rotation matrix in the wrist frame."""
    w, o = physics.bind(wrist), physics.bind(obj)
    rw = w.xmat.reshape(3, 3)
    return rw.T @ (o.xpos - w.xpos), rw.T @ o.xmat.reshape(3, 3)


class GraspStability(composer.Task):
    """Keep a grasped object in the hand for as long as possible."""

    def __init__(
        self,
        arena: GraspArena,
        hand: CapsuleHand,
        prop: Prop | Sequence[Prop],
        *,
        reward: str = "constant",
        control_timestep: float = DEFAULT_CONTROL_TIMESTEP,
        grasp_loss: GraspLoss = GraspLoss(),
        wrist_position: Sequence[float] | None = None,
        physics_params: physics_defaults.PhysicsParameters = physics_defaults.DEFAULT,
    ) -> None:
        """Wires the entities into a task.

        Args:
          arena: The world; its physics options are kept.
          hand: The capsule hand, added as a free entity and welded to a mocap
            wrist target.
          prop: The object to hold, added as a free entity; or several props,
            one drawn per episode with the task's random state (the model is
            then recompiled when the prop changes).
          reward: One of ``REWARDS``.
          control_timestep: Seconds per agent step; a multiple of the physics
            timestep.
          grasp_loss: The grasp-loss criterion that terminates episodes.
          wrist_position: World position of the (still) wrist; the arena's
            workspace centre if None.
          physics_params: Contact parameters applied to the whole model.
        """
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; valid: {', '.join(REWARDS)}")
        n_sub = control_timestep / physics_params.timestep
        if not (control_timestep > 0 and abs(n_sub - round(n_sub)) < 1e-9):
            raise ValueError(
                f"control_timestep {control_timestep!r} must be a positive multiple of the "
                f"physics timestep {physics_params.timestep!r}"
            )
        props = [prop] if isinstance(prop, Prop) else list(prop)
        if not props or not all(isinstance(p, Prop) for p in props):
            raise TypeError("prop must be a Prop or a non-empty sequence of Props")
        self._arena, self._hand = arena, hand
        self._props = props
        self._prop = props[0]
        self._reward = reward
        self._grasp_loss = grasp_loss
        self._wrist_position = (
            arena.workspace_centre if wrist_position is None else np.asarray(wrist_position)
        )
        arena.add_free_entity(hand)
        arena.add_free_entity(self._prop)
        self._wrist_target = arena.mjcf_model.worldbody.add(
            "body",
            name="wrist_target",
            mocap=True,
            pos=self._wrist_position,
            quat=STAND_IN_WRIST_QUAT,
        )
        self._wrist_target.add("site", name="wrist_target", size=[0.003], rgba=[1, 1, 0, 0.5])
        arena.mjcf_model.equality.add(
            "weld",
            name="wrist_weld",
            body1=self._wrist_target,
            body2=hand.root_body,
            relpose=[0, 0, 0, 1, 0, 0, 0],
            solref=physics_params.weld_solref,
        )
        physics_defaults.configure(arena.mjcf_model, physics_params)
        self.set_timesteps(
            control_timestep=control_timestep, physics_timestep=physics_params.timestep
        )

        self._grasps: dict[int, StandInGrasp] = {}
        self._initial_rel_pos = np.zeros(3)
        self._initial_rel_mat = np.eye(3)
        self._lost = False
        self._hand_geom_ids = np.zeros(0, dtype=int)
        self._object_geom_id = -1

        for obs in hand.observables.as_dict().values():
            obs.enabled = True
        self._task_observables = {
            "object_position_in_wrist": observable.Generic(self._object_position_in_wrist),
            "hand_object_force": observable.Generic(
                lambda physics: np.array([self._normal_force(physics)])
            ),
        }
        for obs in self._task_observables.values():
            obs.enabled = True

    # -- Properties ---------------------------------------------------------

    @property
    def root_entity(self) -> GraspArena:
        return self._arena

    @property
    def hand(self) -> CapsuleHand:
        return self._hand

    @property
    def prop(self) -> Prop:
        return self._prop

    @property
    def task_observables(self) -> dict[str, observable.Observable]:
        return self._task_observables

    @property
    def props(self) -> tuple[Prop, ...]:
        return tuple(self._props)

    @property
    def grasp(self) -> StandInGrasp | None:
        """The grasp of the current prop (computed when first compiled)."""
        return self._grasps.get(id(self._prop))

    # -- Observables --------------------------------------------------------

    def _object_position_in_wrist(self, physics: mjcf.Physics) -> np.ndarray:
        # Object position in the wrist frame (m).
        return _relative_pose(physics, self._hand.root_body, self._prop.body)[0]

    def _normal_force(self, physics: mjcf.Physics) -> float:
        return hand_object_normal_force(physics, self._hand_geom_ids, self._object_geom_id)

    # -- Episode hooks ------------------------------------------------------

    def initialize_episode_mjcf(self, random_state: np.random.RandomState) -> None:
        if len(self._props) == 1:
            return
        new = self._props[random_state.randint(len(self._props))]
        if new is not self._prop:
            self._prop.detach()
            self._arena.add_free_entity(new)
            self._prop = new

    def after_compile(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        self._hand_geom_ids = np.array(
            [physics.bind(g).element_id for g in (self._hand.palm_geom, *self._hand.segment_geoms)]
        )
        self._object_geom_id = int(physics.bind(self._prop.geom).element_id)
        if id(self._prop) not in self._grasps:
            self._grasps[id(self._prop)] = close_fingers(
                physics,
                self._hand,
                self._prop,
                object_quat=_STAND_IN_OBJECT_QUATS.get(self._prop.shape),
            )

    def initialize_episode(
        self, physics: mjcf.Physics, random_state: np.random.RandomState
    ) -> None:
        grasp = self._grasps[id(self._prop)]
        wrist = self._wrist_position
        physics.bind(self._wrist_target).mocap_pos = wrist
        quat = STAND_IN_WRIST_QUAT
        physics.bind(self._wrist_target).mocap_quat = quat
        self._hand.set_pose(physics, position=wrist, quaternion=quat)
        physics.bind(self._hand.joints).qpos = grasp.qpos
        jitter = random_state.uniform(-_OBJECT_JITTER, _OBJECT_JITTER, size=3)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        obj_quat = np.zeros(4)
        mujoco.mju_mulQuat(obj_quat, quat, grasp.object_quat)
        self._prop.set_pose(
            physics,
            position=wrist + rot.reshape(3, 3) @ grasp.object_pos + jitter,
            quaternion=obj_quat,
        )
        physics.bind(self._hand.actuators).ctrl = grasp.joint_torques
        physics.forward()
        self._initial_rel_pos, self._initial_rel_mat = _relative_pose(
            physics, self._hand.root_body, self._prop.body
        )
        self._lost = False

    def action_spec(self, physics: mjcf.Physics) -> specs.BoundedArray:
        limits = physics.bind(self._hand.actuators).ctrlrange
        return specs.BoundedArray(
            shape=(len(self._hand.actuators),),
            dtype=np.float64,
            minimum=limits[:, 0].copy(),
            maximum=limits[:, 1].copy(),
            name="\t".join(a.name for a in self._hand.actuators),
        )

    def before_step(
        self, physics: mjcf.Physics, action: np.ndarray, random_state: np.random.RandomState
    ) -> None:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (len(self._hand.actuators),):
            raise ValueError(
                f"action must have shape ({len(self._hand.actuators)},), got {action.shape}"
            )
        if not np.all(np.isfinite(action)):
            bad = np.flatnonzero(~np.isfinite(action))
            names = [self._hand.actuators[i].name for i in bad]
            raise ValueError(f"action has non-finite joint forces for {names}: {action[bad]}")
        physics.bind(self._hand.actuators).ctrl = action

    def after_step(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        pos, mat = _relative_pose(physics, self._hand.root_body, self._prop.body)
        displacement = float(np.linalg.norm(pos - self._initial_rel_pos))
        relative = self._initial_rel_mat.T @ mat
        rotation = float(np.arccos(np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0)))
        self._lost = self._grasp_loss.is_lost(displacement, rotation)

    def get_reward(self, physics: mjcf.Physics) -> float:
        if self._reward == "constant":
            return 1.0  # Eq. 3.16
        return float(np.exp(physics.data.time) / (self._normal_force(physics) + 1.0))  # Eq. 3.17

    def should_terminate_episode(self, physics: mjcf.Physics) -> bool:
        return self._lost

    def get_discount(self, physics: mjcf.Physics) -> float:
        return 0.0 if self._lost else 1.0

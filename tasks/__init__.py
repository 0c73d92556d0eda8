"""Tasks of grab_suite (importable as ``grab_suite.tasks``).

``make_task`` wires a prop into a :class:`GraspStability` task with a fresh
arena and capsule hand; it is the one place the named suite tasks are built.
"""

from __future__ import annotations

from collections.abc import Sequence

from grab_suite.tasks.grasp_stability import (
    DEFAULT_CONTROL_TIMESTEP,
    REWARDS,
    GraspLoss,
    GraspStability,
    hand_object_normal_force,
)
from grab_suite.tasks.stand_in_grasp import StandInGrasp, close_fingers

from grab_suite import physics_defaults
from grab_suite.entities import CapsuleHand, GraspArena, HandSkeleton, Prop

__all__ = [
    "DEFAULT_CONTROL_TIMESTEP",
    "REWARDS",
    "GraspLoss",
    "GraspStability",
    "StandInGrasp",
    "close_fingers",
    "hand_object_normal_force",
    "make_task",
]


def make_task(
    prop: Prop | Sequence[Prop],
    *,
    reward: str = "constant",
    skeleton: HandSkeleton | None = None,
    control_timestep: float = DEFAULT_CONTROL_TIMESTEP,
    grasp_loss: GraspLoss | None = None,
    physics_params: physics_defaults.PhysicsParameters = physics_defaults.DEFAULT,
) -> GraspStability:
    """Builds a GraspStability task around any prop.

    Args:
      prop: The object to hold (a GRAB prop or a ``MeshProp``), or several
        props of which each episode draws one.
      reward: ``"constant"`` (Eq. 3.16) or ``"exponential"`` (Eq. 3.17).
      skeleton: The hand's skeleton; the default adult hand if None.
      control_timestep: Seconds per agent step.
      grasp_loss: Grasp-loss criterion; ``GraspLoss()`` if None.
      physics_params: Physics and contact parameters for the whole model.
    """
    return GraspStability(
        GraspArena(params=physics_params),
        CapsuleHand(skeleton, params=physics_params),
        prop,
        reward=reward,
        control_timestep=control_timestep,
        grasp_loss=GraspLoss() if grasp_loss is None else grasp_loss,
        physics_params=physics_params,
    )

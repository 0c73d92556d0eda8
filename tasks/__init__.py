"""Tasks of grab_suite (importable as ``grab_suite.tasks``).

``make_task`` wires props and episodes into a :class:`GraspStability` task
with a fresh arena and one capsule hand per subject (``HandsBySubject``: built
when an episode of that subject is first drawn); it is the one place the
named suite tasks are built. A prop given without episodes gets synthesised,
transferred ones (``grab_suite.synthesis.synthesize_for_prop``, cached
on disk), so a convex mesh alone makes a working task.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from grab_suite.tasks.config import (
    ACTION_MODES,
    DEFAULT_CONTROL_TIMESTEP,
    DEFAULT_SLIP_HORIZON,
    MAX_SLIP_HORIZON,
    REWARDS,
    GraspLoss,
    TaskConfig,
    check_random,
)
from grab_suite.tasks.grasp_stability import (
    GraspStability,
    HandsBySubject,
    untransferred_joint_forces,
)

from grab_suite.data import Episode
from grab_suite.entities import GraspArena, HandSkeleton, MocapWrist, Prop
from grab_suite.observables.contacts import hand_object_normal_force, solve_constraint_forces
from grab_suite.synthesis import (
    DEFAULT_GRIP_FRACTION,
    StandInGrasp,
    close_fingers,
    stand_in_episode,
    synthesize_for_prop,
)

__all__ = [
    "ACTION_MODES",
    "DEFAULT_CONTROL_TIMESTEP",
    "DEFAULT_GRIP_FRACTION",
    "DEFAULT_SLIP_HORIZON",
    "MAX_SLIP_HORIZON",
    "REWARDS",
    "GraspLoss",
    "GraspStability",
    "HandsBySubject",
    "StandInGrasp",
    "TaskConfig",
    "check_random",
    "close_fingers",
    "hand_object_normal_force",
    "make_task",
    "solve_constraint_forces",
    "stand_in_episode",
    "untransferred_joint_forces",
]


def make_task(
    prop: Prop | Sequence[Prop] | Mapping[str, Prop],
    *,
    episodes: Sequence[Episode] | None = None,
    config: TaskConfig | None = None,
    skeleton: HandSkeleton | None = None,
    synthesis: Mapping[str, Any] | None = None,
    **options: Any,
) -> GraspStability:
    """Builds a GraspStability task around any prop(s).

    Args:
      prop: The object(s) to hold: a prop, a sequence of props, or a mapping
        from object name to prop. Props are keyed by their MJCF model name,
        which for the GRAB objects is the object name (``cube_medium``).
      episodes: The episodes to draw from; each names its object and subject.
        If None, grasps are synthesised and transferred for each prop
        (``synthesize_for_prop``, cached), with ``skeleton``'s hand.
      config: The task's options (``TaskConfig``; its defaults if None).
      skeleton: The hand for synthesised episodes; the default adult hand if None.
      synthesis: Keyword arguments for ``synthesize_for_prop`` when
        ``episodes`` is None (``n_subjects``, ``intents``, ``seed``,
        ``workers``, ``progress``, ``cache``, ``transfer_config``).
      **options: ``TaskConfig`` fields that override ``config``'s
        (``reward``, ``action_mode``, ``control_timestep``,
        ``observation_settings``, ``slip_horizon``, ``grasp_loss``,
        ``physics_params``, ``slip_detector``, ``slip_branch``).

    Raises:
      TypeError: ``prop`` is not a prop or a collection of props, or an
        option is not a ``TaskConfig`` field.
      ValueError: an invalid option, a prop without episodes has no usable
        synthesised grasp, or the episodes do not fit the props.
    """
    config = TaskConfig.make(config, **options)
    physics_params = config.physics_params
    if isinstance(prop, Prop):
        props = {prop.mjcf_model.model: prop}
    elif isinstance(prop, Mapping):
        props = dict(prop)
    elif isinstance(prop, Sequence) and not isinstance(prop, str):
        props = {p.mjcf_model.model if isinstance(p, Prop) else repr(p): p for p in prop}
    else:
        props = {}
    if not props or not all(isinstance(p, Prop) for p in props.values()):
        raise TypeError(
            f"prop must be a Prop, or a non-empty sequence or mapping of Props, got {prop!r}"
        )
    if episodes is None:
        kwargs = {"skeleton": skeleton, "params": physics_params, **(synthesis or {})}
        episodes = [
            # Under a mapping the task knows the prop by its key.
            e.replace(object_name=key, id=f"{e.subject}_{key}_{e.intent}")
            if key != e.object_name
            else e
            for key, p in props.items()
            for e in synthesize_for_prop(p, **kwargs)
        ]
    episodes = list(episodes)
    if not episodes:
        raise ValueError("make_task needs at least one episode")
    skeletons: dict[str, HandSkeleton] = {}
    for episode in episodes:
        known = skeletons.setdefault(episode.subject, episode.skeleton)
        if known != episode.skeleton:
            raise ValueError(
                f"episode {episode.id!r}: subject {episode.subject!r} has two different "
                f"skeletons in this episode set"
            )
    hands = HandsBySubject(skeletons, params=physics_params)
    arena = GraspArena(params=physics_params)
    # The wrist target is welded to the first episode's hand; the task re-welds
    # it whenever an episode brings another subject's hand.
    wrist = MocapWrist(
        arena.mjcf_model, hands[episodes[0].subject].root_body, solref=physics_params.weld_solref
    )
    return GraspStability(arena, hands, props, episodes, config, wrist=wrist)

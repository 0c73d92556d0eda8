"""The suite's episodes as the batched backend replays them, grouped by compiled model.

The CPU suite compiles one MuJoCo model per (subject, object) pair: the
subject's capsule hand and the object, attached in one order
(``GraspStability.model_key``). A :class:`GraspGroup` holds one such model
and, for each of its episodes, the state the CPU task's reset puts it in
(``GraspStability.replay_start``) and the wrist trajectory it replays. The
batched environment steps many worlds of one group at once; every value here
comes from the CPU suite itself, so both start from the same numbers.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import mujoco
import numpy as np
from tqdm import tqdm

from grab_suite.data import Episode
from grab_suite.observables import presets as obs_presets
from grab_suite.observables.slip import SlipDetectorConfig
from grab_suite.tasks.config import GraspLoss, TaskConfig
from grab_suite.tasks.grasp_stability import ReplayLayout, ReplayStart

__all__ = [
    "BRANCH_SCHEDULES",
    "RING",
    "SUPPORTED_PRESETS",
    "GraspGroup",
    "check_supported",
    "grasp_groups",
    "group_arrays",
    "observation_slices",
]


# The observation presets the batched backend makes (``full``'s slip prediction
# by ``grab_suite.batched.branch``); ``full_plus`` needs the branch's grasp-loss test.
SUPPORTED_PRESETS = ("full", "no_slip", "proprio_only")
# When the batched slip branch runs (``grab_suite.batched.branch``): on each
# episode's own steps, as the CPU suite, or on the environment's, all worlds at once.
BRANCH_SCHEDULES = ("episode", "aligned")
# Live rows of contact distances kept per world: a power of two above any
# coarse past a supported preset reads (timestep_factor x history_samples + 1).
RING = 128


def check_supported(config: TaskConfig) -> None:
    """ValueError naming the option unless the batched backend runs a task of ``config``."""
    settings = config.observations
    preset = next((n for n, v in obs_presets.PRESETS.items() if v == settings), None)
    if preset not in SUPPORTED_PRESETS:
        raise ValueError(
            f"the batched backend observes the {', '.join(SUPPORTED_PRESETS)} presets, not "
            f"{preset or settings!r}"
        )
    if config.physics_params.cone != "elliptic":
        raise ValueError(
            f"the batched backend sums the grip force from elliptic cones' normal rows, not "
            f"cone={config.physics_params.cone!r}"
        )
    if not settings.slip_prediction.enabled:
        return
    detector, prediction = config.slip_detector, config.slip_prediction
    if config.slip_branch != "exact":
        raise ValueError(
            f"the batched slip branch is exact, not slip_branch={config.slip_branch!r}"
        )
    if not isinstance(detector, SlipDetectorConfig):
        raise ValueError(
            f"the batched slip branch applies the thesis detector (SlipDetectorConfig), not "
            f"{getattr(detector, 'name', detector)!r}"
        )
    if prediction.learned is not None or prediction.early_stop:
        raise ValueError(
            f"the batched slip branch makes whole branches: slip_prediction "
            f"{prediction.name!r} (learned or early_stop) runs on the CPU suite only"
        )
    factor = prediction.timestep_factor
    history = dataclasses.replace(detector, timestep=detector.timestep * factor).history_samples
    if factor * history + 1 > RING:
        raise ValueError(
            f"slip_prediction {prediction.name!r}: its detector reads {factor * history} live "
            f"physics steps back, more than the {RING - 1} the batched backend keeps"
        )


@dataclasses.dataclass(frozen=True)
class GraspGroup:
    """One compiled model and the episodes that run on it.

    Attributes:
      key: The (subject, object) pair.
      task: The named task (``suite.TASK_NAMES``) the group was read from.
      episodes: Its episodes.
      model: The model the CPU suite compiled for the pair.
      layout: Where the task's quantities are in it.
      starts: Each episode's reset state and trajectory, in ``episode_ids`` order.
      grasp_loss: The task's grasp-loss thresholds.
      reward: ``constant`` or ``exponential``.
      action_mode: ``residual`` or ``absolute``.
      control_substeps: Physics steps per control step.
      observation_settings: The task's observation preset (``presets.ObservationSettings``).
      task_kwargs: The ``suite.load`` task options the group was made with.
      config: The task's whole ``TaskConfig`` (slip horizon, detector, prediction).
    """

    key: tuple[str, str]
    task: str
    episodes: tuple[Episode, ...]
    model: mujoco.MjModel
    layout: ReplayLayout
    starts: tuple[ReplayStart, ...]
    grasp_loss: GraspLoss
    reward: str
    action_mode: str
    control_substeps: int
    observation_settings: Any
    task_kwargs: Mapping[str, Any]
    config: TaskConfig

    @property
    def episode_ids(self) -> tuple[str, ...]:
        return tuple(start.episode_id for start in self.starts)

    def __len__(self) -> int:
        return len(self.starts)


def grasp_groups(
    domain: str = "all",
    task: str = "stabilize_constant",
    *,
    split: str = "train",
    episodes: Sequence[Episode] | None = None,
    progress: bool = False,
    **task_kwargs: Any,
) -> list[GraspGroup]:
    """The usable episodes of a named task, grouped by compiled model (largest group first).

    Args:
      domain, task: As for ``suite.load``.
      split: The episode split (ignored when ``episodes`` is given).
      episodes: Episodes to use instead of the split's.
      progress: Show a progress bar over the episodes.
      **task_kwargs: Other ``suite.load`` task options (``action_mode``,
        ``observation_settings``, ``grasp_loss``...).

    Raises:
      ValueError: an unknown domain, task or option (as ``suite.load`` says),
        or one the batched backend does not run (``check_supported``).
    """
    from grab_suite import suite

    kwargs = dict(task_kwargs, random=0)
    if episodes is not None:
        kwargs["episodes"] = list(episodes)
    else:
        kwargs["split"] = split
    env = suite.load(domain, task, task_kwargs=kwargs)
    cpu_task = env.task
    config = cpu_task.config
    check_supported(config)  # before the resets
    by_key: dict[tuple[str, str], list[Episode]] = {}
    for episode in cpu_task.episodes:
        by_key.setdefault((episode.subject, episode.object_name), []).append(episode)
    groups = []
    bar = tqdm(total=len(cpu_task.episodes), desc="episodes", disable=not progress)
    for key, members in sorted(by_key.items(), key=lambda item: (-len(item[1]), item[0])):
        starts = []
        layout = model = None
        for episode in members:
            cpu_task.select_episode(episode.id)
            env.reset()
            if model is None:
                model = _copy_model(env.physics.model.ptr)
                layout = cpu_task.replay_layout(env.physics)
            starts.append(cpu_task.replay_start(env.physics))
            bar.update()
        groups.append(
            GraspGroup(
                key=key,
                task=task,
                episodes=tuple(members),
                model=model,
                layout=layout,
                starts=tuple(starts),
                grasp_loss=config.grasp_loss,
                reward=config.reward,
                action_mode=config.action_mode,
                control_substeps=config.control_substeps,
                observation_settings=config.observations,
                task_kwargs=dict(task_kwargs),
                config=config,
            )
        )
    bar.close()
    cpu_task.select_episode(None)
    return groups


def _copy_model(model: mujoco.MjModel) -> mujoco.MjModel:
    """A model of its own (the environment's cache may free the one it holds)."""
    return copy.copy(model)


def observation_slices(settings: obs_presets.ObservationSettings) -> dict[str, slice]:
    """Each enabled observation group's columns in a ``presets.flatten`` row."""
    slices, start = {}, 0
    for name, spec in settings._asdict().items():
        if spec.enabled:
            slices[name] = slice(start, start + obs_presets.SIZES[name])
            start += obs_presets.SIZES[name]
    return slices


def group_arrays(group: GraspGroup) -> dict[str, np.ndarray]:
    """The group's episodes as padded arrays (E episodes, T the longest trajectory)."""
    starts = group.starts
    longest = max(len(s.wrist_positions) for s in starts)

    def padded(values: Sequence[np.ndarray]) -> np.ndarray:
        out = np.empty((len(values), longest, values[0].shape[1]))
        for i, v in enumerate(values):
            out[i, : len(v)] = v
            out[i, len(v) :] = v[-1]
        return out

    return {
        "qpos": np.stack([s.qpos for s in starts]),
        "qvel": np.stack([s.qvel for s in starts]),
        "act": np.stack([s.act for s in starts]).reshape(len(starts), -1),
        "ctrl": np.stack([s.ctrl for s in starts]),
        "mocap_pos": np.stack([s.mocap_pos for s in starts]),
        "mocap_quat": np.stack([s.mocap_quat for s in starts]),
        "joint_forces": np.stack([s.joint_forces for s in starts]),
        "wrist_pos": padded([s.wrist_positions for s in starts]),
        "wrist_quat": padded([s.wrist_quaternions for s in starts]),
        "length": np.array([len(s.wrist_positions) for s in starts]),
        "duration": np.array([s.duration for s in starts]),
        "rel_pos": np.stack([s.initial_rel_pos for s in starts]),
        "rel_mat": np.stack([s.initial_rel_mat for s in starts]),
    }

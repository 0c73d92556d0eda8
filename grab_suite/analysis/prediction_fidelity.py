"""How far each slip-prediction setting strays from the exact branch, and what it saves.

Every ``PredictionConfig`` is measured on the live states of episodes driven
by a controller that reads the ``exact`` prediction (the constant-force
baseline, or the slip reflex): at each control step the exact branch gives
the per-segment time to slip, and every other setting predicts from the same
state through its own ``PredictionSchedule`` (its own branches, carried times
and coarse model). Two figures per setting and controller:

- **agreement**: the fraction of segment-steps on which the setting and
  ``exact`` agree whether the segment slips within the horizon;
- **time error**: the mean absolute difference of their times to slip (ms),
  over the segment-steps on which both predict a slip.

Most segment-steps predict no slip under either, so the agreement is also
given over the segment-steps on which either predicts a slip
(``slip_agreement``: both over either).

The cost is the setting's prediction time per control step, over the exact
branch's, measured on the same states in the same process.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import time
from collections.abc import Mapping, Sequence
from concurrent import futures
from typing import Any

import acme
import numpy as np

from grab_suite.data import Episode
from grab_suite.observables.prediction import (
    PredictionConfig,
    PredictionSchedule,
    SlipPredictor,
    resolve_prediction,
)
from grab_suite.replay import episode_timesteps
from grab_suite.transfer import usable_episodes

__all__ = [
    "CONTROLLERS",
    "DEFAULT_OPTIONS",
    "FidelityRow",
    "OptionTrace",
    "exact_environment",
    "fidelity_table",
    "measure_fidelity",
    "trace_options",
]

CONTROLLERS = ("baseline", "reflex")

# What is measured by default: the presets, and a grid of the approximations.
DEFAULT_OPTIONS: Mapping[str, PredictionConfig] = {
    "early_stop": resolve_prediction("early_stop"),
    **{
        f"every_{k}": PredictionConfig(f"every_{k}", every=k, skip_without_contact=True)
        for k in (2, 3, 4, 6)
    },
    "timestep_x2": PredictionConfig("timestep_x2", timestep_factor=2, skip_without_contact=True),
    "timestep_x4": PredictionConfig("timestep_x4", timestep_factor=4, skip_without_contact=True),
    **{
        f"timestep_x2_every_{k}": PredictionConfig(
            f"timestep_x2_every_{k}", every=k, timestep_factor=2, skip_without_contact=True
        )
        for k in (2, 3, 4)
    },
    "fast": resolve_prediction("fast"),
}


@dataclasses.dataclass(frozen=True)
class OptionTrace:
    """One episode under one controller: the exact and each setting's predictions.

    Attributes:
      episode_id, controller: What was run.
      exact: (T, N) the exact normalised times to slip, one row per control step.
      options: name -> (T, N) the setting's times on the same states.
      exact_s: Seconds the exact predictions took.
      option_s: name -> seconds the setting's predictions took.
      branches: name -> branches the setting made (the exact one makes T).
      horizon_ms: The prediction horizon (ms).
    """

    episode_id: str
    controller: str
    exact: np.ndarray
    options: dict[str, np.ndarray]
    exact_s: float
    option_s: dict[str, float]
    branches: dict[str, int]
    horizon_ms: float


@dataclasses.dataclass(frozen=True)
class FidelityRow:
    """One setting under one controller, over all traced episodes."""

    option: str
    controller: str
    agreement: float
    slip_agreement: float
    time_error_ms: float
    cost_ratio: float
    branches_per_step: float
    segment_steps: int


def _controller(name: str, env: Any) -> Any:
    if name == "baseline":
        from grab_suite.evaluation import BaselineActor

        return BaselineActor(acme.make_environment_spec(env))
    if name == "reflex":
        from grab_suite.agents.reflex import SlipReflex

        return SlipReflex(acme.make_environment_spec(env))
    raise ValueError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLERS)}")


def trace_options(
    env: Any,
    episode_id: str,
    options: Mapping[str, PredictionConfig],
    controller: str = "baseline",
) -> OptionTrace:
    """Runs one episode of ``env`` (a residual-mode task with the exact preset) and traces.

    Args:
      env: A dm_env environment around a ``GraspStability`` task in
        ``residual`` action mode whose ``slip_prediction`` is ``exact``, with
        the ``slip_prediction`` observable (``stabilize_exponential``, say).
      episode_id: The episode to run.
      options: The settings to measure.
      controller: ``baseline`` (zero residual) or ``reflex`` (``SlipReflex``).
    """
    task = env.task
    if not task.config.slip_prediction.exact:
        raise ValueError(
            f"the traced task must predict with 'exact', not {task.config.slip_prediction.name!r}"
        )
    substeps = round(task.control_timestep / task.physics_timestep)
    actor = _controller(controller, env)
    timesteps = episode_timesteps(env, actor, episode_id)
    first = next(timesteps)  # after the reset: the episode's model is compiled
    model = env.physics.model.ptr
    columns = task.slip_predictor.columns
    schedules = {
        name: PredictionSchedule(
            SlipPredictor(
                model,
                columns,
                horizon=task.config.slip_horizon,
                detector=task.config.slip_detector,
                timestep_factor=config.timestep_factor,
            ),
            config,
            substeps,
        )
        for name, config in options.items()
    }
    need_loss = task.config.observations.loss_prediction.enabled
    exact, traced = [], {name: [] for name in options}
    exact_s, option_s = 0.0, dict.fromkeys(options, 0.0)
    for _ in itertools.chain([first], timesteps):
        # The observation's exact prediction was made as the step ended; a
        # fresh one of the same state is timed beside the settings'.
        inputs = task.branch_inputs(env.physics)
        t0 = time.perf_counter()
        reference = task.slip_predictor.outlook_of(inputs)
        exact_s += time.perf_counter() - t0
        exact.append(reference.time_to_slip)
        for name, schedule in schedules.items():
            t0 = time.perf_counter()
            outlook = schedule.outlook(inputs, need_loss=need_loss)
            option_s[name] += time.perf_counter() - t0
            traced[name].append(outlook.time_to_slip)
    return OptionTrace(
        episode_id=episode_id,
        controller=controller,
        exact=np.array(exact),
        options={name: np.array(rows) for name, rows in traced.items()},
        exact_s=exact_s,
        option_s=option_s,
        branches={name: schedule.branches for name, schedule in schedules.items()},
        horizon_ms=1e3 * task.config.slip_horizon * task.physics_timestep,
    )


def exact_environment(
    episodes: Sequence[Episode], task: str, task_kwargs: Mapping[str, Any]
) -> Any:
    """An environment of one object's ``episodes`` in residual mode, predicting with ``exact``.

    What the controllers of ``CONTROLLERS`` drive while other predictions are traced.
    """
    from grab_suite import suite

    return suite.load(
        episodes[0].object_name,
        task,
        task_kwargs={
            **task_kwargs,
            "episodes": list(episodes),
            "random": 0,
            "action_mode": "residual",
            "slip_prediction": "exact",
        },
    )


def _trace_object(
    episodes: list[Episode],
    options: Mapping[str, PredictionConfig],
    controllers: Sequence[str],
    task: str,
    task_kwargs: Mapping[str, Any],
) -> list[OptionTrace]:
    env = exact_environment(episodes, task, task_kwargs)
    try:
        return [
            trace_options(env, episode.id, options, controller)
            for controller in controllers
            for episode in episodes
        ]
    finally:
        env.close()


def measure_fidelity(
    source: str | os.PathLike[str] | Sequence[Episode] | None = None,
    *,
    options: Mapping[str, PredictionConfig] = DEFAULT_OPTIONS,
    controllers: Sequence[str] = CONTROLLERS,
    split: str = "test",
    every: int = 1,
    max_episodes: int | None = None,
    task: str = "stabilize_exponential",
    task_kwargs: Mapping[str, Any] | None = None,
    workers: int = 1,
    progress: bool = True,
) -> list[OptionTrace]:
    """Traces the usable episodes of ``split`` (every ``every``-th, at most ``max_episodes``).

    Args:
      source: An episode folder or episodes (default: the embedded set).
      options: The settings to measure against ``exact``.
      controllers: Which of ``CONTROLLERS`` drive the episodes.
      task: The suite task (residual mode is set; it needs the slip observable).
      task_kwargs: More task options (``slip_detector``, ``slip_horizon``).
      workers: Processes, one object at a time each.
    """
    for name in controllers:
        if name not in CONTROLLERS:
            raise ValueError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLERS)}")
    episodes = usable_episodes(source, split=split)[::every][:max_episodes]
    if not episodes:
        raise ValueError(
            f"no transferred, usable episodes in split {split!r} (run `grab-suite transfer`)"
        )
    by_object: dict[str, list[Episode]] = {}
    for episode in episodes:
        by_object.setdefault(episode.object_name, []).append(episode)
    jobs = list(by_object.values())
    kwargs = dict(task_kwargs or {})
    from tqdm import tqdm

    bar = tqdm(total=len(episodes), desc="prediction fidelity", unit="ep", disable=not progress)
    traces: list[OptionTrace] = []
    try:
        if workers <= 1:
            for job in jobs:
                traces += _trace_object(job, options, controllers, task, kwargs)
                bar.update(len(job))
        else:
            with futures.ProcessPoolExecutor(workers) as pool:
                pending = {
                    pool.submit(_trace_object, job, options, controllers, task, kwargs): len(job)
                    for job in jobs
                }
                for done in futures.as_completed(pending):
                    traces += done.result()
                    bar.update(pending[done])
    finally:
        bar.close()
    order = {e.id: i for i, e in enumerate(episodes)}
    return sorted(traces, key=lambda t: (t.controller, order[t.episode_id]))


def fidelity_table(traces: Sequence[OptionTrace]) -> list[FidelityRow]:
    """Agreement, time error and cost of each setting per controller (``FidelityRow``s)."""
    rows = []
    controllers = sorted({t.controller for t in traces}, key=lambda c: (c not in CONTROLLERS, c))
    names = list(traces[0].options) if traces else []
    for controller in controllers:
        mine = [t for t in traces if t.controller == controller]
        exact = np.vstack([t.exact for t in mine])
        exact_s = sum(t.exact_s for t in mine)
        steps = len(exact)
        for name in names:
            option = np.vstack([t.options[name] for t in mine])
            slips, exact_slips = option < 1.0, exact < 1.0
            both = slips & exact_slips
            error = np.abs(option - exact)[both] * mine[0].horizon_ms
            rows.append(
                FidelityRow(
                    option=name,
                    controller=controller,
                    agreement=float(np.mean(slips == exact_slips)),
                    slip_agreement=float(both.sum() / max(1, (slips | exact_slips).sum())),
                    time_error_ms=float(error.mean()) if error.size else 0.0,
                    cost_ratio=sum(t.option_s[name] for t in mine) / exact_s,
                    branches_per_step=sum(t.branches[name] for t in mine) / steps,
                    segment_steps=int(exact.size),
                )
            )
    return rows

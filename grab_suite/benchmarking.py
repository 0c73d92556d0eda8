"""Throughput benchmarks, reported as ratios measured side by side.

``step_throughput`` compares raw ``mj_step`` on a task's compiled model with
``env.step`` of the same task at the same number of physics substeps. Both
start from the same state and apply the same constant joint forces; the raw
loop leaves the mocap wrist where it is, ``env.step`` moves it every substep.
``noslip_cost`` compares raw ``mj_step`` on that model without and with the
NoSlip solver as dm_control's composer arena and physics_defaults set it, in
the same way. ``signal_cost`` compares the slip-aware step of the ``full``
preset (thesis detector) with that of ``full_plus`` and the ``slip_velocity``
detector (tangential forces, loss prediction), interleaved on the same
episode.
"""

from __future__ import annotations

import copy
import dataclasses
import time

import mujoco
import numpy as np
from dm_control import composer

from grab_suite import physics_defaults, suite

__all__ = [
    "NoslipCost",
    "PredictionCost",
    "SignalCost",
    "StepThroughput",
    "noslip_cost",
    "prediction_cost",
    "signal_cost",
    "step_throughput",
]


@dataclasses.dataclass(frozen=True)
class StepThroughput:
    """Physics steps per second of raw ``mj_step`` and of ``env.step``."""

    domain: str
    task: str
    environment: str
    substeps: int
    raw_physics_steps_per_s: float
    env_physics_steps_per_s: float
    env_steps_per_s: float
    reset_ms: float

    @property
    def ratio(self) -> float:
        """env.step throughput over raw mj_step throughput (1.0 = no overhead)."""
        return self.env_physics_steps_per_s / self.raw_physics_steps_per_s


def step_throughput(
    domain: str = "cube_medium",
    task: str = "stabilize_constant_noslip",
    *,
    n_steps: int = 500,
    repeats: int = 3,
    seed: int = 0,
    environment: str = "grasp",
) -> StepThroughput:
    """Measures raw physics and env.step throughput on one task's model.

    Args:
      domain, task: The named task to measure.
      environment: ``grasp`` (the suite's ``GraspEnvironment``) or
        ``composer`` (plain ``composer.Environment`` around the same task,
        recompiling on every reset as composer does by default).
      n_steps: Control steps per timed run.
      repeats: Timed runs of each kind, interleaved; the best of each is kept.
      seed: Task seed.
    """
    env = suite.load(
        domain,
        task,
        task_kwargs={"random": seed},
        environment_kwargs={"time_limit": float("inf")},
    )
    if environment == "composer":
        env = composer.Environment(
            env.task,
            random_state=seed,
            time_limit=float("inf"),
            strip_singleton_obs_buffer_dim=True,
            raise_exception_on_physics_error=False,
        )
    elif environment != "grasp":
        raise ValueError(f"unknown environment {environment!r}; valid: grasp, composer")
    env.reset()
    action = np.asarray(env.task.initial_joint_forces, dtype=np.float64)
    substeps = round(env.control_timestep() / env.physics.timestep())
    model, data = env.physics.model.ptr, env.physics.data.ptr
    start = mujoco.MjData(model)
    mujoco.mj_copyData(start, model, data)

    raw_best, env_best, reset_best = np.inf, np.inf, np.inf
    for _ in range(repeats):
        # Raw: the same model and state, C-level stepping.
        raw_data = mujoco.MjData(model)
        mujoco.mj_copyData(raw_data, model, start)
        raw_data.ctrl[:] = action
        t0 = time.perf_counter()
        for _ in range(n_steps):
            mujoco.mj_step(model, raw_data, nstep=substeps)
        raw_best = min(raw_best, time.perf_counter() - t0)

        t0 = time.perf_counter()
        timestep = env.reset()
        reset_best = min(reset_best, time.perf_counter() - t0)
        t0 = time.perf_counter()
        steps = 0
        while steps < n_steps:
            timestep = env.step(action)
            steps += 1
            if timestep.last():  # grasp lost: time only the steps that ran
                break
        env_best = min(env_best, (time.perf_counter() - t0) * n_steps / steps)
    physics_steps = n_steps * substeps
    return StepThroughput(
        domain=domain,
        task=task,
        environment=environment,
        substeps=substeps,
        raw_physics_steps_per_s=physics_steps / raw_best,
        env_physics_steps_per_s=physics_steps / env_best,
        env_steps_per_s=n_steps / env_best,
        reset_ms=1e3 * reset_best,
    )


@dataclasses.dataclass(frozen=True)
class NoslipCost:
    """Raw ``mj_step`` throughput of one task's model without and with NoSlip.

    Attributes:
      noslip_iterations, noslip_tolerance: The NoSlip setting timed as "on"
        (dm_control's composer arena); "off" is ``noslip_iterations = 0``.
      off_physics_steps_per_s, on_physics_steps_per_s: Physics steps per
        second, the best of the interleaved repeats.
      off_solver_iterations, on_solver_iterations: Constraint-solver
        iterations per physics step, NoSlip's included (``data.solver_niter``).
    """

    domain: str
    task: str
    noslip_iterations: int
    noslip_tolerance: float
    off_physics_steps_per_s: float
    on_physics_steps_per_s: float
    off_solver_iterations: float
    on_solver_iterations: float

    @property
    def ratio(self) -> float:
        """Throughput with NoSlip over throughput without (below 1: NoSlip costs time)."""
        return self.on_physics_steps_per_s / self.off_physics_steps_per_s


def _solver_iterations(model: mujoco.MjModel, start: mujoco.MjData, n_steps: int) -> float:
    """Mean solver iterations per step over ``n_steps`` steps from ``start``."""
    data = mujoco.MjData(model)
    mujoco.mj_copyData(data, model, start)
    total = 0
    for _ in range(n_steps):
        mujoco.mj_step(model, data)
        total += int(np.sum(data.solver_niter[: max(1, data.nisland)]))
    return total / n_steps


def noslip_cost(
    domain: str = "cube_medium",
    task: str = "stabilize_constant_noslip",
    *,
    n_steps: int = 5000,
    repeats: int = 3,
    seed: int = 0,
) -> NoslipCost:
    """Times raw ``mj_step`` on one task's model with NoSlip off and on, interleaved.

    Both copies of the model start from the state after ``env.reset()`` and
    hold the episode's initial joint forces; the mocap wrist stays put. "On"
    is dm_control's composer arena setting, which physics_defaults chooses
    (``physics_defaults.DM_CONTROL_NOSLIP_ITERATIONS``, tolerance
    ``DM_CONTROL_NOSLIP_TOLERANCE``), "off" ``noslip_iterations = 0``.

    Args:
      domain, task: The named task whose compiled model is timed.
      n_steps: Physics steps per timed run.
      repeats: Timed runs of each setting, interleaved; the best of each is kept.
      seed: Task seed.
    """
    if n_steps < 1 or repeats < 1:
        raise ValueError(f"n_steps and repeats must be >= 1, got {n_steps!r}, {repeats!r}")
    env = suite.load(domain, task, task_kwargs={"random": seed})
    env.reset()
    source = env.physics.model.ptr
    start = mujoco.MjData(source)
    mujoco.mj_copyData(start, source, env.physics.data.ptr)
    start.ctrl[:] = env.task.initial_joint_forces
    models = {"off": copy.copy(source), "on": copy.copy(source)}
    models["off"].opt.noslip_iterations = 0
    models["on"].opt.noslip_iterations = physics_defaults.DM_CONTROL_NOSLIP_ITERATIONS
    models["on"].opt.noslip_tolerance = physics_defaults.DM_CONTROL_NOSLIP_TOLERANCE
    best = {name: np.inf for name in models}
    for _ in range(repeats):
        for name, model in models.items():
            data = mujoco.MjData(model)
            mujoco.mj_copyData(data, model, start)
            t0 = time.perf_counter()
            mujoco.mj_step(model, data, nstep=n_steps)
            best[name] = min(best[name], time.perf_counter() - t0)
    iterations = {
        name: _solver_iterations(m, start, min(n_steps, 1000)) for name, m in models.items()
    }
    env.close()
    return NoslipCost(
        domain=domain,
        task=task,
        noslip_iterations=physics_defaults.DM_CONTROL_NOSLIP_ITERATIONS,
        noslip_tolerance=physics_defaults.DM_CONTROL_NOSLIP_TOLERANCE,
        off_physics_steps_per_s=n_steps / best["off"],
        on_physics_steps_per_s=n_steps / best["on"],
        off_solver_iterations=iterations["off"],
        on_solver_iterations=iterations["on"],
    )


@dataclasses.dataclass(frozen=True)
class PredictionCost:
    """One slip prediction (branch of ``horizon`` steps) against ``horizon`` raw mj_steps."""

    horizon: int
    prediction_s: float
    reference_loop_s: float
    raw_steps_s: float

    @property
    def ratio(self) -> float:
        """Prediction time over the time of the same number of raw mj_steps (goal <= 1.2)."""
        return self.prediction_s / self.raw_steps_s


def prediction_cost(horizon: int = 100, *, repeats: int = 5) -> PredictionCost:
    """Times one slip prediction against ``horizon`` raw ``mj_step`` calls.

    The model is the ``sphere_medium`` task's (a transferred embedded grasp,
    15 distance sensors); the raw steps run on a copy of the same state.
    """
    env = suite.load(
        "sphere_medium", "stabilize_constant", task_kwargs={"random": 0, "slip_horizon": horizon}
    )
    env.reset()
    env.step(env.task.initial_joint_forces)
    model, data = env.physics.model.ptr, env.physics.data.ptr
    predictor = env.task.slip_predictor
    pos, quat = env.task.wrist.future(horizon)
    pos, quat = pos[:, None, :], quat[:, None, :]
    ctrl = np.array(data.ctrl)
    best_pred, best_ref, best_raw = np.inf, np.inf, np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        predictor.predict(data, ctrl, pos, quat)
        best_pred = min(best_pred, time.perf_counter() - t0)
        t0 = time.perf_counter()
        predictor.reference_distances(data, ctrl, pos, quat)
        best_ref = min(best_ref, time.perf_counter() - t0)
        scratch = mujoco.MjData(model)
        mujoco.mj_copyData(scratch, model, data)
        t0 = time.perf_counter()
        mujoco.mj_step(model, scratch, nstep=horizon)
        best_raw = min(best_raw, time.perf_counter() - t0)
    return PredictionCost(horizon, best_pred, best_ref, best_raw)


@dataclasses.dataclass(frozen=True)
class SignalCost:
    """Env steps per second of a slip-aware task with two sets of slip signals.

    ``base`` is the task as registered (``full`` preset, ``thesis`` detector);
    ``plus`` adds ``task_kwargs`` (default: the ``full_plus`` preset with the
    ``slip_velocity`` detector) on the same episode and seed.
    """

    domain: str
    task: str
    plus_kwargs: dict
    base_env_steps_per_s: float
    plus_env_steps_per_s: float

    @property
    def ratio(self) -> float:
        """Step time with the added signals over the base step time (1.0 = free)."""
        return self.base_env_steps_per_s / self.plus_env_steps_per_s


def signal_cost(
    domain: str = "cube_medium",
    task: str = "stabilize_constant",
    *,
    plus_kwargs: dict | None = None,
    n_steps: int = 200,
    repeats: int = 3,
    seed: int = 0,
) -> SignalCost:
    """Times ``task`` as registered against it with ``plus_kwargs``, interleaved, best of each."""
    if plus_kwargs is None:
        plus_kwargs = {"observation_settings": "full_plus", "slip_detector": "slip_velocity"}
    envs = [
        suite.load(
            domain,
            task,
            task_kwargs={"random": seed, **extra},
            environment_kwargs={"time_limit": float("inf")},
        )
        for extra in ({}, plus_kwargs)
    ]
    best = [np.inf, np.inf]
    for _ in range(repeats):
        for i, env in enumerate(envs):
            env.reset()
            action = np.asarray(env.task.initial_joint_forces, dtype=np.float64)
            t0 = time.perf_counter()
            steps = 0
            while steps < n_steps:
                steps += 1
                if env.step(action).last():
                    break
            best[i] = min(best[i], (time.perf_counter() - t0) / steps)
    for env in envs:
        env.close()
    return SignalCost(domain, task, dict(plus_kwargs), 1.0 / best[0], 1.0 / best[1])

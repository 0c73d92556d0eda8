"""dm_env wrappers for learning on the grasp tasks.

``FingerGripAction`` replaces the task's 20 joint forces with 5 grip scales,
one per finger: the agent says how much harder (or softer) each finger should
press than it does in the transferred grasp, and the wrapper turns that into
joint forces:

    tau_j = tau0_j * (1 + scale * u_f(j)),   u in [-1, 1]^5

where tau0 are the episode's initial joint forces (the constant-force
baseline, ``env.task.initial_joint_forces``) and f(j) is joint j's finger. It
keeps the direction of each finger's contact force that transfer balanced
(thesis Sec. 3.7) and changes only its size, as a human squeeze does (Sec.
1.1), so the search space is the one a grip reflex lives in. u = 0 is the
baseline exactly (the pass-through start of Sec. 5.2). The wrapped task must
use ``action_mode='residual'``; the wrapper sends the offset tau - tau0.
"""

from __future__ import annotations

from typing import Any

import dm_env
import numpy as np
from dm_env import specs

from grab_suite.entities import FINGERS
from grab_suite.reflex_law import ReflexConfig, reflex_multiplier

__all__ = ["DEFAULT_GRIP_SCALE", "FingerGripAction", "ReflexGripAction"]

# u = +-1 doubles or releases a finger's grip: wide enough for the 10-40%
# human safety margin plus a reflex raise (thesis Sec. 1.1).
DEFAULT_GRIP_SCALE = 1.0
_JOINTS_PER_FINGER = 4  # CapsuleHand JOINT_NAMES: 4 per finger, thumb first


class FingerGripAction(dm_env.Environment):
    """Per-finger grip scales in [-1, 1] instead of 20 residual joint forces."""

    def __init__(self, environment: dm_env.Environment, scale: float = DEFAULT_GRIP_SCALE) -> None:
        task = getattr(environment, "task", None)
        if task is None or getattr(task, "action_mode", None) != "residual":
            raise ValueError(
                "FingerGripAction wraps a grab_suite task environment with action_mode='residual'"
            )
        if not scale > 0:
            raise ValueError(f"scale must be positive, got {scale!r}")
        self._env = environment
        self._scale = float(scale)
        self._spec = specs.BoundedArray(
            shape=(len(FINGERS),),
            dtype=np.float64,
            minimum=-np.ones(len(FINGERS)),
            maximum=np.ones(len(FINGERS)),
            name="\t".join(f"{finger}_grip" for finger in FINGERS),
        )

    @property
    def environment(self) -> dm_env.Environment:
        """The wrapped environment."""
        return self._env

    def __getattr__(self, name: str) -> Any:
        # task, physics, random_state, control_timestep, ... of the wrapped env.
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self._env, name)

    def joint_offsets(self, action: np.ndarray) -> np.ndarray:
        """The residual joint forces (N*m) of grip scales ``action``."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self._spec.shape:
            raise ValueError(f"grip action must have shape {self._spec.shape}, got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"grip action has non-finite values: {action}")
        u = np.repeat(np.clip(action, -1.0, 1.0), _JOINTS_PER_FINGER)
        return self._scale * u * self._env.task.initial_joint_forces

    def observe(self, timestep: dm_env.TimeStep, *, new_episode: bool = False) -> dm_env.TimeStep:
        """This wrapper's view of a timestep the wrapped environment produced elsewhere.

        For loops that step the wrapped environment themselves (a renderer) and
        use this wrapper only to turn actions into joint forces. Grip scales
        keep no state, so the timestep is returned as it is.
        """
        return timestep

    def reseed(self, seed: int) -> None:
        """Reseeds the wrapped environment's episode draws (takes effect at the next reset)."""
        self._env.random_state.seed(seed)

    def reset(self) -> dm_env.TimeStep:
        return self._env.reset()

    def step(self, action: np.ndarray) -> dm_env.TimeStep:
        return self._env.step(self.joint_offsets(action))

    def action_spec(self) -> specs.BoundedArray:
        return self._spec

    def observation_spec(self):
        return self._env.observation_spec()

    def reward_spec(self):
        return self._env.reward_spec()

    def discount_spec(self):
        return self._env.discount_spec()

    def close(self) -> None:
        self._env.close()


class ReflexGripAction(FingerGripAction):
    """Grip scales added to the slip reflex's: residual policy learning on a reflex.

    Each step the slip reflex law (``grab_suite.reflex_law``) updates its
    per-finger multipliers m from the observation's ``slip_prediction`` and
    the agent's grip scales u are added on top:

        tau_j = tau0_j * (m_f(j) + scale * u_f(j))

    so u = 0 is the reflex exactly (the residual-policy-learning start of
    Silver et al. 2018, "Residual Policy Learning", with the reflex as the
    base controller). The reflex's multipliers join the observation as
    ``reflex_multiplier`` (5,), so the policy knows the state of the squeeze
    it corrects. The task needs the slip prediction among its observations.
    """

    def __init__(
        self,
        environment: dm_env.Environment,
        scale: float = DEFAULT_GRIP_SCALE,
        reflex: ReflexConfig | None = None,
    ) -> None:
        super().__init__(environment, scale)
        if "slip_prediction" not in environment.observation_spec():
            raise ValueError("ReflexGripAction needs a task with the slip_prediction observable")
        self._reflex = ReflexConfig() if reflex is None else reflex
        self._multiplier = np.ones(len(FINGERS))
        self._last: dict[str, np.ndarray] | None = None

    def observe(self, timestep: dm_env.TimeStep, *, new_episode: bool = False) -> dm_env.TimeStep:
        """The timestep with ``reflex_multiplier``; ``new_episode`` restarts the squeeze at 1."""
        if new_episode or timestep.first():
            self._multiplier = np.ones(len(FINGERS))
        return self._observe(timestep)

    def _observe(self, timestep: dm_env.TimeStep) -> dm_env.TimeStep:
        self._last = timestep.observation
        observation = dict(timestep.observation)
        observation["reflex_multiplier"] = self._multiplier.copy()
        return timestep._replace(observation=observation)

    def reset(self) -> dm_env.TimeStep:
        self._multiplier = np.ones(len(FINGERS))
        return self._observe(self._env.reset())

    def joint_offsets(self, action: np.ndarray) -> np.ndarray:
        u = super().joint_offsets(action)  # scale * u * tau0, validated
        if self._last is not None:
            self._multiplier = reflex_multiplier(
                self._reflex, self._multiplier, self._last["slip_prediction"]
            )
        reflex = np.repeat(self._multiplier - 1.0, _JOINTS_PER_FINGER)
        return u + reflex * self._env.task.initial_joint_forces

    def step(self, action: np.ndarray) -> dm_env.TimeStep:
        timestep = self._env.step(self.joint_offsets(action))
        if timestep.first():  # the step started a new episode
            self._multiplier = np.ones(len(FINGERS))
        return self._observe(timestep)

    def observation_spec(self):
        spec = dict(self._env.observation_spec())
        spec["reflex_multiplier"] = specs.Array((len(FINGERS),), np.float64, "reflex_multiplier")
        return spec

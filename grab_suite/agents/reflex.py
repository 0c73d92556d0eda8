"""A non-learned slip reflex: squeeze the fingers that are about to slip.

``SlipReflex`` is an acme ``Actor`` that applies the reflex law of
``grab_suite.reflex_law`` (per-finger force multipliers that jump with
predicted slip and decay back to 1; ``ReflexConfig`` and
``reflex_multiplier`` are re-exported here). It is for
``action_mode='residual'`` tasks whose observation has ``slip_prediction``
(the ``full`` preset). It holds the baseline (a zero residual) on an
episode's first step and reads the initial joint forces from the
``joints_torque`` that step reports (the motor forces of the last step; zero
at the reset, when none has been applied).
"""

from __future__ import annotations

import acme
import dm_env
import numpy as np

from grab_suite.entities import FINGERS
from grab_suite.reflex_law import ReflexConfig, reflex_multiplier

__all__ = ["ReflexConfig", "SlipReflex", "reflex_multiplier"]

_JOINTS_PER_FINGER = 4  # JOINT_NAMES: 4 per finger, thumb first


def _key(observation: dict[str, np.ndarray], suffix: str) -> np.ndarray:
    for name, value in observation.items():
        if name == suffix or name.endswith("/" + suffix):
            return np.asarray(value)
    raise KeyError(
        f"the slip reflex needs the observation {suffix!r}; got {sorted(observation)} "
        "(use a task with slip inputs, e.g. stabilize_exponential, in residual mode)"
    )


class SlipReflex(acme.core.Actor):
    """Residual joint forces that raise the grip of fingers predicted to slip."""

    def __init__(
        self, spec: acme.specs.EnvironmentSpec, config: ReflexConfig = ReflexConfig()
    ) -> None:
        if spec.actions.shape != (_JOINTS_PER_FINGER * len(FINGERS),):
            raise ValueError(f"the reflex drives 20 joint forces, got {spec.actions.shape}")
        self._spec = spec.actions
        self._config = config
        self._initial: np.ndarray | None = None
        self._multiplier = np.ones(len(FINGERS))

    @property
    def multiplier(self) -> np.ndarray:
        """The current per-finger force multipliers (thumb first)."""
        return self._multiplier.copy()

    def observe_first(self, timestep: dm_env.TimeStep) -> None:
        self._initial = None
        self._multiplier = np.ones(len(FINGERS))

    def observe(self, action: np.ndarray, next_timestep: dm_env.TimeStep) -> None:
        if self._initial is None:  # the first step held the initial forces
            torque = _key(next_timestep.observation, "joints_torque")
            self._initial = np.asarray(torque, dtype=np.float64).copy()

    def update(self, wait: bool = False) -> None:
        pass

    def select_action(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        if self._initial is None:
            return np.zeros(self._spec.shape)
        self._multiplier = reflex_multiplier(
            self._config, self._multiplier, _key(observation, "slip_prediction")
        )
        scale = np.repeat(self._multiplier, _JOINTS_PER_FINGER)
        action = (scale - 1.0) * self._initial
        return np.clip(action, self._spec.minimum, self._spec.maximum)

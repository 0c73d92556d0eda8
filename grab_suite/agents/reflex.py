"""A non-learned slip reflex: squeeze the fingers that are about to slip.

People hold objects with a 10-40% safety margin above the slip limit and
raise their grip force within about 100 ms of a slip (thesis Sec. 1.1). The
reflex does the same with the task's slip prediction (thesis Sec. 3.9): for
each finger, the imminence of slip is 1 - (normalised time to the earliest
predicted slip of its three segments), 0 when no slip is predicted within the
horizon and 1 when it is predicted now. The finger's joint forces are its
initial forces times a multiplier

    m_f(t) = max(1 + gain * imminence_f(t),  1 + (m_f(t-1) - 1) * decay)

that jumps with predicted slip and relaxes back to 1 with ``decay`` per
control step (a squeeze outlasts its trigger, as a human grip does). With
``share`` > 0 each finger also takes that fraction of the strongest finger's
raise: the object slips as a whole, and opposing fingers must squeeze
together to stay in balance.

It is an acme ``Actor`` for ``action_mode='residual'`` tasks whose
observation has ``slip_prediction`` (the ``full`` preset). It holds the
baseline (a zero residual) on an episode's first step and reads the initial
joint forces from the ``joints_torque`` that step reports (the motor forces
of the last step; zero at the reset, when none has been applied).
"""

from __future__ import annotations

import dataclasses

import dm_env
import numpy as np

from grab_suite._acme import acme
from grab_suite.entities import FINGERS

__all__ = ["ReflexConfig", "SlipReflex", "reflex_multiplier"]

_SEGMENTS_PER_FINGER = 3  # CONTACT_SEGMENTS: proximal, middle, distal per finger
_JOINTS_PER_FINGER = 4  # JOINT_NAMES: 4 per finger, thumb first


@dataclasses.dataclass(frozen=True)
class ReflexConfig:
    """Reflex parameters.

    Attributes:
      gain: Force multiplier raise at imminence 1 (0.5: 50% more force, the
        upper end of the human safety margin, Sec. 1.1, plus its reaction).
      decay: Per-control-step decay of the raise (0.97 at 10 ms: a time
        constant of about 0.33 s).
      share: Fraction of the strongest finger's raise every finger takes.
    """

    gain: float = 0.5
    decay: float = 0.97
    share: float = 0.5

    def __post_init__(self) -> None:
        if not (self.gain >= 0 and 0 <= self.decay < 1 and 0 <= self.share <= 1):
            raise ValueError(f"invalid reflex parameters {self}")


def _key(observation: dict[str, np.ndarray], suffix: str) -> np.ndarray:
    for name, value in observation.items():
        if name == suffix or name.endswith("/" + suffix):
            return np.asarray(value)
    raise KeyError(
        f"the slip reflex needs the observation {suffix!r}; got {sorted(observation)} "
        "(use a task with slip inputs, e.g. stabilize_exponential, in residual mode)"
    )


def reflex_multiplier(
    config: ReflexConfig, previous: np.ndarray, slip_prediction: np.ndarray
) -> np.ndarray:
    """One step of the reflex: the new per-finger multipliers (thumb first).

    Args:
      config: The reflex parameters.
      previous: (5,) multipliers of the last step (ones at the start).
      slip_prediction: (15,) normalised times to predicted slip per segment.
    """
    tau = np.asarray(slip_prediction, dtype=np.float64).reshape(len(FINGERS), _SEGMENTS_PER_FINGER)
    imminence = 1.0 - np.clip(tau.min(axis=1), 0.0, 1.0)
    raise_ = np.maximum(config.gain * imminence, (previous - 1.0) * config.decay)
    raise_ = np.maximum(raise_, config.share * raise_.max())
    return 1.0 + raise_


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

"""The slip reflex's control law: squeeze the fingers that are about to slip.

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

This module is the law alone (a dataclass and numpy), shared by the acme
controller ``grab_suite.agents.reflex.SlipReflex`` and the action wrapper
``grab_suite.wrappers.ReflexGripAction``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from grab_suite.entities import FINGERS

__all__ = ["ReflexConfig", "reflex_multiplier"]

_SEGMENTS_PER_FINGER = 3  # CONTACT_SEGMENTS: proximal, middle, distal per finger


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

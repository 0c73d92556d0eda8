"""Slip ground truth and the scores of a slip signal against it.

Everything here works on per-segment time series sampled at the physics
timestep: arrays of shape (T, N), T steps and N contact segments.

Ground truth (``SlipTruth``):

* The **sliding speed** of a segment at a step is the largest tangential
  relative velocity at its contacts with the object (the tangential rows of
  MuJoCo's ``efc_vel``), 0 without contact
  (``grab_suite.observables.contacts.sliding_speeds``).
* A step **slides** when that speed exceeds ``speed_threshold`` (5 mm/s: ten
  times the 0.1-0.5 mm/s creep of held grasps under MuJoCo's soft contacts).
* A **slip event** is a run of sliding steps, merged across gaps shorter than
  ``quiet_s`` (50 ms), in which some ``onset_window_s`` (10 ms) window holds
  at least ``onset_min_steps`` (3) sliding steps: a single 1 ms spike is not
  slip. Its **onset** is the first sliding step whose window does (spikes
  before it in the run are not slip), so it follows at least ``quiet_s``
  without slip. Slip steps are the sliding steps of slip events from the
  onset on.

Detector scores (``detector_scores``), per segment, with a tolerance of
``tolerance_s`` (50 ms):

* An **alarm onset** is a flagged step after at least ``quiet_s`` without a
  flag. It is a true alarm when a slip step lies within the tolerance of it;
  **precision** is the fraction of true alarms.
* A slip onset is **detected** when a flag lies within the tolerance of it;
  **recall** is the fraction detected, and the **latency** is the first such
  flag's time minus the onset (negative: flagged before).
* ``step_precision`` / ``step_recall`` compare flags and slip steps step by
  step, with no tolerance.

Predictor scores (``prediction_scores``), from the predictions made at the
control steps: a prediction made at step c says "slip within the horizon" when
its normalised time to slip is below 1; it is right when a slip step lies in
[c, c + H). Only segment-steps in contact with the object somewhere in that
window count (segments far from the object are trivially right). An onset is
**predicted** when a prediction made before it, whose horizon reaches it, says
slip; its **lead** is the onset's time minus the earliest such prediction.
An onset less than a horizon into the series cannot be predicted a whole
horizon ahead, so the same two figures are also given over the onsets at
least one horizon in (``*_after_horizon``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import ndimage

from grab_suite.observables.slip import check_positive

__all__ = [
    "SlipTruth",
    "alarm_onsets",
    "detector_scores",
    "prediction_scores",
    "within",
]


@dataclasses.dataclass(frozen=True)
class SlipTruth:
    """Ground-truth slip: thresholds on the sliding speed (see the module docstring).

    Attributes:
      speed_threshold: Sliding speed above which a step slides (m/s).
      onset_window_s: Window at an event's start (s).
      onset_min_steps: Sliding steps the onset window must hold.
      quiet_s: Gap that separates events, and the quiet before an onset (s).
      tolerance_s: Tolerance of the detector scores (s).
      timestep: Sampling period (s): the physics timestep.
    """

    speed_threshold: float = 0.005
    onset_window_s: float = 0.010
    onset_min_steps: int = 3
    quiet_s: float = 0.050
    tolerance_s: float = 0.050
    timestep: float = 0.001

    def __post_init__(self) -> None:
        check_positive(
            self, "speed_threshold", "onset_window_s", "quiet_s", "tolerance_s", "timestep"
        )
        if not 1 <= self.onset_min_steps <= self.steps(self.onset_window_s):
            raise ValueError(
                f"SlipTruth.onset_min_steps must be between 1 and the onset window's "
                f"{self.steps(self.onset_window_s)} steps, got {self.onset_min_steps}"
            )

    def steps(self, seconds: float) -> int:
        """``seconds`` in whole timesteps (at least 1)."""
        return max(1, round(seconds / self.timestep))

    def events(self, speed: np.ndarray) -> list[list[tuple[int, int]]]:
        """Per segment, the slip events as (first, last) sliding steps, inclusive."""
        sliding = _as_series(speed) > self.speed_threshold
        quiet, window = self.steps(self.quiet_s), self.steps(self.onset_window_s)
        events = []
        for column in sliding.T:
            steps = np.flatnonzero(column)
            found = []
            if len(steps):
                breaks = np.flatnonzero(np.diff(steps) > quiet) + 1
                for run in np.split(steps, breaks):
                    # sliding steps in [s, s + window) for each sliding step s of the run
                    held = np.searchsorted(run, run + window) - np.arange(len(run))
                    start = np.flatnonzero(held >= self.onset_min_steps)
                    if len(start):
                        found.append((int(run[start[0]]), int(run[-1])))
            events.append(found)
        return events

    def slip_steps(self, speed: np.ndarray) -> np.ndarray:
        """(T, N) bool: the sliding steps of slip events."""
        speed = _as_series(speed)
        out = np.zeros(speed.shape, dtype=bool)
        for s, found in enumerate(self.events(speed)):
            for first, last in found:
                out[first : last + 1, s] = True
        return out & (speed > self.speed_threshold)


def _as_series(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values)
    if values.ndim != 2:
        raise ValueError(f"expected a (T, N) series, got shape {values.shape}")
    return values


def within(flags: np.ndarray, steps: int) -> np.ndarray:
    """(T, N) bool: a flag lies within ``steps`` of each step (same segment)."""
    flags = _as_series(flags).astype(bool)
    if steps <= 0:
        return flags.copy()
    return ndimage.maximum_filter1d(flags.astype(np.uint8), 2 * steps + 1, axis=0) > 0


def alarm_onsets(flags: np.ndarray, quiet: int) -> list[np.ndarray]:
    """Per segment, the flagged steps that follow at least ``quiet`` steps without a flag."""
    flags = _as_series(flags).astype(bool)
    out = []
    for column in flags.T:
        steps = np.flatnonzero(column)
        if not len(steps):
            out.append(steps)
            continue
        keep = np.concatenate([[True], np.diff(steps) > quiet])
        out.append(steps[keep])
    return out


def detector_scores(
    episodes: Sequence[tuple[np.ndarray, np.ndarray]], truth: SlipTruth = SlipTruth()
) -> dict[str, Any]:
    """Scores of a detector over episodes of (flags, sliding speed), each (T, N).

    Returns counts and the scores of the module docstring: ``precision``,
    ``recall``, ``latency_ms`` (one per detected onset), ``step_precision``,
    ``step_recall``, and the fraction of sliding steps no flag lies within the
    tolerance of (``missed_slip_steps``).
    """
    tol, quiet = truth.steps(truth.tolerance_s), truth.steps(truth.quiet_s)
    alarms = true_alarms = onsets = detected = 0
    latencies: list[float] = []
    flagged = flagged_slip = slip = slip_flagged = slip_near = 0
    for flags, speed in episodes:
        flags = _as_series(flags).astype(bool)
        speed = _as_series(speed)
        if flags.shape != speed.shape:
            raise ValueError(f"flags {flags.shape} and speeds {speed.shape} differ in shape")
        slip_steps = truth.slip_steps(speed)
        near_slip = within(slip_steps, tol)
        near_flag = within(flags, tol)
        for s, starts in enumerate(alarm_onsets(flags, quiet)):
            alarms += len(starts)
            true_alarms += int(np.count_nonzero(near_slip[starts, s]))
        horizon = len(flags)
        for s, found in enumerate(truth.events(speed)):
            for first, _ in found:
                onsets += 1
                lo, hi = max(0, first - tol), min(horizon, first + tol + 1)
                hits = np.flatnonzero(flags[lo:hi, s])
                if len(hits):
                    detected += 1
                    latencies.append((lo + hits[0] - first) * truth.timestep * 1e3)
        flagged += int(flags.sum())
        flagged_slip += int((flags & slip_steps).sum())
        slip += int(slip_steps.sum())
        slip_flagged += int((flags & slip_steps).sum())
        slip_near += int((near_flag & slip_steps).sum())
    return {
        "alarms": alarms,
        "onsets": onsets,
        "precision": true_alarms / alarms if alarms else float("nan"),
        "recall": detected / onsets if onsets else float("nan"),
        "latency_ms": latencies,
        "latency_ms_median": float(np.median(latencies)) if latencies else float("nan"),
        "step_precision": flagged_slip / flagged if flagged else float("nan"),
        "step_recall": slip_flagged / slip if slip else float("nan"),
        "missed_slip_steps": 1.0 - slip_near / slip if slip else float("nan"),
    }


def prediction_scores(
    episodes: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    horizon: int,
    truth: SlipTruth = SlipTruth(),
) -> dict[str, Any]:
    """Scores of a predictor over episodes.

    Each episode is (steps, time_to_slip, speed, in_contact): the physics-step
    index of each prediction (C,), the predictions (C, N) in [0, 1], the
    sliding speed (T, N) and contact (T, N) of the live run.
    """
    tp = fp = fn = tn = 0
    onsets = predicted = late = 0
    leads: list[float] = []
    late_leads: list[float] = []
    for steps, tau, speed, in_contact in episodes:
        steps = np.asarray(steps, dtype=int)
        tau = _as_series(tau)
        speed, in_contact = _as_series(speed), _as_series(in_contact)
        if tau.shape != (len(steps), speed.shape[1]) or in_contact.shape != speed.shape:
            raise ValueError(
                f"predictions {tau.shape} must be (len(steps) = {len(steps)}, N) and contact "
                f"{in_contact.shape} must match speeds {speed.shape}"
            )
        slip_steps = truth.slip_steps(speed)
        length = len(slip_steps)
        # slip (contact) within [c, c + H): cumulative sums over the steps
        cum_slip = np.vstack([np.zeros((1, slip_steps.shape[1])), np.cumsum(slip_steps, 0)])
        cum_contact = np.vstack(
            [np.zeros((1, slip_steps.shape[1])), np.cumsum(_as_series(in_contact), 0)]
        )
        ends = np.minimum(steps + horizon, length)
        starts = np.minimum(steps, length)
        actual = (cum_slip[ends] - cum_slip[starts]) > 0
        relevant = (cum_contact[ends] - cum_contact[starts]) > 0
        said = tau < 1.0
        tp += int((said & actual & relevant).sum())
        fp += int((said & ~actual & relevant).sum())
        fn += int((~said & actual & relevant).sum())
        tn += int((~said & ~actual & relevant).sum())
        for s, found in enumerate(truth.events(speed)):
            for first, _ in found:
                onsets += 1
                late += first >= horizon
                ahead = np.flatnonzero((steps < first) & (steps + horizon > first) & said[:, s])
                if len(ahead):
                    predicted += 1
                    leads.append((first - steps[ahead[0]]) * truth.timestep * 1e3)
                    if first >= horizon:
                        late_leads.append(leads[-1])
    total = tp + fp + fn + tn
    return {
        "segment_steps": total,
        "accuracy": (tp + tn) / total if total else float("nan"),
        "precision": tp / (tp + fp) if tp + fp else float("nan"),
        "recall": tp / (tp + fn) if tp + fn else float("nan"),
        "onsets": onsets,
        "onsets_predicted": predicted / onsets if onsets else float("nan"),
        "lead_ms": leads,
        "lead_ms_median": float(np.median(leads)) if leads else float("nan"),
        "onsets_after_horizon": late,
        "onsets_predicted_after_horizon": len(late_leads) / late if late else float("nan"),
        "lead_ms_median_after_horizon": float(np.median(late_leads))
        if late_leads
        else float("nan"),
    }

"""Slip detection from contact-distance zero crossings (thesis Sec. 3.9, Fig. 3.11).

MuJoCo's soft contacts couple incipient slip with motion along the normal:
an unstable contact's distance oscillates up to zero and back, so it crosses
zero at a frequency that grows with the degree of slip, while a stable
contact settles at a negative distance and only creeps (constant slip, Sec.
3.4.4). The detector counts, per segment, the zero crossings of its contact
distance over a sliding window and turns them into a frequency; non-constant
slip is a frequency above a threshold.

A crossing is a change of contact state: in contact (distance < 0) to out of
contact (distance >= 0), or back. Both directions count, so one loss and
regain of contact is two crossings.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["SlipDetector", "SlipDetectorConfig", "count_crossings", "crossing_frequency"]


@dataclasses.dataclass(frozen=True)
class SlipDetectorConfig:
    """Parameters of the zero-crossing slip detector.

    Attributes:
      window_s: Length of the sliding window (s). 50 ms: half the human grip
        reflex latency (thesis Sec. 1.1), long enough to see several
        oscillations at the 100-1000 Hz crossing rates of a slipping contact
        at the 1 ms timestep (thesis Fig. 3.11).
      frequency_threshold_hz: Crossing frequency above which slip counts as
        non-constant. The slip characterisation study (``grab-suite
        slip-characterize``, sphere on a wall) finds holding contacts at 0 Hz
        and slipping ones at 40.8 Hz and up (T = 0.02 s) or 61.2 Hz and up
        (T = 0.005 s) over a 50 ms window; 20 Hz lies inside both gaps.
      timestep: Sampling period of the distances (s): the physics timestep.
    """

    window_s: float = 0.05
    frequency_threshold_hz: float = 20.0
    timestep: float = 0.001

    def __post_init__(self) -> None:
        for name in ("window_s", "frequency_threshold_hz", "timestep"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"SlipDetectorConfig.{name} must be positive, got {value!r}")
        if self.window_s < 2 * self.timestep:
            raise ValueError("SlipDetectorConfig.window_s must span at least two samples")

    @property
    def window_samples(self) -> int:
        return max(2, round(self.window_s / self.timestep))


def count_crossings(distances: np.ndarray) -> np.ndarray:
    """Zero crossings along the last axis of ``distances`` (..., T) -> (...)."""
    distances = np.asarray(distances, dtype=float)
    in_contact = distances < 0.0
    return np.sum(in_contact[..., 1:] != in_contact[..., :-1], axis=-1)


def crossing_frequency(distances: np.ndarray, timestep: float) -> np.ndarray:
    """Crossings per second over the span of ``distances`` (..., T)."""
    distances = np.asarray(distances, dtype=float)
    span = (distances.shape[-1] - 1) * timestep
    if span <= 0:
        raise ValueError("need at least two samples to measure a crossing frequency")
    return count_crossings(distances) / span


class SlipDetector:
    """Sliding-window zero-crossing detector for N contact segments.

    Feed one distance per segment per physics step with :meth:`update`;
    :meth:`frequency` and :meth:`slipping` read the current window. A segment
    with no contact reports a positive distance (out of contact).
    """

    def __init__(self, n_segments: int, config: SlipDetectorConfig = SlipDetectorConfig()):
        if n_segments < 1:
            raise ValueError(f"n_segments must be >= 1, got {n_segments}")
        self._config = config
        self._n = n_segments
        self._window = np.ones((config.window_samples, n_segments))  # out of contact
        self._count = 0

    @property
    def config(self) -> SlipDetectorConfig:
        return self._config

    def reset(self, distances: np.ndarray | None = None) -> None:
        """Empties the window (optionally filled with the current distances)."""
        fill = np.ones(self._n) if distances is None else self._checked(distances)
        self._window[:] = fill
        self._count = 0

    def _checked(self, distances: np.ndarray) -> np.ndarray:
        distances = np.asarray(distances, dtype=float)
        if distances.shape != (self._n,):
            raise ValueError(f"expected {self._n} distances, got shape {distances.shape}")
        return np.where(np.isfinite(distances), distances, 1.0)

    def update(self, distances: np.ndarray) -> None:
        """Adds one sample per segment (m; >= 0 or non-finite = no contact)."""
        self._window = np.roll(self._window, -1, axis=0)
        self._window[-1] = self._checked(distances)
        self._count += 1

    def frequency(self) -> np.ndarray:
        """(N,) crossing frequency over the window (Hz)."""
        filled = min(self._count, len(self._window))  # samples actually seen
        if filled < 2:
            return np.zeros(self._n)
        return crossing_frequency(self._window[-filled:].T, self._config.timestep)

    def slipping(self) -> np.ndarray:
        """(N,) bool: non-constant slip on each segment."""
        return self.frequency() > self._config.frequency_threshold_hz

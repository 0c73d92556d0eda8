"""Observables: slip detection (and, to come, the mocap wrist, contacts and presets)."""

from grab_suite.observables.slip import (
    SlipDetector,
    SlipDetectorConfig,
    count_crossings,
    crossing_frequency,
)

__all__ = ["SlipDetector", "SlipDetectorConfig", "count_crossings", "crossing_frequency"]

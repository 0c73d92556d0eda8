"""Observables: per-segment contact sensors, slip detection and prediction, presets.

``contacts`` (sensors and contact forces), ``slip`` (the zero-crossing
detector), ``prediction`` (branching the simulation) and ``presets`` (which
observables a task enables) are submodules; the detector is re-exported here.
"""

from grab_suite.observables.slip import (
    SlipDetector,
    SlipDetectorConfig,
    count_crossings,
    crossing_frequency,
)

__all__ = ["SlipDetector", "SlipDetectorConfig", "count_crossings", "crossing_frequency"]

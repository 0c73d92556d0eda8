"""Observables: per-segment contact sensors, slip detection and prediction, presets.

``contacts`` (sensors and contact forces), ``slip`` (the slip
detectors), ``prediction`` (branching the simulation) and ``presets`` (which
observables a task enables) are submodules; the detector is re-exported here.
"""

from grab_suite.observables.slip import (
    DETECTORS,
    SlipDetector,
    SlipDetectorConfig,
    TactileDetectorConfig,
    count_crossings,
    crossing_frequency,
    resolve_detector,
)

__all__ = [
    "DETECTORS",
    "SlipDetector",
    "SlipDetectorConfig",
    "TactileDetectorConfig",
    "count_crossings",
    "crossing_frequency",
    "resolve_detector",
]

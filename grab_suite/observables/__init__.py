"""Observables: per-segment contact sensors, slip detection and prediction, presets.

``contacts`` (sensors and contact forces), ``slip`` (the slip
detectors), ``prediction`` (branching the simulation) and ``presets`` (which
observables a task enables) are submodules; the detectors and the prediction
settings are re-exported here.
"""

from grab_suite.observables.prediction import (
    PREDICTION_PRESETS,
    PredictionConfig,
    resolve_prediction,
)
from grab_suite.observables.slip import (
    DETECTORS,
    Detector,
    SlipDetector,
    SlipDetectorConfig,
    SlipVelocityDetectorConfig,
    TactileDetectorConfig,
    count_crossings,
    crossing_frequency,
    resolve_detector,
)

__all__ = [
    "DETECTORS",
    "PREDICTION_PRESETS",
    "Detector",
    "PredictionConfig",
    "SlipDetector",
    "SlipDetectorConfig",
    "SlipVelocityDetectorConfig",
    "TactileDetectorConfig",
    "count_crossings",
    "crossing_frequency",
    "resolve_detector",
    "resolve_prediction",
]

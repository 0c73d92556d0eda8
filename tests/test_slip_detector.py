"""The zero-crossing slip detector on constructed distance sequences."""

import numpy as np
import pytest

from grab_suite.observables import (
    SlipDetector,
    SlipDetectorConfig,
    count_crossings,
    crossing_frequency,
)


def test_counts_both_directions():
    d = np.array([-1e-4, -1e-4, 1e-5, 2e-5, -1e-4, -2e-4, 0.0, -1e-4])
    # in contact -> out (1), out -> in (2), in -> out at exactly 0 (3), -> in (4)
    assert count_crossings(d) == 4
    assert count_crossings(np.full(10, -1e-4)) == 0  # stable contact
    assert count_crossings(np.full(10, 1e-3)) == 0  # never in contact


def test_frequency_of_a_known_oscillation():
    dt = 0.001
    t = np.arange(1001) * dt  # 1 s
    d = -1e-4 + 2e-4 * np.sin(2 * np.pi * 50 * t + 0.3)  # 50 Hz, crosses twice a period
    assert crossing_frequency(d, dt) == pytest.approx(100.0, abs=2.0)
    settled = -1e-4 * (1 + np.exp(-t / 0.01) * np.sin(2 * np.pi * 50 * t))  # decays, stays < 0
    assert crossing_frequency(settled, dt) == 0.0


def test_detector_window_and_threshold():
    config = SlipDetectorConfig(window_s=0.02, frequency_threshold_hz=100.0, timestep=0.001)
    detector = SlipDetector(2, config)
    # Segment 0 oscillates every 2 ms (500 Hz crossings); segment 1 holds.
    for k in range(40):
        detector.update(np.array([-1e-4 if k % 2 else 1e-5, -1e-4]))
    frequency = detector.frequency()
    assert frequency[0] == pytest.approx(1000.0, rel=0.06)  # 19 crossings / 19 ms
    assert frequency[1] == 0.0
    np.testing.assert_array_equal(detector.slipping(), [True, False])
    # The window slides: 20 quiet samples later segment 0 is no longer slipping.
    for _ in range(20):
        detector.update(np.array([-1e-4, -1e-4]))
    np.testing.assert_array_equal(detector.slipping(), [False, False])


def test_missing_contacts_and_bad_input():
    detector = SlipDetector(3)
    detector.update(np.array([np.nan, np.inf, -1e-4]))  # non-finite = no contact
    detector.update(np.array([-1e-4, -1e-4, -1e-4]))
    assert detector.frequency()[0] > 0 and detector.frequency()[2] == 0
    with pytest.raises(ValueError, match="expected 3 distances"):
        detector.update(np.zeros(2))
    with pytest.raises(ValueError, match="window_s"):
        SlipDetectorConfig(window_s=0.0)
    with pytest.raises(ValueError, match="two samples"):
        crossing_frequency(np.zeros(1), 0.001)

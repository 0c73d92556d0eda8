"""Slip ground truth and the detector and predictor scores, on hand-built series.

Covers ``SlipTruth`` (parameter checks, slip events and slip steps),
``within``, ``alarm_onsets``, ``detector_scores`` and ``prediction_scores``
of ``grab_suite.analysis.slip_metrics``. Every series is sampled at the 1 ms
physics timestep, so step counts and milliseconds coincide.
"""

import math

import numpy as np
import pytest

from grab_suite.analysis.slip_metrics import (
    SlipTruth,
    alarm_onsets,
    detector_scores,
    prediction_scores,
    within,
)

SLIDING = 0.01  # 10 mm/s, above the 5 mm/s default threshold


def speeds(length, *columns):
    """(length, N) sliding speed: column s slides at the steps in ``columns[s]``."""
    out = np.zeros((length, len(columns)))
    for s, steps in enumerate(columns):
        out[list(steps), s] = SLIDING
    return out


def flag_series(length, *columns):
    """(length, N) bool flags: column s is set at the steps in ``columns[s]``."""
    out = np.zeros((length, len(columns)), dtype=bool)
    for s, steps in enumerate(columns):
        out[list(steps), s] = True
    return out


# --- SlipTruth ---------------------------------------------------------------


def test_truth_defaults_in_steps():
    truth = SlipTruth()
    assert truth.steps(truth.quiet_s) == 50
    assert truth.steps(truth.onset_window_s) == 10
    assert truth.steps(truth.tolerance_s) == 50
    assert truth.steps(1e-5) == 1  # at least one step
    assert SlipTruth(timestep=0.002).steps(0.05) == 25


@pytest.mark.parametrize(
    "name, value",
    [
        ("speed_threshold", 0.0),
        ("speed_threshold", -0.001),
        ("onset_window_s", 0.0),
        ("quiet_s", -0.05),
        ("tolerance_s", math.inf),
        ("timestep", math.nan),
        ("timestep", 0.0),
    ],
)
def test_truth_rejects_non_positive_parameters(name, value):
    with pytest.raises(ValueError, match=f"SlipTruth.{name}"):
        SlipTruth(**{name: value})


def test_truth_onset_min_steps_must_fit_the_window():
    with pytest.raises(ValueError, match="onset_min_steps"):
        SlipTruth(onset_min_steps=0)
    with pytest.raises(ValueError, match="onset_min_steps"):
        SlipTruth(onset_min_steps=11)  # the 10 ms window holds 10 steps
    assert SlipTruth(onset_min_steps=10).onset_min_steps == 10
    assert SlipTruth(onset_min_steps=1).onset_min_steps == 1


def test_event_needs_enough_sliding_steps_at_its_start():
    truth = SlipTruth()
    # 3 sliding steps within the first 10 ms (steps 20..29): an event.
    assert truth.events(speeds(200, [20, 25, 29])) == [[(20, 29)]]
    # The third one at step 30 is outside the onset window: no event.
    assert truth.events(speeds(200, [20, 25, 30])) == [[]]
    # Three consecutive steps: an event.
    assert truth.events(speeds(200, range(20, 23))) == [[(20, 22)]]
    # Two sliding steps are not enough.
    assert truth.events(speeds(200, [20, 21])) == [[]]
    # A lower minimum accepts them.
    assert SlipTruth(onset_min_steps=2).events(speeds(200, [20, 21])) == [[(20, 21)]]


def test_single_spike_is_not_slip():
    truth = SlipTruth()
    speed = speeds(200, [100])
    assert truth.events(speed) == [[]]
    assert not truth.slip_steps(speed).any()


def test_speed_at_the_threshold_does_not_slide():
    truth = SlipTruth()
    speed = np.zeros((100, 1))
    speed[10:30] = truth.speed_threshold  # not above it
    assert truth.events(speed) == [[]]
    speed[10:30] = truth.speed_threshold * 1.001
    assert truth.events(speed) == [[(10, 29)]]


def test_runs_closer_than_quiet_merge_farther_are_two_events():
    truth = SlipTruth()
    # 20..24 and 74..78: 49 steps without sliding between them (< 50): one event.
    merged = speeds(200, [*range(20, 25), *range(74, 79)])
    assert truth.events(merged) == [[(20, 78)]]
    # Its slip steps are its sliding steps only, not the gap.
    slip = truth.slip_steps(merged)
    np.testing.assert_array_equal(np.flatnonzero(slip[:, 0]), [*range(20, 25), *range(74, 79)])
    # 20..24 and 75..79: 50 steps without sliding: two events.
    apart = speeds(200, [*range(20, 25), *range(75, 80)])
    assert truth.events(apart) == [[(20, 24), (75, 79)]]
    assert truth.slip_steps(apart).sum() == 10


def test_short_tail_run_is_part_of_the_event_before_it():
    truth = SlipTruth()
    # A lone spike 30 steps after an event merges into it (and is a slip step);
    # on its own it would not be an event.
    speed = speeds(200, [*range(20, 25), 55])
    assert truth.events(speed) == [[(20, 55)]]
    assert truth.slip_steps(speed)[55, 0]


def test_events_are_per_segment():
    truth = SlipTruth()
    speed = speeds(300, range(10, 20), [50], range(200, 205))
    assert truth.events(speed) == [[(10, 19)], [], [(200, 204)]]
    slip = truth.slip_steps(speed)
    assert slip.shape == (300, 3)
    assert slip[:, 0].sum() == 10 and not slip[:, 1].any() and slip[:, 2].sum() == 5


def test_truth_rejects_non_2d_speeds():
    with pytest.raises(ValueError, match=r"\(T, N\) series"):
        SlipTruth().events(np.zeros(10))
    with pytest.raises(ValueError, match=r"\(T, N\) series"):
        SlipTruth().slip_steps(np.zeros((4, 2, 3)))


# --- within / alarm_onsets -----------------------------------------------------


def test_within_marks_steps_near_a_flag():
    flags = flag_series(30, [10], [0, 29])
    near = within(flags, 3)
    np.testing.assert_array_equal(np.flatnonzero(near[:, 0]), range(7, 14))
    np.testing.assert_array_equal(np.flatnonzero(near[:, 1]), [0, 1, 2, 3, 26, 27, 28, 29])
    # Zero steps: the flags themselves, as a copy.
    same = within(flags, 0)
    np.testing.assert_array_equal(same, flags)
    same[0, 0] = True
    assert not flags[0, 0]
    with pytest.raises(ValueError, match=r"\(T, N\) series"):
        within(np.zeros(5, dtype=bool), 1)


def test_alarm_onsets_follow_quiet():
    flags = flag_series(200, [5, 6, 7, 30, 81, 132], [], [0])
    starts = alarm_onsets(flags, 50)
    # 30 is 23 steps after 7; 81 follows 50 unflagged steps; 132 follows 50 too.
    np.testing.assert_array_equal(starts[0], [5, 81, 132])
    assert len(starts[1]) == 0
    np.testing.assert_array_equal(starts[2], [0])
    # 49 unflagged steps are not quiet enough.
    np.testing.assert_array_equal(alarm_onsets(flag_series(100, [0, 50]), 50)[0], [0])


# --- detector_scores -----------------------------------------------------------


def test_detector_true_alarm_after_onset_and_false_alarm_far_away():
    speed = speeds(400, range(100, 140))  # one event: onset 100, 40 slip steps
    flags = flag_series(400, [*range(120, 130), 300])  # 20 ms late; a false alarm at 300
    scores = detector_scores([(flags, speed)])
    assert scores["alarms"] == 2
    assert scores["onsets"] == 1
    assert scores["precision"] == 0.5
    assert scores["recall"] == 1.0
    assert scores["latency_ms"] == [pytest.approx(20.0)]
    assert scores["latency_ms_median"] == pytest.approx(20.0)
    assert scores["step_precision"] == pytest.approx(10 / 11)
    assert scores["step_recall"] == pytest.approx(10 / 40)
    assert scores["missed_slip_steps"] == 0.0  # every slip step within 50 ms of a flag


def test_detector_single_true_alarm():
    speed = speeds(400, range(100, 140))
    flags = flag_series(400, [120])
    scores = detector_scores([(flags, speed)])
    assert (scores["alarms"], scores["onsets"]) == (1, 1)
    assert scores["precision"] == 1.0
    assert scores["recall"] == 1.0
    assert scores["latency_ms"] == [pytest.approx(20.0)]
    assert scores["step_precision"] == 1.0  # step 120 slides
    assert scores["step_recall"] == pytest.approx(1 / 40)


def test_detector_tolerance_edges():
    speed = speeds(400, range(100, 140))
    # 51 ms after the onset: not a detection, though still a true alarm (near slip steps).
    late = detector_scores([(flag_series(400, [151]), speed)])
    assert late["recall"] == 0.0
    assert late["latency_ms"] == []
    assert math.isnan(late["latency_ms_median"])
    assert late["precision"] == 1.0
    # Exactly 50 ms after: detected.
    edge = detector_scores([(flag_series(400, [150]), speed)])
    assert edge["recall"] == 1.0 and edge["latency_ms"] == [pytest.approx(50.0)]
    # Before the onset: negative latency, and the first flag in the window counts.
    early = detector_scores([(flag_series(400, [60, 110]), speed)])
    assert early["recall"] == 1.0
    assert early["latency_ms"] == [pytest.approx(-40.0)]
    # 51 ms before the onset, and more than 50 ms from any slip step: a false alarm.
    before = detector_scores([(flag_series(400, [49]), speed)])
    assert before["recall"] == 0.0 and before["precision"] == 0.0


def test_detector_missed_slip_steps():
    speed = speeds(400, range(100, 200))  # 100 slip steps
    scores = detector_scores([(flag_series(400, [120]), speed)])
    # The flag at 120 is within 50 steps of slip steps 100..170: 71 of 100.
    assert scores["missed_slip_steps"] == pytest.approx(0.29)
    assert scores["step_recall"] == pytest.approx(0.01)


def test_detector_scores_are_per_segment_and_over_episodes():
    # Slip on segment 1, a flag on segment 0 at the same time: neither detects the other.
    speed = speeds(300, [], range(100, 120))
    flags = flag_series(300, [105], [])
    scores = detector_scores([(flags, speed)])
    assert scores["alarms"] == 1 and scores["precision"] == 0.0
    assert scores["onsets"] == 1 and scores["recall"] == 0.0
    assert scores["missed_slip_steps"] == 1.0
    # A second episode with its own detected onset: counts add up.
    detected = (flag_series(300, [], [110]), speed)
    both = detector_scores([(flags, speed), detected])
    assert (both["alarms"], both["onsets"]) == (2, 2)
    assert both["precision"] == 0.5 and both["recall"] == 0.5
    assert both["latency_ms"] == [pytest.approx(10.0)]
    assert both["step_precision"] == 0.5
    assert both["step_recall"] == pytest.approx(1 / 40)


def test_detector_spike_is_no_onset_and_alarm_near_it_is_false():
    speed = speeds(300, [100])  # a 1 ms spike: no slip
    scores = detector_scores([(flag_series(300, [100]), speed)])
    assert scores["onsets"] == 0 and math.isnan(scores["recall"])
    assert scores["precision"] == 0.0
    assert scores["step_precision"] == 0.0
    assert math.isnan(scores["step_recall"]) and math.isnan(scores["missed_slip_steps"])


def test_detector_without_flags_or_slip_is_nan():
    scores = detector_scores([(np.zeros((50, 2), dtype=bool), np.zeros((50, 2)))])
    assert scores["alarms"] == 0 and scores["onsets"] == 0
    for key in ("precision", "recall", "latency_ms_median", "step_precision", "step_recall"):
        assert math.isnan(scores[key]), key
    assert math.isnan(scores["missed_slip_steps"])
    assert scores["latency_ms"] == []
    assert math.isnan(detector_scores([])["precision"])


def test_detector_rejects_bad_shapes():
    with pytest.raises(ValueError, match="differ in shape"):
        detector_scores([(np.zeros((10, 2), dtype=bool), np.zeros((10, 3)))])
    with pytest.raises(ValueError, match=r"\(T, N\) series"):
        detector_scores([(np.zeros(10, dtype=bool), np.zeros((10, 1)))])
    with pytest.raises(ValueError, match=r"\(T, N\) series"):
        detector_scores([(np.zeros((10, 1), dtype=bool), np.zeros(10))])


def test_detector_uses_the_truth_parameters():
    speed = speeds(400, range(100, 140))
    flags = flag_series(400, [160])  # 60 ms after the onset
    assert detector_scores([(flags, speed)])["recall"] == 0.0
    assert detector_scores([(flags, speed)], SlipTruth(tolerance_s=0.07))["recall"] == 1.0
    # A higher threshold: 10 mm/s no longer slides.
    assert detector_scores([(flags, speed)], SlipTruth(speed_threshold=0.02))["onsets"] == 0


# --- prediction_scores ---------------------------------------------------------


def prediction_episode():
    """T = 100, N = 2, predictions every 5 steps; segment 0 slips at 50..59.

    Segment 0 touches the object from step 30 on, segment 1 never. Segment 0
    predicts slip at steps 10, 40, 45, 50 and 80; segment 1 everywhere.
    """
    length = 100
    steps = np.arange(0, length, 5)
    speed = speeds(length, range(50, 60), [])
    in_contact = np.zeros((length, 2), dtype=bool)
    in_contact[30:, 0] = True
    tau = np.ones((len(steps), 2))
    tau[np.isin(steps, [10, 40, 45, 50, 80]), 0] = 0.5
    tau[:, 1] = 0.0
    return steps, tau, speed, in_contact


def test_prediction_counts_only_windows_in_contact():
    scores = prediction_scores([prediction_episode()], horizon=10)
    # Segment 0 windows [c, c + 10) touch contact for c = 25, 30, ..., 95: 15.
    # Slip lies in the window for c = 45, 50, 55. Said: 40, 45, 50, 80 (10 is
    # out of contact). tp = 2 (45, 50), fp = 2 (40, 80), fn = 1 (55), tn = 10.
    # Segment 1 never touches the object: none of its predictions count.
    assert scores["segment_steps"] == 15
    assert scores["accuracy"] == pytest.approx(12 / 15)
    assert scores["precision"] == pytest.approx(0.5)
    assert scores["recall"] == pytest.approx(2 / 3)
    # The onset at 50 is reached by the prediction at 45 only (40's window ends at 49;
    # 50's is not before the onset): predicted, 5 ms ahead.
    assert scores["onsets"] == 1
    assert scores["onsets_predicted"] == 1.0
    assert scores["lead_ms"] == [pytest.approx(5.0)]
    assert scores["lead_ms_median"] == pytest.approx(5.0)


def test_prediction_lead_is_from_the_earliest_prediction():
    steps, tau, speed, in_contact = prediction_episode()
    scores = prediction_scores([(steps, tau, speed, in_contact)], horizon=20)
    # Horizon 20: predictions at 35..45 reach the onset; 40 is the earliest that says slip.
    assert scores["onsets_predicted"] == 1.0
    assert scores["lead_ms"] == [pytest.approx(10.0)]


def test_prediction_at_the_onset_does_not_predict_it():
    steps, tau, speed, in_contact = prediction_episode()
    tau[:, 0] = 1.0
    tau[steps == 50, 0] = 0.0  # tau exactly 1 says no slip; 0 at the onset step itself
    scores = prediction_scores([(steps, tau, speed, in_contact)], horizon=10)
    assert scores["onsets"] == 1
    assert scores["onsets_predicted"] == 0.0
    assert scores["lead_ms"] == [] and math.isnan(scores["lead_ms_median"])
    assert scores["precision"] == 1.0  # the one "slip" said at 50 is right
    assert scores["recall"] == pytest.approx(1 / 3)
    assert scores["accuracy"] == pytest.approx(13 / 15)


def test_prediction_never_saying_slip():
    steps, tau, speed, in_contact = prediction_episode()
    tau[:] = 1.0
    scores = prediction_scores([(steps, tau, speed, in_contact)], horizon=10)
    assert math.isnan(scores["precision"])
    assert scores["recall"] == 0.0
    assert scores["accuracy"] == pytest.approx(12 / 15)
    assert scores["onsets_predicted"] == 0.0


def test_prediction_over_episodes_and_empty():
    episode = prediction_episode()
    twice = prediction_scores([episode, episode], horizon=10)
    assert twice["segment_steps"] == 30 and twice["onsets"] == 2
    assert twice["accuracy"] == pytest.approx(12 / 15)
    assert twice["lead_ms"] == [pytest.approx(5.0)] * 2
    empty = prediction_scores([], horizon=10)
    assert empty["segment_steps"] == 0 and empty["onsets"] == 0
    for key in ("accuracy", "precision", "recall", "onsets_predicted", "lead_ms_median"):
        assert math.isnan(empty[key]), key


def test_prediction_windows_are_clipped_at_the_end():
    length = 20
    steps = np.array([15])
    speed = speeds(length, range(16, 20))  # an event: 4 sliding steps from 16
    in_contact = np.ones((length, 1), dtype=bool)
    tau = np.zeros((1, 1))
    scores = prediction_scores([(steps, tau, speed, in_contact)], horizon=10)
    assert scores["segment_steps"] == 1
    assert scores["precision"] == 1.0 and scores["recall"] == 1.0
    assert scores["lead_ms"] == [pytest.approx(1.0)]


def test_prediction_rejects_non_2d_predictions():
    steps, tau, speed, in_contact = prediction_episode()
    with pytest.raises(ValueError, match=r"\(T, N\) series"):
        prediction_scores([(steps, tau[:, 0], speed, in_contact)], horizon=10)
    with pytest.raises(ValueError, match=r"\(T, N\) series"):
        prediction_scores([(steps, tau, speed[:, 0], in_contact)], horizon=10)


def test_spike_before_a_slip_does_not_hide_it():
    """A lone spike 20 ms before a slip merges into its run but is not its onset."""
    truth = SlipTruth()
    speed = np.zeros((200, 1))
    speed[20, 0] = 0.01
    speed[40:80, 0] = 0.01
    assert truth.events(speed) == [[(40, 79)]]
    slip = truth.slip_steps(speed)
    assert not slip[20, 0] and slip[40:80, 0].all() and slip.sum() == 40


def test_prediction_shapes_are_checked():
    speed = np.zeros((50, 2))
    with pytest.raises(ValueError, match="predictions"):
        prediction_scores([(np.arange(0, 50, 10), np.ones((4, 2)), speed, speed > 0)], 10)
    with pytest.raises(ValueError, match="contact"):
        prediction_scores([(np.arange(0, 50, 10), np.ones((5, 2)), speed, np.ones((50, 3)))], 10)

"""Evaluation against the baseline: run_actor, compare."""

import numpy as np
import pytest

from grab_suite.analysis.baseline import run_baseline
from grab_suite.data import load_episodes
from grab_suite.evaluation import BaselineActor, EpisodeResult, compare, run_actor
from grab_suite.transfer import is_usable


def _result(episode_id, duration, force=5.0):
    return EpisodeResult(
        episode_id, "cube_small", "s0", "lift", duration, 0.5, False, force, False, 0.0, 1
    )


def test_compare_against_hand_worked_numbers():
    baseline = [_result("a", 1.0, 4.0), _result("b", 2.0, 4.0), _result("c", 3.0, 4.0)]
    policy = [_result("a", 1.5, 6.0), _result("b", 2.0, 6.0), _result("c", 4.5, 6.0)]
    # The sweep: (4 N, 2 s) and (8 N, 2.5 s); at 6 N the curve gives 2.25 s.
    sweep = {
        1.2: [_result("a", 2.0, 4.0)],
        2.4: [_result("a", 2.5, 8.0)],
    }
    c = compare(policy, baseline, sweep)
    assert c["baseline_mean_s"] == pytest.approx(2.0)
    assert c["policy_mean_s"] == pytest.approx(8.0 / 3.0)
    assert c["mean_change_s"] == pytest.approx(2.0 / 3.0)
    assert c["mean_change_pct"] == pytest.approx(100.0 / 3.0)
    assert c["fraction_improved"] == pytest.approx(2.0 / 3.0)
    # The margin is taken on the sweep's episode only: "a", 1.5 s at 6 N.
    assert c["pareto_n_episodes"] == 1
    assert c["pareto_duration_at_policy_force_s"] == pytest.approx(2.25)
    assert c["pareto_margin_pct"] == pytest.approx(100.0 * (1.5 / 2.25 - 1.0))
    assert not c["pareto_extrapolated"]
    # A controller that shares no episode with the sweep has no margin.
    other = compare(policy, baseline, {1.2: [_result("z", 2.0, 4.0)]}, seed=0)
    assert other["pareto_margin_pct"] is None and other["pareto_n_episodes"] == 0
    # The curve's points must average the same episodes.
    with pytest.raises(ValueError, match="different episodes"):
        compare(policy, baseline, {**sweep, 3.0: [_result("b", 2.0, 9.0)]})
    assert c["pearson_r"] == pytest.approx(np.corrcoef([0.5, 0.0, 1.5], [1.0, 2.0, 3.0])[0, 1])
    low, high = c["ci95_pct"]
    assert low <= c["mean_change_pct"] <= high
    with pytest.raises(ValueError, match="no baseline for episodes \\['d'\\]"):
        compare([*policy, _result("d", 1.0)], baseline)


def test_baseline_actor_reproduces_the_baseline_study():
    episodes = sorted(
        (e for e in load_episodes(split="test", objects=["sphere_small"]) if is_usable(e)),
        key=lambda e: e.id,
    )[:3]
    results = run_actor(
        BaselineActor,
        domain="sphere_small",
        task="stabilize_constant_noslip",
        source=episodes,
        progress=False,
    )
    records = {r.episode_id: r for r in run_baseline(episodes, progress=False)}
    assert [r.episode_id for r in results] == sorted(records)
    for r in results:
        assert r.stable_duration_s == records[r.episode_id].stable_duration_s
        assert r.mean_grip_force_N == pytest.approx(records[r.episode_id].mean_grip_force_N)

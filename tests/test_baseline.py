"""The baseline study: records, report, Table 4.1 and the overgrip sweep."""

import json

import numpy as np

from grab_suite import suite
from grab_suite.analysis.baseline import correlation_table, run_baseline, write_baseline_report


def test_baseline_report(tmp_path):
    records = run_baseline(overgrips=(1.2, 2.4), max_episodes=4, progress=False)
    assert len(records) == 8
    for r in records:
        assert 0.0 <= r.relative_duration <= 1.0
        assert 0.0 < r.stable_duration_s <= r.episode_length_s + 1e-9
    path = write_baseline_report(records, tmp_path)
    data = json.loads((tmp_path / "baseline.json").read_text())
    summary = data["summary"]
    for key in (
        "n_episodes",
        "mean_relative_duration",
        "std_relative_duration",
        "fraction_held_to_end",
        "mean_stable_duration_s",
    ):
        assert key in summary
    assert summary["n_episodes"] == 4
    assert set(summary["mean_grip_force_N_by_overgrip"]) == {"1.2", "2.4"}
    # Squeezing twice as hard takes more grip force.
    by = summary["mean_grip_force_N_by_overgrip"]
    assert by["2.4"] > by["1.2"]
    for name in (
        "fig4_1_durations.png",
        "fig4_2_4_3_vs_length_acceleration.png",
        "fig4_4_by_characteristic.png",
        "pareto_constant_force.png",
    ):
        assert (tmp_path / name).stat().st_size > 1000
    text = open(path).read()
    assert "27.7%" in text and "synthetic" in text


def test_igd_equals_the_task_metric():
    (record,) = run_baseline(max_episodes=1, progress=False)
    from grab_suite.data import load_episodes

    episode = next(e for e in load_episodes() if e.id == record.episode_id)
    env = suite.load(
        episode.object_name, "stabilize_constant", task_kwargs={"episodes": [episode], "random": 5}
    )
    timestep = env.reset()
    while not timestep.last():
        timestep = env.step(env.task.initial_joint_forces)
    assert env.task.episode_metrics["stable_duration_s"] == record.stable_duration_s


def test_correlation_table_matches_scipy():
    from scipy import stats

    class R:
        def __init__(self, i):
            self.relative_duration = 1.0 / (1 + i)
            self.episode_length_s = 1.0 + i
            self.max_linear_acceleration_m_s2 = float(np.sin(i))
            self.max_angular_acceleration_rad_s2 = float(i % 3)

    records = [R(i) for i in range(10)]
    table = correlation_table(records)
    rel = [r.relative_duration for r in records]
    length = [r.episode_length_s for r in records]
    assert table["episode_length_s"][0] == stats.pearsonr(length, rel).statistic
    assert table["episode_length_s"][2] == stats.spearmanr(length, rel).statistic

"""Evaluation against the baseline, the grip-action wrapper, the slip reflex, train/evaluate."""

import csv
import json

import dm_env
import numpy as np
import pytest
import torch

from grab_suite import cli, suite
from grab_suite._acme import acme
from grab_suite.agents.reflex import ReflexConfig, SlipReflex
from grab_suite.analysis.baseline import run_baseline
from grab_suite.data import load_episodes
from grab_suite.evaluation import BaselineActor, EpisodeResult, compare, run_actor
from grab_suite.runs import load_run_spec
from grab_suite.transfer import is_usable
from grab_suite.wrappers import FingerGripAction


def _result(episode_id, duration, force=5.0):
    return EpisodeResult(
        episode_id, "cube_small", "s0", "lift", duration, 0.5, False, force, False, 0.0, 1
    )


def _residual_env(**kwargs):
    return suite.load(
        "sphere_medium",
        "stabilize_constant_noslip",
        task_kwargs={"random": 0, "action_mode": "residual", **kwargs},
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
    assert c["pareto_duration_at_policy_force_s"] == pytest.approx(2.25)
    assert c["pareto_margin_pct"] == pytest.approx(100.0 * (8.0 / 3.0 / 2.25 - 1.0))
    assert c["pearson_r"] == pytest.approx(np.corrcoef([0.5, 0.0, 1.5], [1.0, 2.0, 3.0])[0, 1])
    low, high = c["ci95_pct"]
    assert low <= c["mean_change_pct"] <= high
    with pytest.raises(ValueError, match="no baseline for episodes \\['d'\\]"):
        compare([*policy, _result("d", 1.0)], baseline)


def test_grip_action_zero_is_the_baseline_and_one_doubles_the_grip():
    plain, wrapped = _residual_env(), FingerGripAction(_residual_env())
    spec = wrapped.action_spec()
    assert spec.shape == (5,) and np.all(spec.minimum == -1) and np.all(spec.maximum == 1)
    plain.reset()
    wrapped.reset()
    for _ in range(20):
        a, b = plain.step(np.zeros(20)), wrapped.step(np.zeros(5))
        np.testing.assert_array_equal(plain.physics.data.qpos, wrapped.physics.data.qpos)
        assert a.reward == b.reward
    wrapped.reset()
    f0 = wrapped.task.initial_joint_forces
    u = np.array([1.0, 0.0, -1.0, 0.5, 0.0])
    wrapped.step(u)
    ctrl = wrapped.physics.bind(wrapped.task.hand.actuators).ctrl
    expected = np.clip(f0 * (1.0 + np.repeat(u, 4)), -wrapped.task.hand.force_limits, None)
    np.testing.assert_allclose(ctrl, np.clip(expected, None, wrapped.task.hand.force_limits))
    with pytest.raises(ValueError, match="shape \\(5,\\)"):
        wrapped.step(np.zeros(20))
    with pytest.raises(ValueError, match="action_mode='residual'"):
        FingerGripAction(suite.load("sphere_medium", "stabilize_constant_noslip"))


def _slip_timestep(tau, torque, first=False):
    obs = {"slip_prediction": np.asarray(tau, float), "capsule_hand/joints_torque": torque}
    step = dm_env.StepType.FIRST if first else dm_env.StepType.MID
    return dm_env.TimeStep(step, None if first else 0.0, None if first else 1.0, obs)


def test_slip_reflex_against_hand_worked_multipliers():
    spec = acme.specs.EnvironmentSpec(
        observations=None,
        actions=dm_env.specs.BoundedArray((20,), np.float64, -np.ones(20), np.ones(20)),
        rewards=None,
        discounts=None,
    )
    reflex = SlipReflex(spec, ReflexConfig(gain=0.5, decay=0.5, share=0.2))
    torque = np.full(20, 0.1)
    none = np.ones(15)
    reflex.observe_first(_slip_timestep(none, np.zeros(20), first=True))
    # First step: the initial forces are unknown yet, the baseline is held.
    np.testing.assert_array_equal(reflex.select_action(none), np.zeros(20))
    reflex.observe(np.zeros(20), _slip_timestep(none, torque))
    np.testing.assert_array_equal(reflex.select_action({"slip_prediction": none}), np.zeros(20))
    # The index finger's distal segment is predicted to slip at 40% of the horizon.
    tau = none.copy()
    tau[5] = 0.4
    action = reflex.select_action({"slip_prediction": tau})
    # index: 1 + 0.5 * 0.6 = 1.3; the others take 0.2 of that raise: 1.06.
    np.testing.assert_allclose(reflex.multiplier, [1.06, 1.3, 1.06, 1.06, 1.06])
    np.testing.assert_allclose(action, 0.1 * (np.repeat(reflex.multiplier, 4) - 1.0))
    # No more slip: the raise halves per step (decay 0.5).
    reflex.select_action({"slip_prediction": none})
    np.testing.assert_allclose(reflex.multiplier, [1.03, 1.15, 1.03, 1.03, 1.03])
    with pytest.raises(KeyError, match="slip_prediction"):
        reflex.select_action({"capsule_hand/joints_torque": torque})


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


REQUIRED = {
    "n_episodes",
    "baseline_mean_s",
    "policy_mean_s",
    "mean_change_s",
    "mean_change_pct",
    "ci95_pct",
    "fraction_improved",
    "pearson_r",
    "pearson_p",
    "baseline_mean_grip_force_N",
    "policy_mean_grip_force_N",
    "pareto_margin_pct",
}


@pytest.mark.slow
def test_train_resume_and_evaluate_from_the_command_line(tmp_path, capsys):
    threads = torch.get_num_threads()
    args = ["--config", "quick", "--task", "stabilize_exponential_noslip", "--set", "num_envs=1"]
    assert cli.main(["train", *args, "--out", str(tmp_path / "full"), "--batches", "2"]) == 0
    assert cli.main(["train", *args, "--out", str(tmp_path / "half"), "--batches", "1"]) == 0
    assert cli.main(["train", "--resume", str(tmp_path / "half"), "--batches", "2"]) == 0
    assert torch.get_num_threads() == threads
    full = torch.load(tmp_path / "full/checkpoints/latest.pt", weights_only=True)
    half = torch.load(tmp_path / "half/checkpoints/latest.pt", weights_only=True)
    for key, value in full["learner"]["networks"].items():
        assert torch.equal(value, half["learner"]["networks"][key]), key

    def rows(run):
        with open(tmp_path / run / "metrics.csv") as f:
            return [{k: v for k, v in r.items() if not k.endswith("_s")} for r in csv.DictReader(f)]

    assert rows("full") == rows("half") and len(rows("full")) == 2
    out = tmp_path / "eval"
    code = cli.main(
        ["evaluate", "--run", str(tmp_path / "full"), "--out", str(out)]
        + ["--max-episodes", "3", "--workers", "1", "--no-train"]
    )
    assert code == 0
    data = json.loads((out / "evaluation.json").read_text())
    assert REQUIRED <= set(data) and data["n_episodes"] == 3
    assert {"policy", "slip reflex"} <= set(data["splits"]["test"]["comparison"])
    for name in ("report.md", "fig4_5_training.png", "fig4_6_durations.png", "pareto.png"):
        assert (out / name).stat().st_size > 0, name
    assert "report:" in capsys.readouterr().out
    video = tmp_path / "policy.mp4"
    code = cli.main(
        ["render", "--domain", "all", "--task", "stabilize_exponential_noslip", "--split", "test"]
        + ["--policy", str(tmp_path / "full"), "--out", str(video), "--max-steps", "5"]
    )
    assert code == 0 and video.stat().st_size > 0


def test_evaluate_needs_a_run(tmp_path):
    assert cli.main(["evaluate"]) == 2
    assert cli.main(["evaluate", "--run", str(tmp_path)]) == 2  # not a run: no run.json
    with pytest.raises(FileNotFoundError, match="not a grab_suite run"):
        load_run_spec(tmp_path)


def test_reflex_grip_zero_action_is_the_reflex():
    from grab_suite.agents.reflex import ReflexConfig, reflex_multiplier
    from grab_suite.wrappers import ReflexGripAction

    env = ReflexGripAction(
        suite.load(
            "sphere_medium",
            "stabilize_exponential",
            task_kwargs={"random": 0, "action_mode": "residual"},
        )
    )
    assert env.observation_spec()["reflex_multiplier"].shape == (5,)
    timestep = env.reset()
    f0 = env.task.initial_joint_forces
    m = np.ones(5)
    limits = env.task.hand.force_limits
    for _ in range(15):
        m = reflex_multiplier(ReflexConfig(), m, timestep.observation["slip_prediction"])
        timestep = env.step(np.zeros(5))
        np.testing.assert_array_equal(timestep.observation["reflex_multiplier"], m)
        ctrl = env.physics.bind(env.task.hand.actuators).ctrl
        np.testing.assert_allclose(ctrl, np.clip(f0 * np.repeat(m, 4), -limits, limits))
        if timestep.last():
            break
    with pytest.raises(ValueError, match="slip_prediction"):
        ReflexGripAction(_residual_env())


@pytest.mark.slow
def test_pretrained_policy_reproduces_its_shipped_headline(tmp_path):
    from grab_suite.runs import evaluate_run, pretrained_run

    run = pretrained_run()
    shipped = json.loads((run / "shipped_evaluation.json").read_text())
    evaluate_run(run, tmp_path, splits=("test",), reflex=False, workers=2, progress=False)
    data = json.loads((tmp_path / "evaluation.json").read_text())
    for key in ("n_episodes", "baseline_mean_s", "policy_mean_s", "mean_change_pct"):
        assert data[key] == pytest.approx(shipped[key], rel=1e-9), key
    # The headline of docs/results.md: at least 25% over the baseline.
    assert data["mean_change_pct"] >= 25.0

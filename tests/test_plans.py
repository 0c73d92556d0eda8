"""Experiment plans: the file's checks, the suite's own plan, paired comparisons, a tiny plan."""

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from grab_suite import cli
from grab_suite.agents.ppo.training import read_metrics
from grab_suite.plans import (
    REFLEX,
    best_run,
    paired_comparison,
    plan_status,
    read_plan,
    run_plan,
    ship_best,
    train_command,
)

ROOT = Path(__file__).parents[1]

TINY = """
title = "tiny"
runs_dir = "runs"
seeds = SEEDS

[validation]
every = 1
episodes = 3

[experiments.slip]
config = "quick"
task = "stabilize_constant"
batches = BATCHES
set = { batch_size = 64, num_envs = 2, num_minibatches = 2 }

[experiments.noslip]
config = "quick"
task = "stabilize_constant_noslip"
batches = BATCHES
set = { batch_size = 64, num_envs = 2, num_minibatches = 2 }

[[comparisons]]
name = "slip inputs"
a = "slip"
b = "noslip"
"""


def _write(tmp_path, text, name="plan.toml"):
    path = tmp_path / name
    path.write_text(text.replace("SEEDS", "[0]"))
    return path


@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda t: t.replace('title = "tiny"', 'titel = "tiny"'), "titel"),
        (lambda t: t.replace('runs_dir = "runs"', 'runs_dir = "../elsewhere"'), "runs_dir"),
        (lambda t: t.replace("seeds = SEEDS", "seeds = [0, 0]"), "seeds"),
        (lambda t: t.replace("seeds = SEEDS", 'seeds = ["0"]'), "seeds"),
        (lambda t: t.replace("every = 1", "every = 0"), "validation.every"),
        (lambda t: t.replace("every = 1", "every = true"), "validation"),
        (lambda t: t.replace('task = "stabilize_constant"\n', 'task = "hold"\n', 1), "hold"),
        (lambda t: t.replace('task = "stabilize_constant"\n', "task = 3\n", 1), "slip.task"),
        (lambda t: t.replace('a = "slip"', "a = [1]"), "comparisons[0].a"),
        (lambda t: t.replace("every = 1", "every = -1"), "validation"),
        (lambda t: t.replace('config = "quick"', 'config = "fast"', 1), "experiments.slip"),
        (lambda t: t.replace('task = "stabilize_constant"\n', 'tusk = "x"\n', 1), "tusk"),
        (lambda t: t.replace("batches = 2", "batches = 0", 1), "experiments.slip.batches"),
        (lambda t: t.replace("batches = 2", "batches = 2\npriority = -1", 1), "slip.priority"),
        (lambda t: t.replace("batch_size = 64", "seed = 3", 1), "experiments.slip.set"),
        (lambda t: t.replace("batch_size = 64", "batch_sise = 64", 1), "batch_sise"),
        (lambda t: t.replace('b = "noslip"', 'b = "nothing"'), "comparisons[0].b"),
        (lambda t: t.replace('a = "slip"', f'a = "{REFLEX}"'), "comparisons[0].a"),
        (lambda t: t.replace("[validation]", "[validation"), "not valid TOML"),
    ],
)
def test_a_bad_plan_is_refused_naming_the_file_and_key(tmp_path, edit, key):
    path = _write(tmp_path, edit(TINY.replace("BATCHES", "2")))
    with pytest.raises(ValueError, match=str(path)) as error:
        read_plan(path)
    assert key in str(error.value)


def test_the_suites_learning_plan():
    plan = read_plan(ROOT / "experiments" / "learning.toml")
    assert plan.seeds == (0, 1, 2)
    assert set(plan.experiments) == {"slip", "noslip", "reflex", "thesis"}
    slip, noslip = plan.experiments["slip"], plan.experiments["noslip"]
    for name in ("slip", "noslip", "reflex"):
        assert plan.experiments[name].steps >= 1_000_000, name
    # (a) and (b) differ in the slip inputs alone.
    assert slip.overrides == noslip.overrides and slip.batches == noslip.batches
    assert noslip.spec.task == f"{slip.spec.task}_noslip"
    assert {f: getattr(slip.spec, f) for f in ("action_space", "config", "slip_prediction")} == {
        f: getattr(noslip.spec, f) for f in ("action_space", "config", "slip_prediction")
    }
    assert plan.experiments["reflex"].spec.action_space == "reflex_grip"
    assert plan.experiments["thesis"].spec.config == "thesis"
    assert plan.experiments["thesis"].overrides.keys() <= {"checkpoint_every"}  # as published
    # (a)-(c) train all their seeds before (d) begins.
    order = plan.runs()
    assert order[:3] == [("slip", 0), ("noslip", 0), ("reflex", 0)]
    assert [name for name, _ in order[-3:]] == ["thesis"] * 3
    pairs = {(c.a, c.b) for c in plan.comparisons}
    assert ("slip", "noslip") in pairs and ("reflex", REFLEX) in pairs
    assert plan.runs_dir == ROOT / "experiments" / "runs" / "learning"
    # Every run trains on the train split and is scored on validation.
    assert all(e.spec.split == "train" for e in plan.experiments.values())
    command = train_command(plan, "slip", 1)
    assert command[command.index("--seed") + 1] == "1"
    assert command[command.index("--eval-every") + 1] == str(plan.validation.every)


def test_paired_comparison_by_hand():
    a = {"e1": [1.0, 3.0], "e2": [2.0, 2.0], "e3": [0.5, 0.5], "only_a": [9.0]}
    b = {"e1": [1.0], "e2": [1.0], "e3": [1.0], "only_b": [9.0]}
    out = paired_comparison(a, b)
    # Seeds averaged per episode: a = (2, 2, 0.5), b = (1, 1, 1) on the common episodes.
    assert out["n_episodes"] == 3
    assert out["a_mean_s"] == pytest.approx(1.5) and out["b_mean_s"] == pytest.approx(1.0)
    assert out["difference_s"] == pytest.approx(0.5)
    assert out["difference_pct"] == pytest.approx(50.0)
    assert out["fraction_a_longer"] == pytest.approx(2 / 3)
    assert out["fraction_b_longer"] == pytest.approx(1 / 3)
    low, high = out["ci95_pct_given_seeds"]
    assert low <= 50.0 <= high
    # Given the seeds, only episodes are resampled: its ends are %s of resamples of them.
    x = np.array([2.0, 2.0, 0.5])  # b is 1 everywhere: a resample's change is mean(x) - 1
    ends = [100 * (x[[i, i, i]].mean() - 1) for i in range(3)]
    assert min(ends) - 1e-9 <= low and high <= max(ends) + 1e-9
    # Pairing: b varies a lot between episodes and a follows it closely, so the
    # interval given the seeds is far narrower than an unpaired one would be.
    rng = np.random.default_rng(1)
    base = rng.uniform(0.2, 3.0, 60)
    near = {f"e{i}": [1.1 * v + 0.01 * rng.standard_normal()] for i, v in enumerate(base)}
    paired = paired_comparison(near, {f"e{i}": [v] for i, v in enumerate(base)})
    assert paired["difference_pct"] == pytest.approx(10.0, abs=0.5)
    low, high = paired["ci95_pct_given_seeds"]
    assert 9.0 < low < 10.0 < high < 11.0
    unpaired = [
        100 * (1.1 * rng.choice(base, 60).mean() / rng.choice(base, 60).mean() - 1)
        for _ in range(2000)
    ]
    assert np.percentile(unpaired, 97.5) - np.percentile(unpaired, 2.5) > 10 * (high - low)
    # Seeds: two seeds of a that disagree by +-20% widen the interval that resamples
    # them, and each seed alone is reported.
    seeds = {f"e{i}": [1.3 * v, 0.9 * v] for i, v in enumerate(base)}
    spread = paired_comparison(seeds, {f"e{i}": [v] for i, v in enumerate(base)})
    assert spread["per_seed_difference_pct"] == pytest.approx([30.0, -10.0])
    assert spread["difference_pct"] == pytest.approx(10.0)
    assert spread["n_seeds"] == [2, 1]
    with_seeds, given = spread["ci95_pct"], spread["ci95_pct_given_seeds"]
    assert with_seeds[0] < given[0] and with_seeds[1] > given[1]
    assert with_seeds[0] < 0 < 20 < with_seeds[1]  # the seeds alone span -10% to +30%
    same = paired_comparison(b, b)
    assert same["difference_pct"] == 0.0 and same["wilcoxon_p"] == 1.0
    with pytest.raises(ValueError, match="two common episodes"):
        paired_comparison({"e1": [1.0]}, {"e1": [1.0], "e2": [1.0]})


@pytest.mark.slow
def test_a_tiny_plan_trains_resumes_and_evaluates(tmp_path, capsys):
    path = tmp_path / "plan.toml"
    path.write_text(TINY.replace("BATCHES", "1").replace("SEEDS", "[0, 1]"))
    plan = read_plan(path)
    statuses = run_plan(plan, parallel=2, progress=False)
    assert [(s.experiment, s.seed, s.batches_done) for s in statuses] == [
        ("slip", 0, 1),
        ("noslip", 0, 1),
        ("slip", 1, 1),
        ("noslip", 1, 1),
    ]
    first = read_metrics(plan.run_dir("slip", 0) / "metrics.csv")
    # A longer plan continues each run from its checkpoint instead of starting again.
    path.write_text(TINY.replace("BATCHES", "2").replace("SEEDS", "[0, 1]"))
    plan = read_plan(path)
    assert "--resume" in train_command(plan, "slip", 0)
    statuses = run_plan(plan, parallel=2, progress=False)
    assert all(s.finished and s.batches_done == 2 for s in statuses)
    resumed = read_metrics(plan.run_dir("slip", 0) / "metrics.csv")
    assert resumed[1]["collect_time_s"] == first[1]["collect_time_s"]  # batch 1 not redone
    assert all(s.best_batch is not None for s in statuses)
    log = (plan.run_dir("slip", 0) / "train.log").read_text()
    assert log.count("run: ") == 2  # two invocations, the second a resume
    assert cli.main(["plan", "status", str(path)]) == 0
    assert "| slip/seed0 | 2/2 | 2 | " in capsys.readouterr().out
    # A fresh clone has only the checkpoints git keeps; the resume point is latest.pt's.
    for numbered in (plan.run_dir("slip", 0) / "checkpoints").glob("ckpt_*.pt"):
        numbered.unlink()
    assert plan_status(plan)[0].checkpointed == 2
    assert cli.main(["plan", "curves", str(path), "--out", str(tmp_path / "figures")]) == 0
    assert (tmp_path / "figures" / "curves_slip.png").stat().st_size > 0
    printed = capsys.readouterr().out
    assert "slip reflex on the validation episodes" in printed
    # The table of the curves: a row per scored batch (before training and after each),
    # a column per run, the scores metrics.csv holds.
    table = (tmp_path / "figures" / "curves.md").read_text()
    assert table in printed
    lines = table.splitlines()
    assert lines[0] == "| batch | slip/seed0 | slip/seed1 | noslip/seed0 | noslip/seed1 |"
    assert [line.split(" | ")[0] for line in lines[2:]] == ["| 0", "| 1", "| 2"]
    score = read_metrics(plan.run_dir("noslip", 1) / "metrics.csv")[2]["val_score"]
    assert lines[4].split(" | ")[-1] == f"{score:+.1f}% |"
    reflex = json.loads((plan.runs_dir / "reflex_validation.json").read_text())
    assert (
        reflex["episode_ids"]
        == json.loads((plan.run_dir("slip", 0) / "validation.json").read_text())["episode_ids"]
    )

    out = tmp_path / "report"
    args = ["plan", "evaluate", str(path), "--out", str(out), "--workers", "1"]
    assert cli.main([*args, "--max-episodes", "3"]) == 0
    printed = capsys.readouterr().out
    assert "Paired comparisons" in printed
    data = json.loads((out / "validation" / "plan_evaluation.json").read_text())
    assert data["split"] == "validation" and data["n_episodes"] == 3
    runs = {f"{name}/seed{seed}" for name in ("slip", "noslip") for seed in (0, 1)}
    assert set(data["runs"]) == runs | {REFLEX}
    # Pooled: each episode's seeds averaged, then the mean over episodes.
    pooled = data["experiments"]["slip"]
    assert pooled["n_seeds"] == 2
    means = [
        (data["episodes"]["slip/seed0"][i] + data["episodes"]["slip/seed1"][i]) / 2
        for i in data["episodes"]["slip/seed0"]
    ]
    assert pooled["policy_mean_s"] == pytest.approx(sum(means) / 3, rel=1e-12)
    # The paired comparison is the one of the per-episode durations it reports.
    episodes = data["episodes"]
    again = paired_comparison(
        {i: [d, episodes["slip/seed1"][i]] for i, d in episodes["slip/seed0"].items()},
        {i: [d, episodes["noslip/seed1"][i]] for i, d in episodes["noslip/seed0"].items()},
    )
    assert data["comparisons"]["slip inputs"]["difference_pct"] == pytest.approx(
        again["difference_pct"], rel=1e-12
    )
    # The best experiment is chosen on the runs' validation scores, never on the split.
    scores = {s.experiment: s.best_score for s in plan_status(plan)}
    assert data["best_experiment"] == max(scores, key=scores.get)
    # Shipping takes the test split's evaluation, and only that.
    ship = ["plan", "ship", str(path), "--out", str(out), "--to", str(tmp_path / "shipped")]
    assert cli.main(ship) == 2  # no test-split evaluation yet
    assert "test/plan_evaluation.json" in capsys.readouterr().err
    with pytest.raises(ValueError, match="not an evaluation of the runs' best.pt on test"):
        ship_best(plan, out / "validation" / "plan_evaluation.json", tmp_path / "shipped")
    assert not (tmp_path / "shipped").exists()
    assert cli.main([*args, "--max-episodes", "3", "--split", "test"]) == 0
    shipped_dir = tmp_path / "shipped"
    assert cli.main(ship) == 2  # a quick evaluation of 3 test episodes is no headline
    assert "evaluated on the first 3 test episodes only" in capsys.readouterr().err
    ship_best(plan, out / "test" / "plan_evaluation.json", shipped_dir, partial_ok=True)
    chosen = best_run(plan)
    shipped = json.loads((shipped_dir / "shipped_evaluation.json").read_text())
    tested = json.loads((out / "test" / "plan_evaluation.json").read_text())
    name = f"{chosen.experiment}/seed{chosen.seed}"
    assert shipped["mean_change_pct"] == tested["runs"][name]["mean_change_pct"]
    # The shipped run alone against the reflex, over the same episodes.
    against = shipped["against_reflex"]
    policy, reflex = tested["episodes"][name], tested["episodes"][REFLEX]
    assert against["n_seeds"] == [1, 1]
    assert against["a_mean_s"] == pytest.approx(sum(policy.values()) / len(policy), rel=1e-12)
    assert against["difference_s"] == pytest.approx(
        sum(policy[i] - reflex[i] for i in policy) / len(policy), rel=1e-12, abs=1e-12
    )
    low, high = against["ci95_pct"]
    assert low <= against["difference_pct"] <= high
    exported = torch.load(shipped_dir / "checkpoints/latest.pt", weights_only=True)
    best = torch.load(chosen.path / "checkpoints/best.pt", weights_only=True)
    for key, value in best["learner"]["networks"].items():
        assert torch.equal(exported["learner"]["networks"][key], value), key
    # The exported policy evaluates to its shipped headline.
    again = tmp_path / "again"
    evaluate = ["evaluate", "--run", str(shipped_dir), "--split", "test", "--out", str(again)]
    assert (
        cli.main([*evaluate, "--max-episodes", "3", "--no-train", "--no-reflex", "--workers", "1"])
        == 0
    )
    replayed = json.loads((again / "evaluation.json").read_text())
    assert replayed["mean_change_pct"] == shipped["mean_change_pct"]
    assert {
        r["episode_id"]: r["stable_duration_s"]
        for r in replayed["splits"]["test"]["episodes"]["policy"]
    } == shipped["episode_durations_s"]["policy"]
    # A run without the asked-for checkpoint is named.
    assert cli.main([*args, "--checkpoint", "ckpt_00099.pt"]) == 2
    assert "ckpt_00099.pt" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_git_keeps_what_a_plan_resumes_from():
    root = ROOT.resolve()
    if not (root / ".git").exists():
        pytest.skip("not a git checkout")
    run = "experiments/runs/learning/slip/seed0"

    def ignored(path: str) -> bool:
        command = ["git", "-C", str(root), "check-ignore", "-q", "--no-index", path]
        return subprocess.run(command, check=False).returncode == 0

    for kept in ("metrics.csv", "validation.json", "checkpoints/best.pt", "checkpoints/latest.pt"):
        assert not ignored(f"{run}/{kept}"), kept
    for dropped in ("checkpoints/ckpt_00010.pt", "checkpoints/best_00020.pt", "train.log"):
        assert ignored(f"{run}/{dropped}"), dropped

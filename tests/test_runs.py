"""Training and evaluation runs: train, resume and evaluate from the CLI; the pretrained run."""

import csv
import json
import shutil
from pathlib import Path

import pytest
import torch
from grab_suite.tasks.config import DEFAULT_CONTROL_TIMESTEP

from grab_suite import cli
from grab_suite.data import load_episodes
from grab_suite.runs import load_run_spec

# One test episode in this many is replayed against the shipped evaluation.
_SAMPLE_EVERY = 24
# How far a replayed duration may move on a CPU other than the one that made
# the shipped evaluation (see test_pretrained_policy_reproduces_its_shipped_headline).
_STEPS_ON_ANOTHER_CPU = 5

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
    args += ["--eval-every", "0"]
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
    # Per-episode records of the baseline beside the controllers', paired by id.
    test = data["splits"]["test"]
    ids = [r["episode_id"] for r in test["baseline_episodes"]]
    assert ids == [r["episode_id"] for r in test["episodes"]["policy"]] and len(ids) == 3
    mean = sum(r["stable_duration_s"] for r in test["baseline_episodes"]) / 3
    assert mean == pytest.approx(data["baseline_mean_s"], rel=1e-12)
    for name in ("report.md", "fig4_5_training.png", "fig4_6_durations.png", "pareto.png"):
        assert (out / name).stat().st_size > 0, name
    assert "report:" in capsys.readouterr().out
    video = tmp_path / "policy.mp4"
    code = cli.main(
        ["render", "--domain", "all", "--task", "stabilize_exponential_noslip", "--split", "test"]
        + ["--policy", str(tmp_path / "full"), "--out", str(video), "--max-steps", "5"]
    )
    assert code == 0 and video.stat().st_size > 0


@pytest.mark.slow
def test_training_with_batched_branches_is_the_same_run(tmp_path):
    args = ["--config", "quick", "--task", "stabilize_exponential", "--set", "num_envs=2"]
    args += ["--set", "batch_size=64", "--batches", "1", "--eval-every", "0"]
    assert cli.main(["train", *args, "--out", str(tmp_path / "plain")]) == 0
    batched = ["--out", str(tmp_path / "batched"), "--branch-threads", "2"]
    assert cli.main(["train", *args, *batched]) == 0
    plain = torch.load(tmp_path / "plain/checkpoints/latest.pt", weights_only=True)
    other = torch.load(tmp_path / "batched/checkpoints/latest.pt", weights_only=True)
    for key, value in plain["learner"]["networks"].items():
        assert torch.equal(value, other["learner"]["networks"][key]), key


def test_evaluate_needs_a_run(tmp_path):
    assert cli.main(["evaluate"]) == 2
    assert cli.main(["evaluate", "--run", str(tmp_path)]) == 2  # not a run: no run.json
    with pytest.raises(FileNotFoundError, match="not a grab_suite run"):
        load_run_spec(tmp_path)


@pytest.mark.slow
def test_pretrained_policy_reproduces_its_shipped_headline():
    """The shipped headline is the mean of its per-episode durations, and a sample of them replays.

    Every test episode is replayed in ``grab-suite evaluate --pretrained``
    (the sweep takes minutes); here one in ``_SAMPLE_EVERY`` is, policy and
    baseline, and each must land on its shipped duration (exactly on the
    machine that made it, to a few control steps on another CPU).
    """
    from grab_suite.analysis.baseline import run_baseline
    from grab_suite.evaluation import run_actor
    from grab_suite.runs import pretrained_run, run_controller

    run = pretrained_run()
    shipped = json.loads((run / "shipped_evaluation.json").read_text())
    durations = shipped["episode_durations_s"]
    for controller, key in (("baseline", "baseline_mean_s"), ("policy", "policy_mean_s")):
        assert len(durations[controller]) == shipped["n_episodes"], controller
        assert sum(durations[controller].values()) / shipped["n_episodes"] == pytest.approx(
            shipped[key], rel=1e-12
        ), controller
    # docs/results.md quotes this headline.
    results = (Path(__file__).parents[1] / "docs" / "results.md").read_text()
    assert f"+{shipped['mean_change_pct']:.1f}%" in results
    ids = sorted(durations["policy"])
    assert ids == sorted(durations["baseline"])
    sample = [e for e in load_episodes(split="test") if e.id in set(ids[::_SAMPLE_EVERY])]
    assert len(sample) == len(ids[::_SAMPLE_EVERY]) >= 5
    factory, kwargs = run_controller(run)
    replayed = {
        r.episode_id: r.stable_duration_s
        for r in run_actor(factory, source=sample, workers=2, progress=False, **kwargs)
    }
    base = {
        r.episode_id: r.stable_duration_s for r in run_baseline(sample, workers=2, progress=False)
    }
    # On the machine that made the shipped evaluation every sampled episode
    # lands on its duration exactly. A CPU whose torch or NumPy kernels round
    # differently can turn those last bits into a control step where a grasp
    # is slipping (1 of 9 sampled policy episodes ends 10 ms later on an
    # AVX2-only EPYC): each episode must stay within _STEPS_ON_ANOTHER_CPU
    # control steps of its shipped duration and the sample's mean within 0.5%.
    tolerance = _STEPS_ON_ANOTHER_CPU * DEFAULT_CONTROL_TIMESTEP + 1e-9
    for controller, got in (("policy", replayed), ("baseline", base)):
        want = {episode_id: durations[controller][episode_id] for episode_id in got}
        for episode_id, duration in got.items():
            assert duration == pytest.approx(want[episode_id], abs=tolerance), (
                controller,
                episode_id,
            )
        assert sum(got.values()) == pytest.approx(sum(want.values()), rel=5e-3), controller


@pytest.mark.slow
def test_validation_during_training_scores_keeps_the_best_and_resumes(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from grab_suite.agents.ppo import load_policy
    from grab_suite.agents.ppo.training import read_metrics
    from grab_suite.evaluation import run_actor
    from grab_suite.runs import run_controller, validation_episodes

    args = ["--config", "quick", "--task", "stabilize_exponential_noslip"]
    args += ["--set", "num_envs=1", "--set", "batch_size=128"]
    scored = ["--eval-every", "1", "--eval-episodes", "3"]
    assert (
        cli.main(["train", *args, *scored, "--out", str(tmp_path / "full"), "--batches", "2"]) == 0
    )
    assert cli.main(["train", *args, "--eval-every", "0", "--out", str(tmp_path / "plain")]) == 0
    half = ["--out", str(tmp_path / "half"), "--batches", "1"]
    assert cli.main(["train", *args, *scored, *half]) == 0
    assert cli.main(["train", "--resume", str(tmp_path / "half"), "--batches", "2"]) == 0

    # Scoring does not touch what is learned: the same parameters as a run without it.
    def networks(path):
        return torch.load(path, weights_only=True)["learner"]["networks"]

    full = networks(tmp_path / "full/checkpoints/latest.pt")
    for name, other in (
        ("plain", "plain/checkpoints/ckpt_00002.pt"),
        ("half", "half/checkpoints/latest.pt"),
    ):
        for key, value in networks(tmp_path / other).items():
            assert torch.equal(value, full[key]), (name, key)

    rows = read_metrics(tmp_path / "full/metrics.csv")
    assert [row["batch"] for row in rows] == [0, 1, 2] and rows[0]["env_steps"] == 0
    for row in rows:
        assert row["val_episodes"] == 3 and row["val_score"] == row["val_change_pct"]
    assert all(
        r["val_score"] == s["val_score"]
        for r, s in zip(rows, read_metrics(tmp_path / "half/metrics.csv"), strict=True)
    )
    # The scored episodes are validation episodes, stratified: three objects.
    description = json.loads((tmp_path / "full/validation.json").read_text())
    episodes = validation_episodes("all", 3)
    assert description["episode_ids"] == [e.id for e in episodes]
    assert len({e.object_name for e in episodes}) == 3
    validation = {e.id for e in load_episodes(split="validation")}
    assert set(description["episode_ids"]) <= validation
    assert not validation & {e.id for e in load_episodes(split="train")}
    # A row's figures are the checkpoint's, replayed on its own.
    factory, kwargs = run_controller(tmp_path / "full", "ckpt_00002.pt")
    replayed = run_actor(
        factory,
        source=episodes,
        progress=False,
        **kwargs,
    )
    mean = sum(r.stable_duration_s for r in replayed) / 3
    assert rows[2]["val_stable_duration_s"] == pytest.approx(mean, rel=1e-12)
    # best.pt is the policy of the best score (the first of equal ones).
    scores = [row["val_score"] for row in rows]
    best = scores.index(max(scores))
    best_state = torch.load(tmp_path / "full/checkpoints/best.pt", weights_only=True)
    assert best_state["learner"]["num_learned_batches"] == best
    best_networks, _ = load_policy(tmp_path / "full", "best.pt")
    if best > 0:
        for key, value in networks(tmp_path / f"full/checkpoints/ckpt_{best:05d}.pt").items():
            assert torch.equal(best_networks.state_dict()[key], value), key
    # The resumed run kept the same best.pt.
    best_half = networks(tmp_path / "half/checkpoints/best.pt")
    for key, value in networks(tmp_path / "full/checkpoints/best.pt").items():
        assert torch.equal(best_half[key], value), key
    # Stopped after scoring batch 2 and before its checkpoint: the resume goes
    # back to batch 1, and best.pt with it (the best of rows 0-1), then on.
    crashed = tmp_path / "crashed"
    shutil.copytree(tmp_path / "full", crashed)
    (crashed / "checkpoints/ckpt_00002.pt").unlink()
    shutil.copyfile(crashed / "checkpoints/ckpt_00001.pt", crashed / "checkpoints/latest.pt")
    assert cli.main(["train", "--resume", str(crashed), "--batches", "1"]) == 0
    early = scores[:2].index(max(scores[:2]))
    state = torch.load(crashed / "checkpoints/best.pt", weights_only=True)
    assert state["learner"]["num_learned_batches"] == early
    assert [r["batch"] for r in read_metrics(crashed / "metrics.csv")] == [0, 1]
    assert cli.main(["train", "--resume", str(crashed), "--batches", "2"]) == 0
    for key, value in networks(tmp_path / "full/checkpoints/best.pt").items():
        assert torch.equal(networks(crashed / "checkpoints/best.pt")[key], value), key
    # TensorBoard has the scores.
    events = EventAccumulator(str(tmp_path / "full/tensorboard"))
    events.Reload()
    steps = [e.step for e in events.Scalars("validation/val_score")]
    assert steps == [0, 1, 2]
    # Another run on the same episodes can reuse the baseline and sweep, not replay them.
    shared = ["--out", str(tmp_path / "shared"), "--batches", "2"]
    reuse = ["--eval-reference", str(tmp_path / "full")]
    assert cli.main(["train", *args, *scored, *shared, *reuse]) == 0
    again = json.loads((tmp_path / "shared/validation.json").read_text())
    assert again["reference"] == description["reference"]
    assert [r["val_score"] for r in read_metrics(tmp_path / "shared/metrics.csv")] == scores
    other = ["--out", str(tmp_path / "other"), "--eval-every", "1", "--eval-episodes", "4"]
    assert cli.main(["train", *args, *other, *reuse]) == 2
    assert not (tmp_path / "other").exists()
    # A resume with other validation settings is refused, and writes nothing.
    before = (tmp_path / "half/validation.json").read_bytes()
    assert cli.main(["train", "--resume", str(tmp_path / "half"), "--eval-every", "2"]) == 2
    assert (tmp_path / "half/validation.json").read_bytes() == before

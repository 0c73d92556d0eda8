"""Training and evaluation runs: train, resume and evaluate from the CLI; the pretrained run."""

import csv
import json

import pytest
import torch

from grab_suite import cli
from grab_suite.runs import load_run_spec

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

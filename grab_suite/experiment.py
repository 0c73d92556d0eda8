"""The main job on the embedded data (``grab-suite experiment``, ``make run``).

On the embedded synthetic episodes it runs, in order:

1. the slip characterisation (thesis Figs. 3.4-3.6, 3.11);
2. the baseline stability study (Sec. 4.2): every usable transferred episode
   replayed along its wrist trajectory with its initial joint forces held, at
   the thesis's 20% overgrip and at harder squeezes (the constant-force
   Pareto curve);
3. the slip signal's validation against the simulator's ground truth on the
   test split (``grab-suite slip-validate``): the detectors' precision and
   recall, the predictors' accuracy and lead, and the loss warnings;
4. a short training run of the ``improved`` PPO config with slip inputs;
5. one evaluation, on the held-out test split, of that run, of the
   pretrained policy (when the package ships one) and of the slip reflex
   against the baseline: every controller on the same episodes, with one
   constant-force sweep for all of them.

It ends with one report folder whose path it returns.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Any

from grab_suite import fileio

__all__ = ["DEFAULT_OVERGRIPS", "print_summary", "run_experiment", "summary_rows"]

# The thesis's 20% (Sec. 4.2) and two harder constant squeezes for the
# Pareto curve.
DEFAULT_OVERGRIPS = (1.2, 1.8, 2.4)
# The short training run: a few minutes of this machine (2 cores) with slip
# inputs; the shipped policy (grab_suite/pretrained) is the long run.
DEFAULT_TRAIN_BATCHES = 4
# The controllers of the report's evaluation (in the folder EVALUATION).
SHORT_RUN_NAME = "short improved run"
PRETRAINED_NAME = "pretrained policy"
REFLEX_NAME = "slip reflex"
EVALUATION = "evaluation"
SLIP_VALIDATION = "slip_validation"
SHORT_RUN = {"batch_size": 2048, "num_envs": 8, "num_minibatches": 16, "checkpoint_every": 2}
SHORT_RUN_VALIDATION_EPISODES = 12


def _time_constants(slip: dict[str, Any]) -> dict[str, dict[str, float]]:
    """The per-time-constant entries of ``slip_characterization.json``."""
    return {k: v for k, v in slip.items() if isinstance(v, dict) and "detected_threshold_N" in v}


def run_experiment(
    out_dir: str | os.PathLike[str] = "reports/experiment",
    *,
    overgrips: Sequence[float] = DEFAULT_OVERGRIPS,
    max_episodes: int | None = None,
    workers: int = 1,
    progress: bool = True,
    train_batches: int = DEFAULT_TRAIN_BATCHES,
    train_batch_size: int = SHORT_RUN["batch_size"],
) -> str:
    """Runs the main job and returns the path of its report folder.

    Args:
      out_dir: The report folder.
      overgrips: The baseline study's constant-force sweep.
      max_episodes: Episodes per study and split (None: all), for quick runs.
      workers: Processes for the studies and evaluations (and Ray rollout
        workers for training when above 1).
      progress: Show progress bars.
      train_batches: Batches of the short training run (0: skip training).
      train_batch_size: Environment steps per batch of that run.
    """
    from grab_suite.agents.reflex import SlipReflex
    from grab_suite.analysis.baseline import run_baseline, write_baseline_report
    from grab_suite.analysis.slip_characterization import characterize
    from grab_suite.analysis.slip_validation import validate
    from grab_suite.evaluation import evaluate_controllers, write_evaluation_report
    from grab_suite.runs import (
        RunSpec,
        ValidationSettings,
        pretrained_run,
        run_controller,
        train_run,
    )

    out_dir = os.fspath(out_dir)
    slip = characterize(os.path.join(out_dir, "slip"), progress=progress)
    records = run_baseline(
        overgrips=overgrips, max_episodes=max_episodes, workers=workers, progress=progress
    )
    write_baseline_report(records, os.path.join(out_dir, "baseline"))
    slip_signal = validate(
        os.path.join(out_dir, SLIP_VALIDATION),
        split="test",
        max_episodes=max_episodes,
        workers=workers,
        progress=progress,
    )
    controllers: dict[str, Any] = {}
    run = None
    if train_batches > 0:
        run = os.path.join(out_dir, "train_improved")
        train_run(
            run,
            RunSpec.for_config("improved"),
            num_batches=train_batches,
            workers=workers,
            resume=True,
            progress=progress,
            # Scored on validation episodes before and after (a few: a check, not a choice);
            # a run already in the folder keeps its own settings.
            validation=None
            if os.path.exists(os.path.join(run, "validation.json"))
            else ValidationSettings(
                every=train_batches,
                episodes=SHORT_RUN_VALIDATION_EPISODES
                if max_episodes is None
                else max(2, min(SHORT_RUN_VALIDATION_EPISODES, max_episodes)),
            ),
            **{**SHORT_RUN, "batch_size": train_batch_size},
        )
        controllers[SHORT_RUN_NAME] = run_controller(run)
    try:
        controllers[PRETRAINED_NAME] = run_controller(pretrained_run())
    except FileNotFoundError:
        pass  # an installation without the shipped policy
    controllers[REFLEX_NAME] = (SlipReflex, {"task": "stabilize_exponential"})
    evaluation = evaluate_controllers(
        controllers,
        splits=("test",),
        max_episodes=max_episodes,
        workers=workers,
        progress=progress,
    )
    write_evaluation_report(
        evaluation,
        os.path.join(out_dir, EVALUATION),
        headline=next(iter(controllers)),
        run=run,
        title="Controllers against the constant-force baseline",
    )
    rows = summary_rows(out_dir)
    lines = [
        "# grab_suite experiment report",
        "",
        "Stages run on the embedded **synthetic** episodes (no GRAB data): the slip",
        "characterisation (thesis Figs. 3.4-3.6, 3.11), the baseline stability study",
        "(constant joint forces, Sec. 4.2), a short `improved` PPO run with slip inputs, and",
        "one evaluation of the controllers against the baseline on the held-out test split.",
        "",
        "The short run is a check that training works end to end (a few batches), not a",
        "trained policy: the pretrained policy's rows are the trained result.",
        "",
        "- [baseline report](baseline/report.md)",
        "- slip characterisation: [report](slip/report.md), `slip/slip_characterization.json`"
        " and figures in `slip/`",
        f"- [slip signal against ground truth]({SLIP_VALIDATION}/report.md)",
        f"- [evaluation of the controllers]({EVALUATION}/report.md)",
    ]
    lines += ["", "## Test split against the constant-force baseline", ""]
    lines += ["| " + " | ".join(SUMMARY_COLUMNS) + " |", "|---" * len(SUMMARY_COLUMNS) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    lines += [
        "",
        "## Slip characterisation",
        "",
        "| solref time constant | analytic m*g/mu (N) | detected threshold (N) |",
        "|---|---|---|",
    ]
    for key, value in _time_constants(slip).items():
        lines.append(
            f"| {key} | {value['analytic_threshold_N']:.4f} | {value['detected_threshold_N']:.4f} |"
        )
    lines += ["", *_slip_signal_lines(slip_signal), ""]
    fileio.write_text(os.path.join(out_dir, "report.md"), "\n".join(lines))
    return out_dir


def _slip_signal_lines(data: dict[str, Any]) -> list[str]:
    """The report's slip-signal table: each detector at the study's thresholds."""

    def cell(value: float | None, digits: int = 3) -> str:
        return "-" if value is None else f"{value:.{digits}f}"

    lines = [
        "## Slip signal against ground truth (test split, constant forces)",
        "",
        f"{data['n_episodes']} episodes, {data['n_lost']} lost; slip is sliding faster than "
        f"{data['truth']['speed_threshold'] * 1e3:g} mm/s, scored within "
        f"±{data['truth']['tolerance_s'] * 1e3:g} ms. Default detector: "
        f"`{data['default_detector']}`; losses warned ≥ "
        f"{data['loss_settings']['warn_ms']:g} ms ahead by the default signals: "
        f"{cell(data['loss_warned_fraction'])}.",
        "",
        "| detector | precision | recall | latency (ms) | prediction accuracy "
        "| onsets predicted | median lead (ms) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, d in data["detectors"].items():
        lines.append(
            f"| `{name}` | {cell(d['precision'])} | {cell(d['recall'])} "
            f"| {cell(d['latency_ms_median'], 1)} | {cell(d['prediction_accuracy'])} "
            f"| {cell(d['onsets_predicted'])} | {cell(d['lead_ms_median'], 1)} |"
        )
    return lines


SUMMARY_COLUMNS = (
    "controller",
    "episodes",
    "mean stable duration (s)",
    "change (%)",
    "Pareto margin (%)",
)


def summary_rows(
    out_dir: str | os.PathLike[str], folder: str = EVALUATION
) -> list[tuple[str, ...]]:
    """The report's summary: the baseline, then one row per controller of the evaluation."""
    from grab_suite.evaluation import format_pct

    path = os.path.join(out_dir, folder, "evaluation.json")
    with open(path, encoding="utf-8") as f:
        data = json.load(f)
    n = str(data["n_episodes"])
    rows = [("baseline (constant forces)", n, f"{data['baseline_mean_s']:.3f}", "", "")]
    for controller, c in data["splits"][data["split"]]["comparison"].items():
        rows.append(
            (
                controller,
                n,
                f"{c['policy_mean_s']:.3f}",
                format_pct(c["mean_change_pct"]),
                format_pct(c.get("pareto_margin_pct")),
            )
        )
    return rows


def print_summary(out_dir: str | os.PathLike[str]) -> None:
    """Prints the summary table of ``out_dir``'s evaluation in the terminal."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title="Test split against the constant-force baseline")
    for column in SUMMARY_COLUMNS:
        table.add_column(column, justify="left" if column == SUMMARY_COLUMNS[0] else "right")
    for row in summary_rows(out_dir):
        table.add_row(*row)
    Console().print(table)

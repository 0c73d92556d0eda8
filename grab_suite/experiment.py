"""The main job on the embedded data (``grab-suite experiment``, ``make run``).

As far as the suite goes today it runs the slip characterisation (thesis
Figs. 3.4-3.6, 3.11) and the baseline stability study (Sec. 4.2) on the
embedded synthetic episodes: every usable transferred
episode replayed along its wrist trajectory with its initial joint forces
held, at the thesis's 20% overgrip and at harder squeezes (the constant-force
Pareto curve). Later stages add the slip characterisation, training and
evaluation. It ends with one report folder whose path it returns.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Sequence
from typing import Any

__all__ = ["DEFAULT_OVERGRIPS", "run_experiment", "write_json_atomic"]

# The thesis's 20% (Sec. 4.2) and two harder constant squeezes for the
# Pareto curve.
DEFAULT_OVERGRIPS = (1.2, 1.8, 2.4)


def write_json_atomic(path: str | os.PathLike[str], data: Any) -> None:
    """Writes JSON to a temporary file in the same folder, then renames it."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".json")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=2)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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
) -> str:
    """Runs the main job and returns the path of its report folder."""
    from grab_suite.analysis.baseline import run_baseline, write_baseline_report
    from grab_suite.analysis.slip_characterization import characterize

    out_dir = os.fspath(out_dir)
    slip = characterize(os.path.join(out_dir, "slip"), progress=progress)
    records = run_baseline(
        overgrips=overgrips, max_episodes=max_episodes, workers=workers, progress=progress
    )
    write_baseline_report(records, os.path.join(out_dir, "baseline"))
    lines = [
        "# grab_suite experiment report",
        "",
        "Stages run: the slip characterisation (thesis Figs. 3.4-3.6, 3.11) and the baseline",
        "stability study (constant joint forces, Sec. 4.2) on the embedded **synthetic**",
        "episodes (no GRAB data). Training and evaluation join this report as they land.",
        "",
        "- [baseline report](baseline/report.md)",
        "- slip characterisation: `slip/slip_characterization.json` and figures in `slip/`",
        "",
        "| solref time constant | analytic m*g/mu (N) | detected threshold (N) |",
        "|---|---|---|",
    ]
    for key, value in _time_constants(slip).items():
        lines.append(
            f"| {key} | {value['analytic_threshold_N']:.4f} | {value['detected_threshold_N']:.4f} |"
        )
    lines.append("")
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "report.md")
    with open(path + ".tmp", "w", encoding="utf-8") as f:
        f.write("\n".join(lines))
    os.replace(path + ".tmp", path)
    return out_dir

"""The main job on the embedded data, as far as the suite goes today.

Today (data issue) the episodes are the embedded synthetic set replayed along
their wrist trajectories, before transfer, and the policy is the
constant-force baseline: each episode holds its initial joint forces. The
study records how long each grasp holds, writes ``results.json``, a markdown
report and a histogram. Later issues extend it with the slip
characterisation, the GRAB-driven baseline, training and evaluation.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import tempfile
from collections.abc import Sequence
from typing import Any

import numpy as np
from tqdm import tqdm

from grab_suite import suite

__all__ = ["EpisodeRecord", "run_constant_force_baseline", "run_experiment", "write_json_atomic"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
    domain: str
    episode_id: str
    stable_duration_s: float
    relative_duration: float
    held_to_end: bool
    mean_grip_force_N: float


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


def run_constant_force_baseline(
    domains: Sequence[str] = suite.OBJECT_DOMAINS,
    *,
    episodes_per_domain: int = 3,
    seed: int = 0,
    progress: bool = True,
) -> list[EpisodeRecord]:
    """Holds each episode's initial joint forces and records how long the grasp holds."""
    records = []
    bar = tqdm(
        total=len(domains) * episodes_per_domain,
        desc="constant-force baseline",
        disable=not progress,
        unit="ep",
    )
    for domain in domains:
        env = suite.load(domain, "stabilize_constant_noslip", task_kwargs={"random": seed})
        for _ in range(episodes_per_domain):
            timestep = env.reset()
            episode = env.task.episode
            action = env.task.initial_joint_forces
            forces = []
            while not timestep.last():
                timestep = env.step(action)
                forces.append(float(timestep.observation["hand_object_force"][0]))
            held = bool(timestep.discount > 0)
            duration = min(float(env.physics.data.time), episode.duration_s)
            records.append(
                EpisodeRecord(
                    domain=domain,
                    episode_id=episode.id,
                    stable_duration_s=duration,
                    relative_duration=duration / episode.duration_s,
                    held_to_end=held,
                    mean_grip_force_N=float(np.mean(forces)) if forces else 0.0,
                )
            )
            bar.update()
        env.close()
    bar.close()
    return records


def _plot(records: Sequence[EpisodeRecord], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    axes[0].hist([r.stable_duration_s for r in records], bins=20, color="#4c72b0")
    axes[0].set_xlabel("stable duration (s)")
    axes[0].set_ylabel("episodes")
    axes[0].set_title("Constant-force baseline (synthetic, before transfer)")
    domains = sorted({r.domain for r in records})
    means = [np.mean([r.stable_duration_s for r in records if r.domain == d]) for d in domains]
    axes[1].barh(domains, means, color="#55a868")
    axes[1].set_xlabel("mean stable duration (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_experiment(
    out_dir: str | os.PathLike[str] = "reports/experiment",
    *,
    episodes_per_domain: int = 3,
    seed: int = 0,
    progress: bool = True,
) -> str:
    """Runs the main job and returns the path of its report folder."""
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    records = run_constant_force_baseline(
        episodes_per_domain=episodes_per_domain, seed=seed, progress=progress
    )
    durations = np.array([r.stable_duration_s for r in records])
    relative = np.array([r.relative_duration for r in records])
    summary = {
        "n_episodes": len(records),
        "mean_stable_duration_s": float(durations.mean()),
        "mean_relative_duration": float(relative.mean()),
        "std_relative_duration": float(relative.std()),
        "fraction_held_to_end": float(np.mean([r.held_to_end for r in records])),
        "data": "embedded synthetic episodes (no GRAB data), before transfer",
    }
    write_json_atomic(
        os.path.join(out_dir, "results.json"),
        {"summary": summary, "records": [dataclasses.asdict(r) for r in records]},
    )
    _plot(records, os.path.join(out_dir, "durations.png"))
    lines = [
        "# grab_suite experiment report",
        "",
        "Stage reached: data. Episodes are the embedded **synthetic** set (no GRAB data),",
        "replayed along their wrist trajectories. They have not been through transfer",
        "(pose adaptation, force closure, balancing) yet: hovering and penetrating",
        "fingers are as injected, and the joint forces are a light stand-in grip.",
        "The policy holds each episode's initial joint forces (the constant-force baseline).",
        "",
        f"- episodes: {summary['n_episodes']}",
        f"- mean stable duration: {summary['mean_stable_duration_s']:.3f} s",
        f"- mean relative duration: {100 * summary['mean_relative_duration']:.1f}% "
        f"± {100 * summary['std_relative_duration']:.1f}%",
        f"- held to the end: {100 * summary['fraction_held_to_end']:.1f}%",
        "",
        "| domain | mean stable duration (s) | held to end | mean grip force (N) |",
        "|---|---|---|---|",
    ]
    for domain in sorted({r.domain for r in records}):
        rs = [r for r in records if r.domain == domain]
        lines.append(
            f"| {domain} | {np.mean([r.stable_duration_s for r in rs]):.3f} | "
            f"{sum(r.held_to_end for r in rs)}/{len(rs)} | "
            f"{np.mean([r.mean_grip_force_N for r in rs]):.1f} |"
        )
    lines += ["", "![durations](durations.png)", ""]
    tmp = os.path.join(out_dir, ".report.md.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write("\n".join(lines))
    os.replace(tmp, os.path.join(out_dir, "report.md"))
    return out_dir

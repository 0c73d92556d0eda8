"""A generic PPO training driver for any dm_env environment, and policy loading.

A run directory holds::

    config.json                 the PPOConfig
    metrics.csv                 one row per batch, columns `CSV_COLUMNS`
    tensorboard/                the same scalars for TensorBoard
    checkpoints/ckpt_XXXXX.pt   after XXXXX batches (every config.checkpoint_every, and the last)
    checkpoints/latest.pt       a copy of the newest checkpoint

Checkpoints are written atomically (temporary file, then `os.replace`) and load with
``torch.load(weights_only=True)``. Because every batch is a function of
``(config.seed, batch_index)`` and the learner's saved state (see `acting`), a run
resumed from a checkpoint ends with the same parameters, bit for bit, as an
uninterrupted one.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import dm_env
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm.auto import tqdm

from grab_suite.agents.ppo.acting import POLICY_VARIABLES, Collector
from grab_suite.agents.ppo.builder import PPOBuilder
from grab_suite.agents.ppo.config import PPOConfig
from grab_suite.agents.ppo.learning import METRICS
from grab_suite.agents.ppo.networks import (
    PPONetworks,
    make_networks,
    spec_from_dict,
    spec_to_dict,
)

__all__ = ["CSV_COLUMNS", "TIME_COLUMNS", "load_policy", "train"]

_log = logging.getLogger(__name__)

_CHECKPOINT_FORMAT = 1
# Columns whose values are wall-clock measurements (the rest are reproducible).
TIME_COLUMNS = ("collect_time_s", "learning_time_s", "steps_per_s")
# metrics.csv columns: batch number (1-based), cumulative env steps, episode statistics
# of the batch (see Batch.stats), the learner's METRICS, timings.
CSV_COLUMNS = (
    "batch",
    "env_steps",
    "episodes",
    "episode_return_mean",
    "episode_return_min",
    "episode_return_max",
    "episode_length_mean",
    "physics_errors",
    *(name for name in METRICS if name != "learning_time_s"),
    *TIME_COLUMNS,
)


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    temporary = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    write(temporary)
    os.replace(temporary, path)


def _write_checkpoint(directory: Path, state: dict[str, Any], num_batches: int) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"ckpt_{num_batches:05d}.pt"
    _atomic_write(path, lambda tmp: torch.save(state, tmp))
    _atomic_write(directory / "latest.pt", lambda tmp: shutil.copyfile(path, tmp))
    return path


def _read_rows(path: Path, before_batch: int) -> list[dict[str, str]]:
    """Rows of an existing metrics.csv for batches 1..before_batch."""
    if not path.exists():
        return []
    with path.open(newline="") as file:
        return [row for row in csv.DictReader(file) if int(row["batch"]) <= before_batch]


def train(
    env_factory: Callable[[], dm_env.Environment] | None,
    config: PPOConfig,
    out_dir: str | os.PathLike[str],
    *,
    num_batches: int | None = None,
    collector: Collector | None = None,
    resume: bool = False,
    progress: bool = True,
    torch_threads: int | None = None,
) -> Path:
    """Trains PPO on environments from ``env_factory``; returns the run directory.

    Args:
      env_factory: makes one environment (called ``config.num_envs`` times) unless
        ``collector`` is given.
      config: the hyperparameters, written to ``config.json``.
      out_dir: the run directory (created).
      num_batches: train until this many batches in total (default
        ``config.num_batches``); with ``resume`` the count includes the resumed ones.
      collector: collects the batches instead of a `LocalCollector` (closed by the
        caller, not here).
      resume: continue from ``checkpoints/latest.pt`` (fresh start if there is none);
        ``config`` must match the run's ``config.json``.
      progress: show a tqdm progress bar.
      torch_threads: torch's intra-op threads while training (restored afterwards);
        None leaves them alone. The networks are small: 1 is usually fastest, and on
        a machine shared with other jobs several threads can be >10x slower.

    Raises:
      FileExistsError: ``out_dir`` holds checkpoints and ``resume`` is False.
      ValueError: resuming with a config different from the run's, or neither
        ``env_factory`` nor ``collector`` given.
    """
    if env_factory is None and collector is None:
        raise ValueError("train() needs an env_factory or a collector")
    out_dir = Path(out_dir)
    checkpoints = out_dir / "checkpoints"
    latest = checkpoints / "latest.pt"
    config_path = out_dir / "config.json"
    metrics_path = out_dir / "metrics.csv"
    total = config.num_batches if num_batches is None else num_batches
    if not resume and latest.exists():
        raise FileExistsError(f"{out_dir} already holds a run; pass resume=True or a new out_dir")
    if resume and config_path.exists():
        previous, current = json.loads(config_path.read_text()), config.to_dict()
        if previous != current:
            keys = previous.keys() | current.keys()
            changed = sorted(k for k in keys if previous.get(k) != current.get(k))
            raise ValueError(f"config differs from the run's config.json in: {', '.join(changed)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write(config_path, lambda tmp: tmp.write_text(json.dumps(config.to_dict(), indent=2)))

    builder = PPOBuilder(config)
    own_collector = collector is None
    if collector is None:
        collector = builder.make_collector(env_factory)
    spec = collector.environment_spec
    networks = builder.make_networks(spec)
    learner = builder.make_learner(networks)
    if resume and latest.exists():
        learner.restore(torch.load(latest, weights_only=True)["learner"])
        _log.info("resuming %s after %d batches", out_dir, learner.num_learned_batches)
    elif resume:
        _log.info("nothing to resume in %s; starting fresh", out_dir)
    start = learner.num_learned_batches

    rows = _read_rows(metrics_path, start)  # drops rows written after the checkpoint

    def write_rows(path: Path) -> None:
        with path.open("w", newline="") as file:
            table = csv.DictWriter(file, CSV_COLUMNS)
            table.writeheader()
            table.writerows(rows)

    _atomic_write(metrics_path, write_rows)
    writer = SummaryWriter(str(out_dir / "tensorboard"), purge_step=start + 1 if start else None)
    bar = tqdm(
        range(start, total),
        initial=start,
        total=total,
        disable=not progress,
        desc="PPO",
        unit="batch",
    )
    threads = torch.get_num_threads()
    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    try:
        for batch_index in bar:
            began = time.perf_counter()
            (variables,) = learner.get_variables([POLICY_VARIABLES])
            batch = collector.collect(variables, batch_index)
            collect_time = time.perf_counter() - began
            metrics = learner.learn(batch)
            number = batch_index + 1
            row: dict[str, float] = {"batch": number, "env_steps": number * config.batch_size}
            row.update(batch.stats())
            row.update(metrics)
            row["collect_time_s"] = collect_time
            row["steps_per_s"] = config.batch_size / (time.perf_counter() - began)
            with metrics_path.open("a", newline="") as file:
                csv.DictWriter(file, CSV_COLUMNS, extrasaction="ignore").writerow(row)
            for name in CSV_COLUMNS[2:]:
                writer.add_scalar(f"ppo/{name}", row[name], global_step=number)
            bar.set_postfix(ret=f"{row['episode_return_mean']:.1f}", kl=f"{row['approx_kl']:.4f}")
            _log.info(
                "batch %d/%d: return %.3f over %d episodes, actor %.4f, critic %.4f, kl %.5f, "
                "%.0f steps/s",
                number, total, row["episode_return_mean"], int(row["episodes"]),
                row["actor_loss"], row["critic_loss"], row["approx_kl"], row["steps_per_s"],
            )  # fmt: skip
            if number % config.checkpoint_every == 0 or number == total:
                state = {
                    "format": _CHECKPOINT_FORMAT,
                    "config": config.to_dict(),
                    "spec": spec_to_dict(spec),
                    "learner": learner.save(),
                }
                path = _write_checkpoint(checkpoints, state, number)
                _log.info("checkpoint %s", path)
    finally:
        torch.set_num_threads(threads)
        bar.close()
        writer.close()
        if own_collector:
            collector.close()
    return out_dir


def load_policy(path_or_run_dir: str | os.PathLike[str]) -> tuple[PPONetworks, PPOConfig]:
    """The networks (in eval mode) and config of a checkpoint, or a run's latest one."""
    path = Path(path_or_run_dir)
    if path.is_dir():
        path = path / "checkpoints" / "latest.pt"
    state = torch.load(path, weights_only=True, map_location="cpu")
    if state.get("format") != _CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a PPO checkpoint of format {_CHECKPOINT_FORMAT}")
    config = PPOConfig.from_dict(state["config"])
    networks = make_networks(spec_from_dict(state["spec"]), config)
    networks.load_state_dict(state["learner"]["networks"])
    networks.eval()
    return networks, config

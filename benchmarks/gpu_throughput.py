"""Throughput of the batched backend (MuJoCo Warp): env steps/s against B, and PPO steps/s.

Run: python benchmarks/gpu_throughput.py [--device cuda] [--worlds 256 1024 4096 16384]
     [--steps 40] [--ppo-batches 3] [--json FILE] [--budget-s 540]

For each number of worlds B, the largest grasp group of the train split is
stepped B worlds at a time under the constant-force baseline (zero residual
actions; finished worlds reset to their next episode as they end), with the
slip prediction (``stabilize_constant``: the full preset, ``fast``
prediction, on each episode's own schedule and on the ``aligned`` one) and
without (``stabilize_constant_noslip``), side by side in this one run.
Each is timed over ``--steps`` control steps after three untimed ones
(kernel compilation and graph capture); a world's control step is 10
physics steps. Then PPO end to end (``BatchedCollector`` and the PPO
learner, grip actions, slip on) at the largest B that ran, on one group per
256 worlds (the same ones every batch: the steady state, after one untimed
batch), for ``--ppo-batches`` batches of 32 steps per world, and the
thesis's budget of 500 x 16,384 steps at that rate, with the aligned branch
schedule and then the episode one.

The figures go to stdout as a table and to ``--json``. Sizes whose turn comes
after ``--budget-s`` seconds are skipped (and listed), so that the script ends
within about ten minutes on any device. Without a GPU it runs on Warp's CPU
device with smaller B (1, 8, 64 by default). The CPU suite's own rate on the
same group's episodes (one composer environment, one core) is measured first,
as the reference.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time

import numpy as np
import torch

from grab_suite import fileio

TASKS = {"slip": "stabilize_constant", "noslip": "stabilize_constant_noslip"}
THESIS_STEPS = 500 * 16384  # thesis Sec. 3.11: 500 batches of 16,384 steps


def _env_rate(
    group, worlds: int, device: str, steps: int, schedule: str = "episode"
) -> dict[str, float]:
    from grab_suite.batched import BatchedGraspEnv

    env = BatchedGraspEnv(group, worlds, device=device, seed=0, branch_schedule=schedule)
    env.reset()
    action = torch.zeros(worlds, env.action_size, device=env.torch_device)
    for _ in range(3):  # compile, then capture
        env.step(action)
    _synchronize(env.torch_device)
    branch = env.slip_branch
    rollouts = branch.rollouts if branch is not None else 0
    began = time.perf_counter()
    episodes = 0
    for _ in range(steps):
        episodes += len(env.step(action).metrics)
    _synchronize(env.torch_device)
    elapsed = time.perf_counter() - began
    return {
        "steps_per_s": worlds * steps / elapsed,
        "seconds": elapsed,
        "episodes": episodes,
        "rollouts_per_step": (branch.rollouts - rollouts) / steps if branch is not None else 0.0,
    }


def _cpu_suite_rate(group, steps: int) -> float:
    """Control steps/s of the CPU suite on the group's episodes (one environment)."""
    from grab_suite import suite

    kwargs = dict(group.task_kwargs, episodes=list(group.episodes), random=0)
    env = suite.load(group.key[1], group.task, task_kwargs=kwargs)
    action = np.zeros(env.action_spec().shape)
    env.reset()
    for _ in range(3):
        env.step(action)
    began = time.perf_counter()
    for _ in range(steps):
        if env.step(action).last():
            env.reset()
    return steps / (time.perf_counter() - began)


def _ppo_rate(
    groups, worlds: int, device: str, batches: int, schedule: str = "episode"
) -> dict[str, float]:
    import acme

    from grab_suite.agents.ppo import get_config
    from grab_suite.agents.ppo.training import train
    from grab_suite.batched.collector import BatchedCollector
    from grab_suite.runs import RunSpec, make_env

    steps = 32
    config = get_config(
        "improved",
        batch_size=worlds * steps,
        num_envs=worlds,
        num_minibatches=max(1, worlds * steps // 4096),
        checkpoint_every=10**6,
    )
    spec = RunSpec(task=TASKS["slip"], action_space="grip")
    environment_spec = acme.make_environment_spec(make_env(spec, split="train"))
    # The steady state of a long run: the same groups every batch, so that the
    # untimed batch has built their environments and compiled their kernels
    # (a group's first use costs both once; docs/batched.md).
    per_batch = min(len(groups), max(1, worlds // 256))
    collector = BatchedCollector(
        groups[:per_batch],
        config,
        environment_spec,
        action_space="grip",
        device=device,
        groups_per_batch=per_batch,
        branch_schedule=schedule,
    )
    with tempfile.TemporaryDirectory() as folder:
        train(None, config, folder, num_batches=1, collector=collector, progress=False)
        began = time.perf_counter()
        train(
            None,
            config,
            folder,
            num_batches=1 + batches,
            collector=collector,
            resume=True,
            progress=False,
        )
        elapsed = time.perf_counter() - began
    return {
        "steps_per_s": batches * config.batch_size / elapsed,
        "seconds": elapsed,
        "worlds": worlds,
        "groups_per_batch": collector.groups_per_batch,
        "branch_schedule": schedule,
    }


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default=None, help="Warp device (default: cuda if any)")
    parser.add_argument("--worlds", type=int, nargs="+", default=None)
    parser.add_argument("--steps", type=int, default=40, help="timed control steps per size")
    parser.add_argument("--ppo-batches", type=int, default=3, help="timed PPO batches (0: none)")
    parser.add_argument("--json", default=None, help="write the figures here")
    parser.add_argument("--budget-s", type=float, default=540.0)
    args = parser.parse_args(argv)

    import warp as wp

    from grab_suite.batched import grasp_groups

    wp.init()
    device = args.device or ("cuda" if wp.get_cuda_device_count() > 0 else "cpu")
    on_gpu = wp.get_device(device).is_cuda
    worlds = args.worlds or ([256, 1024, 4096, 16384] if on_gpu else [1, 8, 64])
    began = time.perf_counter()
    groups = {
        name: grasp_groups("all", task, split="train", action_mode="residual")
        for name, task in TASKS.items()
    }
    results: dict[str, object] = {
        "device": device,
        "device_name": wp.get_device(device).name,
        "torch_device_name": torch.cuda.get_device_name() if on_gpu else "cpu",
        "group": list(groups["slip"][0].key),
        "control_steps_timed": args.steps,
        "sizes": [],
        "skipped": [],
    }
    cpu_steps = max(args.steps, 200)
    results["cpu_suite_steps_per_s"] = {
        name: _cpu_suite_rate(groups[name][0], cpu_steps) for name in TASKS
    }
    print(
        "CPU suite, one environment on one core: "
        + ", ".join(f"{k} {v:.0f} steps/s" for k, v in results["cpu_suite_steps_per_s"].items())
    )
    largest = None
    print(
        f"| B | no slip steps/s | slip steps/s | slip / no slip | slip, aligned schedule "
        f"steps/s | aligned / episode | rollouts per step, episode / aligned |   ({device})"
    )
    print("|---|---|---|---|---|---|---|")
    for b in worlds:
        if time.perf_counter() - began > args.budget_s:
            results["skipped"].append(b)
            continue
        row = {"worlds": b}
        for name in ("noslip", "slip"):
            row[name] = _env_rate(groups[name][0], b, device, args.steps)
        row["slip_aligned"] = _env_rate(groups["slip"][0], b, device, args.steps, "aligned")
        ratio = row["noslip"]["steps_per_s"] / row["slip"]["steps_per_s"]
        row["noslip_over_slip_time"] = 1.0 / ratio if ratio else math.nan
        results["sizes"].append(row)
        largest = b
        slip, aligned = row["slip"], row["slip_aligned"]
        print(
            f"| {b} | {row['noslip']['steps_per_s']:.0f} | {slip['steps_per_s']:.0f} | "
            f"{slip['steps_per_s'] / row['noslip']['steps_per_s']:.2f} | "
            f"{aligned['steps_per_s']:.0f} | {aligned['steps_per_s'] / slip['steps_per_s']:.2f} | "
            f"{slip['rollouts_per_step']:.2f} / {aligned['rollouts_per_step']:.2f} |"
        )
        sys.stdout.flush()
    if args.ppo_batches > 0 and largest is not None:
        if time.perf_counter() - began > args.budget_s:
            results["ppo"] = None
            print("PPO skipped: over the time budget")
        else:
            for schedule in ("aligned", "episode"):  # the trainer's fast option first
                if time.perf_counter() - began > args.budget_s:
                    print(f"PPO ({schedule} schedule) skipped: over the time budget")
                    continue
                ppo = _ppo_rate(groups["slip"], largest, device, args.ppo_batches, schedule)
                ppo["thesis_budget_minutes"] = THESIS_STEPS / ppo["steps_per_s"] / 60.0
                results["ppo" if schedule == "episode" else "ppo_aligned"] = ppo
                print(
                    f"PPO end to end, B={largest}, {schedule} branch schedule: "
                    f"{ppo['steps_per_s']:.0f} steps/s; the thesis's 8.2M steps would take "
                    f"{ppo['thesis_budget_minutes']:.1f} min"
                )
    results["wall_s"] = time.perf_counter() - began
    if results["skipped"]:
        print(f"skipped (time budget): B = {results['skipped']}")
    if args.json:
        fileio.write_json(args.json, results)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Cost of a reset against the number of compiled models an environment keeps.

Run: python benchmarks/reset_cache.py [--task stabilize_exponential] [--sizes 64 320]

For each ``model_cache_size``, one environment of the task on the embedded
training split draws episodes at random (as training does) until its XML
cache holds every (subject, object) pair it met, then times ``--resets``
further resets. The sizes are measured side by side in this one run, in
round-robin order, and given as a ratio to the first size. Short episodes
make resets the cost of a batch: the thesis configuration's episodes last 4-5
control steps after a few batches.
"""

from __future__ import annotations

import argparse
import os
import time

from grab_suite import suite


def _resident_mb() -> float:
    """This process's resident memory (Linux's /proc; NaN elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return float("nan")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="stabilize_exponential")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 320])
    parser.add_argument("--warmup", type=int, default=1200, help="resets before timing")
    parser.add_argument("--resets", type=int, default=200, help="timed resets per round")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args(argv)

    envs = {}
    for size in args.sizes:
        before = _resident_mb()
        env = suite.load(
            "all",
            args.task,
            task_kwargs={"random": 0, "split": "train"},
            environment_kwargs={"model_cache_size": size},
        )
        for _ in range(args.warmup):
            env.reset()
        envs[size] = (env, _resident_mb() - before)
    best = {size: float("inf") for size in args.sizes}
    for _ in range(args.rounds):
        for size, (env, _) in envs.items():
            start = time.perf_counter()
            for _ in range(args.resets):
                env.reset()
            best[size] = min(best[size], (time.perf_counter() - start) / args.resets)
    first = args.sizes[0]
    print("| model_cache_size | models kept | memory (MB) | reset (ms) | ratio to first |")
    print("|---|---|---|---|---|")
    for size, (env, memory) in envs.items():
        print(
            f"| {size} | {len(env.cached_models)} | {memory:.0f} | {1e3 * best[size]:.1f} | "
            f"{best[size] / best[first]:.2f} |"
        )
        env.close()


if __name__ == "__main__":
    main()

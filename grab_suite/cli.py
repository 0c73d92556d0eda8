"""The ``grab-suite`` command line."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

__all__ = ["main"]


def _cmd_tasks(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from grab_suite import suite

    tagged = set(suite.tasks_by_tag(args.tag)) if args.tag else None
    table = Table(title="grab_suite tasks")
    for column in ("domain", "task", "tags"):
        table.add_column(column)
    for domain, task in suite.ALL_TASKS:
        if tagged is not None and (domain, task) not in tagged:
            continue
        tags = [t for t in suite.TAGS if (domain, task) in suite.tasks_by_tag(t)]
        table.add_row(domain, task, ", ".join(tags))
    Console().print(table)
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from grab_suite.benchmarking import step_throughput

    r = step_throughput(args.domain, args.task, n_steps=args.steps, repeats=args.repeats)
    print(f"model: {r.domain}/{r.task}, {r.substeps} substeps per env step")
    print(f"raw mj_step:  {r.raw_physics_steps_per_s:10.0f} physics steps/s")
    print(
        f"env.step:     {r.env_physics_steps_per_s:10.0f} physics steps/s "
        f"({r.env_steps_per_s:.0f} env steps/s)"
    )
    print(f"ratio env/raw: {r.ratio:.3f}")
    print(f"reset: {r.reset_ms:.1f} ms")
    return 0


def _cmd_experiment(args: argparse.Namespace) -> int:
    from grab_suite.experiment import run_experiment

    path = run_experiment(args.out, episodes_per_domain=args.episodes, seed=args.seed)
    print(f"report: {path}/report.md")
    return 0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="grab-suite", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("tasks", help="list the registered tasks as a table")
    p.add_argument("--tag", help="only tasks with this tag")
    p.set_defaults(fn=_cmd_tasks)

    p = sub.add_parser("bench", help="env.step versus raw mj_step throughput, as a ratio")
    p.add_argument("--domain", default="cube_medium")
    p.add_argument("--task", default="stabilize_constant_noslip")
    p.add_argument("--steps", type=int, default=500, help="control steps per timed run")
    p.add_argument("--repeats", type=int, default=3)
    p.set_defaults(fn=_cmd_bench)

    p = sub.add_parser(
        "experiment", help="the main job on the embedded data; prints the report folder"
    )
    p.add_argument("--out", default="reports/experiment")
    p.add_argument("--episodes", type=int, default=3, help="episodes per object")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(fn=_cmd_experiment)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return args.fn(args)
    except (ValueError, TypeError, FileNotFoundError) as e:
        print(f"grab-suite {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""Why PPO on the exponential reward drifts away from the slip reflex: reward or batch noise?

Replays the validation episodes with the constant-force baseline and with the slip
reflex under both rewards (thesis Eqs. 3.16 and 3.17) and prints, per controller and
reward, the mean and median episode return, how much of all return the top 10% of
episodes carry, and the relative standard error of a batch's mean return at the
batch sizes of the PPO runs (episodes per batch = batch size / mean episode length).

    .venv/bin/python experiments/reward_noise.py [--episodes N] [--batch-sizes 2048 4096]

If the reflex's mean return is higher than the baseline's under a reward, the reward
does not prefer the baseline: a policy that starts at the reflex and moves away is
pushed by noise, not by what the reward asks for. docs/learning.md has the figures.
"""

from __future__ import annotations

import argparse

import numpy as np

from grab_suite.agents.reflex import SlipReflex
from grab_suite.evaluation import BaselineActor, run_actor
from grab_suite.runs import validation_episodes

REWARDS = {
    "constant (Eq. 3.16)": "stabilize_constant",
    "exponential (Eq. 3.17)": "stabilize_exponential",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=None, help="validation episodes (all)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[2048, 4096])
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    episodes = validation_episodes("all", args.episodes)
    print(f"{len(episodes)} validation episodes")
    header = "| controller | reward | mean return | median | top 10% share | mean duration (s) |"
    header += "".join(f" batch-mean SE @ {b} |" for b in args.batch_sizes)
    print(header)
    print("|---" * (header.count("|") - 1) + "|")
    for name, actor in (("baseline", BaselineActor), ("slip reflex", SlipReflex)):
        for reward, task in REWARDS.items():
            results = run_actor(actor, source=episodes, task=task, workers=args.workers)
            returns = np.array([r.episode_return for r in results])
            steps = np.mean([r.steps for r in results])
            share = np.sort(returns)[::-1][: max(1, len(returns) // 10)].sum() / returns.sum()
            cv = returns.std() / returns.mean()
            errors = "".join(f" {cv / np.sqrt(b / steps):.2f} |" for b in args.batch_sizes)
            duration = np.mean([r.stable_duration_s for r in results])
            print(
                f"| {name} | {reward} | {returns.mean():.1f} | {np.median(returns):.1f} | "
                f"{share:.2f} | {duration:.3f} |{errors}"
            )


if __name__ == "__main__":
    main()

"""acme is an ordinary dependency: a user's script can import it first and run a suite task."""

import json
import os
import subprocess
import sys

# A user's own script: acme comes first, before anything from grab_suite.
_USER_SCRIPT = """
import json, sys
import acme
from acme import environment_loop
import numpy as np
from grab_suite import suite


class RandomActor(acme.core.Actor):
    def __init__(self, spec):
        self._spec = spec.actions
        self._rng = np.random.default_rng(0)
        self.observed = 0

    def select_action(self, observation):
        return self._rng.uniform(self._spec.minimum, self._spec.maximum).astype(self._spec.dtype)

    def observe_first(self, timestep):
        assert timestep.first()

    def observe(self, action, next_timestep):
        self._spec.validate(action)
        self.observed += 1

    def update(self, wait=False):
        pass


env = suite.load("cube_medium", "stabilize_constant_noslip", task_kwargs={"random": 0})
actor = RandomActor(acme.make_environment_spec(env))
counter = acme.utils.counting.Counter()
logger = acme.utils.loggers.InMemoryLogger()
loop = environment_loop.EnvironmentLoop(
    env, actor, counter=counter, logger=logger, should_update=False
)
loop.run(num_episodes=2)
print(json.dumps({
    "version": acme.__version__,
    "counts": counter.get_counts(),
    "observed": actor.observed,
    "episode_lengths": [int(row["episode_length"]) for row in logger.data],
    "episode_returns": [float(row["episode_return"]) for row in logger.data],
    "launchpad_loaded": "launchpad" in sys.modules,
}))
"""


def test_user_script_imports_acme_first_and_runs_a_suite_task(tmp_path):
    # Run from an empty folder so that nothing but the installed packages is importable.
    process = subprocess.run(
        [sys.executable, "-c", _USER_SCRIPT],
        cwd=tmp_path,
        env=os.environ.copy(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert process.returncode == 0, (
        "a fresh interpreter could not import acme and run EnvironmentLoop on "
        f"cube_medium/stabilize_constant_noslip:\n{process.stderr[-3000:]}"
    )
    report = json.loads(process.stdout.strip().splitlines()[-1])
    assert report["counts"]["episodes"] == len(report["episode_lengths"]) == 2
    assert report["counts"]["steps"] == sum(report["episode_lengths"]) == report["observed"]
    assert min(report["episode_lengths"]) >= 1
    assert all(abs(value) < float("inf") for value in report["episode_returns"])
    # acme's single-process core runs without Launchpad, real or stand-in.
    assert not report["launchpad_loaded"]

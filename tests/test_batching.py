"""Batched slip branches: one rollout call over several environments, bit for bit."""

import dataclasses

import numpy as np
import pytest
import torch

from grab_suite import suite
from grab_suite.agents import ppo
from grab_suite.agents.ppo.acting import LocalCollector
from grab_suite.observables.batching import BranchBatcher, step_together


def _factory():
    return suite.load(
        "all",
        "stabilize_exponential",
        task_kwargs={"random": 0, "action_mode": "residual", "slip_prediction": "exact"},
    )


def test_a_batched_collection_is_the_sequential_one_bit_for_bit():
    config = dataclasses.replace(
        ppo.get_config("quick"), num_envs=3, batch_size=60, num_minibatches=2
    )
    batches, calls = [], []
    for threads in (None, 2):
        collector = LocalCollector(_factory, config, branch_threads=threads)
        networks = ppo.make_networks(collector.environment_spec, config)
        try:
            batches.append(collector.collect(networks.variables(), 0))
            if threads is not None:
                batcher = collector._batcher
                calls.append((batcher.calls, batcher.branches))
        finally:
            collector.close()
    sequential, batched = batches
    for field in dataclasses.fields(sequential):
        value = getattr(sequential, field.name)
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, getattr(batched, field.name)), field.name
    (n_calls, n_branches) = calls[0]
    assert n_branches >= 60  # every step and reset branches with the exact preset
    assert n_calls < n_branches  # and the environments' branches shared calls


def test_branches_outside_a_step_together_are_made_at_once():
    env = _factory()
    env.reset()
    batcher = BranchBatcher(2)
    env.task.share_branches(batcher)
    try:
        timestep = env.step(np.zeros(20))
        assert batcher.calls == 1 and batcher.branches == 1  # the step's observation
        env.task.share_branches(None)
        again = env.task.slip_outlook(env.physics)  # cached: no new branch
        key = next(k for k in timestep.observation if k.endswith("slip_prediction"))
        np.testing.assert_array_equal(again.time_to_slip, timestep.observation[key])
    finally:
        batcher.close()
        env.close()


def test_step_together_keeps_order_and_raises_after_every_job():
    batcher = BranchBatcher(1)
    done = []

    def job(i):
        def run():
            done.append(i)
            if i == 1:
                raise RuntimeError("job 1 failed")
            return i * 10

        return run

    assert step_together(batcher, [job(0), job(2), job(3)]) == [0, 20, 30]
    with pytest.raises(RuntimeError, match="job 1 failed"):
        step_together(batcher, [job(0), job(1), job(2)])
    assert sorted(done[-3:]) == [0, 1, 2]
    assert batcher._active == 0  # every job left
    with pytest.raises(ValueError, match="threads must be a whole number"):
        BranchBatcher(0)
    batcher.close()

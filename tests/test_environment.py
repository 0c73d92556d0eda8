"""GraspEnvironment's substep loop reproduces composer.Environment bit for bit."""

import numpy as np
import pytest
from dm_control import composer
from dm_control.rl import control

from grab_suite import suite
from grab_suite.environment import GraspEnvironment


def _episode(env, seed):
    rng = np.random.default_rng(seed)
    timestep = env.reset()
    out = [np.concatenate([np.ravel(v) for v in timestep.observation.values()])]
    while not timestep.last():
        timestep = env.step(env.task.baseline_action + rng.normal(0.0, 0.02, 20))
        flat = np.concatenate([np.ravel(v) for v in timestep.observation.values()])
        out.append(np.concatenate([flat, [timestep.reward, timestep.discount]]))
        out.append(np.array(env.physics.data.qpos))
    return out, env.task.episode_metrics


@pytest.mark.parametrize("task_name", ["stabilize_exponential", "stabilize_constant_noslip"])
def test_same_trajectories_as_composer(task_name):
    fast = suite.load("sphere_medium", task_name, task_kwargs={"random": 3})
    assert isinstance(fast, GraspEnvironment)
    plain = composer.Environment(fast.task, random_state=3, strip_singleton_obs_buffer_dim=True)
    a, metrics_a = _episode(fast, 0)
    fast.close()
    b, metrics_b = _episode(plain, 0)
    assert metrics_a == metrics_b
    assert len(a) == len(b) > 10
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_physics_error_raises_unless_asked_not_to():
    env = suite.load(
        "sphere_medium",
        "stabilize_constant_noslip",
        task_kwargs={"random": 0},
        environment_kwargs={"raise_exception_on_physics_error": True},
    )
    env.reset()
    env.physics.data.qvel[:] = np.nan
    with pytest.raises(control.PhysicsError, match="mjWARN_BAD"):
        env.step(env.task.baseline_action)


def test_model_is_recompiled_only_when_the_episode_needs_another():
    env = suite.load("sphere_medium", "stabilize_constant_noslip", task_kwargs={"random": 0})
    env.reset()
    assert len({e.subject for e in env.task.episodes}) > 1
    # Same hand and object as the last episode: the compiled model is kept.
    env.task.select_episode(env.task.episode.id)
    model = env.physics.model.ptr
    env.reset()
    assert env.physics.model.ptr is model
    # Another subject's hand: a new model.
    other = next(e for e in env.task.episodes if e.subject != env.task.episode.subject)
    env.task.select_episode(other.id)
    env.reset()
    assert env.physics.model.ptr is not model
    assert env.task.episode.subject == other.subject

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


def _replay(env, episode_id, n_steps=15):
    """Observations, rewards and the body names of one episode's first steps."""
    env.task.select_episode(episode_id)
    timestep = env.reset()
    model = env.physics.model
    out = [np.concatenate([np.ravel(v) for v in timestep.observation.values()])]
    for _ in range(n_steps):
        timestep = env.step(env.task.baseline_action)
        out.append(np.concatenate([np.ravel(v) for v in timestep.observation.values()]))
        out.append(np.array([timestep.reward]))
        if timestep.last():
            break
    return [model.body(i).name for i in range(model.nbody)], out


@pytest.fixture(scope="module")
def three_episodes():
    """An episode, one of its subject on another object, one of its object by another subject."""
    episodes = suite.load("all", "stabilize_constant", task_kwargs={"split": "test"}).task.episodes
    a = episodes[0]
    by_subject = next(
        e for e in episodes if e.subject == a.subject and e.object_name != a.object_name
    )
    by_object = next(
        e for e in episodes if e.subject != a.subject and e.object_name == a.object_name
    )
    return a, by_subject, by_object


@pytest.mark.parametrize("cache", [0, 1, 8])
def test_an_episode_does_not_depend_on_the_ones_before(three_episodes, cache):
    # A reset that changes only the hand used to attach it after the object,
    # reordering bodies and contacts; a cached model must equal a fresh one.
    a, by_subject, by_object = three_episodes

    def history(*before):
        env = suite.load(
            "all",
            "stabilize_constant",
            task_kwargs={"episodes": list(three_episodes), "random": 0},
            environment_kwargs={"model_cache_size": cache},
        )
        for episode in before:
            _replay(env, episode.id, n_steps=2)
        return _replay(env, a.id)

    names, reference = history()
    for before in ([by_object], [by_subject], [by_subject, by_object], [a, by_object]):
        other_names, other = history(*before)
        assert other_names == names, [e.id for e in before]
        assert len(other) == len(reference)
        for x, y in zip(other, reference):
            np.testing.assert_array_equal(x, y)


def test_compiled_models_are_cached_per_hand_and_object(three_episodes):
    a, by_subject, by_object = three_episodes
    env = suite.load(
        "all",
        "stabilize_constant_noslip",
        task_kwargs={"episodes": list(three_episodes), "random": 0},
        environment_kwargs={"model_cache_size": 2},
    )
    models = {}
    for episode in (a, by_subject, a, by_subject):
        env.task.select_episode(episode.id)
        env.reset()
        models.setdefault(episode.id, env.physics.model.ptr)
        assert env.physics.model.ptr is models[episode.id]  # reused, not recompiled
    assert env.cached_models == (
        (a.subject, a.object_name),
        (by_subject.subject, by_subject.object_name),
    )
    env.task.select_episode(by_object.id)
    env.reset()  # a third model: the least recently used goes
    assert env.cached_models == (
        (by_subject.subject, by_subject.object_name),
        (by_object.subject, by_object.object_name),
    )
    env.task.select_episode(a.id)
    env.reset()
    assert env.physics.model.ptr is not models[a.id]


@pytest.mark.parametrize("size, error", [(-1, ValueError), (2.5, TypeError), (True, TypeError)])
def test_model_cache_size_is_checked(size, error):
    with pytest.raises(error, match="model_cache_size"):
        suite.load(
            "sphere_medium",
            "stabilize_constant_noslip",
            environment_kwargs={"model_cache_size": size},
        )

"""The grip-scale action wrappers: FingerGripAction, ReflexGripAction."""

import numpy as np
import pytest

from grab_suite import suite
from grab_suite.wrappers import FingerGripAction


def _residual_env(**kwargs):
    return suite.load(
        "sphere_medium",
        "stabilize_constant_noslip",
        task_kwargs={"random": 0, "action_mode": "residual", **kwargs},
    )


def test_grip_action_zero_is_the_baseline_and_one_doubles_the_grip():
    plain, wrapped = _residual_env(), FingerGripAction(_residual_env())
    spec = wrapped.action_spec()
    assert spec.shape == (5,) and np.all(spec.minimum == -1) and np.all(spec.maximum == 1)
    plain.reset()
    wrapped.reset()
    for _ in range(20):
        a, b = plain.step(np.zeros(20)), wrapped.step(np.zeros(5))
        np.testing.assert_array_equal(plain.physics.data.qpos, wrapped.physics.data.qpos)
        assert a.reward == b.reward
    wrapped.reset()
    f0 = wrapped.task.initial_joint_forces
    u = np.array([1.0, 0.0, -1.0, 0.5, 0.0])
    wrapped.step(u)
    ctrl = wrapped.physics.bind(wrapped.task.hand.actuators).ctrl
    expected = np.clip(f0 * (1.0 + np.repeat(u, 4)), -wrapped.task.hand.force_limits, None)
    np.testing.assert_allclose(ctrl, np.clip(expected, None, wrapped.task.hand.force_limits))
    with pytest.raises(ValueError, match="shape \\(5,\\)"):
        wrapped.step(np.zeros(20))
    with pytest.raises(ValueError, match="action_mode='residual'"):
        FingerGripAction(suite.load("sphere_medium", "stabilize_constant_noslip"))


def test_reflex_grip_zero_action_is_the_reflex():
    from grab_suite.agents.reflex import ReflexConfig, reflex_multiplier
    from grab_suite.wrappers import ReflexGripAction

    env = ReflexGripAction(
        suite.load(
            "sphere_medium",
            "stabilize_exponential",
            task_kwargs={"random": 0, "action_mode": "residual"},
        )
    )
    assert env.observation_spec()["reflex_multiplier"].shape == (5,)
    timestep = env.reset()
    f0 = env.task.initial_joint_forces
    m = np.ones(5)
    limits = env.task.hand.force_limits
    for _ in range(15):
        m = reflex_multiplier(ReflexConfig(), m, timestep.observation["slip_prediction"])
        timestep = env.step(np.zeros(5))
        np.testing.assert_array_equal(timestep.observation["reflex_multiplier"], m)
        ctrl = env.physics.bind(env.task.hand.actuators).ctrl
        np.testing.assert_allclose(ctrl, np.clip(f0 * np.repeat(m, 4), -limits, limits))
        if timestep.last():
            break
    with pytest.raises(ValueError, match="slip_prediction"):
        ReflexGripAction(_residual_env())


def test_reflex_grip_observe_follows_an_outside_loop_exactly():
    from grab_suite.wrappers import ReflexGripAction

    def load():
        return suite.load(
            "sphere_medium",
            "stabilize_exponential",
            task_kwargs={"random": 0, "action_mode": "residual"},
        )

    wrapped = ReflexGripAction(load())
    outside = ReflexGripAction(load())  # only turns actions into joint forces
    a = wrapped.reset()
    b = outside.observe(outside.environment.reset(), new_episode=True)
    for _ in range(10):
        key = "reflex_multiplier"
        np.testing.assert_array_equal(a.observation[key], b.observation[key])
        if a.last():
            break
        a = wrapped.step(np.zeros(5))
        b = outside.observe(outside.environment.step(outside.joint_offsets(np.zeros(5))))
        np.testing.assert_array_equal(wrapped.physics.data.qpos, outside.physics.data.qpos)
    # A new episode restarts the squeeze.
    restarted = outside.observe(b, new_episode=True)
    np.testing.assert_array_equal(restarted.observation["reflex_multiplier"], np.ones(5))

"""The task registry: every named task loads and steps; bad names are refused."""

import unittest

import numpy as np
import pytest
from dm_env import test_utils
from grab_suite.tasks import hand_object_normal_force

from grab_suite import suite


def test_registry_contents():
    assert len(suite.DOMAINS) == 13 and "all" in suite.DOMAINS
    assert len(suite.ALL_TASKS) == 13 * 4
    assert set(suite.TASK_NAMES) == {
        "stabilize_constant",
        "stabilize_exponential",
        "stabilize_constant_noslip",
        "stabilize_exponential_noslip",
    }
    assert set(suite.tasks_by_tag("thesis")) == {("all", t) for t in suite.TASK_NAMES}
    assert ("cube_small", "stabilize_constant") in suite.tasks_by_tag("cube")
    assert ("sphere_large", "stabilize_constant") not in suite.tasks_by_tag("cube")


def test_unknown_names():
    with pytest.raises(ValueError, match="unknown domain 'mug'.*cube_small"):
        suite.load("mug", "stabilize_constant")
    with pytest.raises(ValueError, match="unknown task 'juggle'.*stabilize_constant"):
        suite.load("cube_small", "juggle")
    with pytest.raises(ValueError, match="unknown tag 'fast'.*thesis"):
        suite.tasks_by_tag("fast")
    with pytest.raises(TypeError, match="unknown task_kwargs \\['colour'\\].*random"):
        suite.load("cube_small", "stabilize_constant", task_kwargs={"colour": "red"})


@pytest.mark.parametrize("domain,task", suite.ALL_TASKS)
def test_smoke(domain, task):
    env = suite.load(domain, task, task_kwargs={"random": 0})
    action_spec = env.action_spec()
    assert action_spec.shape == (20,)
    assert np.all(action_spec.minimum < 0) and np.all(action_spec.maximum > 0)
    obs_spec = env.observation_spec()
    timestep = env.reset()
    assert timestep.first()
    for name, spec in obs_spec.items():
        spec.validate(timestep.observation[name])
    for _ in range(5):
        timestep = env.step(env.task.grasp.joint_torques)
        for name, value in timestep.observation.items():
            assert np.all(np.isfinite(value)), name
        assert np.isfinite(timestep.reward)
        env.reward_spec().validate(np.asarray(timestep.reward))
        if timestep.last():
            break
    env.close()


def test_same_seed_same_episodes_different_seed_different():
    def rollout(seed):
        env = suite.load("all", "stabilize_exponential", task_kwargs={"random": seed})
        out = []
        for _ in range(2):
            timestep = env.reset()
            obs = [timestep.observation["object_position_in_wrist"].copy()]
            name = env.task._prop.mjcf_model.model
            for _ in range(20):
                timestep = env.step(env.task.grasp.joint_torques)
                obs.append(timestep.observation["object_position_in_wrist"].copy())
                obs.append(np.array([timestep.reward]))
                if timestep.last():
                    break
            out.append((name, np.concatenate(obs)))
        return out

    a, b, c = rollout(3), rollout(3), rollout(4)
    for (na, oa), (nb, ob) in zip(a, b):
        assert na == nb
        np.testing.assert_array_equal(oa, ob)
    assert any(
        na != nc or oa.shape != oc.shape or not np.array_equal(oa, oc)
        for (na, oa), (nc, oc) in zip(a, c)
    )


def test_exponential_reward_recomputed_from_physics():
    env = suite.load("sphere_medium", "stabilize_exponential", task_kwargs={"random": 0})
    env.reset()
    task = env.task
    hand_ids = np.array(
        [env.physics.bind(g).element_id for g in (task.hand.palm_geom, *task.hand.segment_geoms)]
    )
    obj_id = env.physics.bind(task.prop.geom).element_id
    for _ in range(10):
        timestep = env.step(task.grasp.joint_torques)
        force = hand_object_normal_force(env.physics, hand_ids, obj_id)
        expected = np.exp(env.physics.data.time) / (force + 1.0)  # Eq. 3.17
        assert timestep.reward == pytest.approx(expected, rel=1e-12)
        assert force > 0  # the grasp touches the object


def test_constant_reward_is_one():
    env = suite.load("cube_small", "stabilize_constant", task_kwargs={"random": 0})
    env.reset()
    assert env.step(env.task.grasp.joint_torques).reward == 1.0  # Eq. 3.16


def test_non_finite_action_is_refused():
    env = suite.load("cube_small", "stabilize_constant", task_kwargs={"random": 0})
    env.reset()
    action = np.zeros(20)
    action[3] = np.nan
    with pytest.raises(ValueError, match="non-finite joint forces.*thumb_ip"):
        env.step(action)


def test_grasp_loss_terminates_with_zero_discount():
    env = suite.load("cube_small", "stabilize_constant", task_kwargs={"random": 0})
    env.reset()
    # Open the hand as hard as the motors allow: the grasp must be lost.
    timestep = env.step(env.action_spec().minimum)
    for _ in range(200):
        if timestep.last():
            break
        timestep = env.step(env.action_spec().minimum)
    assert timestep.last() and timestep.discount == 0.0
    assert env.physics.data.time < suite.EPISODE_TIME_LIMIT


class CubeSmallConformanceTest(test_utils.EnvironmentTestMixin, unittest.TestCase):
    """dm_env's own conformance checks on one task (every task: issue 6)."""

    def make_object_under_test(self):
        return suite.load("cube_small", "stabilize_constant", task_kwargs={"random": 0})

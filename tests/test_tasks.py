"""GraspStability's surface: action modes, divergence, metrics, clients.

Every registered task passes dm_env's conformance mixin and runs under acme's
EnvironmentLoop; the residual zero action is the constant-force baseline.
"""

import functools
import unittest

import acme
import dm_env
import numpy as np
import pytest
from dm_env import test_utils

from grab_suite import suite
from grab_suite.analysis.baseline import run_baseline
from grab_suite.data import Episode, load_episodes
from grab_suite.transfer import is_usable


@functools.cache
def _embedded_episodes() -> tuple[Episode, ...]:
    """The embedded set, read once per process and shared by the per-task tests.

    Reading it is most of a ``suite.load`` (every file's identity is checked);
    handing the list to ``suite.load`` gives the same environment, which
    ``test_shared_episodes_give_the_default_task_set`` checks.
    """
    return tuple(load_episodes())


def _load_shared(domain: str, task: str, **task_kwargs) -> dm_env.Environment:
    kwargs = {"random": 0, "episodes": list(_embedded_episodes()), **task_kwargs}
    return suite.load(domain, task, task_kwargs=kwargs)


def test_shared_episodes_give_the_default_task_set():
    for task in ("stabilize_constant", "stabilize_exponential_noslip"):
        default = suite.load("all", task, task_kwargs={"random": 0})
        shared = _load_shared("all", task)
        assert [e.id for e in shared.task.episodes] == [e.id for e in default.task.episodes]
        assert shared.task.episodes == default.task.episodes
        np.testing.assert_array_equal(
            shared.reset().observation["capsule_hand/joints_pos"],
            default.reset().observation["capsule_hand/joints_pos"],
        )


def test_hands_are_built_when_their_subjects_are_drawn():
    # A domain's task holds every subject's episodes; it builds a subject's
    # capsule hand when an episode of that subject is first drawn, and keeps it.
    from grab_suite.tasks import HandsBySubject

    env = _load_shared("sphere_medium", "stabilize_constant")
    hands = env.task._hands
    assert isinstance(hands, HandsBySubject)
    subjects = {e.subject for e in env.task.episodes}
    assert set(hands) == subjects and len(subjects) > 10
    assert len(hands.built) == 1  # the first episode's, to weld the wrist to
    keys = set(env.reset().observation)
    others = [e for e in env.task.episodes if e.subject not in hands.built]
    env.task.select_episode(others[0].id)
    timestep = env.reset()
    assert others[0].subject in hands.built and len(hands.built) <= 3
    assert set(timestep.observation) == keys
    hand = hands[others[0].subject]
    env.task.select_episode(others[0].id)
    env.reset()
    assert hands[others[0].subject] is hand and env.task.hand is hand
    with pytest.raises(KeyError):
        hands["nobody"]


def _run(env, action_fn, max_steps=10_000):
    timestep = env.reset()
    qpos = [np.array(env.physics.data.qpos)]
    steps = 0
    while not timestep.last() and steps < max_steps:
        timestep = env.step(action_fn())
        qpos.append(np.array(env.physics.data.qpos))
        steps += 1
    return timestep, np.array(qpos)


def test_residual_zero_is_the_constant_force_baseline():
    episode = next(
        e for e in load_episodes(split="test", objects=["sphere_medium"]) if is_usable(e)
    )
    kwargs = {"random": 0, "episodes": [episode]}
    absolute = suite.load("sphere_medium", "stabilize_constant_noslip", task_kwargs=kwargs)
    residual = suite.load(
        "sphere_medium",
        "stabilize_constant_noslip",
        task_kwargs={**kwargs, "action_mode": "residual"},
    )
    assert residual.task.action_mode == "residual"
    np.testing.assert_array_equal(residual.task.baseline_action, np.zeros(20))
    _, q_abs = _run(absolute, lambda: absolute.task.initial_joint_forces)
    _, q_res = _run(residual, lambda: np.zeros(20))
    np.testing.assert_array_equal(q_abs, q_res)  # bit-identical dynamics
    m = residual.task.episode_metrics
    assert m == absolute.task.episode_metrics
    # The baseline study's value for that episode (overgrip 1.2 = as transferred).
    (record,) = run_baseline([episode], overgrips=(1.2,), workers=1, progress=False)
    assert m["episode_id"] == record.episode_id == episode.id
    assert m["stable_duration_s"] == record.stable_duration_s
    assert m["mean_grip_force_N"] == pytest.approx(record.mean_grip_force_N, rel=1e-12)


def test_residual_action_spec_and_clipping():
    env = suite.load(
        "sphere_medium", "stabilize_constant", task_kwargs={"random": 0, "action_mode": "residual"}
    )
    env.reset()
    task = env.task
    limits = task.hand.force_limits
    spec = env.action_spec()
    # Any motor can be driven across its whole range from any initial force.
    np.testing.assert_allclose(spec.maximum, 2 * limits)
    np.testing.assert_allclose(spec.minimum, -2 * limits)
    offset = np.linspace(-0.5, 0.5, 20)
    np.testing.assert_allclose(
        task.joint_forces(offset), np.clip(task.initial_joint_forces + offset, -limits, limits)
    )
    env.step(spec.maximum)
    np.testing.assert_array_equal(env.physics.bind(task.hand.actuators).ctrl, limits)
    env.reset()
    env.step(spec.minimum)
    np.testing.assert_array_equal(env.physics.bind(task.hand.actuators).ctrl, -limits)


def test_absolute_action_spec_is_the_actuator_range():
    env = suite.load("sphere_medium", "stabilize_constant", task_kwargs={"random": 0})
    env.reset()
    spec = env.action_spec()
    ranges = env.physics.bind(env.task.hand.actuators).ctrlrange
    np.testing.assert_array_equal(spec.minimum, ranges[:, 0])
    np.testing.assert_array_equal(spec.maximum, ranges[:, 1])
    np.testing.assert_array_equal(env.task.baseline_action, env.task.initial_joint_forces)


def test_unknown_action_mode_and_kwargs_are_refused():
    with pytest.raises(ValueError, match="unknown action_mode 'relative'.*residual"):
        suite.load("sphere_medium", "stabilize_constant", task_kwargs={"action_mode": "relative"})
    with pytest.raises(TypeError, match="unknown task_kwargs \\['action_scale'\\]"):
        suite.load("sphere_medium", "stabilize_constant", task_kwargs={"action_scale": 2})


def test_physics_divergence_ends_the_episode_with_a_flag():
    env = suite.load("sphere_medium", "stabilize_exponential", task_kwargs={"random": 0})
    env.reset()
    for _ in range(3):
        env.step(env.task.baseline_action)
    # A non-finite velocity: MuJoCo warns (a bad qacc) and resets the state.
    env.physics.data.qvel[:] = np.nan
    timestep = env.step(env.task.baseline_action)
    assert timestep.last() and timestep.discount == 0.0 and timestep.reward == 0.0
    for name, value in timestep.observation.items():
        assert np.all(np.isfinite(value)), name
    metrics = env.task.episode_metrics
    assert metrics["physics_diverged"] is True and not metrics["held_to_end"]
    assert metrics["stable_duration_s"] == pytest.approx(0.03)  # the last sound step
    # The next episode starts clean.
    assert env.step(env.task.baseline_action).first()
    assert env.task.episode_metrics["physics_diverged"] is False
    timestep = env.step(env.task.baseline_action)
    assert timestep.mid() and timestep.discount == 1.0


def test_episode_metrics_keys_and_units():
    env = suite.load(
        "sphere_medium", "stabilize_constant", task_kwargs={"random": 1, "action_mode": "residual"}
    )
    timestep, _ = _run(env, lambda: np.zeros(20))
    m = env.task.episode_metrics
    assert set(m) == {
        "episode_id",
        "stable_duration_s",
        "relative_duration",
        "held_to_end",
        "mean_grip_force_N",
        "physics_diverged",
    }
    duration = env.task.trajectory_duration_s
    assert duration == pytest.approx(env.task.episode.duration_s, abs=1e-3)
    assert 0.0 <= m["relative_duration"] <= 1.0
    assert m["relative_duration"] == pytest.approx(min(1.0, m["stable_duration_s"] / duration))
    assert m["held_to_end"] == (timestep.discount == 1.0)
    assert m["mean_grip_force_N"] > 0.0


def test_same_seed_gives_the_same_100_steps_and_other_seeds_differ():
    def rollout(seed):
        env = suite.load(
            "all", "stabilize_exponential", task_kwargs={"random": seed, "action_mode": "residual"}
        )
        rng = np.random.default_rng(0)  # the same actions for every seed
        ids, observations, rewards = [], [], []
        timestep = env.reset()
        ids.append(env.task.episode.id)
        for _ in range(100):
            action = rng.normal(0.0, 0.05, 20)
            timestep = env.step(action)
            if timestep.first():
                ids.append(env.task.episode.id)
            else:
                rewards.append(timestep.reward)
            flat = [np.ravel(v) for v in timestep.observation.values()]
            observations.append(np.concatenate(flat))
        return ids, np.array(observations), np.array(rewards)

    (ia, oa, ra), (ib, ob, rb) = rollout(7), rollout(7)
    assert ia == ib
    np.testing.assert_array_equal(oa, ob)
    np.testing.assert_array_equal(ra, rb)
    others = {rollout(seed)[0][0] for seed in range(8, 12)}
    assert others - {ia[0]}, "different seeds must draw different episodes"


class _RandomActor(acme.core.Actor):
    """Uniform random joint forces within the action spec."""

    def __init__(self, spec: acme.specs.EnvironmentSpec, seed: int) -> None:
        self._spec = spec.actions
        self._rng = np.random.default_rng(seed)

    def select_action(self, observation):
        action = self._rng.uniform(self._spec.minimum, self._spec.maximum)
        self._spec.validate(action)
        return action

    def observe_first(self, timestep: dm_env.TimeStep) -> None:
        assert timestep.first()

    def observe(self, action, next_timestep: dm_env.TimeStep) -> None:
        self._spec.validate(action)

    def update(self, wait: bool = False) -> None:
        pass


# Every registered task, none skipped: each domain must have usable episodes.
@pytest.mark.parametrize("domain,task", suite.ALL_TASKS)
def test_acme_environment_loop_two_episodes(domain, task):
    env = _load_shared(domain, task, action_mode="residual")
    counter = acme.utils.counting.Counter()
    loop = acme.EnvironmentLoop(
        env,
        _RandomActor(acme.make_environment_spec(env), seed=0),
        counter=counter,
        logger=acme.utils.loggers.NoOpLogger(),
        should_update=False,
    )
    loop.run(num_episodes=2)
    counts = counter.get_counts()
    assert counts["episodes"] == 2 and counts["steps"] >= 2


def _conformance_case(domain: str, task: str) -> type:
    class Conformance(test_utils.EnvironmentTestMixin, unittest.TestCase):
        def make_object_under_test(self):
            return _load_shared(domain, task)

    Conformance.__name__ = Conformance.__qualname__ = f"Conformance_{domain}_{task}"
    return Conformance


# dm_env's own conformance checks, one unittest case per registered task (all
# of them, none skipped).
for _domain, _task in suite.ALL_TASKS:
    _case = _conformance_case(_domain, _task)
    globals()[_case.__name__] = _case
del _domain, _task, _case


def test_task_receives_its_wrist_and_refuses_a_foreign_one():
    from grab_suite.tasks import GraspStability

    from grab_suite.entities import CapsuleHand, GraspArena, MocapWrist, make_prop

    episode = next(e for e in load_episodes(objects=["sphere_small"]) if is_usable(e))
    hands = {episode.subject: CapsuleHand(episode.skeleton)}
    props = {"sphere_small": make_prop("sphere_small")}
    arena, elsewhere = GraspArena(), GraspArena()
    hand_root = hands[episode.subject].root_body
    foreign = MocapWrist(elsewhere.mjcf_model, hand_root, solref=(0.005, 1.0))
    with pytest.raises(ValueError, match="must be in the task's arena"):
        GraspStability(arena, hands, props, [episode], wrist=foreign)
    wrist = MocapWrist(arena.mjcf_model, hand_root, solref=(0.005, 1.0))
    task = GraspStability(arena, hands, props, [episode], wrist=wrist)
    assert task.wrist is wrist

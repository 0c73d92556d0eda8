"""PPO agent: GAE and loss by hand, collector and learner on a spec-checking fake, pass-through
start, exact resume, and learning dm_control's cartpole balance."""

import csv
import dataclasses
import errno
import itertools
import logging
import math
import time

import acme
import dm_env
import numpy as np
import pytest
import torch
from dm_control import composer, suite
from dm_control.rl import control
from dm_env import specs

from grab_suite.agents.ppo import (
    CONFIGS,
    METRICS,
    TIME_COLUMNS,
    LocalCollector,
    PPOActor,
    PPOBuilder,
    PPOConfig,
    PPOLearner,
    collect_batch,
    compute_gae,
    explained_variance,
    get_config,
    load_policy,
    make_networks,
    ppo_loss,
    reseed,
    spec_from_dict,
    spec_to_dict,
    train,
)


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Small MLPs run fastest on one thread, and far faster on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class FakeEnv(dm_env.Environment):
    """Dict observations, an asymmetric bounded action, random-length episodes.

    Each episode lasts 2-7 steps and ends either by termination (discount 0) or by
    truncation (discount 1). ``step`` asserts that the action matches the spec exactly
    (type, shape, dtype, bounds). ``episodes`` logs every ended episode as
    ``(length, kind, return)``, kind in {"termination", "truncation", "physics_error"}.
    ``diverge_at`` lists global step counts at which ``step`` raises PhysicsError.
    """

    OBSERVATIONS = {
        "position": specs.Array((2,), np.float64, name="position"),
        "touch": specs.BoundedArray((2, 2), np.float32, 0.0, 1.0, name="touch"),
    }
    ACTIONS = specs.BoundedArray(
        (3,), np.float64, minimum=[-1.0, 0.0, -2.0], maximum=[1.0, 2.0, 6.0], name="force"
    )

    def __init__(self, diverge_at: tuple[int, ...] = ()) -> None:
        self._random = np.random.RandomState(0)
        self._diverge_at = set(diverge_at)
        self.num_steps = 0
        self.episodes: list[tuple[int, str, float]] = []
        self.actions: list[np.ndarray] = []
        self._length = self._t = 0
        self._terminates = False
        self._return = 0.0
        self._state = np.zeros(2)

    def reseed(self, seed: int) -> None:
        self._random.seed(seed)

    def observation_spec(self):
        return self.OBSERVATIONS

    def action_spec(self):
        return self.ACTIONS

    def _observation(self):
        touch = (self._random.rand(2, 2) < 0.5).astype(np.float32)
        return {"position": self._state.copy(), "touch": touch}

    def reset(self) -> dm_env.TimeStep:
        self._length = int(self._random.randint(2, 8))
        self._terminates = bool(self._random.rand() < 0.5)
        self._t, self._return = 0, 0.0
        self._state = self._random.randn(2)
        return dm_env.restart(self._observation())

    def step(self, action) -> dm_env.TimeStep:
        assert isinstance(action, np.ndarray)
        assert action.shape == self.ACTIONS.shape and action.dtype == self.ACTIONS.dtype
        assert np.all(action >= self.ACTIONS.minimum) and np.all(action <= self.ACTIONS.maximum)
        self.ACTIONS.validate(action)
        self.actions.append(action.copy())
        self.num_steps += 1
        self._t += 1
        if self.num_steps in self._diverge_at:
            self.episodes.append((self._t, "physics_error", self._return))
            raise control.PhysicsError("fake divergence")
        self._state = 0.9 * self._state + 0.1 * action[:2]
        reward = 1.0 - 0.1 * float(np.sum(np.square(action - 0.5)))
        self._return += reward
        if self._t < self._length:
            return dm_env.transition(reward, self._observation())
        kind = "termination" if self._terminates else "truncation"
        self.episodes.append((self._t, kind, self._return))
        if self._terminates:
            return dm_env.termination(reward, self._observation())
        return dm_env.truncation(reward, self._observation())


def fake_spec():
    return acme.make_environment_spec(FakeEnv())


def small_config(**overrides) -> PPOConfig:
    return get_config("quick", num_envs=3, batch_size=120, num_minibatches=4, **overrides)


# GAE and the loss, by hand.


def test_gae_hand_worked():
    # 5 steps, gamma 0.9, lambda 0.8 (gamma*lambda = 0.72):
    #   t=0 inside an episode; t=1 terminates (d=0; its next value 9 must be ignored);
    #   t=2 starts a new episode; t=3 is truncated (d=1, bootstraps from V(last obs) = 3);
    #   t=4 starts another episode and is cut by the batch end (bootstraps from V(s_5) = 4).
    rewards = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    values = np.array([0.5, 1.0, 1.5, 2.0, 2.5])
    next_values = np.array([1.0, 9.0, 2.0, 3.0, 4.0])
    discounts = np.array([1.0, 0.0, 1.0, 1.0, 1.0])
    ends = np.array([False, True, False, True, False])
    # delta_4 = 5 + 0.9*4 - 2.5 = 6.1                  A_4 = 6.1
    # delta_3 = 4 + 0.9*3 - 2.0 = 4.7                  A_3 = 4.7 (episode end)
    # delta_2 = 3 + 0.9*2 - 1.5 = 3.3                  A_2 = 3.3 + 0.72*4.7 = 6.684
    # delta_1 = 2 + 0.9*0*9 - 1.0 = 1.0 (termination)  A_1 = 1.0
    # delta_0 = 1 + 0.9*1 - 0.5 = 1.4                  A_0 = 1.4 + 0.72*1.0 = 2.12
    expected_advantages = np.array([2.12, 1.0, 6.684, 4.7, 6.1])
    expected_returns = expected_advantages + values  # [2.62, 2.0, 8.184, 6.7, 8.6]
    advantages, returns = compute_gae(
        rewards, values, next_values, discounts, ends, gamma=0.9, lam=0.8
    )
    np.testing.assert_allclose(advantages, expected_advantages, rtol=1e-12)
    np.testing.assert_allclose(returns, [2.62, 2.0, 8.184, 6.7, 8.6], rtol=1e-12)
    np.testing.assert_allclose(returns, expected_returns, rtol=1e-12)

    # [T, N] tensors: the same column next to one episode running through the batch with
    # r = 1, V = 0: A_4 = 1, A_t = 1 + 0.72*A_{t+1}.
    second = [2.88038656, 2.611648, 2.2384, 1.72, 1.0]
    column = torch.ones(5, dtype=torch.float64)
    t_advantages, t_returns = compute_gae(
        torch.stack([torch.from_numpy(rewards), column], 1),
        torch.stack([torch.from_numpy(values), 0 * column], 1),
        torch.stack([torch.from_numpy(next_values), 0 * column], 1),
        torch.stack([torch.from_numpy(discounts), column], 1),
        torch.stack([torch.from_numpy(ends), torch.zeros(5, dtype=torch.bool)], 1),
        gamma=0.9,
        lam=0.8,
    )
    assert isinstance(t_advantages, torch.Tensor) and t_advantages.shape == (5, 2)
    np.testing.assert_allclose(t_advantages[:, 0].numpy(), expected_advantages, rtol=1e-12)
    np.testing.assert_allclose(t_advantages[:, 1].numpy(), second, rtol=1e-12)
    np.testing.assert_allclose(t_returns[:, 1].numpy(), second, rtol=1e-12)


def _loss_inputs(ratios, advantages, **overrides):
    n = len(ratios)
    inputs = dict(
        new_log_probs=torch.log(torch.tensor(ratios, dtype=torch.float64)).requires_grad_(),
        old_log_probs=torch.zeros(n, dtype=torch.float64),
        advantages=torch.tensor(advantages, dtype=torch.float64),
        new_values=torch.zeros(n, dtype=torch.float64),
        old_values=torch.zeros(n, dtype=torch.float64),
        returns=torch.zeros(n, dtype=torch.float64),
        entropy=torch.zeros(n, dtype=torch.float64),
        clip_epsilon=0.2,
        value_coef=0.5,
        entropy_coef=0.0,
    )
    inputs.update(overrides)
    return inputs


def test_ppo_loss_at_ratio_one():
    inputs = _loss_inputs([1.0, 1.0, 1.0], [1.0, -2.0, 4.0])
    loss, stats = ppo_loss(**inputs)
    assert float(stats["clipfrac"]) == 0.0
    assert float(stats["approx_kl"]) == 0.0
    assert float(stats["actor_loss"]) == pytest.approx(-1.0)  # -mean(A)
    assert float(loss.detach()) == pytest.approx(-1.0)


def test_ppo_loss_clipping():
    # eps = 0.2. Sample by sample, min(r*A, clip(r, 0.8, 1.2)*A):
    #   r=1.5, A=+1: min(1.5, 1.2) = 1.2   clipped, no gradient
    #   r=0.5, A=+1: min(0.5, 0.8) = 0.5   outside the range but unclipped (pessimistic)
    #   r=1.5, A=-1: min(-1.5, -1.2) = -1.5
    #   r=1.0, A=+2: 2.0
    # actor_loss = -(1.2 + 0.5 - 1.5 + 2.0)/4 = -0.55; clipfrac = 3/4 (|r-1| > 0.2);
    # approx_kl = mean((r-1) - log r) = (2*(0.5 - ln 1.5) + (-0.5 + ln 2) + 0)/4.
    inputs = _loss_inputs([1.5, 0.5, 1.5, 1.0], [1.0, 1.0, -1.0, 2.0])
    loss, stats = ppo_loss(**inputs)
    assert float(stats["actor_loss"]) == pytest.approx(-0.55)
    assert float(stats["clipfrac"]) == pytest.approx(0.75)
    kl = (2 * (0.5 - math.log(1.5)) + (-0.5 + math.log(2.0))) / 4
    assert float(stats["approx_kl"]) == pytest.approx(kl)
    loss.backward()
    # d(-min)/d(log r) = -r*A/4 where unclipped, 0 where the clipped term is the min.
    np.testing.assert_allclose(inputs["new_log_probs"].grad.numpy(), [0.0, -0.125, 0.375, -0.5])

    # Value loss: V = 1, V_old = 0, R = 2. Unclipped 0.5*(1-2)^2 = 0.5; clipped
    # V_clip = 0 + clip(1, +/-0.2) = 0.2, 0.5*max(1, (0.2-2)^2 = 3.24) = 1.62.
    values = dict(
        new_values=torch.tensor([1.0], dtype=torch.float64),
        returns=torch.tensor([2.0], dtype=torch.float64),
    )
    _, plain = ppo_loss(**_loss_inputs([1.0], [0.0], **values))
    _, clipped = ppo_loss(**_loss_inputs([1.0], [0.0], **values, clip_value_loss=True))
    assert float(plain["critic_loss"]) == pytest.approx(0.5)
    assert float(clipped["critic_loss"]) == pytest.approx(1.62)


def test_explained_variance():
    y = np.array([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(y, y) == 1.0
    assert explained_variance(np.full(4, y.mean()), y) == pytest.approx(0.0)
    assert math.isnan(explained_variance(y, np.ones(4)))
    assert explained_variance(torch.tensor(y), torch.tensor(y)) == 1.0


# Config.


def test_configs():
    thesis = CONFIGS["thesis"]
    assert thesis.hidden_sizes == (256,) and thesis.batch_size == 16384
    assert thesis.num_batches == 500 and thesis.action_std == 0.01
    assert thesis.clip_epsilon == 0.2 and not thesis.normalize_observations
    assert not thesis.zero_init_policy_output
    improved = CONFIGS["improved"]
    assert improved.normalize_observations and improved.zero_init_policy_output
    assert improved.minibatch_size == improved.batch_size // improved.num_minibatches
    assert improved.steps_per_env * improved.num_envs == improved.batch_size
    assert get_config("quick", seed=3).seed == 3
    assert get_config("quick", hidden_sizes=[8, 8]).hidden_sizes == (8, 8)
    with pytest.raises(ValueError, match="improved.*quick.*thesis"):
        get_config("nope")
    with pytest.raises(TypeError, match="learning_rat"):
        get_config("quick", learning_rat=1e-3)
    with pytest.raises(ValueError, match="num_envs"):
        get_config("quick", num_envs=3)  # 512 steps do not split over 3 environments
    assert PPOConfig.from_dict(improved.to_dict()) == improved


# Networks, acting, collecting, learning on the fake.


def test_networks_flatten_and_spec_round_trip():
    spec = fake_spec()
    networks = make_networks(spec, small_config())
    observation = FakeEnv().reset().observation
    flat = networks.flatten(observation)
    expected = np.concatenate([observation["position"], observation["touch"].ravel()])
    np.testing.assert_array_equal(flat.numpy(), expected.astype(np.float32))  # sorted keys
    batched = {key: np.stack([value] * 4) for key, value in observation.items()}
    assert networks.flatten(batched).shape == (4, 6)
    rebuilt = spec_from_dict(spec_to_dict(spec))
    assert sorted(rebuilt.observations) == ["position", "touch"]
    np.testing.assert_array_equal(rebuilt.actions.maximum, FakeEnv.ACTIONS.maximum)
    array_spec = acme.make_environment_spec(suite.load("cartpole", "balance"))
    assert spec_from_dict(spec_to_dict(array_spec)).actions.shape == (1,)


def _expected_episode_marks(env: FakeEnv, horizon: int):
    ends = np.zeros(horizon, dtype=bool)
    discounts = np.ones(horizon, dtype=np.float32)
    position = 0
    for length, kind, _ in env.episodes:
        position += length
        ends[position - 1] = True
        discounts[position - 1] = 1.0 if kind == "truncation" else 0.0
    return ends, discounts


def test_collector_and_learner_on_fake():
    config = small_config()
    collector = LocalCollector(FakeEnv, config)
    builder = PPOBuilder(config)
    networks = builder.make_networks(collector.environment_spec)
    learner = builder.make_learner(networks)
    (variables,) = learner.get_variables(["policy"])
    batch = collector.collect(variables, batch_index=0)
    horizon, n = config.steps_per_env, config.num_envs
    assert batch.observations.shape == (horizon, n, 6)
    assert batch.actions.shape == (horizon, n, 3)
    for name in ("log_probs", "values", "rewards", "discounts", "episode_ends", "next_values"):
        assert getattr(batch, name).shape == (horizon, n), name
    assert batch.episode_ends.dtype == torch.bool

    lengths = []
    for i, env in enumerate(collector.environments):
        assert env.num_steps == horizon
        ends, discounts = _expected_episode_marks(env, horizon)
        np.testing.assert_array_equal(batch.episode_ends[:, i].numpy(), ends)
        np.testing.assert_array_equal(batch.discounts[:, i].numpy(), discounts)
        lengths += [length for length, _, _ in env.episodes]
        # The env saw exactly the mapped actions; inside episodes V(s_{t+1}) = V of step t+1.
        np.testing.assert_array_equal(
            np.stack(env.actions), networks.to_env_action(batch.actions[:, i])
        )
        inside = ~batch.episode_ends[:-1, i]
        torch.testing.assert_close(
            batch.next_values[:-1, i][inside], batch.values[1:, i][inside], rtol=0, atol=0
        )
    assert {k for e in collector.environments for _, k, _ in e.episodes} == {
        "termination",
        "truncation",
    }
    assert sorted(batch.episode_lengths.tolist()) == sorted(lengths)
    assert batch.num_physics_errors == 0

    metrics = learner.learn(batch)
    assert tuple(metrics) == METRICS
    assert all(math.isfinite(value) for value in metrics.values())
    assert learner.num_learned_batches == 1

    # The same batch index gives the same batch (every env is reseeded and reset).
    again = collector.collect(variables, batch_index=0)
    for name in ("observations", "actions", "log_probs", "rewards", "next_values"):
        assert torch.equal(getattr(batch, name), getattr(again, name)), name
    other = collector.collect(variables, batch_index=1)
    assert not torch.equal(batch.observations, other.observations)


def test_physics_error_ends_the_episode_and_the_batch_goes_on():
    config = small_config()
    envs = [FakeEnv(diverge_at=(5,)), FakeEnv()]
    actor = PPOActor(make_networks(fake_spec(), config))
    batch = collect_batch(envs, actor, steps_per_env=20, seeds=[1, 2])
    assert batch.num_physics_errors == 1
    assert envs[0].num_steps == 20  # reset after the error and carried on
    ends, discounts = _expected_episode_marks(envs[0], 20)
    assert [kind for _, kind, _ in envs[0].episodes].count("physics_error") == 1
    assert batch.episode_ends[4, 0] and batch.discounts[4, 0] == 0.0
    assert batch.rewards[4, 0] == 0.0 and batch.next_values[4, 0] == 0.0
    np.testing.assert_array_equal(batch.episode_ends[:, 0].numpy(), ends)
    np.testing.assert_array_equal(batch.discounts[:, 0].numpy(), discounts)
    assert batch.stats()["physics_errors"] == 1.0


def test_pass_through_start():
    config = small_config(zero_init_policy_output=True, normalize_observations=True)
    networks = make_networks(fake_spec(), config)
    actor = PPOActor(networks, mode="eval")
    centre = (FakeEnv.ACTIONS.minimum + FakeEnv.ACTIONS.maximum) / 2
    env = FakeEnv()
    for seed in range(3):
        env.reseed(seed)
        action = actor.select_action(env.reset().observation)
        assert action.dtype == np.float64
        np.testing.assert_array_equal(action, centre)
    # Sampling still explores around the centre.
    sampled = PPOActor(networks, mode="sample", seed=0).select_action(env.reset().observation)
    assert not np.array_equal(sampled, centre)
    assert FakeEnv.ACTIONS.validate(sampled) is not None


def test_actor_in_acme_environment_loop():
    config = small_config()
    spec = fake_spec()
    builder = PPOBuilder(config)
    learner = builder.make_learner(builder.make_networks(spec))
    actor = builder.make_actor(learner, "sample", spec=spec, record=True)
    loop = acme.EnvironmentLoop(FakeEnv(), actor, logger=acme.utils.loggers.NoOpLogger())
    results = [loop.run_episode() for _ in range(5)]
    trajectory = actor.take_trajectory()
    lengths = [int(result["episode_length"]) for result in results]
    assert trajectory.observations.shape == (sum(lengths), 1, 6)
    ends = [step == length - 1 for length in lengths for step in range(length)]
    assert trajectory.episode_ends[:, 0].tolist() == ends
    assert trajectory.episode_lengths.tolist() == lengths
    returns = [float(result["episode_return"]) for result in results]
    assert trajectory.episode_returns.tolist() == pytest.approx(returns)
    assert math.isfinite(learner.learn(trajectory)["critic_loss"])
    # The actor has its own copy of the networks and follows the learner on update().
    assert not torch.equal(actor.networks.critic[0].weight, learner.networks.critic[0].weight)
    actor.update()
    assert torch.equal(actor.networks.critic[0].weight, learner.networks.critic[0].weight)


def test_reseed():
    env = suite.load("cartpole", "balance")
    reseed(env, 7)
    first = env.reset().observation["position"]
    reseed(env, 7)
    np.testing.assert_array_equal(env.reset().observation["position"], first)

    class EmptyTask(composer.Task):
        def __init__(self):
            self._arena = composer.Arena()

        @property
        def root_entity(self):
            return self._arena

        def get_reward(self, physics):
            return 0.0

    composed = composer.Environment(EmptyTask())
    reseed(composed, 11)
    assert composed.random_state.randint(1 << 30) == np.random.RandomState(11).randint(1 << 30)

    class NotReseedable(dm_env.Environment):
        reset = step = observation_spec = action_spec = lambda *args: None

    with pytest.raises(TypeError, match="cannot reseed a NotReseedable"):
        reseed(NotReseedable(), 0)


# Training driver.


def _rows(run_dir):
    with (run_dir / "metrics.csv").open(newline="") as file:
        return [
            {k: v for k, v in row.items() if k not in TIME_COLUMNS} for row in csv.DictReader(file)
        ]


def test_exact_resume(tmp_path):
    config = get_config("quick", batch_size=256, checkpoint_every=2)
    whole, split = tmp_path / "whole", tmp_path / "split"
    train(FakeEnv, config, whole, num_batches=4, progress=False)
    train(FakeEnv, config, split, num_batches=2, progress=False)
    with pytest.raises(FileExistsError):
        train(FakeEnv, config, split, num_batches=4, progress=False)
    with pytest.raises(ValueError, match="seed"):
        train(FakeEnv, get_config("quick", batch_size=256, seed=1), split, resume=True)
    train(FakeEnv, config, split, num_batches=4, resume=True, progress=False)

    a, _ = load_policy(whole)
    b, loaded_config = load_policy(split / "checkpoints" / "ckpt_00004.pt")
    assert loaded_config == dataclasses.replace(config, num_batches=4)  # the run's target
    state_a, state_b = a.state_dict(), b.state_dict()
    assert state_a.keys() == state_b.keys()
    for key in state_a:
        assert torch.equal(state_a[key], state_b[key]), key
    optimiser_a = torch.load(whole / "checkpoints/latest.pt", weights_only=True)["learner"]
    optimiser_b = torch.load(split / "checkpoints/latest.pt", weights_only=True)["learner"]
    for key, value in optimiser_a["optimizer"]["state"].items():
        for name in value:
            assert torch.equal(value[name], optimiser_b["optimizer"]["state"][key][name])
    rows = _rows(whole)
    assert [row["batch"] for row in rows] == ["1", "2", "3", "4"]
    assert rows == _rows(split)
    assert sorted(p.name for p in (whole / "checkpoints").iterdir()) == [
        "ckpt_00002.pt",
        "ckpt_00004.pt",
        "latest.pt",
    ]
    assert any((whole / "tensorboard").iterdir())


def _checkpoint_names(run_dir):
    return sorted(p.name for p in (run_dir / "checkpoints").iterdir())


def _assert_same_networks(run_a, run_b):
    a, b = load_policy(run_a)[0].state_dict(), load_policy(run_b)[0].state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_full_disk_keeps_the_previous_checkpoint(tmp_path, monkeypatch, full_disk_on_save):
    config = get_config("quick", batch_size=256, checkpoint_every=1)
    whole, run = tmp_path / "whole", tmp_path / "run"
    train(FakeEnv, config, whole, num_batches=2, progress=False)
    # The second checkpoint is cut short by a full disk.
    full_disk_on_save(when=lambda: (run / "checkpoints" / "ckpt_00001.pt").exists())
    with pytest.raises(OSError, match="ckpt_00002.pt") as error:
        train(FakeEnv, config, run, num_batches=2, progress=False)
    assert error.value.errno == errno.ENOSPC
    assert _checkpoint_names(run) == ["ckpt_00001.pt", "latest.pt"]  # no temporary file
    state = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)
    assert state["learner"]["num_learned_batches"] == 1
    monkeypatch.undo()  # torch.save as it was: there is room again
    train(FakeEnv, config, run, resume=True, progress=False)
    _assert_same_networks(whole, run)
    assert _rows(run) == _rows(whole)


def test_resume_falls_back_to_the_newest_intact_checkpoint(tmp_path, caplog):
    config = get_config("quick", batch_size=256, checkpoint_every=1)
    whole, run = tmp_path / "whole", tmp_path / "run"
    train(FakeEnv, config, whole, num_batches=4, progress=False)
    train(FakeEnv, config, run, num_batches=3, progress=False)
    checkpoints = run / "checkpoints"
    for name in ("latest.pt", "ckpt_00003.pt"):  # e.g. cut short by a crash outside fileio
        data = (checkpoints / name).read_bytes()
        (checkpoints / name).write_bytes(data[: len(data) // 2])
    with caplog.at_level(logging.WARNING):
        train(FakeEnv, config, run, num_batches=4, resume=True, progress=False)
    assert f"{checkpoints / 'latest.pt'}: damaged" in caplog.text
    assert f"{checkpoints / 'ckpt_00003.pt'}: damaged" in caplog.text
    assert f"resuming from {checkpoints / 'ckpt_00002.pt'}" in caplog.text
    _assert_same_networks(whole, run)
    assert _rows(run) == _rows(whole)

    for path in checkpoints.iterdir():
        path.write_bytes(b"")
    with pytest.raises(ValueError, match="no intact checkpoint.*latest.pt.*ckpt_00001.pt"):
        train(FakeEnv, config, run, num_batches=5, resume=True, progress=False)


def test_resume_keeps_the_runs_target(tmp_path):
    config = get_config("quick", batch_size=256, checkpoint_every=1)  # num_batches=3

    class PowerCut(LocalCollector):
        def collect(self, variables, batch_index):
            if batch_index == 2:
                raise RuntimeError("power cut")
            return super().collect(variables, batch_index)

    collector = PowerCut(FakeEnv, config)
    with pytest.raises(RuntimeError, match="power cut"):
        train(None, config, tmp_path, num_batches=5, collector=collector, progress=False)
    collector.close()
    train(FakeEnv, config, tmp_path, resume=True, progress=False)
    assert [row["batch"] for row in _rows(tmp_path)] == ["1", "2", "3", "4", "5"]
    train(FakeEnv, config, tmp_path, num_batches=6, resume=True, progress=False)  # a new one
    assert len(_rows(tmp_path)) == 6
    with pytest.raises(ValueError, match="after 6 batches, past the target of 4"):
        train(FakeEnv, config, tmp_path, num_batches=4, resume=True, progress=False)
    assert len(_rows(tmp_path)) == 6


# Learning.


@pytest.mark.slow
def test_learns_cartpole_balance(tmp_path):
    # ~98k steps: 12 batches of 8192 (8 environments x 1024 steps). A 64x64 network, lr
    # 1e-3 and std 0.5 learn balance in this budget on seeds 0, 1, 2 (eval ~990-999).
    config = get_config(
        "improved",
        hidden_sizes=(64, 64),
        batch_size=8192,
        num_batches=12,
        learning_rate=1e-3,
        action_std=0.5,
        seed=0,
    )
    start = time.perf_counter()
    train(lambda: suite.load("cartpole", "balance"), config, tmp_path, progress=False)
    networks, _ = load_policy(tmp_path)
    returns = []
    for seed in range(3):
        env = suite.load("cartpole", "balance", task_kwargs={"random": 100 + seed})
        actor = PPOActor(networks, mode="eval")
        loop = acme.EnvironmentLoop(env, actor, logger=acme.utils.loggers.NoOpLogger())
        returns.append(float(loop.run_episode()["episode_return"]))
    elapsed = time.perf_counter() - start
    print(f"cartpole balance eval returns {returns}, {elapsed:.0f} s")
    assert np.mean(returns) >= 800, returns


def test_learner_step_reads_an_iterator():
    config = small_config()
    collector = LocalCollector(FakeEnv, config)

    def batches():  # collects each batch with the learner's latest variables
        for index in itertools.count():
            yield collector.collect(learner.get_variables(["policy"])[0], index)

    networks = make_networks(collector.environment_spec, config)
    learner = PPOLearner(networks, config, iterator=batches())
    learner.run(num_steps=2)
    assert learner.num_learned_batches == 2
    with pytest.raises(RuntimeError, match="iterator"):
        PPOLearner(networks, config).step()

"""PPO experience from the batched backend: a ``Collector`` for ``ppo.training.train``.

:class:`BatchedCollector` gives the learner the same ``Batch`` a
``LocalCollector`` gives, from ``BatchedGraspEnv`` worlds instead of CPU
environments, so that checkpoints, metrics, validation and resumes are the
CPU suite's, and a policy trained here is evaluated by the CPU suite as it
is (the observation spec is the CPU task's, flattened in the same order).

A batch spreads its ``num_envs`` worlds over ``groups_per_batch`` grasp
groups drawn for that batch (each a model of its own), every world starting
an episode of its group at the batch's start and resetting to another when
one ends. The policy runs on the simulation's torch device next to the
worlds (``wp.to_torch`` views: nothing goes to the host inside the loop);
the finished batch is moved to the CPU for the learner. A batch depends only
on the run's seed, the batch index and the policy variables.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Mapping, Sequence

import acme
import numpy as np
import torch

from grab_suite.agents.ppo.acting import Batch, derive_seed
from grab_suite.agents.ppo.config import PPOConfig
from grab_suite.agents.ppo.networks import make_networks
from grab_suite.batched.env import BatchedGraspEnv
from grab_suite.batched.groups import GraspGroup
from grab_suite.observables import presets as obs_presets
from grab_suite.wrappers import DEFAULT_GRIP_SCALE

__all__ = ["ACTION_SPACES", "BatchedCollector", "observation_order"]

# What the policy's actions are: the task's 20 joint forces, or the
# FingerGripAction wrapper's 5 grip scales (``grab_suite.wrappers``).
ACTION_SPACES = ("joint", "grip")
_GROUP_STREAM, _RESET_STREAM, _NOISE_STREAM = 11, 12, 13


def observation_order(settings: obs_presets.ObservationSettings) -> np.ndarray:
    """Columns that turn a ``presets.flatten`` row into ``PPONetworks.flatten``'s order.

    The networks flatten an observation dict in sorted key order; the batched
    environment gives the preset's (Table 3.3) order.
    """
    starts, start = {}, 0
    for group, spec in settings._asdict().items():
        if spec.enabled:
            starts[obs_presets.KEYS[group]] = (start, obs_presets.SIZES[group])
            start += obs_presets.SIZES[group]
    return np.concatenate([np.arange(s, s + n) for _, (s, n) in sorted(starts.items())])


class BatchedCollector:
    """`Collector` stepping ``config.num_envs`` worlds of the batched backend.

    Args:
      groups: The grasp groups to train on (``grasp_groups``).
      config: The PPO settings (``num_envs`` worlds, ``steps_per_env``, ``seed``).
      environment_spec: The CPU task's spec (the policy's inputs and outputs).
      action_space: ``joint`` or ``grip`` (``ACTION_SPACES``).
      device: The Warp device.
      groups_per_batch: Groups a batch's worlds are spread over (default: one
        per 256 worlds on a GPU, one per world on the CPU device; at most the
        number of groups).
      grip_scale: ``FingerGripAction``'s scale.
      cache_size: Environments kept between batches (each holds its worlds'
        two Warp ``Data`` and captured graphs); the least recently used go first.
      branch_schedule: The environments' slip branch schedule
        (``BatchedGraspEnv``): ``episode``, as the CPU suite, or ``aligned``.
    """

    def __init__(
        self,
        groups: Sequence[GraspGroup],
        config: PPOConfig,
        environment_spec: acme.specs.EnvironmentSpec,
        *,
        action_space: str = "grip",
        device: str = "cpu",
        groups_per_batch: int | None = None,
        grip_scale: float = DEFAULT_GRIP_SCALE,
        cache_size: int = 64,
        branch_schedule: str = "episode",
    ) -> None:
        self._branch_schedule = branch_schedule
        if action_space not in ACTION_SPACES:
            raise ValueError(
                f"the batched backend's action spaces are {', '.join(ACTION_SPACES)}, "
                f"not {action_space!r}"
            )
        if not groups:
            raise ValueError("BatchedCollector needs at least one grasp group")
        settings = {g.observation_settings for g in groups}
        if len(settings) != 1 or len({(g.task, g.action_mode) for g in groups}) != 1:
            raise ValueError("the groups must come from one task with one action mode")
        if action_space == "grip" and groups[0].action_mode != "residual":
            raise ValueError("grip actions need the task's action_mode='residual'")
        # On a GPU a group's worlds are stepped by one set of kernel launches, so a
        # batch keeps at least 256 worlds per group; on the CPU device every world
        # costs alike, and each may have a group of its own.
        on_gpu = str(device).startswith("cuda")
        default = max(1, config.num_envs // 256) if on_gpu else config.num_envs
        per_batch = min(len(groups), default) if groups_per_batch is None else groups_per_batch
        if type(per_batch) is not int or not 1 <= per_batch <= min(len(groups), config.num_envs):
            raise ValueError(
                f"groups_per_batch must be from 1 to {min(len(groups), config.num_envs)} "
                f"(groups and worlds), got {per_batch}"
            )
        self._groups = list(groups)
        self._config = config
        self._spec = environment_spec
        self._action_space = action_space
        self._device = device
        self._per_batch = per_batch
        self._grip_scale = float(grip_scale)
        sizes = np.array([len(g) for g in self._groups], dtype=float)
        self._weights = sizes / sizes.sum()
        self._envs: collections.OrderedDict[tuple[int, int], BatchedGraspEnv] = (
            collections.OrderedDict()
        )
        self._cache_size = max(self._per_batch, cache_size)
        keys = sorted(environment_spec.observations)
        wanted = sorted(
            obs_presets.KEYS[g]
            for g, spec in groups[0].observation_settings._asdict().items()
            if spec.enabled
        )
        if keys != wanted:
            raise ValueError(
                f"the spec observes {keys}, the groups' preset {wanted}: make the spec from "
                "the groups' task"
            )
        first = self._env(0, 1)
        self._torch_device = first.torch_device
        self._order = torch.as_tensor(
            observation_order(groups[0].observation_settings), device=self._torch_device
        )
        self._networks = make_networks(environment_spec, config).to(self._torch_device)
        if first.observation_size != self._networks.observation_size:
            raise ValueError(
                f"the spec's observations have {self._networks.observation_size} values, the "
                f"batched environment's {first.observation_size}"
            )
        spec = environment_spec.actions
        as_tensor = lambda x: torch.tensor(  # noqa: E731
            np.array(x, dtype=np.float64).ravel(), device=self._torch_device
        )
        self._centre = as_tensor((spec.maximum + spec.minimum) / 2)
        self._half_range = as_tensor((spec.maximum - spec.minimum) / 2)
        self._minimum, self._maximum = as_tensor(spec.minimum), as_tensor(spec.maximum)
        self.last_collect_s = 0.0

    @property
    def environment_spec(self) -> acme.specs.EnvironmentSpec:
        return self._spec

    @property
    def torch_device(self) -> torch.device:
        return self._torch_device

    @property
    def groups_per_batch(self) -> int:
        """Grasp groups a batch's worlds are spread over."""
        return self._per_batch

    def _env(self, group: int, worlds: int) -> BatchedGraspEnv:
        """The environment of ``worlds`` worlds of a group, kept in a cache of ``cache_size``."""
        key = (group, worlds)
        env = self._envs.get(key)
        if env is None:
            env = BatchedGraspEnv(
                self._groups[group],
                worlds,
                device=self._device,
                record_metrics=False,
                branch_schedule=self._branch_schedule,
            )
            self._envs[key] = env
            while len(self._envs) > self._cache_size:
                self._envs.popitem(last=False)  # the least recently used
        self._envs.move_to_end(key)
        return env

    def _plan(self, batch_index: int) -> list[tuple[int, int]]:
        """(group, worlds) of the batch's environments."""
        seed = self._config.seed
        rng = np.random.default_rng(derive_seed(seed, batch_index, _GROUP_STREAM))
        # Groups weighted by their episodes, so that each episode is about as likely
        # as in the CPU suite's uniform draw over episodes.
        chosen = rng.choice(len(self._groups), size=self._per_batch, replace=False, p=self._weights)
        counts = np.full(self._per_batch, self._config.num_envs // self._per_batch)
        counts[: self._config.num_envs % self._per_batch] += 1
        return [(int(g), int(n)) for g, n in zip(chosen, counts)]

    def _env_action(self, u: torch.Tensor) -> torch.Tensor:
        """``PPONetworks.to_env_action`` on the device (float64, within the spec's bounds)."""
        action = self._centre + self._half_range * torch.clamp(u.to(torch.float64), -1.0, 1.0)
        return torch.minimum(torch.maximum(action, self._minimum), self._maximum)

    def _joint_offsets(self, env: BatchedGraspEnv, grip: torch.Tensor) -> torch.Tensor:
        """``FingerGripAction.joint_offsets`` of (B, 5) grip scales."""
        forces = env.initial_joint_forces.to(torch.float64)
        scales = torch.repeat_interleave(torch.clamp(grip, -1.0, 1.0), 4, dim=1)
        return self._grip_scale * scales * forces

    @torch.no_grad()
    def collect(self, variables: Mapping[str, np.ndarray], batch_index: int) -> Batch:
        began = time.perf_counter()
        networks = self._networks
        networks.load_variables(variables)
        networks.to(self._torch_device)
        config, device = self._config, self._torch_device
        horizon, n = config.steps_per_env, config.num_envs
        plan = self._plan(batch_index)
        envs = [self._env(group, worlds) for group, worlds in plan]
        observations = []
        for k, env in enumerate(envs):
            env.reseed(derive_seed(config.seed, batch_index, _RESET_STREAM, k))
            observations.append(env.reset())
        generator = torch.Generator(device=device).manual_seed(
            derive_seed(config.seed, batch_index, _NOISE_STREAM)
        )
        noise = torch.randn(horizon, n, networks.action_size, generator=generator, device=device)
        size, actions_size = networks.observation_size, networks.action_size
        b_obs = torch.zeros(horizon, n, size, device=device)
        b_actions = torch.zeros(horizon, n, actions_size, device=device)
        b_log_probs = torch.zeros(horizon, n, device=device)
        b_values = torch.zeros(horizon, n, device=device)
        b_rewards = torch.zeros(horizon, n, device=device)
        b_discounts = torch.zeros(horizon, n, device=device)
        b_ends = torch.zeros(horizon, n, dtype=torch.bool, device=device)
        b_next = torch.zeros(horizon, n, device=device)
        b_diverged = torch.zeros(n, dtype=torch.bool, device=device)
        running_return = torch.zeros(n, dtype=torch.float64, device=device)
        running_length = torch.zeros(n, dtype=torch.long, device=device)
        b_returns = torch.zeros(horizon, n, dtype=torch.float64, device=device)
        b_lengths = torch.zeros(horizon, n, dtype=torch.long, device=device)
        errors = torch.zeros((), dtype=torch.long, device=device)  # physics divergences
        obs = torch.cat(observations)[:, self._order]
        slices, start = [], 0
        for env in envs:
            slices.append(slice(start, start + env.num_worlds))
            start += env.num_worlds
        for t in range(horizon):
            distribution = networks.distribution(obs)
            u = distribution.mean + distribution.stddev * noise[t]
            b_obs[t], b_actions[t] = obs, u
            b_log_probs[t] = distribution.log_prob(u).sum(-1)
            b_values[t] = networks.value(obs)
            action = self._env_action(u)
            next_obs, final_obs = [], []
            for env, rows in zip(envs, slices):
                act = action[rows]
                if self._action_space == "grip":
                    act = self._joint_offsets(env, act)
                step = env.step(act)
                b_rewards[t, rows] = step.reward.to(torch.float32)
                b_discounts[t, rows] = step.discount.to(torch.float32)
                b_ends[t, rows] = step.ended
                b_diverged[rows] = step.diverged
                next_obs.append(step.observation)
                final_obs.append(step.final_observation)
                errors += step.diverged.sum()
            obs = torch.cat(next_obs)[:, self._order]
            final = torch.cat(final_obs)[:, self._order]
            ends = b_ends[t]
            running_return += b_rewards[t].to(torch.float64)
            running_length += 1
            b_returns[t], b_lengths[t] = running_return, running_length
            running_return = torch.where(ends, 0.0, running_return)
            running_length = torch.where(ends, 0, running_length)
            # V of the observation the step returned: the last one where an episode
            # ended (a bootstrap on truncation; discount 0 otherwise), else the next.
            b_next[t] = networks.value(torch.where(ends[:, None], final, obs))
            b_next[t] = torch.where(b_diverged, 0.0, b_next[t])  # after a physics error
        b_next[:-1] = torch.where(b_ends[:-1], b_next[:-1], b_values[1:])
        self.last_collect_s = time.perf_counter() - began
        cpu = lambda x: x.cpu()  # noqa: E731
        return Batch(
            observations=cpu(b_obs),
            actions=cpu(b_actions),
            log_probs=cpu(b_log_probs),
            values=cpu(b_values),
            rewards=cpu(b_rewards),
            discounts=cpu(b_discounts),
            episode_ends=cpu(b_ends),
            next_values=cpu(b_next),
            # The episodes that ended, in (step, world) order as LocalCollector lists them.
            episode_returns=cpu(b_returns[b_ends]),
            episode_lengths=cpu(b_lengths[b_ends]),
            num_physics_errors=int(errors),
        )

    def close(self) -> None:
        self._envs.clear()

"""Acting: the acme `PPOActor`, the `Batch` of experience, and collectors.

Every batch is reproducible from ``(config.seed, batch_index)`` alone: each environment
is reseeded with a seed derived from ``(config.seed, batch_index, env_index)`` and
reset, and its sampling noise comes from its own generator seeded from the same triple.
Nothing carries over between batches (episodes still running at the batch's end are
cut and bootstrapped), so a collector holds no state worth checkpointing, and another
collector (e.g. one on Ray workers) that follows the same recipe produces the same
batch. One caveat for bit-identity: `LocalCollector` evaluates the networks on the
``[num_envs, D]`` stack of observations per step, and float32 matmuls can round
differently for other stack sizes, so a distributed collector must gather one step's
observations into the same stack before evaluating the policy.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent import futures
from typing import Any, NamedTuple, Protocol

import acme
import dm_env
import numpy as np
import torch
from dm_control import composer
from dm_control.rl import control

from grab_suite.agents.ppo.config import PPOConfig
from grab_suite.agents.ppo.networks import PPONetworks, make_networks
from grab_suite.observables.batching import BranchBatcher, step_together

__all__ = [
    "MODES",
    "PHYSICS_ERRORS",
    "POLICY_VARIABLES",
    "Batch",
    "Collector",
    "LocalCollector",
    "PPOActor",
    "PolicyStep",
    "SlotRollout",
    "batch_seeds",
    "collect_batch",
    "collect_slots",
    "derive_seed",
    "merge_rollouts",
    "reseed",
    "share_branches",
    "step_environment",
]

_log = logging.getLogger(__name__)

# "sample": u ~ pi(. | s), for collecting experience; "eval": u = mean of pi(. | s).
MODES = ("sample", "eval")
# Exceptions from env.step that end the episode (as a termination) instead of the batch.
PHYSICS_ERRORS: tuple[type[BaseException], ...] = (control.PhysicsError,)
# The variables an actor pulls from a VariableSource (see PPOLearner.get_variables).
POLICY_VARIABLES = "policy"

# Seed streams (distinct non-zero keys: numpy's SeedSequence pads with zeros, so
# trailing zero keys would collide).
_COLLECT_STREAM = 1
_ENV_STREAM = 3
_NOISE_STREAM = 4


def derive_seed(*keys: int) -> int:
    """A 32-bit seed derived from integer keys (numpy's SeedSequence hash)."""
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1, np.uint32)[0])


def batch_seeds(seed: int, batch_index: int, num_envs: int) -> list[int]:
    """One seed per environment for batch ``batch_index`` of a run seeded ``seed``."""
    return [derive_seed(seed, _COLLECT_STREAM, batch_index, i) for i in range(num_envs)]


def reseed(env: dm_env.Environment, seed: int) -> None:
    """Reseeds ``env``'s episode-initialisation RNG (takes effect at the next reset).

    Supports `composer.Environment` (``env.random_state``), dm_control's
    `control.Environment` (``env.task.random``) and any environment with its own
    ``reseed(seed)`` method (e.g. test fakes).

    Raises:
      TypeError: for any other environment.
    """
    if isinstance(env, composer.Environment):
        env.random_state.seed(seed)
    elif isinstance(env, control.Environment):
        env.task.random.seed(seed)
    elif callable(getattr(env, "reseed", None)):
        env.reseed(seed)
    else:
        raise TypeError(
            f"cannot reseed a {type(env).__name__}: expected a dm_control composer."
            "Environment, a dm_control.rl.control.Environment, or an environment with a "
            "reseed(seed) method"
        )


@dataclasses.dataclass(frozen=True)
class Batch:
    """Time-major experience ``[T, N, ...]`` (T steps of N environments) and episode stats.

    Step t of environment n: the policy saw ``observations[t, n]`` (raw, flat), sampled
    ``actions[t, n]`` (normalised, unclipped u) with ``log_probs[t, n]`` and valued the
    state ``values[t, n]``; the environment answered ``rewards[t, n]`` (unscaled) and
    ``discounts[t, n]`` (0 on termination and on a physics error, 1 otherwise, truncation
    included). ``episode_ends[t, n]`` marks an episode's last step; the environment is
    then reset, so ``observations[t + 1, n]`` starts a new episode. ``next_values[t, n]``
    is V of the observation the step returned: ``values[t + 1, n]`` inside an episode,
    V(last observation) at an episode's end (0 after a physics error), and V(s_T) at the
    batch's cut.
    """

    observations: torch.Tensor  # [T, N, observation_size] float32
    actions: torch.Tensor  # [T, N, action_size] float32
    log_probs: torch.Tensor  # [T, N] float32
    values: torch.Tensor  # [T, N] float32
    rewards: torch.Tensor  # [T, N] float32
    discounts: torch.Tensor  # [T, N] float32
    episode_ends: torch.Tensor  # [T, N] bool
    next_values: torch.Tensor  # [T, N] float32
    episode_returns: torch.Tensor  # [E] float64, undiscounted, of episodes that ended
    episode_lengths: torch.Tensor  # [E] int64, steps of those episodes
    num_physics_errors: int  # steps that raised one of the recoverable errors

    @property
    def num_steps(self) -> int:
        """T."""
        return int(self.rewards.shape[0])

    @property
    def num_envs(self) -> int:
        """N."""
        return int(self.rewards.shape[1])

    def stats(self) -> dict[str, float]:
        """Episode statistics (NaN when no episode ended in the batch)."""
        returns = self.episode_returns
        lengths = self.episode_lengths.to(torch.float64)
        ended = returns.numel() > 0
        return {
            "episodes": float(returns.numel()),
            "episode_return_mean": float(returns.mean()) if ended else float("nan"),
            "episode_return_min": float(returns.min()) if ended else float("nan"),
            "episode_return_max": float(returns.max()) if ended else float("nan"),
            "episode_length_mean": float(lengths.mean()) if ended else float("nan"),
            "physics_errors": float(self.num_physics_errors),
        }


class PolicyStep(NamedTuple):
    """One batched policy evaluation (normalised units)."""

    actions: torch.Tensor  # u [N, action_size]
    log_probs: torch.Tensor  # log pi(u | s) [N]
    values: torch.Tensor  # V(s) [N]


class _Transition(NamedTuple):
    observation: torch.Tensor  # s_t, raw flat [D]
    step: PolicyStep  # u_t, log pi(u_t | s_t), V(s_t), unbatched
    reward: float
    discount: float
    end: bool
    next_value: float  # V(s_{t+1}) of the observation the step returned


class PPOActor(acme.core.Actor):
    """Acts with a `PPONetworks` policy; optionally records what it sees.

    ``mode="sample"`` draws u ~ N(mean, std) with its own seeded generator;
    ``mode="eval"`` takes u = mean. `select_action` returns env actions in the action
    spec's dtype (float64 for dm_control), always within its bounds. With
    ``record=True``, `select_action` + `observe` append transitions to a buffer that
    `take_trajectory` returns as a ``[T, 1]`` `Batch` (the acme-loop way of collecting;
    `collect_batch` is the faster batched way).
    """

    def __init__(
        self,
        networks: PPONetworks,
        *,
        mode: str = "sample",
        seed: int = 0,
        variable_source: acme.core.VariableSource | None = None,
        record: bool = False,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown actor mode {mode!r}; valid: {', '.join(MODES)}")
        self.networks = networks
        self.mode = mode
        self.record = record
        self._generator = torch.Generator().manual_seed(seed)
        self._variable_source = variable_source
        self._pending: tuple[torch.Tensor, PolicyStep] | None = None
        self._transitions: list[_Transition] = []
        self._episode_returns: list[float] = []
        self._episode_lengths: list[int] = []
        self._episode_return = 0.0
        self._episode_length = 0

    @torch.no_grad()
    def policy_step(self, obs_flat: torch.Tensor, noise: torch.Tensor | None = None) -> PolicyStep:
        """u, log pi(u | s), V(s) for raw flat observations ``[N, D]``.

        In sample mode ``u = mean + std * noise`` with standard-normal ``noise``
        ``[N, action_size]`` (drawn from this actor's generator when None); in eval mode
        u = mean and ``noise`` is ignored.
        """
        distribution = self.networks.distribution(obs_flat)
        if self.mode == "sample":
            if noise is None:
                noise = torch.randn(distribution.mean.shape, generator=self._generator)
            actions = distribution.mean + distribution.stddev * noise  # u = mu(s) + sigma*eps
        else:
            actions = distribution.mean  # u = mu(s)
        # log pi(u|s) = sum_i log N(u_i; mu_i, sigma_i), of the unclipped u
        log_probs = distribution.log_prob(actions).sum(-1)
        return PolicyStep(actions, log_probs, self.networks.value(obs_flat))

    def select_action(self, observation: Any) -> np.ndarray:
        """The env action for one observation (remembered for `observe` when recording)."""
        obs_flat = self.networks.flatten(observation).unsqueeze(0)
        step = self.policy_step(obs_flat)
        self._pending = (obs_flat[0], PolicyStep(*(x[0] for x in step)))
        return self.networks.to_env_action(step.actions[0])

    def observe_first(self, timestep: dm_env.TimeStep) -> None:
        """Starts an episode (its first observation reaches `select_action` directly)."""
        self._pending = None
        self._episode_return = 0.0
        self._episode_length = 0

    def observe(self, action: Any, next_timestep: dm_env.TimeStep) -> None:
        """Records the transition of the last `select_action` when ``record`` is on."""
        if not self.record:
            return
        if self._pending is None:
            raise RuntimeError("observe() without a preceding select_action(): nothing to record")
        obs_flat, step = self._pending
        self._pending = None
        reward = float(next_timestep.reward)
        discount = float(next_timestep.discount)
        end = next_timestep.last()
        with torch.no_grad():
            next_obs = self.networks.flatten(next_timestep.observation).unsqueeze(0)
            next_value = float(self.networks.value(next_obs)[0])
        self._transitions.append(_Transition(obs_flat, step, reward, discount, end, next_value))
        self._episode_return += reward
        self._episode_length += 1
        if end:
            self._episode_returns.append(self._episode_return)
            self._episode_lengths.append(self._episode_length)

    def update(self, wait: bool = False) -> None:
        """Pulls the policy variables from the variable source, if there is one."""
        if self._variable_source is not None:
            (variables,) = self._variable_source.get_variables([POLICY_VARIABLES])
            self.networks.load_variables(variables)

    def take_trajectory(self) -> Batch:
        """The recorded transitions as a ``[T, 1]`` `Batch`; clears the buffer."""
        transitions, count = self._transitions, len(self._transitions)
        observations = torch.zeros(count, 1, self.networks.observation_size)
        actions = torch.zeros(count, 1, self.networks.action_size)
        for t, transition in enumerate(transitions):
            observations[t, 0] = transition.observation
            actions[t, 0] = transition.step.actions

        def column(values: list[Any], dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.tensor(values, dtype=dtype).reshape(count, 1)

        batch = Batch(
            observations=observations,
            actions=actions,
            log_probs=column([float(x.step.log_probs) for x in transitions]),
            values=column([float(x.step.values) for x in transitions]),
            rewards=column([x.reward for x in transitions]),
            discounts=column([x.discount for x in transitions]),
            episode_ends=column([x.end for x in transitions], torch.bool),
            next_values=column([x.next_value for x in transitions]),
            episode_returns=torch.tensor(self._episode_returns, dtype=torch.float64),
            episode_lengths=torch.tensor(self._episode_lengths, dtype=torch.int64),
            num_physics_errors=0,
        )
        self._transitions = []
        self._episode_returns = []
        self._episode_lengths = []
        return batch


def step_environment(
    env: dm_env.Environment,
    action: np.ndarray,
    recoverable_errors: tuple[type[BaseException], ...],
    *,
    slot: int,
    step: int,
) -> tuple[dm_env.TimeStep | None, float, float, bool]:
    """One environment step; a recoverable error ends the episode like a termination.

    Returns ``(timestep, reward, discount, end)``: the timestep (None after an
    error, which is logged), its reward and discount (0 and 0 after an error),
    and whether the episode ended.
    """
    try:
        timestep = env.step(action)
    except recoverable_errors as error:
        _log.warning("environment %d raised %r at step %d; resetting it", slot, error, step)
        return None, 0.0, 0.0, True
    return timestep, float(timestep.reward), float(timestep.discount), timestep.last()


def _step_and_reset(
    env: dm_env.Environment,
    action: np.ndarray,
    recoverable_errors: tuple[type[BaseException], ...],
    *,
    slot: int,
    step: int,
) -> tuple[tuple[dm_env.TimeStep | None, float, float, bool], dm_env.TimeStep | None]:
    """`step_environment`, then the next episode's first timestep where this one ended."""
    result = step_environment(env, action, recoverable_errors, slot=slot, step=step)
    return result, env.reset() if result[3] else None


@dataclasses.dataclass(frozen=True)
class SlotRollout:
    """What `collect_slots` stepped for slots ``[start, start + k)`` of a collector.

    Per-step tensors are ``[T, k, ...]`` as in `Batch`. Unlike a `Batch`, it carries
    the raw material of the next values, which need every slot's observations in one
    stack (see `merge_rollouts`): the observations ``s_T`` at the batch's cut and the
    last observation of every episode that ended by itself. A distributed collector's
    workers each return one; `merge_rollouts` makes the `Batch`.
    """

    start: int
    observations: torch.Tensor  # [T, k, D]
    actions: torch.Tensor  # [T, k, A]
    log_probs: torch.Tensor  # [T, k]
    values: torch.Tensor  # [T, k]
    rewards: torch.Tensor  # [T, k]
    discounts: torch.Tensor  # [T, k]
    episode_ends: torch.Tensor  # [T, k] bool
    final_observations: torch.Tensor  # [k, D], s_T
    # (t, global slot, last observation) of episodes that ended at step t (no error).
    last_observations: tuple[tuple[int, int, torch.Tensor], ...]
    # (t, global slot, undiscounted return, length) of every episode that ended.
    episodes: tuple[tuple[int, int, float, int], ...]
    num_physics_errors: int
    elapsed_s: float


def collect_slots(
    envs: Sequence[dm_env.Environment],
    actor: PPOActor,
    steps_per_env: int,
    seeds: Sequence[int],
    *,
    slots: range | None = None,
    num_envs: int | None = None,
    exact: bool = True,
    recoverable_errors: tuple[type[BaseException], ...] = PHYSICS_ERRORS,
    batcher: BranchBatcher | None = None,
) -> SlotRollout:
    """Steps every environment ``steps_per_env`` times with ``actor``; the core of collection.

    ``envs[j]`` and ``seeds[j]`` belong to slot ``slots[j]`` of a ``num_envs``-slot
    collector (default: all slots, ``range(len(envs))``). Environment ``j`` is first
    reseeded from ``seeds[j]`` and reset; its sampling noise comes from a generator
    seeded from ``seeds[j]`` too. With ``exact`` the policy sees a ``[num_envs, D]``
    stack with these slots' rows filled (zeros elsewhere), so that a worker's actions
    are those of one process stepping every slot bit for bit; otherwise only these rows.

    A step that raises one of ``recoverable_errors`` (dm_control's PhysicsError by
    default) is counted, recorded as a termination (reward 0, discount 0, episode end)
    and followed by a reset.

    With a ``batcher`` (``grab_suite.observables.batching.BranchBatcher``, shared by the
    environments' tasks through ``share_branches``) the environments of a time step are
    stepped in threads and their slip branches made as one rollout call; the rollout is
    the same bit for bit.
    """
    began = time.perf_counter()
    if len(seeds) != len(envs):
        raise ValueError(f"{len(envs)} environments but {len(seeds)} seeds")
    slots = range(len(envs)) if slots is None else slots
    num_envs = len(envs) if num_envs is None else num_envs
    if len(slots) != len(envs) or slots.start < 0 or slots.stop > num_envs:
        raise ValueError(f"slots {slots} do not fit {len(envs)} environments of {num_envs}")
    networks = actor.networks
    count, horizon = len(envs), steps_per_env
    rows = slice(slots.start, slots.stop) if exact else slice(0, count)
    stack_size = num_envs if exact else count
    noise = []  # per environment [T, action_size], so that each env's noise is its own
    timesteps = []
    for env, seed in zip(envs, seeds):
        reseed(env, derive_seed(seed, _ENV_STREAM))
        generator = torch.Generator().manual_seed(derive_seed(seed, _NOISE_STREAM))
        noise.append(torch.randn(horizon, networks.action_size, generator=generator))
        timesteps.append(env.reset())
    b_noise = torch.zeros(horizon, stack_size, networks.action_size)
    b_noise[:, rows] = torch.stack(noise, dim=1)
    obs = torch.stack([networks.flatten(ts.observation) for ts in timesteps])
    stack = torch.zeros(stack_size, networks.observation_size)

    b_obs = torch.zeros(horizon, count, networks.observation_size)
    b_actions = torch.zeros(horizon, count, networks.action_size)
    b_log_probs = torch.zeros(horizon, count)
    b_values = torch.zeros(horizon, count)
    b_rewards = np.zeros((horizon, count), dtype=np.float32)
    b_discounts = np.zeros((horizon, count), dtype=np.float32)
    b_ends = np.zeros((horizon, count), dtype=bool)
    last_observations: list[tuple[int, int, torch.Tensor]] = []
    episodes: list[tuple[int, int, float, int]] = []
    running_return = [0.0] * count
    running_length = [0] * count
    physics_errors = 0

    # Threads step the environments of a time step together when their branches are batched.
    executor = futures.ThreadPoolExecutor(count) if batcher is not None else None
    try:
        for t in range(horizon):
            stack[rows] = obs
            step = actor.policy_step(stack, b_noise[t])
            actions, log_probs, values = (x[rows] for x in step)
            env_actions = networks.to_env_action(actions)
            b_obs[t], b_actions[t], b_log_probs[t], b_values[t] = obs, actions, log_probs, values
            results = step_together(
                batcher,
                [
                    functools.partial(
                        _step_and_reset, env, env_actions[j], recoverable_errors, slot=slot, step=t
                    )
                    for j, (env, slot) in enumerate(zip(envs, slots))
                ],
                executor,
            )
            next_rows: list[torch.Tensor] = []
            for j, slot in enumerate(slots):
                (timestep, reward, discount, end), first = results[j]
                if timestep is None:
                    physics_errors += 1
                elif timestep.last():
                    last_observations.append((t, slot, networks.flatten(timestep.observation)))
                running_return[j] += reward
                running_length[j] += 1
                if end:
                    episodes.append((t, slot, running_return[j], running_length[j]))
                    running_return[j], running_length[j] = 0.0, 0
                    timestep = first
                b_rewards[t, j], b_discounts[t, j], b_ends[t, j] = reward, discount, end
                next_rows.append(networks.flatten(timestep.observation))
            obs = torch.stack(next_rows)
    finally:
        if executor is not None:
            executor.shutdown()

    return SlotRollout(
        start=slots.start,
        observations=b_obs,
        actions=b_actions,
        log_probs=b_log_probs,
        values=b_values,
        rewards=torch.from_numpy(b_rewards),
        discounts=torch.from_numpy(b_discounts),
        episode_ends=torch.from_numpy(b_ends),
        final_observations=obs,
        last_observations=tuple(last_observations),
        episodes=tuple(episodes),
        num_physics_errors=physics_errors,
        elapsed_s=time.perf_counter() - began,
    )


def merge_rollouts(parts: Sequence[SlotRollout], networks: PPONetworks) -> Batch:
    """One `Batch` from the rollouts of every slot (any order; they must tile the slots).

    ``networks`` (holding the batch's policy variables) computes the next values that
    need every slot: V(s_T) over the ``[num_envs, D]`` stack, and V(last observation) over
    the stack of all episode ends in (step, slot) order.
    """
    parts = sorted(parts, key=lambda part: part.start)

    def cat(name: str) -> torch.Tensor:
        return torch.cat([getattr(part, name) for part in parts], dim=1)

    b_values = cat("values")
    b_episode_ends = cat("episode_ends")
    horizon, num_envs = b_values.shape
    final_observations = torch.cat([part.final_observations for part in parts])
    last_observations = sorted(
        (item for part in parts for item in part.last_observations), key=lambda x: x[:2]
    )
    episodes = sorted((item for part in parts for item in part.episodes), key=lambda x: x[:2])
    with torch.no_grad():
        b_next_values = torch.empty(horizon, num_envs)
        b_next_values[:-1] = b_values[1:]  # inside an episode V(s_{t+1}) is the next step's V
        b_next_values[-1] = networks.value(final_observations)  # V(s_T) at the batch's cut
        b_next_values[b_episode_ends] = 0.0  # after a physics error (discount 0 anyway)
        if last_observations:  # V(last observation) at episode ends: bootstrap on truncation
            index = tuple(torch.tensor([item[:2] for item in last_observations]).T)
            stacked = torch.stack([item[2] for item in last_observations])
            b_next_values[index] = networks.value(stacked)
    return Batch(
        observations=cat("observations"),
        actions=cat("actions"),
        log_probs=cat("log_probs"),
        values=b_values,
        rewards=cat("rewards"),
        discounts=cat("discounts"),
        episode_ends=b_episode_ends,
        next_values=b_next_values,
        episode_returns=torch.tensor([item[2] for item in episodes], dtype=torch.float64),
        episode_lengths=torch.tensor([item[3] for item in episodes], dtype=torch.int64),
        num_physics_errors=sum(part.num_physics_errors for part in parts),
    )


def collect_batch(
    envs: Sequence[dm_env.Environment],
    actor: PPOActor,
    steps_per_env: int,
    seeds: Sequence[int],
    *,
    recoverable_errors: tuple[type[BaseException], ...] = PHYSICS_ERRORS,
    batcher: BranchBatcher | None = None,
) -> Batch:
    """Steps every environment ``steps_per_env`` times with ``actor``; see `Batch`.

    `collect_slots` over all the environments, merged (`merge_rollouts`).
    """
    rollout = collect_slots(
        envs,
        actor,
        steps_per_env,
        seeds,
        recoverable_errors=recoverable_errors,
        batcher=batcher,
    )
    return merge_rollouts([rollout], actor.networks)


class Collector(Protocol):
    """Produces batch ``batch_index`` of a run from the learner's policy variables.

    Implementations must give the same `Batch` for the same variables, batch index and
    seed (see the module docstring), wherever their environments run.
    """

    @property
    def environment_spec(self) -> acme.specs.EnvironmentSpec:
        """The spec of the environments collected from."""
        ...

    def collect(self, variables: Mapping[str, np.ndarray], batch_index: int) -> Batch:
        """The batch for ``variables`` (`PPOLearner.get_variables(["policy"])[0]`)."""
        ...

    def close(self) -> None:
        """Releases the environments."""
        ...


def share_branches(envs: Sequence[dm_env.Environment], threads: int | None) -> BranchBatcher | None:
    """A `BranchBatcher` of ``threads`` threads shared by the environments' tasks.

    None (no batcher) when ``threads`` is None.

    Raises:
      ValueError: an environment is not around a task that can share its branches
        (``GraspStability.share_branches``).
    """
    if threads is None:
        return None
    tasks = [getattr(env, "task", None) for env in envs]
    if not all(hasattr(task, "share_branches") for task in tasks):
        raise ValueError("branch_threads needs environments around a GraspStability task")
    batcher = BranchBatcher(threads)
    for task in tasks:
        task.share_branches(batcher)
    return batcher


class LocalCollector:
    """`Collector` stepping ``config.num_envs`` environments in this process.

    Args:
      env_factory: Makes one environment.
      config: The PPO settings (``num_envs``, ``steps_per_env``, ``seed``).
      recoverable_errors: Step errors that end an episode instead of the run.
      branch_threads: With slip-aware tasks, make the environments' slip
        branches of a time step as one ``mujoco.rollout`` call on this many
        threads (``BranchBatcher``; the batches are the same bit for bit).
        None: each environment branches on its own.
    """

    def __init__(
        self,
        env_factory: Callable[[], dm_env.Environment],
        config: PPOConfig,
        *,
        recoverable_errors: tuple[type[BaseException], ...] = PHYSICS_ERRORS,
        branch_threads: int | None = None,
    ) -> None:
        self._config = config
        self._recoverable_errors = recoverable_errors
        self._envs = [env_factory() for _ in range(config.num_envs)]
        self._batcher = share_branches(self._envs, branch_threads)
        self._spec = acme.make_environment_spec(self._envs[0])
        self._actor = PPOActor(make_networks(self._spec, config), mode="sample")

    @property
    def environment_spec(self) -> acme.specs.EnvironmentSpec:
        return self._spec

    @property
    def environments(self) -> tuple[dm_env.Environment, ...]:
        return tuple(self._envs)

    def collect(self, variables: Mapping[str, np.ndarray], batch_index: int) -> Batch:
        self._actor.networks.load_variables(variables)
        seeds = batch_seeds(self._config.seed, batch_index, self._config.num_envs)
        return collect_batch(
            self._envs,
            self._actor,
            self._config.steps_per_env,
            seeds,
            recoverable_errors=self._recoverable_errors,
            batcher=self._batcher,
        )

    def close(self) -> None:
        for env in self._envs:
            env.close()
        if self._batcher is not None:
            self._batcher.close()

"""PPO learning: GAE, the clipped loss (thesis Eq. 3.14) and the acme `PPOLearner`.

``b_`` tensors span a whole batch (flattened to ``[T*N, ...]``), ``mb_`` tensors one
minibatch.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Iterator, Sequence
from typing import Any, TypeVar

import acme
import numpy as np
import torch

from grab_suite.agents.ppo.acting import POLICY_VARIABLES, Batch, derive_seed
from grab_suite.agents.ppo.config import PPOConfig
from grab_suite.agents.ppo.networks import PPONetworks

__all__ = ["METRICS", "PPOLearner", "compute_gae", "explained_variance", "ppo_loss"]

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)

# Seed stream of the learner's minibatch shuffling (see acting.derive_seed).
_LEARNER_STREAM = 2
# Added to the advantage std when standardising a minibatch (cleanrl: 1e-8).
_ADVANTAGE_EPSILON = 1e-8

# What `PPOLearner.learn` returns, in this order.
METRICS = (
    "actor_loss",
    "critic_loss",
    "entropy",
    "approx_kl",
    "clipfrac",
    "explained_variance",
    "std",
    "grad_norm",
    "learning_time_s",
)


def compute_gae(
    rewards: ArrayT,
    values: ArrayT,
    next_values: ArrayT,
    discounts: ArrayT,
    episode_ends: ArrayT,
    gamma: float,
    lam: float,
) -> tuple[ArrayT, ArrayT]:
    """Generalised advantage estimates and value targets, time-major ``[T]`` or ``[T, N]``.

    ``discounts`` are the environment's per-step discounts d_t (0 on termination, 1 on
    truncation and inside episodes), ``next_values`` V(s_{t+1}) of the observation each
    step returned (its episode's last observation at an end, which is how truncation
    bootstraps; V(s_T) at the batch's cut) and ``episode_ends`` flags each episode's last
    step, across which no advantage flows. Numpy in, numpy out; tensors in, tensors out.

    Returns:
      ``(advantages, returns)``, returns = advantages + values.
    """
    as_numpy = not isinstance(rewards, torch.Tensor)
    r, v, v_next, d, ends = (
        torch.as_tensor(np.asarray(x) if as_numpy else x)
        for x in (rewards, values, next_values, discounts, episode_ends)
    )
    dtype = torch.float64 if as_numpy else r.dtype
    r, v, v_next, d = (x.to(dtype) for x in (r, v, v_next, d))
    not_end = 1.0 - ends.to(dtype)
    advantages = torch.zeros_like(r)
    next_advantage = torch.zeros_like(r[0])  # A_T = 0 beyond the batch's end
    for t in reversed(range(r.shape[0])):
        # delta_t = r_t + gamma*d_t*V(s_{t+1}) - V(s_t)
        delta = r[t] + gamma * d[t] * v_next[t] - v[t]
        # A_t = delta_t + gamma*lambda*d_t*(1 - end_t)*A_{t+1}
        next_advantage = delta + gamma * lam * d[t] * not_end[t] * next_advantage
        advantages[t] = next_advantage
    returns = advantages + v  # R_t = A_t + V(s_t), the critic's target
    if as_numpy:
        return advantages.numpy(), returns.numpy()
    return advantages, returns


def ppo_loss(
    *,
    new_log_probs: torch.Tensor,
    old_log_probs: torch.Tensor,
    advantages: torch.Tensor,
    new_values: torch.Tensor,
    old_values: torch.Tensor,
    returns: torch.Tensor,
    entropy: torch.Tensor,
    clip_epsilon: float,
    value_coef: float,
    entropy_coef: float,
    clip_value_loss: bool = False,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Total PPO loss of a minibatch ``[B]`` and its (detached) statistics.

    Statistics: ``actor_loss`` (the negated clipped surrogate), ``critic_loss``,
    ``entropy``, ``approx_kl`` (the (r - 1) - log r estimator) and ``clipfrac`` (share
    of samples with |r - 1| > eps).
    """
    log_ratio = new_log_probs - old_log_probs  # log r = log pi_theta(u|s) - log pi_old(u|s)
    ratio = log_ratio.exp()  # r = pi_theta(u|s) / pi_old(u|s)
    surrogate = ratio * advantages  # r*A
    clipped = ratio.clamp(1.0 - clip_epsilon, 1.0 + clip_epsilon) * advantages  # clip(r,1+/-eps)*A
    actor_loss = -torch.min(surrogate, clipped).mean()  # -L_PPO = -E[min(r*A, clip(r,1+/-eps)*A)]
    if clip_value_loss:
        # V_clip = V_old + clip(V - V_old, +/-eps); L_V = 0.5*E[max((V - R)^2, (V_clip - R)^2)]
        clipped_values = old_values + (new_values - old_values).clamp(-clip_epsilon, clip_epsilon)
        squared = torch.max((new_values - returns).square(), (clipped_values - returns).square())
        critic_loss = 0.5 * squared.mean()
    else:
        critic_loss = 0.5 * (new_values - returns).square().mean()  # L_V = 0.5*E[(V - R)^2]
    mean_entropy = entropy.mean()  # H = E[H(pi_theta(.|s))]
    # L = -L_PPO + c_V*L_V - c_H*H
    total = actor_loss + value_coef * critic_loss - entropy_coef * mean_entropy
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()  # KL ~= E[(r - 1) - log r]
        clipfrac = ((ratio - 1.0).abs() > clip_epsilon).float().mean()  # share with |r - 1| > eps
    stats = {
        "actor_loss": actor_loss.detach(),
        "critic_loss": critic_loss.detach(),
        "entropy": mean_entropy.detach(),
        "approx_kl": approx_kl,
        "clipfrac": clipfrac,
    }
    return total, stats


def explained_variance(
    y_pred: np.ndarray | torch.Tensor, y_true: np.ndarray | torch.Tensor
) -> float:
    """1 - Var[y_true - y_pred] / Var[y_true]; NaN when y_true is constant."""
    y_pred = np.asarray(y_pred.detach() if isinstance(y_pred, torch.Tensor) else y_pred)
    y_true = np.asarray(y_true.detach() if isinstance(y_true, torch.Tensor) else y_true)
    var_true = np.var(y_true.astype(np.float64))
    if var_true == 0:
        return float("nan")
    return float(1.0 - np.var(y_true.astype(np.float64) - y_pred.astype(np.float64)) / var_true)


class PPOLearner(acme.core.Learner):
    """Updates a `PPONetworks` from batches: epochs x minibatches of Adam on `ppo_loss`.

    `learn(batch)` is the main entry point (the training driver calls it). acme's
    argument-less `step()` pulls the next batch from ``iterator`` (a stream of
    batches, e.g. a generator that collects with the latest variables) and learns from
    it, as acme learners read from their dataset iterators.

    Before the epochs, the observation normaliser absorbs the batch's observations, so
    the weights are trained (and next act) under the statistics they will be used with;
    the behaviour log-probs and values are kept as collected, so the first epoch's ratio
    is exactly 1 only where the statistics did not move.
    """

    def __init__(
        self,
        networks: PPONetworks,
        config: PPOConfig,
        *,
        seed: int | None = None,
        iterator: Iterator[Batch] | None = None,
        logger: acme.utils.loggers.Logger | None = None,
    ) -> None:
        self.networks = networks
        self._config = config
        self._iterator = iterator
        self._logger = logger
        self._parameters = [p for p in networks.parameters() if p.requires_grad]
        self._optimizer = torch.optim.Adam(
            self._parameters, lr=config.learning_rate, eps=config.adam_epsilon
        )
        base_seed = config.seed if seed is None else seed
        self._generator = torch.Generator().manual_seed(derive_seed(base_seed, _LEARNER_STREAM))
        self._num_learned_batches = 0

    @property
    def num_learned_batches(self) -> int:
        """Batches learned from so far (restored by `restore`)."""
        return self._num_learned_batches

    def step(self) -> None:
        """Learns from the next batch of ``iterator`` (acme's Learner interface)."""
        if self._iterator is None:
            raise RuntimeError("PPOLearner.step() needs an iterator of batches; or call learn()")
        self.learn(next(self._iterator))

    def learn(self, batch: Batch) -> dict[str, float]:
        """One PPO update from ``batch``; returns `METRICS` (means over all minibatches).

        The batch may hold any number of steps S (e.g. a recorded trajectory): each
        epoch splits a fresh permutation into ``num_minibatches`` minibatches of
        S // num_minibatches samples (the remainder sits that epoch out).

        Raises:
          ValueError: S // num_minibatches < 2 (advantages need a spread to standardise).
        """
        config = self._config
        start = time.perf_counter()
        obs_size = self.networks.observation_size
        b_obs = batch.observations.reshape(-1, obs_size)
        self.networks.normalizer.update(b_obs)  # statistics first (see the class docstring)

        advantages, returns = compute_gae(
            batch.rewards * config.reward_scale,
            batch.values,
            batch.next_values,
            batch.discounts,
            batch.episode_ends,
            gamma=config.discount,
            lam=config.gae_lambda,
        )
        b_actions = batch.actions.reshape(-1, self.networks.action_size)
        b_log_probs = batch.log_probs.reshape(-1)
        b_values = batch.values.reshape(-1)
        b_advantages = advantages.reshape(-1)
        b_returns = returns.reshape(-1)
        size = b_obs.shape[0]
        minibatch_size = size // config.num_minibatches
        if minibatch_size < 2:
            raise ValueError(
                f"a batch of {size} steps is too small for {config.num_minibatches} "
                "minibatches of at least 2"
            )

        averaged = ("actor_loss", "critic_loss", "entropy", "approx_kl", "clipfrac", "grad_norm")
        sums = dict.fromkeys(averaged, 0.0)
        updates = 0
        for _ in range(config.num_epochs):
            permutation = torch.randperm(size, generator=self._generator)
            for first in range(0, minibatch_size * config.num_minibatches, minibatch_size):
                mb = permutation[first : first + minibatch_size]
                mb_obs = b_obs[mb]
                distribution = self.networks.distribution(mb_obs)
                mb_advantages = b_advantages[mb]
                if config.normalize_advantages:  # A_hat = (A - mean A) / (std A + 1e-8)
                    mb_advantages = (mb_advantages - mb_advantages.mean()) / (
                        mb_advantages.std() + _ADVANTAGE_EPSILON
                    )
                loss, stats = ppo_loss(
                    new_log_probs=distribution.log_prob(b_actions[mb]).sum(-1),
                    old_log_probs=b_log_probs[mb],
                    advantages=mb_advantages,
                    new_values=self.networks.value(mb_obs),
                    old_values=b_values[mb],
                    returns=b_returns[mb],
                    entropy=distribution.entropy().sum(-1),
                    clip_epsilon=config.clip_epsilon,
                    value_coef=config.value_coef,
                    entropy_coef=config.entropy_coef,
                    clip_value_loss=config.clip_value_loss,
                )
                self._optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(self._parameters, config.max_grad_norm)
                self._optimizer.step()
                for name, value in stats.items():
                    sums[name] += float(value)
                sums["grad_norm"] += float(grad_norm)
                updates += 1

        self._num_learned_batches += 1
        metrics = {name: value / updates for name, value in sums.items()}
        metrics["explained_variance"] = explained_variance(b_values, b_returns)
        metrics["std"] = float(self.networks.log_std.detach().exp().mean())
        metrics["learning_time_s"] = time.perf_counter() - start
        metrics = {name: metrics[name] for name in METRICS}
        if self._logger is not None:
            self._logger.write(metrics)
        return metrics

    def get_variables(self, names: Sequence[str]) -> list[dict[str, np.ndarray]]:
        """Numpy copies of the networks' state for each of ``names``.

        The one name is ``"policy"``: every parameter and buffer (normaliser statistics
        included; the critic too, since collectors record V(s)).
        """
        unknown = [name for name in names if name != POLICY_VARIABLES]
        if unknown:
            raise KeyError(f"unknown variables {unknown}; valid: [{POLICY_VARIABLES!r}]")
        return [self.networks.variables() for _ in names]

    def save(self) -> dict[str, Any]:
        """A deep copy of everything `learn` depends on: networks (normaliser included),
        Adam, the shuffling generator and the batch counter."""
        return {
            "networks": {k: v.detach().clone() for k, v in self.networks.state_dict().items()},
            "optimizer": copy.deepcopy(self._optimizer.state_dict()),
            "generator": self._generator.get_state(),
            "num_learned_batches": self._num_learned_batches,
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Inverse of `save`: afterwards `learn` continues exactly as it would have."""
        self.networks.load_state_dict(state["networks"])
        self._optimizer.load_state_dict(state["optimizer"])
        self._generator.set_state(state["generator"])
        self._num_learned_batches = int(state["num_learned_batches"])

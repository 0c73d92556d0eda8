"""PPO hyperparameters: one frozen dataclass and the named presets.

Every default lives here and only here; `PPOBuilder` turns a config into the agent's
parts, and the collectors read the sizes they need from it. Sources: the thesis (Sec.
3.10.1 network, Sec. 3.11 training set-up, Eq. 3.14 clipped objective) where it states a
value, otherwise the PPO paper's MuJoCo settings
(Schulman et al. 2017, Table 3) as used by cleanrl's ``ppo_continuous_action.py``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

__all__ = ["CONFIGS", "PPOConfig", "get_config"]


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters; sizes that follow from them are properties."""

    # Hidden layer widths of both the actor and the critic MLP (tanh). Thesis Sec. 3.10.1
    # and 3.11: a single hidden layer of 256 units.
    hidden_sizes: tuple[int, ...] = (256,)
    # Environment steps per batch, over all environments together. Thesis Sec. 3.11: 16,384.
    batch_size: int = 16384
    # Batches (collect, then learn) in a full training run. Thesis Sec. 3.11: 500.
    num_batches: int = 500
    # Initial standard deviation of the Gaussian policy, in normalised action units (the
    # policy acts in u in [-1, 1] per dimension, mapped onto the spec's [minimum, maximum]).
    # Thesis Sec. 3.11: 0.01.
    action_std: float = 0.01
    # Whether the (state-independent) log standard deviation is trained. The thesis keeps
    # its 0.01 fixed ("a policy output standard deviation value of 0.01 was selected").
    learn_std: bool = False
    # PPO clip range eps of the probability ratio. Thesis Sec. 3.11 and Eq. 3.14: 0.2.
    clip_epsilon: float = 0.2
    # Whether the value loss is clipped around the collected values with the same eps
    # (cleanrl's ``clip_vloss``); off by default (Andrychowicz et al. 2021 found it no help).
    clip_value_loss: bool = False
    # GAE lambda (Schulman et al. 2016); PPO paper Table 3: 0.95.
    gae_lambda: float = 0.95
    # Discount gamma, applied on top of the environment's per-step discount; PPO paper: 0.99.
    discount: float = 0.99
    # Adam learning rate, constant; PPO paper Table 3: 3e-4.
    learning_rate: float = 3e-4
    # Adam eps; cleanrl uses 1e-5 instead of torch's 1e-8.
    adam_epsilon: float = 1e-5
    # Passes over each batch; PPO paper Table 3: 10.
    num_epochs: int = 10
    # Minibatches per pass (minibatch_size = batch_size // num_minibatches); cleanrl: 32.
    num_minibatches: int = 32
    # Weight of the value loss in the total loss; cleanrl: 0.5.
    value_coef: float = 0.5
    # Weight of the entropy bonus; PPO paper's MuJoCo runs: 0.
    entropy_coef: float = 0.0
    # Global gradient-norm clip; cleanrl: 0.5.
    max_grad_norm: float = 0.5
    # Running mean/std normalisation of observations (updated by the learner per batch).
    # The thesis feeds raw observations.
    normalize_observations: bool = False
    # Normalised values are clipped to +/-obs_clip (cleanrl / gym NormalizeObservation: 10).
    obs_clip: float = 10.0
    # Standardise advantages per minibatch (cleanrl default).
    normalize_advantages: bool = True
    # Rewards are multiplied by this before GAE; logged episode returns stay unscaled.
    reward_scale: float = 1.0
    # Environments stepped side by side by one collector. The thesis samples one
    # environment sequentially and concatenates its episodes into a batch (Sec. 4.3).
    num_envs: int = 1
    # Zero the actor's output layer (weights and bias) so that the initial mean action is
    # exactly 0 in normalised units, i.e. the action spec's centre: a "pass-through start"
    # (the thesis's future-work idea) when the task centres its action spec on the
    # initial grasp forces.
    zero_init_policy_output: bool = False
    # Write a checkpoint every this many batches (and always after the last one).
    checkpoint_every: int = 50
    # Seeds network initialisation, minibatch shuffling, environment resets and sampling.
    seed: int = 0

    def __post_init__(self) -> None:
        positive = (
            "batch_size",
            "num_batches",
            "num_epochs",
            "num_minibatches",
            "num_envs",
            "checkpoint_every",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"PPOConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.hidden_sizes or any(size < 1 for size in self.hidden_sizes):
            raise ValueError(f"PPOConfig.hidden_sizes must be positive, got {self.hidden_sizes}")
        if self.batch_size % self.num_envs:
            raise ValueError(
                f"batch_size {self.batch_size} is not a multiple of num_envs {self.num_envs}"
            )
        if self.batch_size % self.num_minibatches:
            raise ValueError(
                f"batch_size {self.batch_size} is not a multiple of "
                f"num_minibatches {self.num_minibatches}"
            )
        if not self.action_std > 0:
            raise ValueError(f"PPOConfig.action_std must be > 0, got {self.action_std}")
        if not 0 < self.discount <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError("PPOConfig.discount must be in (0, 1] and gae_lambda in [0, 1]")

    @property
    def steps_per_env(self) -> int:
        """Steps each environment contributes to a batch (the batch's time length T)."""
        return self.batch_size // self.num_envs

    @property
    def minibatch_size(self) -> int:
        """Samples per gradient step."""
        return self.batch_size // self.num_minibatches

    @property
    def updates_per_batch(self) -> int:
        """Gradient steps per batch."""
        return self.num_epochs * self.num_minibatches

    @property
    def total_steps(self) -> int:
        """Environment steps of a full run."""
        return self.batch_size * self.num_batches

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly field values (tuples become lists)."""
        return {
            key: list(value) if isinstance(value, tuple) else value
            for key, value in dataclasses.asdict(self).items()
        }

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> PPOConfig:
        """Inverse of `to_dict`; unknown keys raise TypeError."""
        _check_fields(values)
        fields = dict(values)
        if "hidden_sizes" in fields:
            fields["hidden_sizes"] = tuple(fields["hidden_sizes"])
        return cls(**fields)


CONFIGS: dict[str, PPOConfig] = {
    # As published (thesis Sec. 3.10.1, 3.11): one 256-unit hidden layer, 16,384-step
    # batches, 500 batches, fixed std 0.01, clip 0.2, raw observations, random-init output.
    "thesis": PPOConfig(),
    # What we expect to work better on the grasp tasks: normalised observations, a
    # pass-through start (zero-init output), a 20x larger learned std so that exploration
    # is visible at the force scale (0.2 of the half range), smaller batches for more
    # updates per environment step (4096 x 250 ~ 1M steps, an eighth of the thesis's
    # 8.2M), 8 environments per collector. reward_scale 1: the constant reward (Eq. 3.16)
    # is 1 per step; for the exponential reward (Eq. 3.17), which grows as e^t, pass a
    # smaller reward_scale so that the value targets stay O(1)-O(100).
    "improved": PPOConfig(
        batch_size=4096,
        num_batches=250,
        action_std=0.2,
        learn_std=True,
        normalize_observations=True,
        zero_init_policy_output=True,
        num_envs=8,
        checkpoint_every=25,
    ),
    # Tiny, for tests and smoke runs: 512 steps per batch, 3 batches, few updates.
    "quick": PPOConfig(
        hidden_sizes=(32,),
        batch_size=512,
        num_batches=3,
        action_std=0.2,
        learn_std=True,
        num_epochs=2,
        num_minibatches=4,
        normalize_observations=True,
        num_envs=2,
        checkpoint_every=1,
    ),
}


def _check_fields(overrides: Mapping[str, Any]) -> None:
    valid = {field.name for field in dataclasses.fields(PPOConfig)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise TypeError(
            f"unknown PPOConfig field(s) {', '.join(unknown)}; valid: {', '.join(sorted(valid))}"
        )


def get_config(name: str, **overrides: Any) -> PPOConfig:
    """The named preset with ``overrides`` applied.

    Raises:
      ValueError: ``name`` is not in `CONFIGS` (the message lists the valid names).
      TypeError: an override is not a `PPOConfig` field (the message names it).
    """
    if name not in CONFIGS:
        raise ValueError(f"unknown PPO config {name!r}; valid: {', '.join(sorted(CONFIGS))}")
    _check_fields(overrides)
    if "hidden_sizes" in overrides:
        overrides["hidden_sizes"] = tuple(overrides["hidden_sizes"])
    return dataclasses.replace(CONFIGS[name], **overrides)

"""Actor-critic networks for PPO, built from one `acme.specs.EnvironmentSpec`.

The policy acts in *normalised* action units u (one per action dimension, nominally in
[-1, 1]) and `PPONetworks.to_env_action` maps them onto the spec's bounds::

    a = centre + half_range * clip(u, -1, 1),  centre = (max + min) / 2,
                                              half_range = (max - min) / 2

Clipping happens only in that mapping: the Gaussian's samples u are stored unclipped and
all log-probabilities are of the unclipped u (cleanrl does the same), so the likelihood
ratio of PPO stays that of a plain Gaussian.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import acme
import numpy as np
import torch
from dm_env import specs as dm_specs
from torch import nn

from grab_suite.agents.ppo.config import PPOConfig

__all__ = [
    "ObservationNormalizer",
    "PPONetworks",
    "make_networks",
    "spec_from_dict",
    "spec_to_dict",
]

# Added to the running variance before the square root (gym's RunningMeanStd: 1e-8).
_VARIANCE_EPSILON = 1e-8
# Orthogonal-init gains as in cleanrl's ppo_continuous_action.py: sqrt(2) for tanh hidden
# layers, 0.01 for the actor's output (near-zero initial mean), 1 for the critic's output.
_HIDDEN_GAIN = math.sqrt(2.0)
_ACTOR_OUTPUT_GAIN = 0.01
_CRITIC_OUTPUT_GAIN = 1.0


class ObservationNormalizer(nn.Module):
    """Running mean/variance of flat observations (Chan et al.'s parallel update).

    The statistics are float64 buffers, so they travel in ``state_dict`` and in the
    variables actors pull. Only the learner calls `update` (once per batch, on the whole
    batch); actors only read. When disabled, `forward` is the identity.
    """

    def __init__(self, size: int, *, enabled: bool, clip: float) -> None:
        super().__init__()
        self.enabled = enabled
        self.clip = clip
        self.register_buffer("mean", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("var", torch.ones(size, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, b_obs: torch.Tensor) -> None:
        """Folds a batch ``[B, D]`` of raw flat observations into the statistics."""
        if not self.enabled:
            return
        b_obs = b_obs.reshape(-1, self.mean.shape[0]).to(torch.float64)
        b_count = float(b_obs.shape[0])
        b_mean = b_obs.mean(dim=0)
        b_var = b_obs.var(dim=0, unbiased=False)
        total = self.count + b_count
        delta = b_mean - self.mean  # delta = mean_B - mean_A
        new_mean = self.mean + delta * b_count / total  # mean = mean_A + delta*n_B/n
        m2 = (  # M2 = var_A*n_A + var_B*n_B + delta^2*n_A*n_B/n
            self.var * self.count + b_var * b_count + delta.square() * self.count * b_count / total
        )
        self.mean.copy_(new_mean)
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def forward(self, obs_flat: torch.Tensor) -> torch.Tensor:
        """clip((x - mean) / sqrt(var + 1e-8), +/-clip) in float32, or x when disabled."""
        if not self.enabled:
            return obs_flat
        std = torch.sqrt(self.var + _VARIANCE_EPSILON).to(obs_flat.dtype)
        normalised = (obs_flat - self.mean.to(obs_flat.dtype)) / std
        return normalised.clamp(-self.clip, self.clip)


def _size(shape: Sequence[int]) -> int:
    return int(np.prod(shape, dtype=np.int64))


def _mlp(sizes: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (fan_in, fan_out) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(fan_in, fan_out))
        if i < len(sizes) - 2:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def _orthogonal_init(
    mlp: nn.Sequential, output_gain: float, generator: torch.Generator, *, zero_output: bool
) -> None:
    linears = [layer for layer in mlp if isinstance(layer, nn.Linear)]
    with torch.no_grad():
        for i, layer in enumerate(linears):
            last = i == len(linears) - 1
            if last and zero_output:
                layer.weight.zero_()
            else:
                gain = output_gain if last else _HIDDEN_GAIN
                nn.init.orthogonal_(layer.weight, gain=gain, generator=generator)
            layer.bias.zero_()


def _observation_items(observation_spec: Any) -> tuple[tuple[str | None, dm_specs.Array], ...]:
    """(key, spec) in sorted key order, or ((None, spec),) for a plain array spec."""
    if isinstance(observation_spec, dm_specs.Array):
        return ((None, observation_spec),)
    if isinstance(observation_spec, Mapping):
        items = []
        for key in sorted(observation_spec):
            spec = observation_spec[key]
            if not isinstance(spec, dm_specs.Array):
                raise TypeError(
                    f"observation {key!r}: expected a flat dict of dm_env Array specs, "
                    f"got {type(spec).__name__}"
                )
            items.append((key, spec))
        return tuple(items)
    raise TypeError(
        f"observation spec must be a dm_env Array or a dict of them, got {observation_spec!r}"
    )


class PPONetworks(nn.Module):
    """Observation flattener and normaliser, Gaussian actor, critic, action mapping.

    Observations are flattened in sorted key order (dict observations) and each entry is
    flattened row-major; every method taking ``obs_flat`` expects these *raw* flat
    observations ``[..., observation_size]`` and normalises them itself.
    """

    def __init__(
        self,
        spec: acme.specs.EnvironmentSpec,
        *,
        hidden_sizes: Sequence[int],
        action_std: float,
        learn_std: bool,
        normalize_observations: bool,
        obs_clip: float,
        zero_init_policy_output: bool,
        seed: int,
    ) -> None:
        super().__init__()
        action_spec = spec.actions
        if not isinstance(action_spec, dm_specs.BoundedArray):
            raise TypeError(f"PPO needs a BoundedArray action spec, got {action_spec!r}")
        minimum = np.broadcast_to(action_spec.minimum, action_spec.shape).astype(np.float64)
        maximum = np.broadcast_to(action_spec.maximum, action_spec.shape).astype(np.float64)
        if not (np.all(np.isfinite(minimum)) and np.all(np.isfinite(maximum))):
            raise ValueError(f"PPO needs finite action bounds, got {action_spec!r}")
        self.spec = spec
        self._observation_items = _observation_items(spec.observations)
        self.observation_size = int(sum(_size(s.shape) for _, s in self._observation_items))
        self.action_shape: tuple[int, ...] = tuple(action_spec.shape)
        self.action_size = _size(self.action_shape)
        self.action_dtype = np.dtype(action_spec.dtype)
        self.action_minimum = minimum
        self.action_maximum = maximum
        self.action_centre = (maximum + minimum) / 2.0  # centre = (max + min) / 2
        self.action_half_range = (maximum - minimum) / 2.0  # half_range = (max - min) / 2

        self.normalizer = ObservationNormalizer(
            self.observation_size, enabled=normalize_observations, clip=obs_clip
        )
        self.actor = _mlp([self.observation_size, *hidden_sizes, self.action_size])
        self.critic = _mlp([self.observation_size, *hidden_sizes, 1])
        self.log_std = nn.Parameter(
            torch.full((self.action_size,), math.log(action_std)), requires_grad=learn_std
        )
        generator = torch.Generator().manual_seed(seed)
        _orthogonal_init(
            self.actor, _ACTOR_OUTPUT_GAIN, generator, zero_output=zero_init_policy_output
        )
        _orthogonal_init(self.critic, _CRITIC_OUTPUT_GAIN, generator, zero_output=False)

    # Observations.

    def flatten(self, observation: Any) -> torch.Tensor:
        """Raw flat float32 observations ``[..., observation_size]``.

        ``observation`` is one observation (a dict keyed like the spec, or an array) of
        numpy arrays or tensors; any leading batch dimensions are kept.
        """
        items = self._observation_items
        values = [observation if key is None else observation[key] for key, _ in items]
        if any(isinstance(value, torch.Tensor) for value in values):
            parts: list[Any] = [torch.as_tensor(value, dtype=torch.float32) for value in values]
        else:  # numpy: one conversion to torch at the end
            parts = [np.asarray(value, dtype=np.float32) for value in values]
        batch_shape: tuple[int, ...] | None = None
        for part, (key, spec) in zip(parts, items):
            lead = tuple(part.shape[: part.ndim - len(spec.shape)])
            if tuple(part.shape[len(lead) :]) != tuple(spec.shape):
                raise ValueError(f"observation {key!r}: shape {part.shape}, spec {spec.shape}")
            if batch_shape is None:
                batch_shape = lead
            elif lead != batch_shape:
                raise ValueError(f"observation {key!r}: batch shape {lead} != {batch_shape}")
        flat = [
            part.reshape(*batch_shape, _size(spec.shape)) for part, (_, spec) in zip(parts, items)
        ]
        if isinstance(parts[0], torch.Tensor):
            return torch.cat(flat, dim=-1)
        return torch.from_numpy(np.concatenate(flat, axis=-1))

    # Policy and value.

    def action_mean(self, obs_flat: torch.Tensor) -> torch.Tensor:
        """Mean action ``[..., action_size]`` in normalised units."""
        return self.actor(self.normalizer(obs_flat))

    def distribution(self, obs_flat: torch.Tensor) -> torch.distributions.Normal:
        """pi(u | s): a diagonal Gaussian with state-independent std exp(log_std)."""
        mean = self.action_mean(obs_flat)
        return torch.distributions.Normal(
            mean, self.log_std.exp().expand_as(mean), validate_args=False
        )

    def value(self, obs_flat: torch.Tensor) -> torch.Tensor:
        """V(s) ``[...]``."""
        return self.critic(self.normalizer(obs_flat)).squeeze(-1)

    def forward(self, obs_flat: torch.Tensor) -> tuple[torch.distributions.Normal, torch.Tensor]:
        """(pi(. | s), V(s))."""
        return self.distribution(obs_flat), self.value(obs_flat)

    # Actions.

    def to_env_action(self, u: torch.Tensor | np.ndarray) -> np.ndarray:
        """Env action ``a = centre + half_range * clip(u, -1, 1)`` in the spec's dtype.

        ``u`` is ``[..., action_size]``; the result is ``[..., *action_shape]`` and always
        within the spec's bounds (a final clip removes rounding at the edges).
        """
        if isinstance(u, torch.Tensor):
            u = u.detach().cpu().numpy()
        u = np.asarray(u, dtype=np.float64)
        u = u.reshape(*u.shape[:-1], *self.action_shape)
        action = self.action_centre + self.action_half_range * np.clip(u, -1.0, 1.0)
        action = np.clip(action, self.action_minimum, self.action_maximum)
        return action.astype(self.action_dtype, copy=False)

    # Variables (acme VariableSource format: numpy arrays).

    def variables(self) -> dict[str, np.ndarray]:
        """Numpy copies of every parameter and buffer (normaliser included)."""
        return {
            key: value.detach().cpu().numpy().copy() for key, value in self.state_dict().items()
        }

    def load_variables(self, variables: Mapping[str, np.ndarray]) -> None:
        """Loads what `variables` returned (all keys required)."""
        self.load_state_dict({key: torch.as_tensor(np.asarray(v)) for key, v in variables.items()})


def make_networks(spec: acme.specs.EnvironmentSpec, config: PPOConfig) -> PPONetworks:
    """The actor-critic for ``spec``, initialised from ``config.seed``."""
    return PPONetworks(
        spec,
        hidden_sizes=config.hidden_sizes,
        action_std=config.action_std,
        learn_std=config.learn_std,
        normalize_observations=config.normalize_observations,
        obs_clip=config.obs_clip,
        zero_init_policy_output=config.zero_init_policy_output,
        seed=config.seed,
    )


# Spec (de)serialisation for checkpoints: plain lists and strings, so that checkpoints
# load with torch.load(weights_only=True) and without the environment.


def _array_to_dict(spec: dm_specs.Array) -> dict[str, Any]:
    out: dict[str, Any] = {"shape": list(spec.shape), "dtype": np.dtype(spec.dtype).str}
    if isinstance(spec, dm_specs.BoundedArray):
        out["minimum"] = np.broadcast_to(spec.minimum, spec.shape).astype(np.float64).tolist()
        out["maximum"] = np.broadcast_to(spec.maximum, spec.shape).astype(np.float64).tolist()
    if spec.name:
        out["name"] = spec.name
    return out


def _array_from_dict(values: Mapping[str, Any]) -> dm_specs.Array:
    shape = tuple(values["shape"])
    dtype = np.dtype(values["dtype"])
    name = values.get("name")
    if "minimum" in values:
        return dm_specs.BoundedArray(
            shape,
            dtype,
            np.asarray(values["minimum"], dtype=dtype).reshape(shape),
            np.asarray(values["maximum"], dtype=dtype).reshape(shape),
            name=name,
        )
    return dm_specs.Array(shape, dtype, name=name)


def spec_to_dict(spec: acme.specs.EnvironmentSpec) -> dict[str, Any]:
    """Observation and action specs as plain data (rewards/discounts are not kept)."""
    items = _observation_items(spec.observations)
    if items[0][0] is None:
        observations: Any = _array_to_dict(items[0][1])
    else:
        observations = {key: _array_to_dict(s) for key, s in items}
    return {
        "observations_are_dict": items[0][0] is not None,
        "observations": observations,
        "actions": _array_to_dict(spec.actions),
    }


def spec_from_dict(values: Mapping[str, Any]) -> acme.specs.EnvironmentSpec:
    """Inverse of `spec_to_dict`, with dm_env's default reward and discount specs."""
    if values["observations_are_dict"]:
        observations: Any = {
            key: _array_from_dict(s) for key, s in sorted(values["observations"].items())
        }
    else:
        observations = _array_from_dict(values["observations"])
    return acme.specs.EnvironmentSpec(
        observations=observations,
        actions=_array_from_dict(values["actions"]),
        rewards=dm_specs.Array((), float, name="reward"),  # dm_env's default reward spec
        discounts=dm_specs.BoundedArray((), float, 0.0, 1.0, name="discount"),  # and discount
    )

"""`PPOBuilder`: turns a `PPOConfig` into the agent's networks, learner, actor and collector."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import acme
import dm_env

from grab_suite.agents.ppo.acting import Batch, LocalCollector, PPOActor, derive_seed
from grab_suite.agents.ppo.config import PPOConfig
from grab_suite.agents.ppo.learning import PPOLearner
from grab_suite.agents.ppo.networks import PPONetworks, make_networks

__all__ = ["PPOBuilder"]

# Seed stream of actors the builder makes (collectors seed their own noise per batch).
_ACTOR_STREAM = 5


class PPOBuilder:
    """Builds networks, learner, actors and collectors from one config (acme-style)."""

    def __init__(self, config: PPOConfig) -> None:
        self._config = config

    @property
    def config(self) -> PPOConfig:
        return self._config

    def make_networks(self, spec: acme.specs.EnvironmentSpec) -> PPONetworks:
        """Fresh networks for ``spec``, initialised from ``config.seed``."""
        return make_networks(spec, self._config)

    def make_learner(
        self,
        networks: PPONetworks,
        *,
        iterator: Iterator[Batch] | None = None,
        logger: acme.utils.loggers.Logger | None = None,
    ) -> PPOLearner:
        """A learner that updates ``networks`` in place."""
        return PPOLearner(networks, self._config, iterator=iterator, logger=logger)

    def make_actor(
        self,
        networks_or_variable_source: PPONetworks | acme.core.VariableSource,
        mode: str = "sample",
        *,
        spec: acme.specs.EnvironmentSpec | None = None,
        record: bool = False,
    ) -> PPOActor:
        """An actor on shared ``networks``, or on its own copy pulled from a source.

        With a `VariableSource` (e.g. a `PPOLearner`), ``spec`` is required; the actor
        builds its own networks and loads the source's variables now and on `update()`.
        """
        seed = derive_seed(self._config.seed, _ACTOR_STREAM)
        if isinstance(networks_or_variable_source, PPONetworks):
            return PPOActor(networks_or_variable_source, mode=mode, seed=seed, record=record)
        if spec is None:
            raise ValueError("make_actor(variable_source) needs the environment spec")
        actor = PPOActor(
            self.make_networks(spec),
            mode=mode,
            seed=seed,
            variable_source=networks_or_variable_source,
            record=record,
        )
        actor.update()
        return actor

    def make_collector(self, env_factory: Callable[[], dm_env.Environment]) -> LocalCollector:
        """``config.num_envs`` environments from ``env_factory`` stepped in this process."""
        return LocalCollector(env_factory, self._config)

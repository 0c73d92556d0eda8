"""Collection on Ray workers: `RayCollector` and `make_collector`.

`RayCollector` holds the ``config.num_envs`` environment slots of a `LocalCollector`,
split into contiguous blocks over ``num_workers`` Ray actors that each build their
environments with the (picklable) ``env_factory``. Per batch the driver puts the policy
variables into the object store once, every worker steps its slots with
`acting.collect_slots`, the function `collect_batch` runs over all slots (slot ``i`` is
reseeded from ``batch_seeds(config.seed, batch_index, config.num_envs)[i]`` and draws its
sampling noise from its own generator seeded from the same seed), and the driver merges
the workers' `SlotRollout`s along the environment axis, in slot order, into one `Batch`
(`acting.merge_rollouts`, as `collect_batch` does with its single rollout).

Bit-identity with `LocalCollector`. The local collector evaluates the networks on the
``[num_envs, D]`` stack of one step's observations, and a float32 matmul over a smaller
stack can round differently (by ~1e-7 here). With ``exact=True`` (the default) each
worker therefore evaluates the policy on a ``[num_envs, D]`` stack that holds its own
slots' observations in their rows and zeros elsewhere, and keeps its rows: for a given
stack shape and row position the CPU kernels compute a row the same way whatever the
other rows hold, so every action, log-probability and value is computed exactly as
locally. The values that need several workers' slots in
one stack (V(s_T) at the batch's cut over all slots, and V(last observation) over every
episode end of the batch in (step, slot) order) are computed by the driver on the same
stacks as `collect_batch` builds. The result: for the same variables, batch index and
seed, every tensor of the `Batch` (observations, actions, log_probs, values, rewards,
discounts, episode_ends, next_values, episode_returns, episode_lengths) and
``num_physics_errors`` equal the local collector's bit for bit, and every slot runs the
same episodes (the same resets, hence the same episode ids), provided the environments'
resets and steps are themselves deterministic given the reseed (true for dm_control and
the grab_suite tasks; see tests/test_distributed.py) and the workers run the same torch
build on the same kind of CPU as the local collector would (a cluster of other CPUs can
pick other float32 kernels and round differently). The padding costs
``num_envs / slots_per_worker`` times the (small) policy compute per step; with
``exact=False`` a worker evaluates only its own ``[slots, D]`` stack, and actions then
equal the local ones up to float32 round-off, which the simulation can amplify over an
episode.

Worker death (`ray.exceptions.RayActorError`, which includes ActorDiedError, and
WorkerCrashedError) during a batch is survived: the worker is replaced by a new actor for
the same slots that collects them again for that batch, which, batches being functions of
``(config.seed, batch_index)`` and the variables alone, gives the same result. At most
``max_restarts`` replacements per batch, then `CollectionError`.

Without a ``ray_address`` the collector starts Ray itself (`start_local_ray`): every Ray
process listens on 127.0.0.1 only, with no dashboard, metrics or usage stats. Joining a
cluster is explicit (``ray_address``); docs/distributed.md says what that exposes.

Ray is an optional dependency (``pip install grab_suite[ray]``); it is imported when a
`RayCollector` is made.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import ipaddress
import itertools
import logging
import math
import os
from collections.abc import Callable, Iterator, Mapping
from typing import TYPE_CHECKING, Any

import acme
import dm_env
import numpy as np
import torch

from grab_suite.agents.ppo.acting import (
    PHYSICS_ERRORS,
    Batch,
    Collector,
    LocalCollector,
    PPOActor,
    SlotRollout,
    batch_seeds,
    collect_slots,
    merge_rollouts,
    share_branches,
)
from grab_suite.agents.ppo.config import PPOConfig
from grab_suite.agents.ppo.networks import make_networks

if TYPE_CHECKING:
    import ray

__all__ = [
    "CollectionError",
    "RayCollector",
    "make_collector",
    "split_slots",
    "start_local_ray",
]

_log = logging.getLogger(__name__)

# Replacements of dead workers allowed per batch (RayCollector's default).
DEFAULT_MAX_RESTARTS = 3
# How long RayCollector waits for its workers to build their environments.
DEFAULT_START_TIMEOUT_S = 600.0
# The only address a local Ray instance listens on.
_LOOPBACK = "127.0.0.1"
# Ray's switch for usage-stats reporting, read by each of its processes.
_USAGE_STATS_VARIABLE = "RAY_USAGE_STATS_ENABLED"


class CollectionError(RuntimeError):
    """A batch could not be collected: workers kept dying (or never started)."""


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as error:  # pragma: no cover - depends on the installation
        raise ImportError(
            "RayCollector needs Ray: pip install 'grab_suite[ray]' (or pip install ray)"
        ) from error
    return ray


def _worker_errors() -> tuple[type[BaseException], ...]:
    """The exceptions from `ray.get` that mean the worker process is gone."""
    exceptions = _import_ray().exceptions
    return (exceptions.RayActorError, exceptions.WorkerCrashedError)


def split_slots(num_envs: int, num_workers: int) -> tuple[range, ...]:
    """Contiguous blocks of slot indices, one per worker, sizes differing by at most 1.

    Raises:
      ValueError: ``num_workers`` is not in ``[1, num_envs]``.
    """
    if not 1 <= num_workers <= num_envs:
        raise ValueError(f"num_workers must be in [1, num_envs={num_envs}], got {num_workers}")
    bounds = [w * num_envs // num_workers for w in range(num_workers + 1)]
    return tuple(range(a, b) for a, b in itertools.pairwise(bounds))


class _Worker:
    """A Ray actor's state: the environments of some slots and a sampling actor."""

    def __init__(
        self,
        env_factory: Callable[[], dm_env.Environment],
        config: PPOConfig,
        slots: range,
        recoverable_errors: tuple[type[BaseException], ...],
        exact: bool,
        torch_threads: int | None,
        branch_threads: int | None = None,
    ) -> None:
        if torch_threads is not None:
            torch.set_num_threads(torch_threads)
        self._config = config
        self._slots = slots
        self._recoverable_errors = recoverable_errors
        self._exact = exact
        self._envs = [env_factory() for _ in slots]
        self._batcher = share_branches(self._envs, branch_threads)
        self._spec = acme.make_environment_spec(self._envs[0])
        self._actor = PPOActor(make_networks(self._spec, config), mode="sample")

    def environment_spec(self) -> acme.specs.EnvironmentSpec:
        """The spec of this worker's first environment."""
        return self._spec

    def collect(self, variables: Mapping[str, np.ndarray], batch_index: int) -> SlotRollout:
        """This worker's slots of batch ``batch_index`` under ``variables``."""
        # Copies: arrays from Ray's object store are read-only.
        self._actor.networks.load_variables({k: np.array(v) for k, v in variables.items()})
        seeds = batch_seeds(self._config.seed, batch_index, self._config.num_envs)
        return collect_slots(
            self._envs,
            self._actor,
            self._config.steps_per_env,
            [seeds[i] for i in self._slots],
            slots=self._slots,
            num_envs=self._config.num_envs,
            exact=self._exact,
            recoverable_errors=self._recoverable_errors,
            batcher=self._batcher,
        )

    def map_environments(self, function: Callable[[dm_env.Environment], Any]) -> list[Any]:
        """``function(env)`` for this worker's environments, in slot order."""
        return [function(env) for env in self._envs]

    def close(self) -> None:
        """Closes the environments."""
        for env in self._envs:
            env.close()
        if self._batcher is not None:
            self._batcher.close()


def _init_ray(
    ray_address: str | None, num_cpus: int, ray_init_kwargs: Mapping[str, Any] | None
) -> bool:
    """Connects to Ray unless already connected; True when this call started it.

    Without ``ray_address`` (or with Ray's ``"local"``) this starts a local instance
    (`start_local_ray`), else it joins the cluster at ``ray_address``.
    """
    ray = _import_ray()
    if ray.is_initialized():
        return False
    if ray_address in (None, "local"):
        start_local_ray(num_cpus, ray_init_kwargs)
        return True
    kwargs: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
    kwargs.update(ray_init_kwargs or {}, address=ray_address)
    ray.init(**kwargs)
    return True


# ray.init arguments a local instance fixes: they decide what it exposes and where it runs.
_LOCAL_ONLY_KEYS = ("address", "_node_ip_address", "include_dashboard", "dashboard_host")


def _is_loopback(host: str) -> bool:
    """Whether ``host`` is a loopback address (127.0.0.0/8, ::1, ::ffff:127.x.x.x)."""
    try:
        address = ipaddress.ip_address(host)
    except ValueError:  # a host name: not known to be loopback
        return False
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return address.is_loopback


@contextlib.contextmanager
def _loopback_node_address() -> Iterator[None]:
    """Makes `ray.init` give the node 127.0.0.1 as its address, as it does on macOS and
    Windows (Ray's single-machine mode, ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``).

    Ray's servers (GCS, raylet, workers, agents) listen on 127.0.0.1 only when that is the
    node's address; elsewhere on all interfaces. ``ray.init`` replaces a loopback
    ``_node_ip_address`` by the machine's outward address unless this switch, which Ray
    reads from the environment only when it is imported, is off.
    """
    constants = importlib.import_module("ray._private.ray_constants")
    saved = getattr(constants, "ENABLE_RAY_CLUSTER", True)
    constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        constants.ENABLE_RAY_CLUSTER = saved


def start_local_ray(num_cpus: int, ray_init_kwargs: Mapping[str, Any] | None = None) -> None:
    """Starts a Ray instance for this process that only this machine can reach.

    Every Ray process (the GCS, the raylet, Ray's agents, the workers and this process's
    own Ray server) listens on 127.0.0.1 only. No dashboard, no metrics collection, and
    no usage-stats reporting (``RAY_USAGE_STATS_ENABLED=0`` is set in this process's
    environment, which Ray's processes inherit). It never joins a running cluster
    (``address="local"``: neither ``RAY_ADDRESS`` nor a cluster from ``ray start`` is
    used). Workers run at niceness 0 rather than Ray's 15, which on a busy machine starves
    them; collection is the workload. Shut it down with ``ray.shutdown()``.

    Args:
      num_cpus: CPUs the instance offers.
      ray_init_kwargs: extra `ray.init` arguments, overriding ``num_cpus`` and the
        defaults ``log_to_driver=False`` and ``logging_level=WARNING``; a
        ``_system_config`` is merged into ``{"worker_niceness": 0,
        "enable_metrics_collection": False}``.

    Raises:
      ValueError: ``ray_init_kwargs`` sets one of ``address``, ``_node_ip_address``,
        ``include_dashboard`` or ``dashboard_host``.
      RuntimeError: Ray is already initialised in this process, or the instance did not
        take 127.0.0.1 as its address (it is shut down again).
    """
    ray = _import_ray()
    extra = dict(ray_init_kwargs or {})
    fixed = sorted(set(extra) & set(_LOCAL_ONLY_KEYS))
    if fixed:
        raise ValueError(
            f"ray_init_kwargs may not set {', '.join(fixed)}: a local Ray instance listens "
            "on 127.0.0.1 only and has no dashboard. To use another Ray cluster, start it "
            "yourself and pass its address (ray_address, or grab-suite train --ray-address)."
        )
    if ray.is_initialized():
        raise RuntimeError(
            "Ray is already initialised in this process; call ray.shutdown() before "
            "starting a local instance, or use the running one"
        )
    system_config = {"worker_niceness": 0, "enable_metrics_collection": False}
    system_config.update(extra.pop("_system_config", None) or {})
    kwargs: dict[str, Any] = {
        "num_cpus": num_cpus,
        "log_to_driver": False,
        "logging_level": logging.WARNING,
    }
    kwargs.update(extra)
    kwargs.update(
        address="local",
        _node_ip_address=_LOOPBACK,
        include_dashboard=False,
        _system_config=system_config,
    )
    os.environ[_USAGE_STATS_VARIABLE] = "0"
    with _loopback_node_address():
        ray.init(**kwargs)
    address = ray.util.get_node_ip_address()
    if not _is_loopback(address):
        ray.shutdown()
        raise RuntimeError(
            f"the local Ray instance took {address} as its address, so it would listen on "
            f"every interface; it was shut down. This Ray version ({ray.__version__}) no "
            "longer honours the single-machine switch: start a cluster bound to "
            "127.0.0.1 yourself and pass its address (grab-suite train --ray-address)."
        )


class RayCollector:
    """`Collector` whose ``config.num_envs`` environments live on Ray worker actors.

    See the module docstring for what it shares with `LocalCollector` (everything, bit
    for bit, with ``exact=True``) and how it survives worker death.

    Args:
      env_factory: makes one environment; pickled to the workers (a module-level
        function or a `functools.partial` of one, e.g. ``functools.partial(suite.load,
        'all', 'stabilize_exponential', task_kwargs={...})``).
      config: the run's config (``num_envs``, ``steps_per_env``, ``seed``, networks).
      num_workers: Ray actors, 1 to ``config.num_envs``; slots are split into
        contiguous blocks (`split_slots`).
      ray_address: join this cluster (``ray.init(address=...)``); its nodes then run
        ``env_factory``, and whoever else can reach it can run code there too (see
        docs/distributed.md). None (or ``"local"``) starts a local Ray instance with
        ``ceil(num_workers * worker_cpus)`` CPUs that listens on 127.0.0.1 only
        (`start_local_ray`). Ignored
        when Ray is already initialised in this process (that connection is used).
      max_restarts: dead workers replaced per batch before `collect` raises
        `CollectionError`.
      recoverable_errors: exceptions from ``env.step`` that end an episode (see
        `collect_batch`); must be picklable classes.
      exact: evaluate the policy on the full ``[num_envs, D]`` stack in every worker
        (bit-identical to `LocalCollector`); False evaluates each worker's own slots only.
      worker_cpus: Ray CPUs reserved per worker.
      torch_threads: torch intra-op threads in each worker (None leaves Ray's default).
      branch_threads: threads of each worker's `BranchBatcher` (see `LocalCollector`);
        None: each environment branches on its own.
      start_timeout_s: how long to wait for the workers to start (Ray queues actors
        that do not fit the free CPUs); None waits forever.
      ray_init_kwargs: extra `ray.init` arguments, overriding the defaults
        ``log_to_driver=False`` and ``logging_level=WARNING``; for a local instance see
        `start_local_ray` (which refuses the arguments that would expose it).

    Raises:
      ValueError: ``num_workers`` is not in ``[1, config.num_envs]``, ``max_restarts``
        is negative, or ``ray_init_kwargs`` would expose a local instance.
      CollectionError: a worker failed to start (e.g. ``env_factory`` raised) or did not
        start within ``start_timeout_s``.
    """

    def __init__(
        self,
        env_factory: Callable[[], dm_env.Environment],
        config: PPOConfig,
        *,
        num_workers: int,
        ray_address: str | None = None,
        max_restarts: int = DEFAULT_MAX_RESTARTS,
        recoverable_errors: tuple[type[BaseException], ...] = PHYSICS_ERRORS,
        exact: bool = True,
        worker_cpus: float = 1.0,
        torch_threads: int | None = 1,
        branch_threads: int | None = None,
        ray_init_kwargs: Mapping[str, Any] | None = None,
        start_timeout_s: float | None = DEFAULT_START_TIMEOUT_S,
    ) -> None:
        slots = split_slots(config.num_envs, num_workers)
        if max_restarts < 0:
            raise ValueError(f"max_restarts must be >= 0, got {max_restarts}")
        self._ray = _import_ray()
        self._env_factory = env_factory
        self._config = config
        self._slots = slots
        self._max_restarts = max_restarts
        self._recoverable_errors = tuple(recoverable_errors)
        self._exact = exact
        self._worker_cpus = worker_cpus
        self._torch_threads = torch_threads
        self._branch_threads = branch_threads
        self._restarts = 0
        self._worker_times: tuple[float, ...] = ()
        self._closed = False
        self._owns_ray = _init_ray(
            ray_address, max(1, math.ceil(num_workers * worker_cpus)), ray_init_kwargs
        )
        self._remote_worker = self._ray.remote(_Worker)
        self._workers: list[ray.actor.ActorHandle] = []
        try:
            self._workers = [self._start_worker(w) for w in range(num_workers)]
            specs = self._ray.get(
                [worker.environment_spec.remote() for worker in self._workers],
                timeout=start_timeout_s,
            )
        except self._ray.exceptions.GetTimeoutError as error:
            free = self._ray.available_resources().get("CPU", 0.0)
            self.close()
            raise CollectionError(
                f"{num_workers} Ray worker(s) of {worker_cpus} CPU(s) each did not start "
                f"within {start_timeout_s} s: does the Ray instance have that many free CPUs "
                f"({free} now)?"
            ) from error
        except _worker_errors() as error:
            self.close()
            raise CollectionError(f"a Ray worker failed to start: {error}") from error
        except BaseException:
            self.close()
            raise
        self._spec: acme.specs.EnvironmentSpec = specs[0]
        self._networks = make_networks(self._spec, config)

    def _start_worker(self, index: int) -> ray.actor.ActorHandle:
        actor_class = self._remote_worker.options(
            num_cpus=self._worker_cpus, max_restarts=0, scheduling_strategy="SPREAD"
        )
        return actor_class.remote(
            self._env_factory,
            self._config,
            self._slots[index],
            self._recoverable_errors,
            self._exact,
            self._torch_threads,
            self._branch_threads,
        )

    def _replace_worker(self, index: int) -> None:
        with contextlib.suppress(Exception):  # already gone is fine
            self._ray.kill(self._workers[index], no_restart=True)
        self._workers[index] = self._start_worker(index)
        self._restarts += 1

    @property
    def environment_spec(self) -> acme.specs.EnvironmentSpec:
        return self._spec

    @property
    def num_workers(self) -> int:
        return len(self._slots)

    @property
    def slots(self) -> tuple[range, ...]:
        """The slot indices each worker holds."""
        return self._slots

    @property
    def workers(self) -> tuple[ray.actor.ActorHandle, ...]:
        """The current worker actors (replaced ones are gone)."""
        return tuple(self._workers)

    @property
    def restarts(self) -> int:
        """Workers replaced since this collector started."""
        return self._restarts

    @property
    def worker_times_s(self) -> tuple[float, ...]:
        """Each worker's collection time in the last batch (of its final attempt)."""
        return self._worker_times

    @property
    def owns_ray(self) -> bool:
        """Whether this collector started Ray (and `close` shuts it down)."""
        return self._owns_ray

    def collect(self, variables: Mapping[str, np.ndarray], batch_index: int) -> Batch:
        """Batch ``batch_index`` under ``variables``; equal to `LocalCollector`'s.

        Raises:
          CollectionError: workers died more than ``max_restarts`` times in this batch.
          RuntimeError: the collector is closed.
        """
        if self._closed:
            raise RuntimeError("collect() on a closed RayCollector")
        ray = self._ray
        errors = _worker_errors()
        self._networks.load_variables(variables)
        variables_ref = ray.put(dict(variables))
        pending = {
            worker.collect.remote(variables_ref, batch_index): index
            for index, worker in enumerate(self._workers)
        }
        parts: dict[int, SlotRollout] = {}
        restarts = 0
        while pending:
            (ready,), _ = ray.wait(list(pending), num_returns=1)
            index = pending.pop(ready)
            try:
                parts[index] = ray.get(ready)
            except errors as error:
                slots = self._slots[index]
                if restarts >= self._max_restarts:
                    self._replace_worker(index)  # ready for the next batch
                    raise CollectionError(
                        f"Ray worker {index} (slots {slots.start}-{slots.stop - 1}) died "
                        f"during batch {batch_index} after {restarts} restart(s) in this "
                        f"batch (max_restarts={self._max_restarts}): {error}"
                    ) from error
                restarts += 1
                _log.warning(
                    "Ray worker %d (slots %d-%d) died during batch %d (%s); restarting it "
                    "and collecting its slots again (restart %d of at most %d this batch)",
                    index, slots.start, slots.stop - 1, batch_index, type(error).__name__,
                    restarts, self._max_restarts,
                )  # fmt: skip
                self._replace_worker(index)
                pending[self._workers[index].collect.remote(variables_ref, batch_index)] = index
        ordered = [parts[index] for index in range(len(self._workers))]
        self._worker_times = tuple(part.elapsed_s for part in ordered)
        return merge_rollouts(ordered, self._networks)

    def map_environments(self, function: Callable[[dm_env.Environment], Any]) -> list[Any]:
        """``function(env)`` for every slot's environment, in slot order (on the workers).

        ``function`` is pickled to the workers and its results back; e.g.
        ``collector.map_environments(lambda env: env.task.episode.id)``.
        """
        per_worker = self._ray.get([w.map_environments.remote(function) for w in self._workers])
        return [result for results in per_worker for result in results]

    def close(self) -> None:
        """Kills the workers; shuts Ray down if this collector started it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for worker in self._workers:
            with contextlib.suppress(Exception):  # already gone is fine
                self._ray.kill(worker, no_restart=True)
        self._workers = []
        if self._owns_ray and self._ray.is_initialized():
            self._ray.shutdown()

    def __enter__(self) -> RayCollector:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def make_collector(
    env_factory: Callable[[], dm_env.Environment],
    config: PPOConfig,
    workers: int,
    ray_address: str | None = None,
    *,
    recoverable_errors: tuple[type[BaseException], ...] = PHYSICS_ERRORS,
    branch_threads: int | None = None,
    **ray_kwargs: Any,
) -> Collector:
    """`LocalCollector` for ``workers <= 1`` without an address, else `RayCollector`.

    With a ``ray_address`` and ``workers <= 1`` the collector runs one worker on the
    cluster. ``branch_threads`` goes to either (each worker batches its own slots'
    branches); ``ray_kwargs`` (``max_restarts``, ``exact``, ``worker_cpus``, ...) go to
    `RayCollector` and are ignored by the local collector.
    """
    if workers <= 1 and ray_address is None:
        return LocalCollector(
            env_factory,
            config,
            recoverable_errors=recoverable_errors,
            branch_threads=branch_threads,
        )
    return RayCollector(
        env_factory,
        config,
        num_workers=max(1, workers),
        ray_address=ray_address,
        recoverable_errors=recoverable_errors,
        branch_threads=branch_threads,
        **ray_kwargs,
    )


def _batches_equal(a: Batch, b: Batch) -> bool:
    for field in dataclasses.fields(Batch):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, torch.Tensor):
            if x.shape != y.shape or not torch.equal(x, y):
                return False
        elif x != y:
            return False
    return True

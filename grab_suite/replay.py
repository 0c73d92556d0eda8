"""Replaying episodes with an acme actor: the one engine of the evaluation and baseline studies.

``replay_episodes`` runs jobs, each a ``ReplaySetup`` (the actor, the task it
drives, an optional transfer to apply first) and the episodes to replay once
each, and returns one ``EpisodeResult`` per replayed episode:

* episodes are split into chunks of consecutive episodes; a chunk is one
  environment (``suite.load``) in one process, which replays its episodes in
  order with ``select_episode`` and ``reset``;
* ``workers > 1`` runs the chunks in a process pool; an episode's result does
  not depend on the chunking or on the episodes before it
  (``GraspStability`` attaches hand and prop in one order, and
  ``GraspEnvironment`` starts every episode from ``mj_resetData``), so results
  do not depend on ``workers``;
* one progress bar counts the episodes of all jobs.

``grab_suite.evaluation.run_actor`` (one job: a controller over a split) and
``grab_suite.analysis.baseline.run_baseline`` (one job per overgrip of the
sweep, each transferring the episodes at that overgrip first) are built on it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import acme
import numpy as np
from tqdm import tqdm

from grab_suite import physics_defaults
from grab_suite.data import Episode
from grab_suite.transfer import TransferConfig, is_usable, transfer_episodes, transfer_key

__all__ = [
    "ActorFactory",
    "BaselineActor",
    "EpisodeResult",
    "ReplayJob",
    "ReplayOutcome",
    "ReplaySetup",
    "episode_timesteps",
    "replay_episodes",
]

ActorFactory = Callable[[acme.specs.EnvironmentSpec], acme.core.Actor]

# Chunks per worker: enough for the pool to balance uneven chunks and for the
# progress bar to move, few enough that building environments stays cheap.
_CHUNKS_PER_WORKER = 4


class BaselineActor(acme.core.Actor):
    """The constant-force baseline: a zero residual (the initial forces held)."""

    def __init__(self, spec: acme.specs.EnvironmentSpec) -> None:
        self._zero = np.zeros(spec.actions.shape, dtype=spec.actions.dtype)

    def select_action(self, observation: Any) -> np.ndarray:
        return self._zero.copy()

    def observe_first(self, timestep) -> None:
        pass

    def observe(self, action, next_timestep) -> None:
        pass

    def update(self, wait: bool = False) -> None:
        pass


def episode_timesteps(env: Any, actor: acme.core.Actor, episode_id: str) -> Iterator[Any]:
    """Runs one episode of ``env``'s task with ``actor``; yields every timestep.

    The first is the reset's; each is yielded before the actor acts on it, so
    ``env.physics`` then holds its state.
    """
    env.task.select_episode(episode_id)
    timestep = env.reset()
    actor.observe_first(timestep)
    yield timestep
    while not timestep.last():
        action = actor.select_action(timestep.observation)
        timestep = env.step(action)
        actor.observe(action, next_timestep=timestep)
        yield timestep


@dataclasses.dataclass(frozen=True)
class EpisodeResult:
    """One episode under one controller (the task's ``episode_metrics`` and more)."""

    episode_id: str
    object_name: str
    subject: str
    intent: str
    stable_duration_s: float
    relative_duration: float
    held_to_end: bool
    mean_grip_force_N: float
    physics_diverged: bool
    episode_return: float
    steps: int


@dataclasses.dataclass(frozen=True)
class ReplaySetup:
    """What episodes are replayed in; picklable when ``workers > 1``.

    Attributes:
      make_actor: Builds the actor from the environment spec (a module-level
        class or a ``functools.partial``).
      task: The named task (its observations are the actor's inputs).
      domain: The suite domain each environment is loaded with; None: each
        chunk's object (chunks then hold one object each), which also serves
        objects converted into the episode folder.
      task_kwargs: More ``suite.load`` task kwargs (not ``episodes``,
        ``action_mode`` or ``random``, which the engine sets).
      wrap: Wraps the task environment (e.g. ``FingerGripAction``).
      action_mode: The task's action mode (``BaselineActor`` and the reflex
        need ``residual``).
      transfer: Transfer the episodes with this configuration first (a stored
        transfer of the same key is kept); the episodes it finds infeasible are
        not replayed. None: replay them as they are.
      params: Physics parameters of that transfer.
    """

    make_actor: ActorFactory
    task: str = "stabilize_exponential"
    domain: str | None = "all"
    task_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    wrap: Callable[[Any], Any] | None = None
    action_mode: str = "residual"
    transfer: TransferConfig | None = None
    params: physics_defaults.PhysicsParameters = physics_defaults.DEFAULT

    def __post_init__(self) -> None:
        clash = sorted({"episodes", "action_mode", "random"} & set(self.task_kwargs))
        if clash:
            raise TypeError(f"the replay sets task_kwargs {clash} itself")


@dataclasses.dataclass(frozen=True)
class ReplayJob:
    """Episodes to replay once each in one setup.

    Attributes:
      setup: The actor, task and transfer.
      episodes: In the order they are replayed; ids must be unique.
    """

    setup: ReplaySetup
    episodes: Sequence[Episode]


@dataclasses.dataclass
class ReplayOutcome:
    """What a job gave.

    Attributes:
      results: One per replayed episode, in the job's order.
      infeasible: For each episode the setup's transfer found infeasible (not
        replayed), the reason.
      transfers: For a job with a transfer, each replayed episode's transfer
        record (``Episode.metadata["transfer"]``: status, forces, contacts).
    """

    results: list[EpisodeResult] = dataclasses.field(default_factory=list)
    infeasible: dict[str, str] = dataclasses.field(default_factory=dict)
    transfers: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class _Chunk:
    job: int
    setup: ReplaySetup
    episodes: tuple[Episode, ...]


def _chunks(jobs: Sequence[ReplayJob], workers: int) -> list[_Chunk]:
    total = sum(len(job.episodes) for job in jobs)
    target = max(1, _CHUNKS_PER_WORKER * workers)
    chunks = []
    for index, job in enumerate(jobs):
        ids = [e.id for e in job.episodes]
        if len(set(ids)) != len(ids):
            raise ValueError(f"replay job {index} lists an episode twice")
        groups: list[list[Episode]] = []
        if job.setup.domain is None:  # one object per chunk
            by_object: dict[str, list[Episode]] = {}
            for episode in job.episodes:
                by_object.setdefault(episode.object_name, []).append(episode)
            groups = list(by_object.values())
        elif job.episodes:
            groups = [list(job.episodes)]
        for group in groups:
            pieces = max(1, min(len(group), math.ceil(target * len(group) / total)))
            for piece in np.array_split(np.array(group, dtype=object), pieces):
                chunks.append(_Chunk(index, job.setup, tuple(piece)))
    return chunks


def _replay_chunk(chunk: _Chunk) -> tuple[int, ReplayOutcome]:
    """Replays one chunk; returns its job and its part of the job's outcome."""
    from grab_suite import suite

    try:  # one thread per worker process: the workers are the parallelism
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    setup, episodes = chunk.setup, list(chunk.episodes)
    outcome = ReplayOutcome()
    if setup.transfer is not None:
        key = transfer_key(setup.transfer, setup.params)
        todo = [e for e in episodes if not (e.transfer_key == key and e.transferred)]
        done = {
            e.id: e for e in transfer_episodes(todo, setup.transfer, setup.params, progress=False)
        }
        episodes = [done.get(e.id, e) for e in episodes]
        for e in episodes:
            record = dict(e.metadata.get("transfer", {}))
            if e.transferred and is_usable(e):
                outcome.transfers[e.id] = record
            else:
                outcome.infeasible[e.id] = record.get("reason", "")
        episodes = [e for e in episodes if e.id not in outcome.infeasible]
    if not episodes:
        return chunk.job, outcome
    env = suite.load(
        setup.domain if setup.domain is not None else episodes[0].object_name,
        setup.task,
        task_kwargs={
            **setup.task_kwargs,
            "episodes": episodes,
            "action_mode": setup.action_mode,
            "random": 0,
        },
    )
    if setup.wrap is not None:
        env = setup.wrap(env)
    actor = setup.make_actor(acme.make_environment_spec(env))
    for episode in episodes:
        total, steps = 0.0, 0
        for timestep in episode_timesteps(env, actor, episode.id):
            if not timestep.first():
                total += float(timestep.reward)
                steps += 1
        m = env.task.episode_metrics
        outcome.results.append(
            EpisodeResult(
                episode_id=episode.id,
                object_name=episode.object_name,
                subject=episode.subject,
                intent=episode.intent,
                stable_duration_s=float(m["stable_duration_s"]),
                relative_duration=float(m["relative_duration"]),
                held_to_end=bool(m["held_to_end"]),
                mean_grip_force_N=float(m["mean_grip_force_N"]),
                physics_diverged=bool(m["physics_diverged"]),
                episode_return=total,
                steps=steps,
            )
        )
    env.close()
    return chunk.job, outcome


def replay_episodes(
    jobs: Sequence[ReplayJob],
    *,
    workers: int = 1,
    progress: bool = True,
    desc: str = "replay",
) -> list[ReplayOutcome]:
    """Replays every job's episodes once; results do not depend on ``workers``.

    Args:
      jobs: What to replay, each in its own setup.
      workers: Processes (a pool of chunks; 1: in this process).
      progress: Show one progress bar over all the jobs' episodes.
      desc: The progress bar's label.

    Returns:
      One ``ReplayOutcome`` per job.

    Raises:
      ValueError: a job lists an episode twice.
    """
    chunks = _chunks(jobs, workers)
    outcomes = [ReplayOutcome() for _ in jobs]
    bar = tqdm(
        total=sum(len(c.episodes) for c in chunks), desc=desc, unit="ep", disable=not progress
    )

    def collect(result: tuple[int, ReplayOutcome], n: int) -> None:
        job, part = result
        outcomes[job].results.extend(part.results)
        outcomes[job].infeasible.update(part.infeasible)
        outcomes[job].transfers.update(part.transfers)
        bar.update(n)

    try:
        if workers <= 1:
            for chunk in chunks:
                collect(_replay_chunk(chunk), len(chunk.episodes))
        else:
            with ProcessPoolExecutor(workers) as pool:
                futures = [(pool.submit(_replay_chunk, c), len(c.episodes)) for c in chunks]
                for future, n in futures:
                    collect(future.result(), n)
    finally:
        bar.close()
    for job, outcome in zip(jobs, outcomes):
        order = {e.id: i for i, e in enumerate(job.episodes)}
        outcome.results.sort(key=lambda r: order[r.episode_id])
    return outcomes

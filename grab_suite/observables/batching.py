"""Slip branches of several simulations made together: one ``mujoco.rollout`` call over N states.

A slip-aware control step is dominated by its branch, a C++ rollout of the
model ``horizon`` steps ahead. When N environments are stepped together (a
PPO collector's, say) their N branches are independent and can share one
call: ``mujoco.rollout.Rollout`` runs them on a persistent pool of threads,
each with its own ``MjData``, bit for bit as N separate calls would.

``BranchBatcher`` collects the branches: environments stepped in threads
(``step_together``) each enter the batcher as a participant; a branch
request waits until every participant is waiting on a branch or has left
its step, and then one call makes all the waiting branches. Models of the
same size signature (every environment of a domain, and the suite's
``all``) share a call; other models get one call per signature. A request
from a thread that is not a participant is rolled out at once.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent import futures
from typing import Any, TypeVar

import mujoco
import numpy as np
from mujoco import rollout

__all__ = ["BranchBatcher", "BranchJob", "step_together"]

_T = TypeVar("_T")


@dataclasses.dataclass
class BranchJob:
    """One branch to roll out (``BranchBatcher.run``): inputs, and the arrays it fills."""

    model: mujoco.MjModel
    state: np.ndarray  # (nstate,)
    control: np.ndarray  # (nstep, ncontrol)
    warmstart: np.ndarray  # (nv,)
    control_spec: int
    state_out: np.ndarray  # (nstep, nstate), written
    sensors_out: np.ndarray  # (nstep, nsensordata), written
    done: bool = False
    error: BaseException | None = None


class BranchBatcher:
    """Batches the branch rollouts of the participating threads into single calls.

    Args:
      threads: Threads of the rollout pool (1: the calling thread rolls out).
    """

    def __init__(self, threads: int = 1) -> None:
        if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
            raise ValueError(f"threads must be a whole number >= 1, got {threads!r}")
        self._threads = threads
        self._pool = rollout.Rollout(nthread=threads if threads > 1 else 0)
        self._data: dict[Any, list[mujoco.MjData]] = {}
        self._condition = threading.Condition()
        self._active = 0
        self._pending: list[BranchJob] = []
        self._local = threading.local()
        self.calls = 0  # rollout calls made
        self.branches = 0  # branches rolled out

    @property
    def threads(self) -> int:
        return self._threads

    def close(self) -> None:
        """Shuts the thread pool down."""
        self._pool.close()

    def __enter__(self) -> BranchBatcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _join(self, n: int) -> None:
        with self._condition:
            self._active += n

    def _leave(self) -> None:
        self._local.participating = False
        with self._condition:
            self._active -= 1
            self._flush_if_all_waiting()

    @contextlib.contextmanager
    def participant(self) -> Iterator[None]:
        """The calling thread's branches wait to be batched with the other participants'.

        ``step_together`` enters all its threads at once, so that none is
        rolled out alone before the others have started.
        """
        self._join(1)
        self._local.participating = True
        try:
            yield
        finally:
            self._leave()

    def rollout(
        self,
        model: mujoco.MjModel,
        state: np.ndarray,
        control: np.ndarray,
        warmstart: np.ndarray,
        control_spec: int,
        state_out: np.ndarray,
        sensors_out: np.ndarray,
    ) -> None:
        """Rolls ``model`` out from one state (as ``mujoco.rollout``), with the others' if batched.

        Args:
          model: The model.
          state: (nstate,) initial ``mjSTATE_FULLPHYSICS`` state.
          control: (nstep, ncontrol) controls in ``control_spec`` order.
          warmstart: (nv,) initial ``qacc_warmstart``.
          control_spec: The controls' ``mjtState`` bits.
          state_out, sensors_out: (nstep, nstate) and (nstep, nsensordata), written.
        """
        job = BranchJob(model, state, control, warmstart, control_spec, state_out, sensors_out)
        if not getattr(self._local, "participating", False):
            self.run([job])
            return
        with self._condition:
            self._pending.append(job)
            self._flush_if_all_waiting()
            while not job.done:
                self._condition.wait()
        if job.error is not None:
            raise job.error

    def _flush_if_all_waiting(self) -> None:
        # Holding the condition: once every participant waits on a branch (or
        # has left), make all the waiting branches and wake their threads.
        if not self._pending or len(self._pending) < self._active:
            return
        jobs, self._pending = self._pending, []
        try:
            self.run(jobs)
        except BaseException as error:
            for job in jobs:
                job.error = error
        for job in jobs:
            job.done = True
        self._condition.notify_all()

    def run(self, jobs: Sequence[BranchJob]) -> None:
        """Rolls out ``jobs`` now, one ``Rollout`` call per model size signature and length."""
        groups: dict[Any, list[BranchJob]] = {}
        for job in jobs:
            key = (job.model.signature, len(job.control), job.control_spec)
            groups.setdefault(key, []).append(job)
        for (signature, nstep, spec), group in groups.items():
            data = self._data.get(signature)
            if data is None:
                data = [mujoco.MjData(group[0].model) for _ in range(self._threads)]
                self._data[signature] = data
            n = len(group)
            state_out = np.empty((n, nstep, group[0].state_out.shape[1]))
            sensors_out = np.empty((n, nstep, group[0].sensors_out.shape[1]))
            self._pool.rollout(
                [job.model for job in group],
                data,
                np.stack([job.state for job in group]),
                np.stack([job.control for job in group]),
                control_spec=spec,
                initial_warmstart=np.stack([job.warmstart for job in group]),
                state=state_out,
                sensordata=sensors_out,
                chunk_size=1,
            )
            self.calls += 1
            self.branches += n
            for i, job in enumerate(group):
                job.state_out[:] = state_out[i]
                job.sensors_out[:] = sensors_out[i]


def step_together(
    batcher: BranchBatcher | None,
    jobs: Sequence[Callable[[], _T]],
    executor: futures.ThreadPoolExecutor | None = None,
) -> list[_T]:
    """Runs ``jobs`` (one environment step each) in threads whose branches are batched.

    Without a batcher the jobs run one after the other in this thread. The
    results come back in the jobs' order; a job's exception is raised here
    after every job has finished.
    """
    if batcher is None or len(jobs) < 2:
        return [job() for job in jobs]

    def run(job: Callable[[], _T]) -> _T:
        batcher._local.participating = True
        try:
            return job()
        finally:
            batcher._leave()

    own = executor is None
    pool = executor or futures.ThreadPoolExecutor(len(jobs))
    batcher._join(len(jobs))  # every job counts before the first can request a branch
    try:
        running = []
        for i, job in enumerate(jobs):
            try:
                running.append(pool.submit(run, job))
            except BaseException:
                for _ in range(len(jobs) - i):  # the jobs that will not run leave
                    batcher._leave()
                raise
        futures.wait(running)
        return [f.result() for f in running]
    finally:
        if own:
            pool.shutdown()

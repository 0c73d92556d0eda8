"""Distilling the exact slip branch into a network (``grab-suite distill-slip``).

``collect_samples`` replays train episodes under the constant-force baseline
and the slip reflex, both reading the ``exact`` prediction, and keeps, at
every control step with a segment in contact, the branch's inputs
(``distilled.branch_features``) and the exact per-segment times to slip.
``train_distilled`` fits a two-layer tanh network (torch) to them: a logistic
loss on "slips within the horizon" and a squared error on the time where the
exact branch slips. The result is a ``DistilledPredictor``; the ``distilled``
prediction preset uses the one shipped in ``grab_suite/pretrained``, and
``grab_suite.analysis.prediction_fidelity`` measures it against ``exact`` on
test episodes like every other setting.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from concurrent import futures
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from grab_suite.analysis.prediction_fidelity import CONTROLLERS, _controller, exact_environment
from grab_suite.data import Episode
from grab_suite.observables.distilled import DistilledPredictor, features_of
from grab_suite.replay import episode_timesteps
from grab_suite.transfer import usable_episodes

__all__ = ["DistillationData", "collect_samples", "train_distilled"]


@dataclasses.dataclass(frozen=True)
class DistillationData:
    """States with contact and what the exact branch predicted from them.

    Attributes:
      features: (S, F) float32 ``branch_features``.
      times: (S, N) float32 exact normalised times to slip (1: none).
      episode_ids: (S,) the episode of each state.
      nsensordata, nu, horizon, detector: The task they came from.
    """

    features: np.ndarray
    times: np.ndarray
    episode_ids: np.ndarray
    nsensordata: int
    nu: int
    horizon: int
    detector: str


def _sample_object(
    episodes: list[Episode],
    controllers: Sequence[str],
    task: str,
    task_kwargs: Mapping[str, Any],
) -> tuple[list[np.ndarray], list[np.ndarray], list[str], tuple[int, int, int, str]]:
    torch.set_num_threads(1)
    env = exact_environment(episodes, task, task_kwargs)
    features, times, ids = [], [], []
    try:
        for controller in controllers:
            actor = _controller(controller, env)
            for episode in episodes:
                for _ in episode_timesteps(env, actor, episode.id):
                    physics = env.physics
                    columns = env.task.slip_predictor.columns
                    if (np.asarray(physics.data.sensordata)[columns.distance] < 0.0).any():
                        inputs = env.task.branch_inputs(physics)
                        features.append(features_of(inputs, columns).astype(np.float32))
                        # The observation's prediction, cached for this state.
                        times.append(env.task.slip_outlook(physics).time_to_slip.astype(np.float32))
                        ids.append(episode.id)
        model = env.physics.model
        config = env.task.config
        shape = (model.nsensordata, model.nu, config.slip_horizon, config.slip_detector.name)
    finally:
        env.close()
    return features, times, ids, shape


def collect_samples(
    source: str | os.PathLike[str] | Sequence[Episode] | None = None,
    *,
    split: str = "train",
    every: int = 4,
    controllers: Sequence[str] = CONTROLLERS,
    task: str = "stabilize_exponential",
    task_kwargs: Mapping[str, Any] | None = None,
    workers: int = 1,
    progress: bool = True,
) -> DistillationData:
    """The exact branch's inputs and outputs on every ``every``-th usable episode of ``split``.

    Args:
      source: An episode folder or episodes (default: the embedded set).
      controllers: Which of ``prediction_fidelity.CONTROLLERS`` drive the episodes.
      task: The suite task (residual mode and the exact preset are set).
      task_kwargs: More task options (``slip_detector``, ``slip_horizon``).
      workers: Processes, one object at a time each.
    """
    for name in controllers:
        if name not in CONTROLLERS:
            raise ValueError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLERS)}")
    episodes = usable_episodes(source, split=split)[::every]
    if not episodes:
        raise ValueError(f"no transferred, usable episodes in split {split!r}")
    by_object: dict[str, list[Episode]] = {}
    for episode in episodes:
        by_object.setdefault(episode.object_name, []).append(episode)
    jobs = list(by_object.values())
    kwargs = dict(task_kwargs or {})
    parts = []
    bar = tqdm(total=len(episodes), desc="distillation samples", unit="ep", disable=not progress)
    try:
        if workers <= 1:
            for job in jobs:
                parts.append(_sample_object(job, controllers, task, kwargs))
                bar.update(len(job))
        else:
            with futures.ProcessPoolExecutor(workers) as pool:
                pending = [
                    (pool.submit(_sample_object, job, controllers, task, kwargs), len(job))
                    for job in jobs
                ]
                for future, n in pending:  # in job order: the data do not depend on workers
                    parts.append(future.result())
                    bar.update(n)
    finally:
        bar.close()
    shapes = {part[3] for part in parts}
    if len(shapes) != 1:
        raise ValueError(f"the episodes' tasks differ in sensors or actuators: {sorted(shapes)}")
    (nsensordata, nu, horizon, detector) = shapes.pop()
    features = [f for part in parts for f in part[0]]
    if not features:
        raise ValueError("no state with a segment in contact in these episodes")
    return DistillationData(
        features=np.stack(features),
        times=np.stack([t for part in parts for t in part[1]]),
        episode_ids=np.array([i for part in parts for i in part[2]]),
        nsensordata=nsensordata,
        nu=nu,
        horizon=horizon,
        detector=detector,
    )


def train_distilled(
    data: DistillationData,
    *,
    hidden: int = 128,
    epochs: int = 40,
    batch_size: int = 512,
    learning_rate: float = 1e-3,
    time_weight: float = 10.0,
    weight_decay: float = 0.0,
    seed: int = 0,
    progress: bool = True,
) -> tuple[DistilledPredictor, list[float]]:
    """Fits the network; returns the predictor and the mean training loss of each epoch.

    The loss is the logistic loss of "slips within the horizon" plus
    ``time_weight`` times the squared error of the normalised time where the
    exact branch slips (a 0.01 error is one physics step of a 100-step
    horizon; the weight keeps it from drowning in the logistic term);
    ``weight_decay`` is AdamW's. The same data and seed give the same weights
    (one torch thread).
    """
    if epochs < 1 or hidden < 1 or batch_size < 1:
        raise ValueError("epochs, hidden and batch_size must be positive")
    x = data.features.astype(np.float64)
    mean = x.mean(axis=0)
    scale = np.maximum(x.std(axis=0), 1e-6)  # constant features (e.g. unused sensors) stay 0
    n = data.times.shape[1]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        generator = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        inputs = torch.from_numpy(((x - mean) / scale).astype(np.float32))
        times = torch.from_numpy(data.times.astype(np.float32))
        slips = (times < 1.0).float()
        net = torch.nn.Sequential(
            torch.nn.Linear(inputs.shape[1], hidden),
            torch.nn.Tanh(),
            torch.nn.Linear(hidden, hidden),
            torch.nn.Tanh(),
            torch.nn.Linear(hidden, 2 * n),
        )
        optimizer = torch.optim.AdamW(net.parameters(), lr=learning_rate, weight_decay=weight_decay)
        losses = []
        for _ in tqdm(range(epochs), desc="distill", unit="epoch", disable=not progress):
            order = torch.randperm(len(inputs), generator=generator)
            total = 0.0
            for start in range(0, len(order), batch_size):
                batch = order[start : start + batch_size]
                out = net(inputs[batch])
                slip_logit, time = out[:, :n], torch.sigmoid(out[:, n:])
                mask = slips[batch]
                loss = torch.nn.functional.binary_cross_entropy_with_logits(slip_logit, mask)
                squared = ((time - times[batch]) ** 2 * mask).sum() / mask.sum().clamp(min=1)
                loss = loss + time_weight * squared
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                total += loss.item() * len(batch)
            losses.append(total / len(order))
    finally:
        torch.set_num_threads(threads)
    layers = [m for m in net if isinstance(m, torch.nn.Linear)]
    predictor = DistilledPredictor(
        mean=mean,
        scale=scale,
        weights=tuple(m.weight.detach().double().numpy().T.copy() for m in layers),
        biases=tuple(m.bias.detach().double().numpy().copy() for m in layers),
        n_segments=n,
        nsensordata=data.nsensordata,
        nu=data.nu,
        horizon=data.horizon,
        detector=data.detector,
    )
    return predictor, losses

"""The named grab_suite tasks, loaded as in dm_control's suite.

    from grab_suite import suite
    env = suite.load('cube_medium', 'stabilize_exponential', task_kwargs={'random': 0})

Domains are the 12 convex GRAB objects (``{cube,cylinder,sphere,pyramid}_
{small,medium,large}``) plus ``all``, which draws the object per episode.
Each domain has the four tasks of ``TASK_NAMES``. The ``_noslip`` variants
drop the slip-prediction observable (preset ``no_slip``, 146 values; the
others use ``full``, the 161 values of thesis Table 3.3).

Episodes come from the embedded synthetic set, or from a directory of
converted GRAB episodes (``task_kwargs={'episodes': PATH}`` or the
``GRAB_SUITE_EPISODES`` environment variable). A domain only uses the
episodes of its object; ``all`` uses every object's.
"""

from __future__ import annotations

import functools
import inspect
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from dm_control import composer
from dm_control.utils import containers

from grab_suite.data import (
    EPISODES_ENV_VAR,
    Episode,
    embedded_episodes_dir,
    load_episodes,
    object_props,
    read_objects,
)
from grab_suite.entities import PROP_SIZES, make_prop
from grab_suite.environment import GraspEnvironment
from grab_suite.tasks import TaskConfig, check_random, make_task
from grab_suite.transfer import is_usable

__all__ = [
    "ALL_TASKS",
    "DOMAINS",
    "TAGS",
    "TASK_NAMES",
    "load",
    "tasks_by_tag",
]

OBJECT_DOMAINS: tuple[str, ...] = tuple(
    f"{shape}_{size}" for shape in PROP_SIZES for size in PROP_SIZES[shape]
)
DOMAINS: tuple[str, ...] = (*OBJECT_DOMAINS, "all")

# task name -> (reward, slip observables)
_TASK_VARIANTS: Mapping[str, tuple[str, bool]] = {
    "stabilize_constant": ("constant", True),
    "stabilize_exponential": ("exponential", True),
    "stabilize_constant_noslip": ("constant", False),
    "stabilize_exponential_noslip": ("exponential", False),
}
TASK_NAMES: tuple[str, ...] = tuple(_TASK_VARIANTS)


def _build(
    domain: str,
    reward: str,
    slip: bool,
    *,
    random: Any = None,
    split: str = "all",
    episodes: str | os.PathLike[str] | Sequence[Episode] | None = None,
    intents: Sequence[str] | None = None,
    environment_kwargs: Mapping[str, Any] | None = None,
    **options: Any,
) -> composer.Environment:
    """The one place where a named task is wired; ``options`` are ``TaskConfig`` fields."""
    options.setdefault("observation_settings", "full" if slip else "no_slip")
    config = TaskConfig.make(reward=reward, **options)  # validated before any work
    check_random(random)
    objects = list(OBJECT_DOMAINS) if domain == "all" else [domain]
    if episodes is None or isinstance(episodes, (str, os.PathLike)):
        chosen = load_episodes(episodes, split=split, objects=objects, intents=intents)
    else:
        chosen = [
            e
            for e in episodes
            if e.object_name in objects and (intents is None or e.intent in intents)
        ]
    # Grasps that transfer found infeasible are kept out of the task set.
    chosen = [e for e in chosen if is_usable(e)]
    if not chosen:
        raise ValueError(
            f"no usable episodes for domain {domain!r} (split={split!r}, intents={intents!r})"
        )
    names = sorted({e.object_name for e in chosen})
    params = config.physics_params
    props = {name: make_prop(name, params=params) for name in names if name in OBJECT_DOMAINS}
    own = [name for name in names if name not in props]
    if own:  # converted objects: their meshes are in the episode folder
        props.update(object_props(_episode_folder(episodes), own, params))
    task = make_task(props, episodes=chosen, config=config)
    # A diverging simulation ends its episode (flagged in the task's
    # episode_metrics) instead of raising PhysicsError into a training run.
    kwargs: dict[str, Any] = {
        "strip_singleton_obs_buffer_dim": True,
        "raise_exception_on_physics_error": False,
    }
    kwargs.update(environment_kwargs or {})
    return GraspEnvironment(task, random_state=random, **kwargs)


def _episode_folder(episodes: str | os.PathLike[str] | Sequence[Episode] | None) -> str:
    if isinstance(episodes, (str, os.PathLike)):
        return os.fspath(episodes)
    return os.environ.get(EPISODES_ENV_VAR) or embedded_episodes_dir()


def _converted_objects(episodes: Any) -> tuple[str, ...]:
    """Objects of an episode folder that come with their own mesh (``read_objects``)."""
    if episodes is not None and not isinstance(episodes, (str, os.PathLike)):
        return ()
    folder = _episode_folder(episodes)
    try:
        return tuple(read_objects(folder))
    except FileNotFoundError:
        return ()


def _register() -> tuple[dict[str, containers.TaggedTasks], tuple[str, ...]]:
    """One TaggedTasks container per domain, each task a one-line variant."""
    suites: dict[str, containers.TaggedTasks] = {}
    for domain in DOMAINS:
        tasks = containers.TaggedTasks()
        shape = "all" if domain == "all" else domain.split("_")[0]
        for task_name, (reward, slip) in _TASK_VARIANTS.items():
            tags = [shape, reward, "slip" if slip else "noslip"]
            if domain == "all":
                tags.append("thesis")
            if slip:
                tags.append("benchmarking")
            tasks.add(*tags)(_named(functools.partial(_build, domain, reward, slip), task_name))
        suites[domain] = tasks
    return suites, tuple(sorted({t for s in suites.values() for t in s.tags()}))


def _named(fn: Callable[..., composer.Environment], name: str) -> Callable[..., Any]:
    def task(**kwargs: Any) -> composer.Environment:
        return fn(**kwargs)

    task.__name__ = name
    return task


_SUITES, TAGS = _register()

ALL_TASKS: tuple[tuple[str, str], ...] = tuple(
    (domain, task) for domain in DOMAINS for task in _SUITES[domain]
)

# What task_kwargs may hold: the episode choice and seed, and every TaskConfig
# field but the reward, which the task name sets.
_TASK_KWARGS = (
    *(
        p
        for p in inspect.signature(_build).parameters
        if p not in ("domain", "reward", "slip", "environment_kwargs", "options")
    ),
    *(f for f in TaskConfig.field_names() if f != "reward"),
)


def tasks_by_tag(tag: str) -> tuple[tuple[str, str], ...]:
    """(domain, task) pairs with ``tag``; ``ValueError`` for an unknown tag."""
    if tag not in TAGS:
        raise ValueError(f"unknown tag {tag!r}; valid: {', '.join(TAGS)}")
    return tuple((domain, task) for domain in DOMAINS for task in _SUITES[domain].tagged(tag))


def load(
    domain_name: str,
    task_name: str,
    task_kwargs: Mapping[str, Any] | None = None,
    environment_kwargs: Mapping[str, Any] | None = None,
) -> composer.Environment:
    """Returns the composer environment of a named task.

    Args:
      domain_name: One of ``DOMAINS``, or an object converted with its mesh
        into the episode folder (``grab-suite convert --objects all``; the
        folder of ``task_kwargs['episodes']`` or ``$GRAB_SUITE_EPISODES``).
      task_name: One of ``TASK_NAMES``.
      task_kwargs: ``random`` (seed or RandomState, as in dm_control's
        suite), ``split`` (``all``/``train``/``test``), ``episodes`` (a
        directory of episodes, or a list of ``Episode``), ``intents`` (GRAB
        intents to keep), and any ``grab_suite.tasks.TaskConfig`` field but
        ``reward`` (``action_mode``, ``control_timestep``,
        ``observation_settings`` (default by task name), ``slip_horizon``,
        ``grasp_loss``, ``physics_params``, ``slip_detector``).
      environment_kwargs: Passed on to ``composer.Environment``.

    Raises:
      ValueError: unknown domain or task name (the message lists valid ones),
        or an invalid task option (the message names it).
      TypeError: unknown key in ``task_kwargs``.
    """
    task_kwargs = dict(task_kwargs or {})
    converted = () if domain_name in _SUITES else _converted_objects(task_kwargs.get("episodes"))
    if domain_name not in _SUITES and domain_name not in converted:
        extra = f"; converted objects in the episode folder: {', '.join(converted)}"
        raise ValueError(
            f"unknown domain {domain_name!r}; valid: {', '.join(DOMAINS)}"
            + (extra if converted else "")
        )
    tasks = _SUITES.get(domain_name, _SUITES[OBJECT_DOMAINS[0]])
    if task_name not in tasks:
        raise ValueError(
            f"unknown task {task_name!r} for domain {domain_name!r}; valid: {', '.join(tasks)}"
        )
    unknown = sorted(set(task_kwargs) - set(_TASK_KWARGS))
    if unknown:
        raise TypeError(
            f"unknown task_kwargs {unknown} for {domain_name}/{task_name}; valid: "
            f"{', '.join(_TASK_KWARGS)}"
        )
    if domain_name in converted:
        reward, slip = _TASK_VARIANTS[task_name]
        return _build(
            domain_name, reward, slip, environment_kwargs=environment_kwargs, **task_kwargs
        )
    return _SUITES[domain_name][task_name](environment_kwargs=environment_kwargs, **task_kwargs)

"""``GraspEnvironment``: composer's Environment with a lean physics substep loop.

``composer.Environment.step`` runs each physics substep through dm_control's
``Physics.step`` (a ``check_invalid_state`` context and the legacy
``mj_step2``/``mj_step1`` wrapper) plus the substep hooks of every entity.
For a 10-substep control step that Python costs about as much as a third of
the physics itself. ``GraspEnvironment`` keeps composer's semantics and hooks
(``before_step``, ``before_substep``, ``after_substep``, ``after_step``,
observation updates after every substep) but checks for invalid physics once
per control step and calls ``mj_step2``/``mj_step1`` directly: the same calls
in the same order as ``Physics.step`` with ``legacy_step``, so trajectories
are bit-identical to ``composer.Environment`` (``tests/test_environment.py``).

A reset that brings another hand or object needs another compiled model.
PyMJCF's XML generation and MuJoCo's compiler cost about 50 ms together on
the suite's models, while a fresh policy's episodes last some 30 control
steps of about 5 ms (docs/results.md), so ``GraspEnvironment`` keeps the
generated XML of every model and the compiled ``Physics`` of the last
``model_cache_size`` models (keyed by the task's ``model_key``) and reuses
them when a model comes back. ``Physics.reset`` (``mj_resetData``) starts each
episode from the model's defaults, so a reused model gives the same episode
bit for bit as a fresh compile (``tests/test_environment.py``).

With ``raise_exception_on_physics_error=False`` a diverging control step ends
the episode with reward 0 and discount 0, as in composer. Composer stops the
control step at the first substep that warns; this loop finishes it (MuJoCo
has already reset the state), so only diverged steps can differ.
"""

from __future__ import annotations

import collections
import logging
import weakref
from collections.abc import Hashable

import dm_env
import mujoco
from dm_control import composer, mjcf
from dm_control.rl import control

__all__ = ["DEFAULT_MODEL_CACHE_SIZE", "GraspEnvironment"]

# Compiled models kept per environment. A kept Physics costs about 0.8-1.2 MB
# (docs/results.md, "Resets"). The embedded training split draws from 286
# (subject, object) pairs and GRAB has at most 10 subjects x 51 objects, so 320
# keeps every embedded pair (a few hundred MB per environment at most) and most
# of GRAB's. A model that is not kept is compiled again from its cached XML
# (about 36 KB a pair, kept for every pair seen): 22.5 ms a reset against
# 12.4 ms with every model kept on the thesis task (benchmarks/reset_cache.py).
DEFAULT_MODEL_CACHE_SIZE = 320

_log = logging.getLogger(__name__)


class GraspEnvironment(composer.Environment):
    """A ``composer.Environment`` whose substeps skip dm_control's per-step wrappers.

    It also recompiles the model only when the episode needs another one: a
    task with a ``model_changed`` property (``GraspStability``: another
    subject's hand or another object) is recompiled after
    ``initialize_episode_mjcf`` only when that is true. composer's default
    recompiles on every reset (``recompile_mjcf_every_episode=True``), which
    costs tens of milliseconds for an unchanged model.

    A task with a ``model_key`` property (hashable; equal keys promise the
    same MJCF model) has its compiled models cached: ``model_cache_size``
    (keyword argument; 0 turns the cache off) bounds how many are kept, the
    least recently used going first.
    """

    def __init__(
        self,
        task: composer.Task,
        *args,
        model_cache_size: int = DEFAULT_MODEL_CACHE_SIZE,
        **kwargs,
    ) -> None:
        if isinstance(model_cache_size, bool) or not isinstance(model_cache_size, int):
            raise TypeError(f"model_cache_size must be an int, got {model_cache_size!r}")
        if model_cache_size < 0:
            raise ValueError(f"model_cache_size must be >= 0, got {model_cache_size}")
        self._model_cache_size = model_cache_size
        self._models: collections.OrderedDict[Hashable, mjcf.Physics] = collections.OrderedDict()
        self._sources: dict[Hashable, tuple[str, dict]] = {}
        self._recompile_when_changed = hasattr(task, "model_changed") and kwargs.get(
            "recompile_mjcf_every_episode", True
        )
        if self._recompile_when_changed:
            kwargs["recompile_mjcf_every_episode"] = False
        super().__init__(task, *args, **kwargs)

    def _reset_attempt(self) -> dm_env.TimeStep:
        if (
            self._recompile_when_changed
            and not self._mjcf_never_compiled
            and not self._fixed_initial_state
        ):
            self._hooks.initialize_episode_mjcf(self._random_state)
            if self._task.model_changed:
                self._recompile_physics_and_update_observables(reset_follows=True)
        return super()._reset_attempt()

    def _recompile_physics_and_update_observables(self, reset_follows: bool = False) -> None:
        """composer's recompile; ``reset_follows`` skips a redundant observation reset.

        composer resets the new observation updater here, on the state the
        model compiled with, and again after ``initialize_episode``. When a
        reset follows and no enabled observable draws noise (a corruptor
        consumes the environment's random state), the first reset can change
        nothing: it is skipped, and with it one slip prediction per recompile.
        """
        if not reset_follows or self._observables_draw_noise():
            super()._recompile_physics_and_update_observables()
            return
        self._physics_proxy = None
        self._recompile_physics()
        self._physics_proxy = weakref.proxy(self._physics)
        if self._overridden_n_sub_steps is not None:
            self._n_sub_steps = self._overridden_n_sub_steps
        else:
            self._n_sub_steps = self._task.physics_steps_per_control_step
        self._hooks.refresh_entity_hooks()
        self._hooks.after_compile(self._physics_proxy, self._random_state)
        self._observation_updater = self._make_observation_updater()

    def _observables_draw_noise(self) -> bool:
        return any(
            obs.enabled and obs.corruptor is not None for obs in self._task.observables.values()
        )

    @property
    def cached_models(self) -> tuple[Hashable, ...]:
        """The ``model_key`` of each compiled ``Physics`` kept, least recently used first."""
        return tuple(self._models)

    def _recompile_physics(self) -> None:
        key = getattr(self._task, "model_key", None) if self._model_cache_size else None
        current = getattr(self, "_physics", None)
        physics = self._models.get(key) if key is not None else None
        if physics is not None:
            self._models.move_to_end(key)
            self._physics = physics
            return
        if current is not None and not any(p is current for p in self._models.values()):
            current.free()
        source = self._sources.get(key) if key is not None else None
        if source is None:
            mjcf_model = self._task.root_entity.mjcf_model
            source = (mjcf_model.to_xml_string(), mjcf_model.get_assets())
            try:
                physics = mjcf.Physics.from_xml_string(*source)
            except ValueError:
                # PyMJCF's own compile names the MJCF element that failed.
                mjcf.Physics.from_mjcf_model(mjcf_model)
                raise
            if key is not None:
                self._sources[key] = source
        else:
            physics = mjcf.Physics.from_xml_string(*source)
        physics.legacy_step = self._legacy_step
        if key is not None:
            self._models[key] = physics
            while len(self._models) > self._model_cache_size:
                _, evicted = self._models.popitem(last=False)
                evicted.free()
        self._physics = physics

    def _fast_path(self) -> bool:
        # The direct calls reproduce Physics.step only for its legacy,
        # non-RK4 branch; anything else goes through composer as it is.
        return bool(
            self._physics.legacy_step
            and self._physics.model.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4
        )

    def step(self, action) -> dm_env.TimeStep:
        """Updates the environment using the action and returns a ``TimeStep``."""
        if self._reset_next_step:
            self._reset_next_step = False
            return self.reset()
        if not self._fast_path():
            return super().step(action)

        physics, proxy, random_state = self._physics, self._physics_proxy, self._random_state
        model, data = physics.model.ptr, physics.data.ptr
        hooks, updater = self._hooks, self._observation_updater
        hooks.before_step(proxy, action, random_state)
        updater.prepare_for_next_control_step()
        n = self._n_sub_steps
        try:
            with physics.check_invalid_state():
                for i in range(n):
                    hooks.before_substep(proxy, action, random_state)
                    mujoco.mj_step2(model, data)  # finish the step mj_step1 began
                    mujoco.mj_step1(model, data)  # positions/velocities of the new state
                    hooks.after_substep(proxy, random_state)
                    if i < n - 1:
                        updater.update()
            diverged = False
        except control.PhysicsError as error:
            if self._raise_exception_on_physics_error:
                raise
            _log.warning("%s", error)
            diverged = True

        hooks.after_step(proxy, random_state)
        updater.update()
        if diverged:
            reward, discount, terminating = 0.0, 0.0, True
        else:
            reward = self._task.get_reward(proxy)
            discount = self._task.get_discount(proxy)
            terminating = (
                self._task.should_terminate_episode(proxy) or physics.time() >= self._time_limit
            )
        observation = updater.get_observation()
        if not terminating:
            return dm_env.TimeStep(dm_env.StepType.MID, reward, discount, observation)
        self._reset_next_step = True
        return dm_env.TimeStep(dm_env.StepType.LAST, reward, discount, observation)

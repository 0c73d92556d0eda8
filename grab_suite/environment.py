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

With ``raise_exception_on_physics_error=False`` a diverging control step ends
the episode with reward 0 and discount 0, as in composer. Composer stops the
control step at the first substep that warns; this loop finishes it (MuJoCo
has already reset the state), so only diverged steps can differ.
"""

from __future__ import annotations

import logging

import dm_env
import mujoco
from dm_control import composer
from dm_control.rl import control

__all__ = ["GraspEnvironment"]

_log = logging.getLogger(__name__)


class GraspEnvironment(composer.Environment):
    """A ``composer.Environment`` whose substeps skip dm_control's per-step wrappers.

    It also recompiles the model only when the episode needs another one: a
    task with a ``model_changed`` property (``GraspStability``: another
    subject's hand or another object) is recompiled after
    ``initialize_episode_mjcf`` only when that is true. composer's default
    recompiles on every reset (``recompile_mjcf_every_episode=True``), which
    costs tens of milliseconds for an unchanged model.
    """

    def __init__(self, task: composer.Task, *args, **kwargs) -> None:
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
                self._recompile_physics_and_update_observables()
        return super()._reset_attempt()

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

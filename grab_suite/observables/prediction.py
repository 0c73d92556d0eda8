"""Slip prediction by branching the simulation (thesis Sec. 3.9).

"Prediction of slip can be simply performed by saving the current simulation
state, stepping the simulation forward in time until slip is detected, then
reverting to the original state." Here the branch never touches the live
``MjData``: the full integration state (``mjSTATE_FULLPHYSICS`` and
``qacc_warmstart``, without which a restart is not bit-exact) is snapshot and
rolled out ``horizon`` steps with the current joint forces held and the
mocap wrist continuing along its trajectory. The per-segment contact
distances come back from MJCF ``distance`` sensors in ``sensordata``.

The fast path is ``mujoco.rollout`` (C++, threaded); ``reference_distances``
is the plain ``mj_step`` loop it is checked against, bit for bit.

Output: per segment, the normalised time to predicted slip in [0, 1]: the
first step (over ``horizon``) at which the detector's sliding-window crossing
frequency exceeds its threshold, or 1 if it never does within the horizon.
"""

from __future__ import annotations

import mujoco
import numpy as np
from mujoco import rollout

from grab_suite.observables.slip import SlipDetectorConfig

__all__ = ["SlipPredictor", "time_to_slip"]

_CONTROL_SPEC = (
    mujoco.mjtState.mjSTATE_CTRL
    | mujoco.mjtState.mjSTATE_MOCAP_POS
    | mujoco.mjtState.mjSTATE_MOCAP_QUAT
)
_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


def time_to_slip(distances: np.ndarray, config: SlipDetectorConfig) -> np.ndarray:
    """Normalised time to non-constant slip per segment.

    Args:
      distances: (H, N) contact distances over the branch (m).
      config: Detector window and threshold.

    Returns:
      (N,) in [0, 1]: first step whose trailing window (the samples so far,
      up to ``config.window_samples``) crosses zero faster than the
      threshold, divided by H; 1 when none does.
    """
    distances = np.asarray(distances, dtype=float)
    horizon = distances.shape[0]
    in_contact = distances < 0.0
    flips = (in_contact[1:] != in_contact[:-1]).astype(int)  # (H-1, N)
    cumulative = np.vstack(
        [np.zeros((1, distances.shape[1]), dtype=int), np.cumsum(flips, axis=0)]
    )  # crossings up to step t
    window = config.window_samples
    t = np.arange(horizon)
    start = np.maximum(0, t - window + 1)
    crossings = cumulative[t] - cumulative[start]
    span = np.maximum(t - start, 1)[:, None] * config.timestep
    slipping = crossings / span > config.frequency_threshold_hz
    first = np.where(slipping.any(axis=0), slipping.argmax(axis=0), horizon)
    return first / horizon


class SlipPredictor:
    """Predicts per-segment slip over a horizon by rolling the model out.

    Args:
      model: The compiled model (its ``distance`` sensors give the contact
        distances).
      sensor_ids: Ids of the N distance sensors, one per contact segment.
      horizon: Steps to roll out (physics timesteps).
      config: Detector window and threshold.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        sensor_ids: np.ndarray,
        *,
        horizon: int = 100,
        config: SlipDetectorConfig = SlipDetectorConfig(),
    ) -> None:
        if horizon < 2:
            raise ValueError(f"horizon must be at least 2 steps, got {horizon}")
        self._model = model
        self._config = config
        self._horizon = horizon
        self._sensor_ids = np.asarray(sensor_ids, dtype=int)
        self._columns = model.sensor_adr[self._sensor_ids]
        self._scratch = mujoco.MjData(model)
        self._state = np.empty(mujoco.mj_stateSize(model, _STATE_SPEC))
        ncontrol = mujoco.mj_stateSize(model, _CONTROL_SPEC)
        self._control = np.empty((1, horizon, ncontrol))
        self._out_state = np.empty((1, horizon, mujoco.mj_stateSize(model, _STATE_SPEC)))
        self._out_sensors = np.empty((1, horizon, model.nsensordata))

    @property
    def horizon(self) -> int:
        return self._horizon

    @property
    def sensor_ids(self) -> np.ndarray:
        """Ids of the distance sensors read, one per segment."""
        return self._sensor_ids.copy()

    def _controls(
        self, ctrl: np.ndarray, mocap_pos: np.ndarray, mocap_quat: np.ndarray
    ) -> np.ndarray:
        """(H, ncontrol) control rows in mjtState order: ctrl, mocap_pos, mocap_quat."""
        h, nu = self._horizon, self._model.nu
        mocap_pos = np.asarray(mocap_pos, dtype=float).reshape(h, -1)
        mocap_quat = np.asarray(mocap_quat, dtype=float).reshape(h, -1)
        return np.hstack(
            [np.broadcast_to(np.asarray(ctrl, dtype=float), (h, nu)), mocap_pos, mocap_quat]
        )

    def rollout_distances(
        self, data: mujoco.MjData, ctrl: np.ndarray, mocap_pos: np.ndarray, mocap_quat: np.ndarray
    ) -> np.ndarray:
        """Fast path: (H, N) distances from ``mujoco.rollout``; ``data`` is untouched.

        Args (keyword shapes): ctrl (nu,), held; mocap_pos [H] x nmocap x 3 and
        mocap_quat [H] x nmocap x 4, the mocap pose applied before each step.
        """
        mujoco.mj_getState(self._model, data, self._state, _STATE_SPEC)
        self._control[0] = self._controls(ctrl, mocap_pos, mocap_quat)
        rollout.rollout(
            self._model,
            self._scratch,
            self._state[None],
            self._control,
            control_spec=_CONTROL_SPEC,
            initial_warmstart=data.qacc_warmstart[None].copy(),
            state=self._out_state,
            sensordata=self._out_sensors,
        )
        return self._out_sensors[0][:, self._columns].copy()

    def reference_distances(
        self, data: mujoco.MjData, ctrl: np.ndarray, mocap_pos: np.ndarray, mocap_quat: np.ndarray
    ) -> np.ndarray:
        """Reference: the same branch with a Python loop of ``mj_step`` on a scratch copy."""
        scratch = mujoco.MjData(self._model)
        mujoco.mj_getState(self._model, data, self._state, _STATE_SPEC)
        mujoco.mj_setState(self._model, scratch, self._state, _STATE_SPEC)
        scratch.qacc_warmstart[:] = data.qacc_warmstart
        controls = self._controls(ctrl, mocap_pos, mocap_quat)
        out = np.empty((self._horizon, len(self._columns)))
        for k in range(self._horizon):
            mujoco.mj_setState(self._model, scratch, controls[k], _CONTROL_SPEC)
            mujoco.mj_step(self._model, scratch)
            out[k] = scratch.sensordata[self._columns]
        return out

    def predict(
        self, data: mujoco.MjData, ctrl: np.ndarray, mocap_pos: np.ndarray, mocap_quat: np.ndarray
    ) -> np.ndarray:
        """(N,) normalised time to predicted slip per segment (1 = none within H)."""
        return time_to_slip(self.rollout_distances(data, ctrl, mocap_pos, mocap_quat), self._config)

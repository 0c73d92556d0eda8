"""Slip and grasp-loss prediction by branching the simulation (thesis Sec. 3.9).

"Prediction of slip can be simply performed by saving the current simulation
state, stepping the simulation forward in time until slip is detected, then
reverting to the original state." Here the branch never touches the live
``MjData``: the full integration state (``mjSTATE_FULLPHYSICS`` and
``qacc_warmstart``, without which a restart is not bit-exact) is snapshot and
rolled out ``horizon`` steps with the current joint forces held and the
mocap wrist continuing along its trajectory.

The branch records ``sensordata``: row k holds the sensors of the state k
physics steps ahead (row 0 is the present; ``mujoco.rollout`` reads the
sensors of each step's start). With the wrist poses the live loop will apply
(``MocapWrist.future``) and the same joint forces, the branch is the live
simulation's future bit for bit.

A slip detector (``grab_suite.observables.slip``) reads the branch's rows
after the live simulation's recent past (``history``, complete rows of the
last physics steps), as if it kept running: the normalised time to predicted
slip of a segment is the first flagged row over ``horizon``, 1 when none is.

The fast path is ``mujoco.rollout`` (C++); ``reference_branch`` is the plain
``mj_step`` loop it is checked against, bit for bit.
"""

from __future__ import annotations

import mujoco
import numpy as np
from mujoco import rollout

from grab_suite.observables.contacts import SignalColumns
from grab_suite.observables.slip import Detector, first_flag, resolve_detector

__all__ = ["SlipPredictor", "grasp_motion", "time_to_loss", "time_to_slip"]

_CONTROL_SPEC = (
    mujoco.mjtState.mjSTATE_CTRL
    | mujoco.mjtState.mjSTATE_MOCAP_POS
    | mujoco.mjtState.mjSTATE_MOCAP_QUAT
)
_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


def time_to_slip(
    rows: np.ndarray,
    columns: SignalColumns,
    detector: str | Detector,
    history: np.ndarray | None = None,
) -> np.ndarray:
    """(N,) normalised time to the first detected slip per segment, 1 if none.

    Args:
      rows: (H, nsensordata) branch rows, row 0 the present.
      columns: Where the detector's inputs are in a row.
      detector: A detector or its name.
      history: (L, nsensordata) complete rows of the live past, oldest first;
        only the last ``detector.history_samples`` are read.
    """
    detector = resolve_detector(detector)
    rows = np.atleast_2d(rows)
    past = 0
    if history is not None and detector.history_samples:
        past = min(len(history), detector.history_samples)
        if past:
            rows = np.vstack([history[-past:], rows])
    return first_flag(detector.flags(columns.signals(rows)), len(rows) - past)


def grasp_motion(
    relative_pos: np.ndarray,
    relative_quat: np.ndarray,
    initial_pos: np.ndarray,
    initial_quat: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(H,) displacement (m) and rotation (rad) of the object relative to the wrist since the start.

    Args:
      relative_pos: (H, 3) the object's position in the wrist frame.
      relative_quat: (H, 4) its orientation relative to the wrist (w, x, y, z).
      initial_pos, initial_quat: The same at the episode's start.
    """
    relative_pos = np.atleast_2d(relative_pos)
    displacement = np.linalg.norm(relative_pos - initial_pos, axis=1)
    dot = np.abs(np.atleast_2d(relative_quat) @ np.asarray(initial_quat, dtype=float))
    return displacement, 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def time_to_loss(
    relative_pos: np.ndarray,
    relative_quat: np.ndarray,
    initial_pos: np.ndarray,
    initial_quat: np.ndarray,
    max_displacement: float,
    max_rotation_rad: float,
) -> float:
    """Normalised time to the first branch row where the grasp counts as lost, 1 if none.

    Args: those of ``grasp_motion``, and the grasp-loss thresholds
    (``GraspLoss``): lost once the object moved or turned more.
    """
    displacement, rotation = grasp_motion(relative_pos, relative_quat, initial_pos, initial_quat)
    lost = (displacement > max_displacement) | (rotation > max_rotation_rad)
    return float(lost.argmax() / len(lost)) if lost.any() else 1.0


class SlipPredictor:
    """Predicts per-segment slip over a horizon by rolling the model out.

    Args:
      model: The compiled model.
      columns: Where the segments' sensors are in its ``sensordata``.
      horizon: Steps to roll out (physics timesteps).
      detector: The slip detector applied to the branch (or its name).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        columns: SignalColumns,
        *,
        horizon: int = 100,
        detector: str | Detector = "thesis",
    ) -> None:
        if horizon < 2:
            raise ValueError(f"horizon must be at least 2 steps, got {horizon}")
        self._model = model
        self._detector = resolve_detector(detector)
        self._horizon = horizon
        self._columns = columns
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
    def detector(self) -> Detector:
        return self._detector

    @property
    def columns(self) -> SignalColumns:
        """Where the segments' sensors are in ``sensordata``."""
        return self._columns

    @property
    def sensor_ids(self) -> np.ndarray:
        """``sensordata`` columns of the distance sensors, one per segment."""
        return self._columns.distance.copy()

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

    def branch(
        self, data: mujoco.MjData, ctrl: np.ndarray, mocap_pos: np.ndarray, mocap_quat: np.ndarray
    ) -> np.ndarray:
        """Fast path: (H, nsensordata) rows from ``mujoco.rollout``; ``data`` is untouched.

        Args (shapes): ctrl (nu,), held; mocap_pos [H] x nmocap x 3 and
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
        return self._out_sensors[0].copy()

    def reference_branch(
        self, data: mujoco.MjData, ctrl: np.ndarray, mocap_pos: np.ndarray, mocap_quat: np.ndarray
    ) -> np.ndarray:
        """Reference: the same branch with a Python loop of ``mj_step`` on a scratch copy."""
        scratch = mujoco.MjData(self._model)
        mujoco.mj_getState(self._model, data, self._state, _STATE_SPEC)
        mujoco.mj_setState(self._model, scratch, self._state, _STATE_SPEC)
        scratch.qacc_warmstart[:] = data.qacc_warmstart
        controls = self._controls(ctrl, mocap_pos, mocap_quat)
        out = np.empty((self._horizon, self._model.nsensordata))
        for k in range(self._horizon):
            mujoco.mj_setState(self._model, scratch, controls[k], _CONTROL_SPEC)
            mujoco.mj_step(self._model, scratch)
            out[k] = scratch.sensordata
        return out

    def rollout_distances(
        self, data: mujoco.MjData, ctrl: np.ndarray, mocap_pos: np.ndarray, mocap_quat: np.ndarray
    ) -> np.ndarray:
        """(H, N) contact distances of the branch (row 0: the present)."""
        return self.branch(data, ctrl, mocap_pos, mocap_quat)[:, self._columns.distance]

    def reference_distances(
        self, data: mujoco.MjData, ctrl: np.ndarray, mocap_pos: np.ndarray, mocap_quat: np.ndarray
    ) -> np.ndarray:
        """``rollout_distances`` by the reference loop."""
        return self.reference_branch(data, ctrl, mocap_pos, mocap_quat)[:, self._columns.distance]

    def predict(
        self,
        data: mujoco.MjData,
        ctrl: np.ndarray,
        mocap_pos: np.ndarray,
        mocap_quat: np.ndarray,
        history: np.ndarray | None = None,
    ) -> np.ndarray:
        """(N,) normalised time to predicted slip per segment (1 = none within H)."""
        rows = self.branch(data, ctrl, mocap_pos, mocap_quat)
        return time_to_slip(rows, self._columns, self._detector, history)

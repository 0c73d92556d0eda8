"""Slip prediction: the branch is the live simulation's future, bit for bit.

The rollout fast path equals the mj_step reference, and both equal what the
live environment then does under the same constant action. The tasks here
predict with the ``exact`` preset (a full branch at every control step); the
cheaper presets are tested in test_prediction_schedule.py.
"""

import mujoco
import numpy as np
import pytest

from grab_suite import suite
from grab_suite.observables import SlipDetectorConfig
from grab_suite.observables.contacts import SignalColumns
from grab_suite.observables.prediction import (
    SlipPredictor,
    grasp_motion,
    time_to_loss,
    time_to_slip,
)

HORIZON = 60


@pytest.fixture(scope="module")
def scene():
    """The sphere_medium task after a few steps: a transferred grasp in motion."""
    env = suite.load(
        "sphere_medium",
        "stabilize_constant",
        task_kwargs={"random": 0, "slip_horizon": HORIZON, "slip_prediction": "exact"},
    )
    env.reset()
    for _ in range(2):  # a warm start that is not zero
        env.step(env.task.initial_joint_forces)
    predictor = env.task.slip_predictor
    return env.physics, predictor.columns, env


def _mocap(n, start):
    t = np.arange(1, n + 1)[:, None] * 0.001
    pos = start + np.hstack([0.2 * t, 0 * t, 0.5 * t**2])  # a lift, 1 m/s^2
    quat = np.tile([1.0, 0, 0, 0], (n, 1))
    return pos[:, None, :], quat[:, None, :]


def test_fast_path_equals_reference_exactly(scene):
    physics, columns, _episode = scene
    model, data = physics.model.ptr, physics.data.ptr
    predictor = SlipPredictor(model, columns, horizon=HORIZON)
    pos, quat = _mocap(HORIZON, data.mocap_pos[0].copy())
    ctrl = np.array(data.ctrl)
    fast = predictor.rollout_distances(data, ctrl, pos, quat)
    reference = predictor.reference_distances(data, ctrl, pos, quat)
    np.testing.assert_array_equal(fast, reference)
    assert np.any(fast < 0)  # the grasp is in contact
    rows = predictor.reference_branch(data, ctrl, pos, quat)
    np.testing.assert_array_equal(predictor.branch(data, ctrl, pos, quat), rows)
    prediction = predictor.predict(data, ctrl, pos, quat)
    np.testing.assert_array_equal(prediction, time_to_slip(rows, columns, SlipDetectorConfig()))
    assert prediction.shape == (15,) and np.all((0 <= prediction) & (prediction <= 1))


def test_prediction_leaves_the_live_simulation_untouched(scene):
    physics, columns, _ = scene
    model = physics.model.ptr
    twin = physics.copy(share_model=True)
    predictor = SlipPredictor(model, columns, horizon=HORIZON)
    pos, quat = _mocap(HORIZON, physics.data.mocap_pos[0].copy())
    for k in range(30):
        if k % 5 == 0:
            predictor.predict(physics.data.ptr, np.array(physics.data.ctrl), pos, quat)
        physics.step()
        twin.step()
    for field in ("qpos", "qvel", "qacc_warmstart", "act", "sensordata"):
        np.testing.assert_array_equal(getattr(physics.data, field), getattr(twin.data, field))


def _columns(n):
    """Columns of a made-up row layout: n distances, n contact sensors (10 values), the
    segments' positions, quaternions, linear and angular velocities, then the object's
    position, linear and angular velocity; friction 1."""
    contact = n + 10 * np.arange(n)
    start = 11 * n
    pos, quat, linvel, angvel = (
        start + 3 * np.arange(n),
        start + 3 * n + 4 * np.arange(n),
        start + 7 * n + 3 * np.arange(n),
        start + 10 * n + 3 * np.arange(n),
    )
    obj = start + 13 * n
    columns = SignalColumns(
        np.arange(n), contact, pos, quat, np.ones(n), linvel, angvel, obj, obj + 3, obj + 6
    )
    return columns, obj + 9


def test_time_to_slip_from_constructed_distances():
    config = SlipDetectorConfig(window_s=0.01, frequency_threshold_hz=200.0, timestep=0.001)
    columns, width = _columns(3)
    rows = np.zeros((50, width))
    rows[:, columns.segment_quat] = 1.0  # identity quaternions
    d = np.full((50, 3), -1e-4)
    d[20::2, 0] = 1e-5  # segment 0 starts chattering at step 20
    d[:, 2] = 1e-3  # segment 2 never touches
    rows[:, :3] = d
    result = time_to_slip(rows, columns, config)
    # the crossings at steps 20 and 21 are 2 in the 9 ms the window spans: 222 Hz
    assert result[0] == 21 / 50
    assert result[1] == 1.0 and result[2] == 1.0
    # a branch from step 21 on: with the live past it flags its first row; without,
    # its window is only as long as the branch so far: the crossing at its row 1
    # is 1 in 1 ms (1000 Hz)
    history, branch = rows[:21], rows[21:]
    assert time_to_slip(branch, columns, config, history)[0] == 0.0
    assert time_to_slip(branch, columns, config)[0] == 1 / 29


def test_time_to_loss_uses_the_grasp_loss_thresholds():
    pos = np.zeros((10, 3))
    pos[6:, 0] = 0.021  # moved 2.1 cm from step 6 on
    quat = np.tile([1.0, 0, 0, 0], (10, 1))
    angle = np.radians(31.0)
    quat[8:] = [np.cos(angle / 2), 0, 0, np.sin(angle / 2)]  # turned 31 deg from step 8 on
    displacement, rotation = grasp_motion(pos, quat, np.zeros(3), quat[0])
    np.testing.assert_allclose(displacement[[0, 6]], [0.0, 0.021])
    np.testing.assert_allclose(np.degrees(rotation[[0, 9]]), [0.0, 31.0])
    assert time_to_loss(pos, quat, np.zeros(3), quat[0], 0.02, np.radians(30)) == 0.6
    assert time_to_loss(pos, quat, np.zeros(3), quat[0], 0.03, np.radians(30)) == 0.8
    assert time_to_loss(pos, quat, np.zeros(3), quat[0], 0.03, np.radians(40)) == 1.0


def test_bad_horizon(scene):
    physics, columns, _ = scene
    with pytest.raises(ValueError, match="horizon"):
        SlipPredictor(physics.model.ptr, columns, horizon=1)


def test_branch_is_the_live_future_bit_for_bit():
    """The branch's rows are the rows the live environment then records, bit for bit.

    The live simulation goes on under the same constant action; its complete
    sensor rows (``record_substeps``) over the horizon equal the branch's,
    the contact distances and every other sensor.
    """
    env = suite.load(
        "sphere_medium",
        "stabilize_constant",
        task_kwargs={"random": 0, "slip_horizon": HORIZON, "slip_prediction": "exact"},
    )
    task = env.task
    task.record_substeps(True)
    env.reset()
    action = task.initial_joint_forces
    for _ in range(3):
        env.step(action)
    physics = env.physics
    start = len(task.substep_record().sensordata)  # the present state's row
    assert start == round(physics.data.time / physics.timestep())
    pos, quat = task.wrist.future(HORIZON)
    branch = task.slip_predictor.branch(
        physics.data.ptr, np.array(physics.data.ctrl), pos[:, None], quat[:, None]
    )
    while len(task.substep_record().sensordata) < start + HORIZON:
        assert not env.step(action).last()
    live = task.substep_record().sensordata[start : start + HORIZON]
    columns = task.slip_predictor.columns
    assert np.any(live[:, columns.distance] < 0)  # in contact
    np.testing.assert_array_equal(branch[:, columns.distance], live[:, columns.distance])
    np.testing.assert_array_equal(branch, live)
    # the task's own prediction reads that branch
    outlook = task.slip_outlook(physics)
    assert outlook.rows.shape == (HORIZON, physics.model.nsensordata)


def test_warmstart_matters():
    """Without qacc_warmstart the branch is not bit-exact in general (why it is snapshot)."""
    env = suite.load(
        "sphere_medium",
        "stabilize_constant",
        task_kwargs={"random": 3, "slip_horizon": HORIZON, "slip_prediction": "exact"},
    )
    env.reset()
    differs = []
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    inputs = (
        mujoco.mjtState.mjSTATE_CTRL
        | mujoco.mjtState.mjSTATE_MOCAP_POS
        | mujoco.mjtState.mjSTATE_MOCAP_QUAT
    )
    for _ in range(6):
        timestep = env.step(env.task.initial_joint_forces)
        model, data = env.physics.model.ptr, env.physics.data.ptr
        predictor = env.task.slip_predictor
        pos, quat = env.task.wrist.future(HORIZON)
        ctrl = np.array(data.ctrl)
        exact = predictor.rollout_distances(data, ctrl, pos[:, None], quat[:, None])
        cold = mujoco.MjData(model)
        state = np.empty(mujoco.mj_stateSize(model, spec))
        mujoco.mj_getState(model, data, state, spec)
        mujoco.mj_setState(model, cold, state, spec)
        user = np.empty(mujoco.mj_stateSize(model, inputs))
        mujoco.mj_getState(model, data, user, inputs)
        mujoco.mj_setState(model, cold, user, inputs)  # qacc_warmstart left at zero
        without = SlipPredictor(model, predictor.columns, horizon=HORIZON).rollout_distances(
            cold, ctrl, pos[:, None], quat[:, None]
        )
        differs.append(not np.array_equal(exact, without))
        if timestep.last():
            break
    assert any(differs)


def test_legacy_branch_runs_the_wrist_one_step_ahead():
    """``slip_branch='legacy'`` (the shipped policy's inputs): poses one step ahead, no past."""
    outlooks = {}
    for mode in ("exact", "legacy"):
        env = suite.load(
            "sphere_medium",
            "stabilize_constant",
            task_kwargs={
                "random": 0,
                "slip_horizon": HORIZON,
                "slip_branch": mode,
                "slip_prediction": "exact",
            },
        )
        task = env.task
        env.reset()
        for _ in range(3):
            env.step(task.initial_joint_forces)
        physics = env.physics
        pos, quat = task.wrist.future(HORIZON + 1)
        ahead = task.slip_predictor.branch(
            physics.data.ptr, np.array(physics.data.ctrl), pos[1:, None], quat[1:, None]
        )
        outlooks[mode] = task.slip_outlook(physics)
        if mode == "legacy":
            np.testing.assert_array_equal(outlooks[mode].rows, ahead)
            # the detector reads the branch alone, without the live past
            expected = time_to_slip(ahead, task.slip_predictor.columns, "thesis")
            np.testing.assert_array_equal(outlooks[mode].time_to_slip, expected)
    assert not np.array_equal(outlooks["exact"].rows, outlooks["legacy"].rows)
    with pytest.raises(ValueError, match="slip_branch"):
        suite.load("sphere_medium", "stabilize_constant", task_kwargs={"slip_branch": "ahead"})

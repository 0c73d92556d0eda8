"""Slip prediction: the rollout fast path equals the mj_step reference bit for bit."""

import mujoco
import numpy as np
import pytest

from grab_suite import suite
from grab_suite.observables import SlipDetectorConfig
from grab_suite.observables.prediction import SlipPredictor, time_to_slip

HORIZON = 60


@pytest.fixture(scope="module")
def scene():
    """The sphere_medium task after a few steps: a transferred grasp in motion."""
    env = suite.load(
        "sphere_medium", "stabilize_constant", task_kwargs={"random": 0, "slip_horizon": HORIZON}
    )
    env.reset()
    for _ in range(2):  # a warm start that is not zero
        env.step(env.task.initial_joint_forces)
    predictor = env.task.slip_predictor
    return env.physics, predictor.sensor_ids, env


def _mocap(n, start):
    t = np.arange(1, n + 1)[:, None] * 0.001
    pos = start + np.hstack([0.2 * t, 0 * t, 0.5 * t**2])  # a lift, 1 m/s^2
    quat = np.tile([1.0, 0, 0, 0], (n, 1))
    return pos[:, None, :], quat[:, None, :]


def test_fast_path_equals_reference_exactly(scene):
    physics, ids, _episode = scene
    model, data = physics.model.ptr, physics.data.ptr
    predictor = SlipPredictor(model, ids, horizon=HORIZON)
    pos, quat = _mocap(HORIZON, data.mocap_pos[0].copy())
    ctrl = np.array(data.ctrl)
    fast = predictor.rollout_distances(data, ctrl, pos, quat)
    reference = predictor.reference_distances(data, ctrl, pos, quat)
    np.testing.assert_array_equal(fast, reference)
    assert np.any(fast < 0)  # the grasp is in contact
    prediction = predictor.predict(data, ctrl, pos, quat)
    np.testing.assert_array_equal(prediction, time_to_slip(reference, SlipDetectorConfig()))
    assert prediction.shape == (15,) and np.all((0 <= prediction) & (prediction <= 1))


def test_prediction_leaves_the_live_simulation_untouched(scene):
    physics, ids, _ = scene
    model = physics.model.ptr
    twin = physics.copy(share_model=True)
    predictor = SlipPredictor(model, ids, horizon=HORIZON)
    pos, quat = _mocap(HORIZON, physics.data.mocap_pos[0].copy())
    for k in range(30):
        if k % 5 == 0:
            predictor.predict(physics.data.ptr, np.array(physics.data.ctrl), pos, quat)
        physics.step()
        twin.step()
    for field in ("qpos", "qvel", "qacc_warmstart", "act", "sensordata"):
        np.testing.assert_array_equal(getattr(physics.data, field), getattr(twin.data, field))


def test_time_to_slip_from_constructed_distances():
    config = SlipDetectorConfig(window_s=0.01, frequency_threshold_hz=200.0, timestep=0.001)
    d = np.full((50, 3), -1e-4)
    d[20::2, 0] = 1e-5  # segment 0 starts chattering at step 20
    d[:, 2] = 1e-3  # segment 2 never touches
    result = time_to_slip(d, config)
    assert 20 / 50 <= result[0] <= 24 / 50
    assert result[1] == 1.0 and result[2] == 1.0


def test_bad_horizon(scene):
    physics, ids, _ = scene
    with pytest.raises(ValueError, match="horizon"):
        SlipPredictor(physics.model.ptr, ids, horizon=1)


def test_warmstart_matters():
    """Without qacc_warmstart the branch is not bit-exact in general (why it is snapshot)."""
    env = suite.load(
        "sphere_medium", "stabilize_constant", task_kwargs={"random": 3, "slip_horizon": HORIZON}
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
        without = SlipPredictor(model, predictor.sensor_ids, horizon=HORIZON).rollout_distances(
            cold, ctrl, pos[:, None], quat[:, None]
        )
        differs.append(not np.array_equal(exact, without))
        if timestep.last():
            break
    assert any(differs)

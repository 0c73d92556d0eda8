"""Slip prediction: the rollout fast path equals the mj_step reference bit for bit."""

import mujoco
import numpy as np
import pytest
from dm_control import mjcf

from grab_suite import physics_defaults
from grab_suite.data import load_episodes
from grab_suite.entities import CapsuleHand, GraspArena, make_prop
from grab_suite.observables import SlipDetectorConfig
from grab_suite.observables.prediction import SlipPredictor, time_to_slip

HORIZON = 60


@pytest.fixture(scope="module")
def scene():
    """A transferred grasp: hand welded to a mocap target, object free, distance sensors."""
    episode = next(e for e in load_episodes(objects=["sphere_medium"]) if e.transferred)
    hand, prop, arena = CapsuleHand(episode.skeleton), make_prop("sphere_medium"), GraspArena()
    arena.add_free_entity(hand)
    arena.add_free_entity(prop)
    target = arena.mjcf_model.worldbody.add("body", name="target", mocap=True)
    arena.mjcf_model.equality.add(
        "weld", body1=target, body2=hand.root_body, relpose=[0, 0, 0, 1, 0, 0, 0]
    )
    sensors = [
        arena.mjcf_model.sensor.add("distance", geom1=g, geom2=prop.geom, cutoff=0.01)
        for g in hand.contact_geoms
    ]
    physics_defaults.configure(arena.mjcf_model)
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    physics.bind(target).mocap_pos = [0, 0, 0.3]
    hand.set_pose(physics, position=[0, 0, 0.3])
    physics.bind(hand.joints).qpos = episode.corrected_qpos
    prop.set_pose(
        physics, position=np.array([0, 0, 0.3]) + episode.object_pos, quaternion=episode.object_quat
    )
    physics.bind(hand.actuators).ctrl = episode.initial_joint_forces
    for _ in range(20):  # a warm start that is not zero
        physics.step()
    ids = np.array([physics.bind(s).element_id for s in sensors])
    return physics, ids, episode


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


def test_warmstart_matters(scene):
    """Without qacc_warmstart the branch is not bit-exact (why it is snapshot)."""
    physics, ids, _ = scene
    model, data = physics.model.ptr, physics.data.ptr
    predictor = SlipPredictor(model, ids, horizon=HORIZON)
    pos, quat = _mocap(HORIZON, data.mocap_pos[0].copy())
    ctrl = np.array(data.ctrl)
    exact = predictor.rollout_distances(data, ctrl, pos, quat)
    cold = mujoco.MjData(model)
    state = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(model, data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_setState(model, cold, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_setState(
        model,
        cold,
        np.concatenate([ctrl, data.mocap_pos.ravel(), data.mocap_quat.ravel()]),
        mujoco.mjtState.mjSTATE_CTRL
        | mujoco.mjtState.mjSTATE_MOCAP_POS
        | mujoco.mjtState.mjSTATE_MOCAP_QUAT,
    )
    cold_predictor = SlipPredictor(model, ids, horizon=HORIZON)
    without = cold_predictor.rollout_distances(cold, ctrl, pos, quat)
    assert not np.array_equal(exact, without)

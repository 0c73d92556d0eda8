"""The distilled slip predictor: features, the file format, training, and its use in a task."""

import dataclasses
import types

import mujoco
import numpy as np
import pytest

from grab_suite import suite
from grab_suite.analysis.distillation import DistillationData, collect_samples, train_distilled
from grab_suite.observables import PREDICTION_PRESETS, PredictionConfig
from grab_suite.observables.distilled import (
    FEATURE_VERSION,
    DistilledPredictor,
    branch_features,
    features_of,
    load_distilled,
)
from grab_suite.observables.prediction import DISTILLED_FILE

# One segment: contact 0-9 (found, force, pos, normal), distance 10, segment pos 11,
# linvel 14, angvel 17; the object's pos 20, linvel 23, angvel 26.
COLUMNS = types.SimpleNamespace(
    contact=np.array([0]),
    distance=np.array([10]),
    segment_pos=np.array([11]),
    segment_linvel=np.array([14]),
    segment_angvel=np.array([17]),
    object_pos=20,
    object_linvel=23,
    object_angvel=26,
)


def _poses(horizon, displacement, angle):
    """A wrist at 90 deg about z moving ``displacement`` (its own frame) and turning about x."""
    q0 = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    rotation = np.empty(9)
    mujoco.mju_quat2Mat(rotation, q0)
    rotation = rotation.reshape(3, 3)
    s = np.linspace(0.0, 1.0, horizon)[:, None]
    pos = np.array([0.1, 0.2, 0.3]) + s * (rotation @ displacement)
    quat = np.empty((horizon, 4))
    for k, fraction in enumerate(s[:, 0]):
        turn = np.array([np.cos(angle * fraction / 2), np.sin(angle * fraction / 2), 0.0, 0.0])
        mujoco.mju_mulQuat(quat[k], q0, turn)
    return pos[:, None, :], quat[:, None, :]


def test_features_are_relative_to_the_object_in_the_present_wrist_frame():
    # The wrist is turned 90 deg about z: world +y is its +x, world -x its +y.
    row = np.zeros(29)
    row[0] = 1.0  # in contact
    row[1:4] = [2.0, 0.5, -0.5]  # force, in the contact frame: kept as it is
    row[4:7] = [1.0, 1.0, 1.0]  # the contact point, world
    row[7:10] = [0.0, 1.0, 0.0]  # the normal, world +y
    row[10] = -0.001
    row[11:14] = [1.0, 1.0, 0.0]  # the segment
    row[14:17] = [0.0, 0.3, 0.0]  # its velocity
    row[17:20] = [0.0, 0.0, 2.0]
    row[20:23] = [1.0, 0.0, 0.0]  # the object
    row[23:26] = [0.0, 0.1, 0.0]
    row[26:29] = [0.0, 0.0, 0.5]
    history = np.zeros((2, 29))
    history[:, 10] = [0.004, 0.002]
    pos, quat = _poses(100, np.array([0.02, 0.0, -0.01]), 0.3)
    f = branch_features(row, np.array([1.5, -2.0]), pos, quat, history, COLUMNS)
    assert f.shape == (20 + 6 + 4 + 2 + 5 * 6,)
    segment = f[:20]
    np.testing.assert_allclose(segment[0:4], [1.0, 2.0, 0.5, -0.5])
    np.testing.assert_allclose(segment[4:7], [1.0, 0.0, 0.0], atol=1e-12)  # normal: wrist +x
    np.testing.assert_allclose(segment[7:10], [0.0, 0.0, 1.0], atol=1e-12)  # point - segment
    assert segment[10] == -0.001
    np.testing.assert_allclose(segment[11:14], [1.0, 0.0, 0.0], atol=1e-12)  # segment - object
    np.testing.assert_allclose(segment[14:17], [0.2, 0.0, 0.0], atol=1e-12)  # relative velocity
    np.testing.assert_allclose(segment[17:20], [0.0, 0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(f[20:26], [0.1, 0.0, 0.0, 0.0, 0.0, 0.5], atol=1e-12)
    # Lags 1, 2 read the past; 5 and 10 steps back are not there yet: the present.
    np.testing.assert_array_equal(f[26:30], [0.002, 0.004, -0.001, -0.001])
    np.testing.assert_array_equal(f[30:32], [1.5, -2.0])
    ahead = f[32:].reshape(5, 2, 3)
    # The last point: the whole displacement and the whole turn, about the wrist's x.
    np.testing.assert_allclose(ahead[-1, 0], [0.02, 0.0, -0.01], atol=1e-12)
    np.testing.assert_allclose(ahead[-1, 1], [0.3, 0.0, 0.0], atol=1e-12)
    # Halfway (step 49 of 0..99): 49/99 of both.
    np.testing.assert_allclose(ahead[2, 0], 49 / 99 * np.array([0.02, 0.0, -0.01]), atol=1e-12)
    np.testing.assert_allclose(ahead[2, 1], [0.3 * 49 / 99, 0.0, 0.0], atol=1e-12)
    row[0] = 0.0  # no contact: no contact point
    assert not branch_features(row, np.zeros(2), pos, quat, None, COLUMNS)[7:10].any()


def _predictor(n_features=3, n=2, hidden=4, seed=0):
    rng = np.random.default_rng(seed)
    return DistilledPredictor(
        mean=rng.normal(size=n_features),
        scale=np.ones(n_features),
        weights=(rng.normal(size=(n_features, hidden)), rng.normal(size=(hidden, 2 * n))),
        biases=(np.zeros(hidden), np.zeros(2 * n)),
        n_segments=n,
        nsensordata=10,
        nu=20,
        horizon=100,
        detector="thesis",
    )


def test_a_predictor_survives_its_file_and_predicts_as_its_layers_say(tmp_path):
    predictor = _predictor()
    path = predictor.save(tmp_path / "p.npz")
    loaded = load_distilled(path)
    x = np.array([0.3, -1.0, 2.0])
    np.testing.assert_array_equal(loaded.predict(x), predictor.predict(x))
    hidden = np.tanh((x - predictor.mean) @ predictor.weights[0])
    out = hidden @ predictor.weights[1]
    expected = np.where(out[:2] > 0, np.minimum(1 / (1 + np.exp(-out[2:])), 0.99), 1.0)
    np.testing.assert_allclose(loaded.predict(x), expected)


def test_bad_predictor_files_are_refused_by_name(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_distilled(tmp_path / "missing.npz")
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(ValueError, match="corrupt.npz"):
        load_distilled(corrupt)
    partial = tmp_path / "partial.npz"
    np.savez(partial, version=np.array(FEATURE_VERSION), mean=np.zeros(3))
    with pytest.raises(ValueError, match="partial.npz: not a distilled slip predictor"):
        load_distilled(partial)
    old = tmp_path / "old.npz"
    _predictor().save(old)
    with np.load(old) as f:
        arrays = dict(f)
    np.savez(old, **{**arrays, "version": np.array(FEATURE_VERSION + 1)})
    with pytest.raises(ValueError, match="feature version"):
        load_distilled(old)
    broken = _predictor()
    bad = dataclasses.replace(broken, weights=(broken.weights[0], broken.weights[1][:3]))
    with pytest.raises(ValueError, match="do not chain"):
        load_distilled(bad.save(tmp_path / "shapes.npz"))
    nan = dataclasses.replace(broken, mean=np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="NaN"):
        load_distilled(nan.save(tmp_path / "nan.npz"))


def test_training_learns_a_rule_it_can_be_taught():
    # Segment 0 slips when feature 0 is positive, at a time that grows with feature 1.
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4000, 4)).astype(np.float32)
    slips = x[:, 0] > 0
    time = np.where(slips, 0.2 + 0.3 / (1 + np.exp(-x[:, 1])), 1.0)
    data = DistillationData(
        features=x,
        times=np.stack([time, np.ones(len(x))], axis=1).astype(np.float32),
        episode_ids=np.array(["e"] * len(x)),
        nsensordata=10,
        nu=20,
        horizon=100,
        detector="thesis",
    )
    predictor, losses = train_distilled(data, hidden=16, epochs=40, progress=False)
    again, _ = train_distilled(data, hidden=16, epochs=40, progress=False)
    np.testing.assert_array_equal(again.weights[0], predictor.weights[0])  # seeded
    assert losses[-1] < 0.5 * losses[0]
    test = rng.normal(size=(500, 4))
    predicted = np.array([predictor.predict(row) for row in test])
    assert np.mean((predicted[:, 0] < 1.0) == (test[:, 0] > 0)) > 0.97
    assert np.all(predicted[:, 1] == 1.0)  # never slips
    both = (predicted[:, 0] < 1.0) & (test[:, 0] > 0)
    truth = 0.2 + 0.3 / (1 + np.exp(-test[both, 1]))
    assert np.mean(np.abs(predicted[both, 0] - truth)) < 0.03


def test_a_learned_prediction_config_is_checked():
    with pytest.raises(ValueError, match="learned must be a file path"):
        PredictionConfig("x", learned=3)
    with pytest.raises(ValueError, match="no branch"):
        PredictionConfig("x", learned="a.npz", timestep_factor=2)
    assert not PredictionConfig("x", learned="a.npz").exact


@pytest.mark.slow
def test_samples_pair_each_contact_state_with_its_exact_times():
    from grab_suite.transfer import usable_episodes

    episodes = usable_episodes(split="train")[:2]
    data = collect_samples(episodes, controllers=("baseline",), progress=False)
    assert data.features.shape[0] == data.times.shape[0] > 10
    assert set(data.episode_ids) <= {e.id for e in episodes}
    assert data.times.shape[1] == 15 and ((data.times >= 0) & (data.times <= 1)).all()
    assert (data.times < 1).any()  # the baseline's grasps slip
    env = suite.load(
        episodes[0].object_name,
        "stabilize_exponential",
        task_kwargs={"episodes": episodes[:1], "action_mode": "residual", "random": 0},
    )
    assert data.nsensordata == env.physics.model.nsensordata
    assert data.horizon == env.task.config.slip_horizon


@pytest.mark.skipif(not DISTILLED_FILE.exists(), reason="no shipped distilled predictor")
def test_the_distilled_preset_predicts_with_the_shipped_network():
    predictor = load_distilled(DISTILLED_FILE)
    env = suite.load(
        "all",
        "stabilize_exponential",
        task_kwargs={"random": 1, "slip_prediction": "distilled", "split": "test"},
    )
    timestep = env.reset()
    key = next(k for k in timestep.observation if k.endswith("slip_prediction"))
    touching = 0
    for _ in range(30):
        inputs = env.task.branch_inputs(env.physics)
        columns = env.task.slip_predictor.columns
        expected = np.ones(15)
        if (np.asarray(inputs.data.sensordata)[columns.distance] < 0).any():
            touching += 1
            expected = predictor.predict(features_of(inputs, columns))
        np.testing.assert_array_equal(timestep.observation[key], expected)
        if timestep.last():
            break
        timestep = env.step(env.task.baseline_action)
    assert touching > 0
    assert env.task.slip_predictor is not None and PREDICTION_PRESETS["distilled"].learned


@pytest.mark.skipif(not DISTILLED_FILE.exists(), reason="no shipped distilled predictor")
def test_the_distilled_preset_refuses_what_it_cannot_predict():
    # Both are found when the environment compiles its model and reads a first observation.
    with pytest.raises(ValueError, match="loss_prediction observable needs a branching preset"):
        suite.load(
            "cube_medium",
            "stabilize_exponential",
            task_kwargs={"slip_prediction": "distilled", "observation_settings": "full_plus"},
        )
    with pytest.raises(ValueError, match=r"horizon 50 \(trained on 100\)"):
        suite.load(
            "cube_medium",
            "stabilize_exponential",
            task_kwargs={"slip_prediction": "distilled", "slip_horizon": 50},
        )

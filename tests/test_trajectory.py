"""Tests of grab_suite.data.trajectory against analytic wrist trajectories.

The reference motion is a minimum-jerk reach of REACH_DISTANCE over
REACH_DURATION plus a minimum-jerk rotation of ROTATION_ANGLE about a fixed
axis, sampled at GRAB's 120 Hz over CLIP_DURATION, with seeded Gaussian
"mocap wobble". Recovery bounds were set from measurements on seeds 0-4
(quoted beside each bound) plus a margin; the tests use seed 0.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from grab_suite.data.trajectory import (
    POSITION_SMOOTHING,
    QUATERNION_SMOOTHING,
    WristTrajectory,
    unflip_quaternions,
)

# GRAB's motion-capture frame rate, thesis Sec. 3.8.
GRAB_RATE_HZ = 120.0
# Physics timestep, thesis Sec. 3.4.5 and 3.11.
PHYSICS_DT = 0.001

# The test motion (chosen for these tests, a typical grasp-approach scale).
CLIP_DURATION = 2.0  # s
REACH_START = 0.25  # s
REACH_DURATION = 1.5  # s
REACH_DISTANCE = 0.3  # m
REACH_DIRECTION = np.array([0.6, -0.48, 0.64]) / np.linalg.norm([0.6, -0.48, 0.64])
START_POSITION = np.array([0.1, -0.2, 0.9])  # m
ROTATION_AXIS = np.array([0.2, 0.9, -0.4]) / np.linalg.norm([0.2, 0.9, -0.4])
ROTATION_ANGLE = np.deg2rad(60.0)
START_ORIENTATION = Rotation.from_euler("xyz", [20.0, -35.0, 110.0], degrees=True)

# Mocap wobble added to the samples (chosen for these tests).
POSITION_NOISE = 0.5e-3  # m, std per axis
ORIENTATION_NOISE = np.deg2rad(0.2)  # rad, std of each rotation-vector component

# Peak acceleration of a minimum-jerk profile of distance D over time T is
# 10 / sqrt(3) * D / T^2 (at tau = (3 - sqrt(3)) / 6).
MIN_JERK_PEAK_ACCELERATION_FACTOR = 10.0 / np.sqrt(3.0)


def _minimum_jerk(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimum-jerk fraction s(t) in [0, 1] and its first two time derivatives."""
    tau = np.clip((t - REACH_START) / REACH_DURATION, 0.0, 1.0)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    sd = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / REACH_DURATION
    sdd = (60 * tau - 180 * tau**2 + 120 * tau**3) / REACH_DURATION**2
    return s, sd, sdd


def _truth(t: np.ndarray) -> dict[str, np.ndarray | Rotation]:
    """The analytic reach: position, velocity, rotation, world angular velocity."""
    s, sd, _ = _minimum_jerk(t)
    return {
        "position": START_POSITION + REACH_DISTANCE * s[:, None] * REACH_DIRECTION,
        "velocity": REACH_DISTANCE * sd[:, None] * REACH_DIRECTION,
        "rotation": Rotation.from_rotvec((ROTATION_ANGLE * s)[:, None] * ROTATION_AXIS)
        * START_ORIENTATION,
        "angular_velocity": (ROTATION_ANGLE * sd)[:, None] * ROTATION_AXIS,
    }


def _sample_times() -> np.ndarray:
    return np.arange(round(CLIP_DURATION * GRAB_RATE_HZ) + 1) / GRAB_RATE_HZ


def _noisy_samples(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """(times, noisy positions, noisy quaternions wxyz, truth at the sample times)."""
    rng = np.random.default_rng(seed)
    times = _sample_times()
    truth = _truth(times)
    positions = truth["position"] + rng.normal(0.0, POSITION_NOISE, truth["position"].shape)
    wobble = Rotation.from_rotvec(rng.normal(0.0, ORIENTATION_NOISE, (len(times), 3)))
    quaternions = (wobble * truth["rotation"]).as_quat(scalar_first=True)
    return times, positions, quaternions, truth


def _rms(errors: np.ndarray) -> float:
    return float(np.sqrt(np.mean(errors**2)))


def _angle_error(quaternions: np.ndarray, rotation: Rotation) -> np.ndarray:
    """Rotation angle (rad) between wxyz quaternions and reference rotations."""
    return (Rotation.from_quat(quaternions, scalar_first=True) * rotation.inv()).magnitude()


def _errors(traj: WristTrajectory, t: np.ndarray) -> dict[str, np.ndarray]:
    truth = _truth(t)
    return {
        "position": np.linalg.norm(traj.position(t) - truth["position"], axis=-1),
        "velocity": np.linalg.norm(traj.velocity(t) - truth["velocity"], axis=-1),
        "angle": _angle_error(traj.quaternion(t), truth["rotation"]),
    }


def test_thesis_smoothing_recovers_the_reach():
    """With the thesis factors, the reach is recovered to a few mm / degrees.

    s bounds the summed squared residual (Eq. 3.10), so on this short clip
    (241 samples) s = 0.0004 lets each axis deviate by sqrt(s / 241) = 1.3 mm
    RMS, more than the 0.5 mm wobble, and the spline uses that budget: these
    errors are dominated by smoothing bias, not by the noise.
    """
    times, positions, quaternions, _ = _noisy_samples()
    traj = WristTrajectory.from_samples(times, positions, quaternions)
    e = _errors(traj, np.arange(0.0, CLIP_DURATION + 1e-9, PHYSICS_DT))
    # Measured (seeds 0-4): position max 3.4-3.6 mm, RMS 2.0-2.1 mm.
    assert e["position"].max() < 5e-3
    assert _rms(e["position"]) < 3e-3
    # Measured: velocity RMS 15.6-16.7 mm/s (peak speed of the reach 0.375 m/s).
    assert _rms(e["velocity"]) < 25e-3
    # Measured: angle max 3.0-3.2 deg, RMS 1.23-1.25 deg.
    assert np.rad2deg(e["angle"].max()) < 4.5
    assert np.rad2deg(_rms(e["angle"])) < 2.0


def test_noise_matched_smoothing_is_closer_to_truth_than_raw_samples():
    """With s = T * noise variance the spline beats the raw samples (RMS)."""
    times, positions, quaternions, truth = _noisy_samples()
    n = len(times)
    # A unit-quaternion wobble of rotation vector dtheta is about (0, dtheta / 2)
    # (x) q: variance 3 (sigma / 2)^2 spread over the 4 components.
    quaternion_variance = 0.75 * (ORIENTATION_NOISE / 2.0) ** 2
    traj = WristTrajectory.from_samples(
        times,
        positions,
        quaternions,
        position_smoothing=n * POSITION_NOISE**2,
        quaternion_smoothing=n * quaternion_variance,
    )
    e = _errors(traj, times)
    raw_position = np.linalg.norm(positions - truth["position"], axis=-1)
    raw_angle = _angle_error(quaternions, truth["rotation"])
    assert _rms(e["position"]) < 0.5 * _rms(raw_position)  # measured 0.24 vs 0.86 mm
    assert _rms(e["angle"]) < 0.75 * _rms(raw_angle)  # measured 0.15 vs 0.34 deg
    # Measured (seeds 0-4): position RMS 0.18-0.31 mm, max 0.39-0.73 mm.
    assert _rms(e["position"]) < 0.5e-3
    assert e["position"].max() < 1.5e-3
    # Measured: velocity RMS 2.8-6.0 mm/s.
    assert _rms(e["velocity"]) < 10e-3
    # Measured: angle RMS 0.13-0.17 deg, max 0.29-0.40 deg.
    assert np.rad2deg(_rms(e["angle"])) < 0.25
    assert np.rad2deg(e["angle"].max()) < 0.6


def test_velocity_is_continuous_unlike_raw_differences():
    times, positions, quaternions, _ = _noisy_samples()
    traj = WristTrajectory.from_samples(times, positions, quaternions)
    samples = traj.resample(PHYSICS_DT)
    jumps = np.linalg.norm(np.diff(samples["velocity"], axis=0), axis=-1)
    a_max = traj.max_linear_acceleration
    # |v(t + dt) - v(t)| <= max|a| dt; 1% margin because max|a| is itself
    # taken on the 1 kHz grid. Measured: 8.80e-4 vs 8.81e-4 m/s.
    assert jumps.max() <= a_max * PHYSICS_DT * 1.01
    # Finite differences of the raw samples jump by far more over one frame
    # than the spline's velocity can change in that time (measured: 0.67 vs
    # 0.0073 m/s).
    raw_velocity = np.diff(positions, axis=0) * GRAB_RATE_HZ
    raw_jumps = np.linalg.norm(np.diff(raw_velocity, axis=0), axis=-1)
    assert raw_jumps.max() > 20.0 * a_max / GRAB_RATE_HZ


def test_unflip_quaternions_puts_neighbours_in_one_hemisphere():
    rng = np.random.default_rng(1)
    _, _, quaternions, _ = _noisy_samples()
    signs = np.ones(len(quaternions))
    signs[rng.permutation(len(quaternions))[: len(quaternions) // 2]] = -1.0
    flipped = quaternions * signs[:, None]
    unflipped = unflip_quaternions(flipped)
    assert unflipped is not flipped
    np.testing.assert_array_equal(flipped, quaternions * signs[:, None])  # input untouched
    assert np.all(np.sum(unflipped[1:] * unflipped[:-1], axis=1) >= 0.0)
    # Each output is +-1 times its input, with the same sign everywhere.
    ratio = np.sum(unflipped * quaternions, axis=1)
    np.testing.assert_allclose(np.abs(ratio), 1.0, atol=1e-12)
    assert np.all(np.sign(ratio) == np.sign(ratio[0]))
    with pytest.raises(ValueError, match="quaternions"):
        unflip_quaternions(np.zeros((5, 3)))


def test_quaternions_stay_unit_and_unflipped_with_injected_sign_flips():
    rng = np.random.default_rng(2)
    times, positions, quaternions, _ = _noisy_samples()
    signs = np.ones(len(times))
    signs[rng.permutation(len(times))[: len(times) // 2]] = -1.0
    # Also scale the norms: inputs need not be unit.
    scales = rng.uniform(0.5, 2.0, len(times))
    flipped = quaternions * (signs * scales)[:, None]
    traj = WristTrajectory.from_samples(times, positions, flipped)
    reference = WristTrajectory.from_samples(times, positions, quaternions)
    q = traj.resample(PHYSICS_DT)["quaternion"]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0.0)
    t = np.arange(0.0, CLIP_DURATION + 1e-9, PHYSICS_DT)
    # Same rotations as without the flips (the fit is sign-symmetric).
    same = _angle_error(q, Rotation.from_quat(reference.quaternion(t), scalar_first=True))
    assert same.max() < 1e-6
    # Close to the truth: the thesis-factor bound of
    # test_thesis_smoothing_recovers_the_reach (measured max 3.1 deg).
    assert np.rad2deg(_angle_error(q, _truth(t)["rotation"]).max()) < 4.5


def test_angular_velocity_of_constant_rate_rotation():
    rate = 1.2  # rad/s, chosen for the test
    times = _sample_times()
    rotations = Rotation.from_rotvec((rate * times)[:, None] * ROTATION_AXIS) * START_ORIENTATION
    traj = WristTrajectory.from_samples(
        times,
        np.zeros((len(times), 3)),
        rotations.as_quat(scalar_first=True),
        position_smoothing=0.0,
        quaternion_smoothing=0.0,
    )
    t = np.arange(0.1, CLIP_DURATION - 0.1, PHYSICS_DT)  # away from the spline ends
    omega = traj.angular_velocity(t)
    # World frame: the fixed axis itself, not START_ORIENTATION^-1 of it.
    np.testing.assert_allclose(omega, np.broadcast_to(rate * ROTATION_AXIS, omega.shape), atol=1e-3)
    # Measured: omega error 4e-12 rad/s, angular acceleration 3e-9 rad/s^2.
    np.testing.assert_allclose(traj.angular_acceleration(t), 0.0, atol=1e-6)


def test_angular_acceleration_matches_difference_of_angular_velocity():
    times, positions, quaternions, _ = _noisy_samples()
    traj = WristTrajectory.from_samples(times, positions, quaternions)
    t = np.linspace(0.05, CLIP_DURATION - 0.05, 400)
    h = 1e-5  # s, central-difference step
    difference = (traj.angular_velocity(t + h) - traj.angular_velocity(t - h)) / (2 * h)
    # Measured: largest difference 8e-11 rad/s^2 (peak |alpha| 2.8 rad/s^2).
    np.testing.assert_allclose(traj.angular_acceleration(t), difference, atol=1e-6)


def test_resample_gives_equally_spaced_consistent_samples():
    times, positions, quaternions, _ = _noisy_samples()
    traj = WristTrajectory.from_samples(times, positions, quaternions)
    assert traj.start == 0.0
    assert traj.end == times[-1]
    assert traj.duration == pytest.approx(CLIP_DURATION)
    samples = traj.resample(PHYSICS_DT)
    time = samples["time"]
    n = round(CLIP_DURATION / PHYSICS_DT) + 1
    assert time.shape == (n,)
    np.testing.assert_allclose(np.diff(time), PHYSICS_DT, rtol=0, atol=1e-12)
    assert time[0] == traj.start
    assert traj.end - PHYSICS_DT < time[-1] <= traj.end
    widths = {"quaternion": 4}
    for key in (
        "position",
        "velocity",
        "acceleration",
        "quaternion",
        "angular_velocity",
        "angular_acceleration",
    ):
        assert samples[key].shape == (n, widths.get(key, 3)), key
        assert np.all(np.isfinite(samples[key])), key
    np.testing.assert_array_equal(samples["position"], traj.position(time))
    # Scalars give single vectors; times outside the clip are clipped.
    assert traj.position(0.5).shape == (3,)
    assert traj.quaternion(0.5).shape == (4,)
    np.testing.assert_array_equal(traj.position(-1.0), traj.position(traj.start))
    np.testing.assert_array_equal(traj.quaternion(9.0), traj.quaternion(traj.end))
    with pytest.raises(ValueError, match="dt"):
        traj.resample(0.0)


def _bad_input(case: str) -> tuple[dict, str]:
    """Valid from_samples kwargs with one defect, and the expected message regex."""
    times, positions, quaternions, _ = _noisy_samples()
    kwargs = {"times": times, "positions": positions, "quaternions": quaternions}
    if case == "times_2d":
        kwargs["times"] = times[:, None]
        return kwargs, "times"
    if case == "positions_shape":
        kwargs["positions"] = positions[:, :2]
        return kwargs, "positions"
    if case == "quaternions_shape":
        kwargs["quaternions"] = quaternions[:-1]
        return kwargs, "quaternions"
    if case == "times_nan":
        kwargs["times"] = times.copy()
        kwargs["times"][4] = np.nan
        return kwargs, "times.*index 4"
    if case == "positions_nan":
        kwargs["positions"] = positions.copy()
        kwargs["positions"][7, 1] = np.nan
        return kwargs, "positions.*index 7"
    if case == "quaternions_inf":
        kwargs["quaternions"] = quaternions.copy()
        kwargs["quaternions"][9, 0] = np.inf
        return kwargs, "quaternions.*index 9"
    if case == "times_repeated":
        kwargs["times"] = times.copy()
        kwargs["times"][5] = times[4]
        return kwargs, "times.*index 5"
    if case == "times_decreasing":
        kwargs["times"] = times[::-1].copy()
        return kwargs, "times.*index 1"
    if case == "zero_quaternion":
        kwargs["quaternions"] = quaternions.copy()
        kwargs["quaternions"][3] = 0.0
        return kwargs, "quaternions.*index 3"
    if case == "too_few_samples":
        kwargs = {k: v[:3] for k, v in kwargs.items()}
        return kwargs, "times.*4"
    if case == "negative_smoothing":
        kwargs["position_smoothing"] = -1.0
        return kwargs, "position_smoothing"
    raise AssertionError(case)


@pytest.mark.parametrize(
    "case",
    [
        "times_2d",
        "positions_shape",
        "quaternions_shape",
        "times_nan",
        "positions_nan",
        "quaternions_inf",
        "times_repeated",
        "times_decreasing",
        "zero_quaternion",
        "too_few_samples",
        "negative_smoothing",
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(case):
    kwargs, message = _bad_input(case)
    with pytest.raises(ValueError, match=message):
        WristTrajectory.from_samples(**kwargs)


def test_max_accelerations_of_minimum_jerk_match_analytic_peaks():
    times = _sample_times()
    truth = _truth(times)
    traj = WristTrajectory.from_samples(
        times,
        truth["position"],
        truth["rotation"].as_quat(scalar_first=True),
        position_smoothing=0.0,
        quaternion_smoothing=0.0,
    )
    factor = MIN_JERK_PEAK_ACCELERATION_FACTOR / REACH_DURATION**2
    assert traj.max_linear_acceleration == pytest.approx(factor * REACH_DISTANCE, rel=0.02)
    assert traj.max_angular_acceleration == pytest.approx(factor * ROTATION_ANGLE, rel=0.02)


def test_thesis_constants():
    assert POSITION_SMOOTHING == 0.0004  # thesis Sec. 3.8
    assert QUATERNION_SMOOTHING == 0.014  # thesis Sec. 3.8 and 3.11

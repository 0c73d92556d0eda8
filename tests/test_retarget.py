"""Retargeting: known joint angles are recovered from their keypoints."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from grab_suite.data.retarget import fit_joint_angles, wrist_frame
from grab_suite.entities import HandSkeleton
from grab_suite.entities.kinematics import forward_kinematics, joint_ranges


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_known_angles(seed):
    skeleton = HandSkeleton.default().scaled(0.95 + 0.05 * seed)
    ranges = joint_ranges(skeleton)
    rng = np.random.default_rng(seed)
    span = ranges[:, 1] - ranges[:, 0]
    q = rng.uniform(ranges[:, 0] + 0.1 * span, ranges[:, 1] - 0.1 * span)
    fit = fit_joint_angles(skeleton, forward_kinematics(skeleton, q))
    np.testing.assert_allclose(fit.qpos, q, atol=1e-3)
    assert fit.rms_error_m < 1e-8


def test_noisy_keypoints_give_their_error():
    skeleton = HandSkeleton.default()
    q = np.tile([0.05, 0.6, 0.5, 0.3], 5)
    target = forward_kinematics(skeleton, q)
    noise = np.random.default_rng(0).normal(0, 0.002, target.shape)
    noise[0] = 0
    fit = fit_joint_angles(skeleton, target + noise)
    assert 0.0005 < fit.rms_error_m < 0.004  # about the 2 mm noise, per axis sqrt(3)
    assert np.all(fit.qpos >= ranges_lower(skeleton) - 1e-12)


def ranges_lower(skeleton):
    return joint_ranges(skeleton)[:, 0]


def test_wrist_frame_recovers_rotation():
    kp = HandSkeleton.default().keypoints
    rot = Rotation.from_rotvec([0.3, -1.2, 0.7]).as_matrix()
    moved = kp @ rot.T + [0.1, 0.2, 0.3]
    np.testing.assert_allclose(wrist_frame(moved), rot @ wrist_frame(kp), atol=1e-12)
    np.testing.assert_allclose(wrist_frame(kp), np.eye(3), atol=1e-12)


def test_bad_target():
    with pytest.raises(ValueError, match="21 finite"):
        fit_joint_angles(HandSkeleton.default(), np.zeros((20, 3)))

"""Retargeting: a subject's hand keypoints onto the capsule hand (thesis Sec. 3.6).

The capsule hand's skeleton comes from the subject's keypoints in a flat
(rest) pose; its initial joint angles come from a bounded least-squares fit
(``scipy.optimize.least_squares``) of the capsule hand's forward kinematics to
the keypoints of the grasping pose. Each finger is fitted on its own (its
four joints move only its own three distal keypoints).

The wrist frame follows ``grab_suite.entities.skeleton``: +x from the wrist to
the middle knuckle, +y towards the thumb, the palm facing -z.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import least_squares

from grab_suite.entities import FINGERS, HandSkeleton
from grab_suite.entities.kinematics import finger_keypoints, joint_axes, joint_ranges
from grab_suite.entities.skeleton import KEYPOINT_NAMES

__all__ = ["FitResult", "fit_joint_angles", "wrist_frame"]

# Starting points of the fit, as fractions of each joint's range from its
# lower limit: the rest pose (0 rad, where in range) and mid-range, so a
# strongly flexed finger does not stop in the extended local minimum.
_STARTS = ("rest", 0.5)


@dataclasses.dataclass(frozen=True)
class FitResult:
    """A retargeting fit.

    Attributes:
      qpos: (20,) joint angles (rad), within the joint ranges.
      rms_error_m: RMS distance between fitted and target keypoints (m),
        over the 15 keypoints the joints move.
      per_finger_rms_m: (5,) the same per finger.
    """

    qpos: np.ndarray
    rms_error_m: float
    per_finger_rms_m: np.ndarray


def wrist_frame(keypoints: np.ndarray) -> np.ndarray:
    """Rotation whose columns are the wrist frame's axes, from 21 keypoints.

    Args:
      keypoints: (21, 3) keypoints in ``KEYPOINT_NAMES`` order, any frame.

    Returns:
      (3, 3) matrix R; ``R.T @ (p - wrist)`` expresses a point in the wrist frame.
    """
    kp = np.asarray(keypoints, dtype=float)
    wrist = kp[0]
    index, middle, pinky = (
        kp[KEYPOINT_NAMES.index(f"{f}_mcp")] - wrist for f in ("index", "middle", "pinky")
    )
    x = middle / np.linalg.norm(middle)
    palmar = np.cross(index, pinky)  # out of the palm for a right hand
    z = -(palmar - np.dot(palmar, x) * x)
    norm = np.linalg.norm(z)
    if norm < 1e-9 or np.linalg.norm(middle) < 1e-9:
        raise ValueError("degenerate hand keypoints: cannot define a wrist frame")
    z /= norm
    return np.stack([x, np.cross(z, x), z], axis=1)


# Joint-angle step (rad) of the fit's finite-difference Jacobian.
_JAC_STEP = 1e-6


def fit_joint_angles(skeleton: HandSkeleton, target: np.ndarray) -> FitResult:
    """Fits the capsule hand's joint angles to target keypoints.

    Args:
      skeleton: The capsule hand's rest pose.
      target: (21, 3) keypoints of the pose to reproduce, in the wrist frame
        and ``KEYPOINT_NAMES`` order.
    """
    target = np.asarray(target, dtype=float)
    if target.shape != (21, 3) or not np.all(np.isfinite(target)):
        raise ValueError(f"target must be 21 finite 3-D keypoints, got shape {target.shape}")
    axes = joint_axes(skeleton)
    ranges = joint_ranges(skeleton)
    qpos = np.zeros(20)
    per_finger = np.zeros(len(FINGERS))
    for f in range(len(FINGERS)):
        joints = slice(4 * f, 4 * f + 4)
        moved = slice(2 + 4 * f, 5 + 4 * f)  # the finger's three distal keypoints
        lower, upper = ranges[joints, 0], ranges[joints, 1]

        finger = FINGERS[f]

        def residual(q, finger=finger, moved=moved):
            return (finger_keypoints(skeleton, finger, q, axes)[1:] - target[moved]).ravel()

        def jacobian(q, finger=finger):
            # Central differences of all four joints in one batched call
            # (truncation error ~h^2, far below the fit's tolerance).
            steps = np.concatenate([np.eye(4), -np.eye(4)]) * _JAC_STEP
            kp = finger_keypoints(skeleton, finger, q + steps, axes)[:, 1:].reshape(8, -1)
            return ((kp[:4] - kp[4:]) / (2 * _JAC_STEP)).T

        best = None
        for start in _STARTS:
            x0 = np.clip(0.0, lower, upper) if start == "rest" else lower + start * (upper - lower)
            x0 = np.clip(x0, lower + 1e-9, upper - 1e-9)
            fit = least_squares(
                residual,
                x0,
                jac=jacobian,
                bounds=(lower, upper),
                xtol=1e-12,
                ftol=1e-12,
                gtol=1e-12,
            )
            if best is None or fit.cost < best.cost:
                best = fit
        qpos[joints] = best.x
        per_finger[f] = np.sqrt(np.mean(best.fun.reshape(-1, 3) ** 2 * 3))
    rms = float(np.sqrt(np.mean(per_finger**2)))
    return FitResult(qpos=qpos, rms_error_m=rms, per_finger_rms_m=per_finger)

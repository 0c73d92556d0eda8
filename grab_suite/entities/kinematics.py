"""Forward kinematics of the capsule hand in numpy, identical to MuJoCo's.

Used where compiling a model would be wasteful (retargeting fits thousands of
poses). ``tests/test_kinematics.py`` checks it against MuJoCo to 1e-9 m.

Every body frame of the hand is parallel to the wrist frame at rest, and each
body's joints act at its origin, in MJCF order (the proximal body has two).
So a body's rotation is its parent's times the product of its joints'
rotations about their axes (given in the wrist frame = the body's frame at
rest), as in ``mj_kinematics``.
"""

from __future__ import annotations

import numpy as np

from grab_suite.entities.capsule_hand import joint_specs
from grab_suite.entities.skeleton import FINGERS, HandSkeleton

__all__ = ["finger_keypoints", "forward_kinematics", "joint_axes", "joint_ranges"]


def joint_axes(skeleton: HandSkeleton) -> np.ndarray:
    """(20, 3) joint axes in the wrist frame, in joint order."""
    specs = joint_specs(skeleton)
    return np.array([s.axis for f in FINGERS for s in specs[f]])


def joint_ranges(skeleton: HandSkeleton) -> np.ndarray:
    """(20, 2) joint ranges in rad, in joint order."""
    specs = joint_specs(skeleton)
    return np.array([s.range for f in FINGERS for s in specs[f]])


def forward_kinematics(
    skeleton: HandSkeleton, qpos: np.ndarray, axes: np.ndarray | None = None
) -> np.ndarray:
    """Keypoints of the posed hand in the wrist frame.

    Args:
      skeleton: The rest pose.
      qpos: (..., 20) joint angles in rad, in ``CapsuleHand.joints`` order.
      axes: (20, 3) joint axes; computed from the skeleton if None (pass them
        when calling repeatedly).

    Returns:
      (..., 21, 3) keypoints ordered as ``KEYPOINT_NAMES``.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.shape[-1] != 20:
        raise ValueError(f"qpos must have 20 joint angles in its last axis, got {qpos.shape}")
    axes = joint_axes(skeleton) if axes is None else axes
    batch = qpos.shape[:-1]
    q = qpos.reshape(-1, 20)
    out = np.empty((q.shape[0], 21, 3))
    out[:, 0] = skeleton.keypoints[0]
    for f in range(5):
        out[:, 1 + 4 * f : 5 + 4 * f] = _chain(skeleton, f, q[:, 4 * f : 4 * f + 4], axes)
    return out.reshape(*batch, 21, 3)


def finger_keypoints(
    skeleton: HandSkeleton, finger: str, qpos: np.ndarray, axes: np.ndarray | None = None
) -> np.ndarray:
    """The four keypoints of one finger (MCP / CMC to tip) from its own joint angles.

    Equal to ``forward_kinematics(...)[..., 1 + 4 f : 5 + 4 f, :]`` for the
    finger's index f, at a fifth of its cost: a finger's keypoints depend on
    its four joints only.

    Args:
      skeleton: The rest pose.
      finger: One of ``FINGERS``.
      qpos: (..., 4) the finger's joint angles in rad, in joint order.
      axes: (20, 3) all joint axes (see :func:`forward_kinematics`).

    Returns:
      (..., 4, 3) keypoints in the wrist frame.
    """
    if finger not in FINGERS:
        raise ValueError(f"unknown finger {finger!r}; valid: {', '.join(FINGERS)}")
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.shape[-1] != 4:
        raise ValueError(f"qpos must have 4 joint angles in its last axis, got {qpos.shape}")
    axes = joint_axes(skeleton) if axes is None else axes
    batch = qpos.shape[:-1]
    out = _chain(skeleton, FINGERS.index(finger), qpos.reshape(-1, 4), axes)
    return out.reshape(*batch, 4, 3)


def _chain(skeleton: HandSkeleton, f: int, q: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """(n, 4, 3) keypoints of finger ``f`` from its (n, 4) joint angles."""
    kp = skeleton.keypoints
    j = 4 * f
    base = 1 + j  # index of the finger's first keypoint (MCP / CMC)
    rots = _rotations(axes[j : j + 4], q)  # (n, 4, 3, 3)
    out = np.empty((q.shape[0], 4, 3))
    rot = rots[:, 0] @ rots[:, 1]
    pos = np.broadcast_to(kp[base], (q.shape[0], 3)).copy()
    out[:, 0] = pos
    for k in range(1, 4):
        pos = pos + np.einsum("nij,j->ni", rot, kp[base + k] - kp[base + k - 1])
        out[:, k] = pos
        if k < 3:
            rot = rot @ rots[:, 1 + k]
    return out


def _rotations(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(n, m, 3, 3) rotations by ``angles`` (n, m) about the m ``axes``: Rodrigues' formula.

    Written out in numpy because retargeting evaluates thousands of poses,
    where building scipy ``Rotation`` objects one joint at a time cost ~70%
    of synthesis.
    """
    unit = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    x, y, z = unit[:, 0], unit[:, 1], unit[:, 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(-1, 3, 3)
    s, c = np.sin(angles)[..., None, None], np.cos(angles)[..., None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)

"""Small geometric helpers on MuJoCo models: distances and rotations."""

from __future__ import annotations

from collections.abc import Iterable

import mujoco
import numpy as np
from dm_control import mjcf
from scipy.spatial.transform import Rotation

__all__ = ["min_geom_distance", "quat_to_mat", "rotation_aligning", "wxyz", "xyzw"]

# Distances beyond this (m) are reported as this value by mj_geomDistance.
DISTMAX = 0.5


def min_geom_distance(
    physics: mjcf.Physics, geoms: Iterable[int], target: int | Iterable[int]
) -> float:
    """Smallest signed distance (m) between any of ``geoms`` and ``target`` (one or more geoms).

    Uses MuJoCo's own ``mj_geomDistance`` on the current ``physics`` state
    (call ``physics.forward()`` after changing qpos). Negative = penetration.
    Several targets are the convex pieces of one object: the distance to the
    object is the smallest to any piece.
    """
    m, d = physics.model.ptr, physics.data.ptr
    targets = (int(target),) if np.ndim(target) == 0 else tuple(int(t) for t in target)
    return min(
        mujoco.mj_geomDistance(m, d, int(g), t, DISTMAX, None) for g in geoms for t in targets
    )


def xyzw(quat_wxyz: np.ndarray) -> np.ndarray:
    """MuJoCo (w, x, y, z) to scipy (x, y, z, w) quaternions."""
    return np.roll(np.asarray(quat_wxyz, dtype=float), -1, axis=-1)


def wxyz(quat_xyzw: np.ndarray) -> np.ndarray:
    """scipy (x, y, z, w) to MuJoCo (w, x, y, z) quaternions."""
    return np.roll(np.asarray(quat_xyzw, dtype=float), 1, axis=-1)


def quat_to_mat(quat_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) MuJoCo quaternions to (..., 3, 3) rotation matrices."""
    return Rotation.from_quat(xyzw(quat_wxyz)).as_matrix()


def rotation_aligning(a: np.ndarray, b: np.ndarray) -> Rotation:
    """The smallest rotation taking direction ``a`` to direction ``b``."""
    a = np.asarray(a, dtype=float) / np.linalg.norm(a)
    b = np.asarray(b, dtype=float) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return Rotation.identity()
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return Rotation.from_rotvec(np.pi * perp / np.linalg.norm(perp))
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c))

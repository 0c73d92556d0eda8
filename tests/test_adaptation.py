"""Pose adaptation (Alg. 3.1) on constructed cases with known answers."""

import numpy as np
import pytest

from grab_suite.entities import FINGERS, HandSkeleton
from grab_suite.scene import GraspScene
from grab_suite.transfer.adaptation import AdaptationConfig, adapt_pose

SKELETON = HandSkeleton.default()
CONFIG = AdaptationConfig()


@pytest.fixture(scope="module")
def scene():
    return GraspScene(SKELETON, "cube_small")


def _cube_under_index(scene, gap):
    """Cube position whose top face is ``gap`` below the open index finger (negative: inside)."""
    tip = SKELETON.keypoint("index_tip")
    dip = SKELETON.keypoint("index_dip")
    xy = [0.5 * (tip[0] + dip[0]), tip[1] + 0.012]
    lo, hi = -0.2, 0.0
    q = np.zeros(20)
    for _ in range(60):
        z = 0.5 * (lo + hi)
        scene.set_state(q, np.array([*xy, z]), np.array([1.0, 0, 0, 0]))
        d = scene.distance(q, scene.finger_geoms["index"])
        lo, hi = (z, hi) if d > gap else (lo, z)
    return np.array([*xy, lo])


def test_hovering_finger_ends_in_contact(scene):
    pos = _cube_under_index(scene, 0.002)
    result = adapt_pose(scene, np.zeros(20), pos, np.array([1.0, 0, 0, 0]), CONFIG)
    assert result.proximity_before["index"] == pytest.approx(0.002, abs=1e-6)
    assert result.actions["index"] == "hover_fixed"
    assert -CONFIG.r_max <= result.proximity_after["index"] < 0.0
    # The smallest change: a few grid steps, not a jump to the search's edge.
    assert np.linalg.norm(result.qpos[4:8]) <= 0.15
    for finger in ("thumb", "ring", "pinky"):
        assert result.actions[finger] == "far"
        f = FINGERS.index(finger)
        np.testing.assert_array_equal(result.qpos[4 * f : 4 * f + 4], 0.0)


def test_penetrating_finger_ends_within_r_max(scene):
    pos = _cube_under_index(scene, -0.005)
    result = adapt_pose(scene, np.zeros(20), pos, np.array([1.0, 0, 0, 0]), CONFIG)
    assert result.proximity_before["index"] == pytest.approx(-0.005, abs=1e-6)
    assert result.actions["index"] == "penetration_fixed"
    assert -CONFIG.r_max <= result.proximity_after["index"] <= 0.0 + 1e-4
    # Moved out, not away: the finger still touches (within one r_step of contact).
    assert result.proximity_after["index"] <= CONFIG.r_step


def test_correct_fingers_are_untouched(scene):
    pos = _cube_under_index(scene, -0.0005)
    q = np.zeros(20)
    q[12:16] = [0.0, 0.2, 0.1, 0.0]  # ring flexed away from the object
    result = adapt_pose(scene, q, pos, np.array([1.0, 0, 0, 0]), CONFIG)
    assert result.actions["index"] == "ok"
    np.testing.assert_array_equal(result.qpos[4:8], q[4:8])
    np.testing.assert_array_equal(result.qpos[12:16], q[12:16])
    assert result.proximity_after["index"] == result.proximity_before["index"]


def test_config_validation():
    with pytest.raises(ValueError, match="r_max"):
        AdaptationConfig(r_max=0.0)
    with pytest.raises(ValueError, match="j_step"):
        AdaptationConfig(j_step=1.0, j_max=0.5)

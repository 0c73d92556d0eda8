"""Pose adaptation (Alg. 3.1) on constructed cases with known answers."""

import numpy as np
import pytest

from grab_suite.entities import FINGERS, HandSkeleton
from grab_suite.scene import GraspScene
from grab_suite.transfer.adaptation import (
    AdaptationConfig,
    adapt_pose,
    closing_line,
    reclose_fingers,
)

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
    with pytest.raises(ValueError, match="contact_depth"):
        AdaptationConfig(contact_depth=0.002)


def _index_line_into(scene, pos, abduction, flexion, distance):
    """Scale t of ``t * flexion`` (index MCP, PIP, DIP) where the index first reaches ``distance``.

    An independent scan and bisection, so that the re-closing routine is checked
    against it rather than against itself.
    """
    quat = np.array([1.0, 0, 0, 0])
    scene.set_state(np.zeros(20), pos, quat)

    def dist(t):
        q = np.zeros(20)
        q[4:8] = [abduction, *(t * np.asarray(flexion))]
        return scene.distance(q, scene.finger_geoms["index"])

    ts = np.linspace(0.0, 3.0, 301)
    hit = next(i for i, t in enumerate(ts) if dist(t) <= distance)
    lo, hi = ts[hit - 1], ts[hit]
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if dist(mid) > distance else (lo, mid)
    return hi


@pytest.mark.parametrize("observed_depth", [0.003, -0.002])  # pushed in 3 mm; hovering 2 mm
def test_reclosing_puts_a_labelled_finger_on_its_surface(scene, observed_depth):
    # 8 mm below the open finger: the observed pose is well flexed either way.
    pos = _cube_under_index(scene, 0.008)
    quat = np.array([1.0, 0, 0, 0])
    flexion = np.array([0.3, 0.2, 0.1])
    t_seen = _index_line_into(scene, pos, 0.05, flexion, -observed_depth)
    t_touch = _index_line_into(scene, pos, 0.05, flexion, -CONFIG.contact_depth)
    q = np.zeros(20)
    q[4:8] = [0.05, *(t_seen * flexion)]  # a little abduction, which re-closing keeps
    q[12:16] = [0.0, 0.2, 0.1, 0.0]
    result = reclose_fingers(scene, q, pos, quat, ["index"], CONFIG)
    assert result.actions["index"] == "reclosed"
    assert result.actions["ring"] == "kept" and result.actions["thumb"] == "kept"
    np.testing.assert_array_equal(result.qpos[12:16], q[12:16])
    assert result.qpos[4] == 0.05
    # On the finger's closing line (its observed flexion, scaled) ...
    scale = result.qpos[5:8] / q[5:8]
    np.testing.assert_allclose(scale, scale[0], rtol=1e-9)
    # ... opened if it was pushed in, closed if it hovered ...
    assert (scale[0] < 1.0) == (observed_depth > 0)
    # ... to the first touch at the contact depth.
    assert result.proximity_after["index"] == pytest.approx(-CONFIG.contact_depth, abs=2e-5)
    assert scale[0] * t_seen == pytest.approx(t_touch, rel=1e-4)
    trial = result.qpos.copy()
    for s in np.linspace(0.0, 0.98, 12) * scale[0]:
        trial[5:8] = s * q[5:8]
        assert scene.distance(trial, scene.finger_geoms["index"]) > -CONFIG.contact_depth


def test_closing_line_of_the_thumb_starts_spread(scene):
    q = np.zeros(20)
    q[:4] = [0.3, 0.1, 0.4, 0.5]
    path, stop = closing_line(scene, q, "thumb")
    lo, hi = scene.ranges[:4].T
    np.testing.assert_allclose(path(0.0), [hi[0], 0.0, 0.0, 0.0])
    np.testing.assert_allclose(path(1.0), q[:4])
    # Beyond the pose up to the first joint limit: the CMC abduction, at its lower end.
    assert stop == pytest.approx((lo[0] - hi[0]) / (0.3 - hi[0]))
    np.testing.assert_allclose(path(stop)[0], lo[0])

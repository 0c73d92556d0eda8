"""HandSkeleton: the default asset, validation and serialisation."""

import json

import numpy as np
import pytest

from grab_suite.entities import KEYPOINT_NAMES, SEGMENTS, HandSkeleton


@pytest.fixture(scope="module")
def skeleton():
    return HandSkeleton.default()


def test_default_skeleton_shapes(skeleton):
    assert skeleton.keypoints.shape == (21, 3)
    assert skeleton.radii.shape == (20,)
    assert len(KEYPOINT_NAMES) == 21 and len(SEGMENTS) == 20
    # An adult hand: wrist to middle fingertip between 0.15 and 0.22 m.
    assert 0.15 < np.linalg.norm(skeleton.keypoint("middle_tip")) < 0.22
    # Right hand, palm facing -z.
    np.testing.assert_allclose(skeleton.palmar_normal, [0, 0, -1], atol=1e-6)


def test_segment_lengths_are_keypoint_distances(skeleton):
    for (_, s, e), length in zip(SEGMENTS, skeleton.segment_lengths):
        assert length == pytest.approx(
            np.linalg.norm(skeleton.keypoints[e] - skeleton.keypoints[s])
        )
    assert SEGMENTS[0] == ("thumb_metacarpal", 0, 1)
    assert SEGMENTS[-1] == ("pinky_distal", 19, 20)


def test_arrays_are_read_only(skeleton):
    with pytest.raises(ValueError):
        skeleton.keypoints[1, 0] = 1.0


def test_round_trip(tmp_path, skeleton):
    path = tmp_path / "hand.json"
    path.write_text(json.dumps(skeleton.to_dict()))
    assert HandSkeleton.from_json(path) == skeleton
    assert skeleton.scaled(1.1).keypoints[5] == pytest.approx(1.1 * skeleton.keypoints[5])


def _kp(skeleton):
    return np.array(skeleton.keypoints)


def test_wrong_shape(skeleton):
    with pytest.raises(ValueError, match=r"keypoints must have shape \(21, 3\)"):
        HandSkeleton(_kp(skeleton)[:20], skeleton.radii)
    with pytest.raises(ValueError, match=r"radii must have shape \(20,\)"):
        HandSkeleton(_kp(skeleton), skeleton.radii[:3])


def test_non_finite_names_keypoint(skeleton):
    kp = _kp(skeleton)
    kp[KEYPOINT_NAMES.index("ring_dip"), 1] = np.nan
    with pytest.raises(ValueError, match="'ring_dip'"):
        HandSkeleton(kp, skeleton.radii)


def test_zero_length_segment_names_keypoints(skeleton):
    kp = _kp(skeleton)
    kp[KEYPOINT_NAMES.index("index_dip")] = kp[KEYPOINT_NAMES.index("index_pip")]
    with pytest.raises(ValueError, match="'index_middle'.*'index_pip'.*'index_dip'"):
        HandSkeleton(kp, skeleton.radii)


@pytest.mark.parametrize("bad", [0.0, -0.001, np.inf])
def test_bad_radius_names_segment(skeleton, bad):
    radii = np.array(skeleton.radii)
    radii[7] = bad  # index_distal
    with pytest.raises(ValueError, match="'index_distal'.*'index_tip'"):
        HandSkeleton(skeleton.keypoints, radii)


def test_wrist_must_be_origin(skeleton):
    kp = _kp(skeleton) + 0.01
    with pytest.raises(ValueError, match="'wrist'"):
        HandSkeleton(kp, skeleton.radii)


def test_unknown_keypoint(skeleton):
    with pytest.raises(KeyError, match="unknown keypoint 'elbow'"):
        skeleton.keypoint("elbow")


def test_missing_and_corrupt_files(tmp_path):
    missing = tmp_path / "nope.json"
    with pytest.raises(FileNotFoundError, match="nope.json"):
        HandSkeleton.from_json(missing)
    corrupt = tmp_path / "corrupt.json"
    corrupt.write_text("{not json")
    with pytest.raises(ValueError, match="corrupt.json"):
        HandSkeleton.from_json(corrupt)
    partial = tmp_path / "partial.json"
    data = HandSkeleton.default().to_dict()
    del data["keypoints"]["thumb_tip"]
    partial.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"partial.json.*thumb_tip"):
        HandSkeleton.from_json(partial)

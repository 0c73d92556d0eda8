"""Grasp frames of any shape: antipodal chords cast over the surface, ranked."""

import numpy as np
import pytest
import trimesh

from grab_suite.entities import Decomposition, MeshProp
from grab_suite.scene import PropSpec
from grab_suite.synthesis.frames import grasp_frames

FAST = Decomposition(threshold=0.08, max_pieces=12, resolution=500, mcts_iterations=40)


def _spec(mesh, name, **kwargs):
    return PropSpec.of(MeshProp(mesh, name=name, **kwargs))


def test_a_box_is_grasped_face_to_face_across_its_width():
    box = trimesh.creation.box(extents=[0.05, 0.07, 0.09])
    frames = grasp_frames(_spec(box, "brick"), 0.12)
    best = frames[0]
    assert best.antipodal == pytest.approx(1.0, abs=1e-9)
    assert best.offset == pytest.approx(0.0, abs=1e-9)
    axis = np.abs(best.axis)
    assert axis.max() == pytest.approx(1.0, abs=1e-9)  # along a box axis
    assert best.width == pytest.approx([0.05, 0.07, 0.09][int(np.argmax(axis))], abs=1e-9)
    # Square faces only: every kept chord is within the friction cone (mu = 1 / 1.2).
    assert min(f.antipodal for f in frames) >= 1 / np.sqrt(1 + (1 / 1.2) ** 2) - 1e-12
    # Chords longer than the aperture are left out.
    assert all(f.width <= 0.06 for f in grasp_frames(_spec(box, "brick"), 0.06))


def test_a_ring_is_grasped_on_its_rim_not_through_its_hole():
    ring = trimesh.creation.torus(
        major_radius=0.03, minor_radius=0.008, major_sections=32, minor_sections=12
    )
    prop = MeshProp(ring, name="ring", decomposition=FAST)
    assert len(prop.collision_geoms) > 1
    frames = grasp_frames(PropSpec.of(prop), 0.12)
    for frame in frames[:24]:
        centre, axis = np.array(frame.centre), np.array(frame.axis)
        ends = np.array([centre - 0.5 * frame.width * axis, centre + 0.5 * frame.width * axis])
        # Both ends on the torus: distance sqrt((rho - R)^2 + z^2) - r to its surface,
        # within what CoACD's hulls and the 32-gon add (a few mm).
        rho = np.linalg.norm(ends[:, :2], axis=1)
        surface = np.hypot(rho - 0.03, ends[:, 2]) - 0.008
        assert np.all(np.abs(surface) < 0.004), (frame, surface)
    # The thin axis through the centre of mass crosses only the hole: no chord there.
    assert not any(
        abs(f.axis[2]) > 0.99 and np.linalg.norm(np.array(f.centre)[:2]) < 0.015 for f in frames
    )


def test_frames_are_a_pure_function_of_the_prop_and_seed():
    box = trimesh.creation.box(extents=[0.05, 0.07, 0.09])
    a = grasp_frames(_spec(box, "brick"), 0.12, seed=3)
    b = grasp_frames(_spec(box.copy(), "brick"), 0.12, seed=3)
    assert a == b
    assert grasp_frames(_spec(box, "brick"), 0.12, seed=4) != a


def test_an_object_no_hand_spans_is_a_clear_error():
    slab = trimesh.creation.box(extents=[0.3, 0.3, 0.3])
    with pytest.raises(ValueError, match=r"prop 'slab': no chord.*120 mm"):
        grasp_frames(_spec(slab, "slab"), 0.12)

"""Meshes as users have them: convex within tolerance, decomposed by CoACD, repaired, cached."""

import dataclasses

import mujoco
import numpy as np
import pytest
import trimesh
from dm_control import mjcf

from grab_suite.entities import GraspArena, MeshProp, NonConvexMeshError
from grab_suite.entities.meshes import CONVEXITY_TOLERANCE
from grab_suite.entities.props import COLLISION_GROUP, PLA_DENSITY, VISUAL_GROUP, Decomposition

# A quick CoACD setting for small test meshes.
FAST = Decomposition(threshold=0.1, max_pieces=8, resolution=500, mcts_iterations=40)


def _dumbbell() -> trimesh.Trimesh:
    """Two 2 cm cubes 6 cm apart joined by a 6 mm bar: closed parts that touch, 21% of the hull."""
    a = trimesh.creation.box(extents=[0.02, 0.02, 0.02])
    b = trimesh.creation.box(extents=[0.02, 0.02, 0.02])
    b.apply_translation([0.06, 0, 0])
    bar = trimesh.creation.box(extents=[0.04, 0.006, 0.006])  # from one bell's face to the other's
    bar.apply_translation([0.03, 0, 0])
    return trimesh.util.concatenate([a, b, bar])


@pytest.fixture
def dumbbell_path(tmp_path):
    path = tmp_path / "dumbbell.stl"
    _dumbbell().export(path)
    return path


def _compile(prop, extra=None):
    arena = GraspArena(floor=False)
    arena.add_free_entity(prop)
    if extra is not None:
        extra(arena.mjcf_model)
    return mjcf.Physics.from_mjcf_model(arena.mjcf_model)


def test_non_convex_mesh_refused_without_decomposition(dumbbell_path):
    with pytest.raises(
        NonConvexMeshError,
        match=r"dumbbell.stl.*not convex.*\d+\.\d% of its convex hull.*decomposition=",
    ):
        MeshProp.from_file(dumbbell_path, decomposition=None)


def test_a_non_convex_mesh_becomes_convex_pieces_with_the_original_mass(dumbbell_path):
    mesh = _dumbbell()
    prop = MeshProp.from_file(dumbbell_path, decomposition=FAST)
    pieces = prop.collision_geoms
    assert 3 <= len(pieces) <= FAST.max_pieces
    assert all(p.group == COLLISION_GROUP and p.type == "mesh" for p in pieces)
    assert all(piece.is_convex for piece in prop.pieces)
    assert all(len(piece.vertices) <= FAST.max_vertices_per_piece for piece in prop.pieces)
    # The pieces cover the mesh (they may overlap a little), far from its hull's volume.
    covered = sum(p.volume for p in prop.pieces)
    assert 0.95 * mesh.volume <= covered <= 1.25 * mesh.volume < 0.7 * mesh.convex_hull.volume
    visual = prop.visual_geom
    assert visual.group == VISUAL_GROUP and visual.contype == 0 and visual.conaffinity == 0
    physics = _compile(prop)
    # Mass and inertia are the original mesh's (PLA), not the pieces'.
    body = physics.bind(prop.body)
    assert float(body.mass) == pytest.approx(PLA_DENSITY * mesh.volume, rel=1e-6)  # STL: float32
    np.testing.assert_allclose(
        np.sort(body.inertia),
        np.sort(np.linalg.eigvalsh(mesh.moment_inertia * PLA_DENSITY)),
        rtol=1e-6,
    )
    # The visual geom collides with nothing and sits in a child body, so that
    # sensors on the object's body see the pieces only.
    ids = physics.bind(pieces).element_id
    assert np.all(physics.model.geom_contype[ids] != 0)
    assert np.all(physics.model.geom_bodyid[ids] == body.element_id)
    assert physics.model.geom_bodyid[physics.bind(visual).element_id] != body.element_id


def test_a_point_between_the_bells_is_inside_the_hull_but_outside_the_pieces(dumbbell_path):
    """MuJoCo's one-mesh collision would touch a probe in the gap; the pieces leave it free."""
    prop = MeshProp.from_file(dumbbell_path, decomposition=FAST)

    def add_probe(model):
        probe = model.worldbody.add("body", name="probe")
        probe.add("geom", name="probe", type="sphere", size=[0.0005], contype=0, conaffinity=0)

    physics = _compile(prop, add_probe)
    centre = prop.trimesh.bounds.mean(axis=0)
    point = centre + [0.0, 0.0, 0.007]  # 7 mm above the 6 mm bar's axis, 8 mm below the top
    assert point[2] < prop.trimesh.convex_hull.bounds[1][2]
    physics.named.model.body_pos["probe"] = point
    physics.forward()
    m, d = physics.model.ptr, physics.data.ptr
    probe = physics.model.name2id("probe", "geom")
    gaps = [
        mujoco.mj_geomDistance(m, d, probe, int(g), 0.1, None)
        for g in physics.bind(prop.collision_geoms).element_id
    ]
    # The bar's top is 3 mm above its axis: the probe is about 4 mm clear of it.
    assert min(gaps) == pytest.approx(0.004 - 0.0005, abs=0.0015)


def test_a_tessellated_noisy_box_counts_as_convex_and_is_one_geom(tmp_path):
    box = trimesh.creation.box(extents=[0.1, 0.03, 0.15]).subdivide().subdivide()
    box.vertices += np.random.default_rng(0).normal(0.0, 2e-6, box.vertices.shape)
    assert box.volume < box.convex_hull.volume * (1 - 1e-6)  # the old test refused it
    path = tmp_path / "cereal.stl"
    box.export(path)
    prop = MeshProp.from_file(path)
    assert len(prop.collision_geoms) == 1 and prop.visual_geom is None
    assert prop.convexity > 1 - CONVEXITY_TOLERANCE


def test_decomposition_is_cached_and_a_corrupt_entry_is_remade(
    tmp_path, dumbbell_path, monkeypatch
):
    import coacd

    monkeypatch.setenv("GRAB_SUITE_CACHE", str(tmp_path / "cache"))
    first = MeshProp.from_file(dumbbell_path, decomposition=FAST)
    (cached,) = (tmp_path / "cache" / "decompositions").glob("*.npz")
    run = coacd.run_coacd

    def fail(*args, **kwargs):
        raise AssertionError("decomposed again despite the cache")

    monkeypatch.setattr(coacd, "run_coacd", fail)
    second = MeshProp.from_file(dumbbell_path, decomposition=FAST)
    assert second.mjcf_model.to_xml_string() == first.mjcf_model.to_xml_string()
    # Other settings are another entry.
    with pytest.raises(AssertionError, match="decomposed again"):
        MeshProp.from_file(dumbbell_path, decomposition=dataclasses.replace(FAST, seed=1))
    # A corrupt entry is re-made, with a warning, to the same pieces.
    monkeypatch.setattr(coacd, "run_coacd", run)
    cached.write_bytes(b"not an npz")
    with pytest.warns(UserWarning, match="unreadable cached decomposition"):
        third = MeshProp.from_file(dumbbell_path, decomposition=FAST)
    assert third.mjcf_model.to_xml_string() == first.mjcf_model.to_xml_string()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("threshold", 0.0),
        ("threshold", float("nan")),
        ("max_pieces", 0),
        ("max_vertices_per_piece", 3),
        ("mcts_iterations", 1.5),
    ],
)
def test_bad_decomposition_settings_are_refused(field, value):
    with pytest.raises(ValueError, match=f"Decomposition.{field}"):
        Decomposition(**{field: value})


def test_missing_corrupt_empty_and_flat_mesh_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="absent.stl"):
        MeshProp.from_file(tmp_path / "absent.stl")
    corrupt = tmp_path / "corrupt.stl"
    corrupt.write_bytes(b"solid x\nfacet normal 0 0 nan garbage\n\x00\x01\x02")
    with pytest.raises(ValueError, match="corrupt.stl"):
        MeshProp.from_file(corrupt)
    empty = tmp_path / "empty.obj"
    empty.write_text("# no vertices\n")
    with pytest.raises(ValueError, match="empty.obj.*(no triangles|empty)"):
        MeshProp.from_file(empty)
    flat = tmp_path / "flat.obj"
    flat.write_text("v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nv 0.05 0.05 0\nf 1 2 3\nf 2 4 3\n")
    with pytest.raises(ValueError, match="flat.obj.*(flat|degenerate|volume)"):
        MeshProp.from_file(flat)


def test_an_open_mesh_is_closed_or_replaced_by_its_hull_with_a_warning(tmp_path):
    # A box with a missing face is closed again: the whole box's mass.
    holed = trimesh.creation.box(extents=[0.02, 0.02, 0.02])
    holed.update_faces(np.arange(len(holed.faces) - 2))
    path = tmp_path / "holed.stl"
    holed.export(path)
    repaired = MeshProp.from_file(path)
    assert "holes filled" in repaired.repair
    assert repaired.mass == pytest.approx(PLA_DENSITY * 0.02**3)
    # An open tube (no end rings) is not closed by filling holes: its hull is used.
    tube = trimesh.creation.annulus(r_min=0.018, r_max=0.02, height=0.05, sections=32)
    tube.update_faces(~np.isclose(np.abs(tube.face_normals[:, 2]), 1.0))
    assert not tube.is_watertight
    path = tmp_path / "tube.stl"
    tube.export(path)
    with pytest.warns(UserWarning, match=r"tube.stl.*not closed.*convex hull"):
        hull = MeshProp.from_file(path)
    assert "convex hull" in hull.repair and hull.convexity == pytest.approx(1.0)
    assert hull.mass == pytest.approx(PLA_DENSITY * np.pi * 0.02**2 * 0.05, rel=0.02)


def test_the_segment_sensors_see_every_piece_as_the_object(dumbbell_path):
    """A segment over the second bell (another piece) reads as one over the first does."""
    from grab_suite.observables.contacts import SegmentContacts

    prop = MeshProp.from_file(dumbbell_path, decomposition=FAST)
    arena = GraspArena(floor=False)
    arena.add_free_entity(prop)
    centre = prop.trimesh.bounds.mean(axis=0)
    segments = []
    for name, x in (("over_first", -0.03), ("over_second", 0.03)):
        # A horizontal capsule (radius 5 mm) whose surface is 2 mm above a bell's top.
        body = arena.mjcf_model.worldbody.add(
            "body", name=name, pos=centre + [x, 0.0, 0.01 + 0.005 + 0.002]
        )
        segments.append(
            body.add(
                "geom", name=name, type="capsule", size=[0.005], fromto=[-0.008, 0, 0, 0.008, 0, 0]
            )
        )
    contacts = SegmentContacts(arena.mjcf_model, segments, prop.body)
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    physics.forward()
    ids = contacts.distance_sensor_ids(physics)
    distances = physics.data.sensordata[physics.model.sensor_adr[ids]]
    # Both read the same gap: 2 mm to the mesh, less the little CoACD's hulls add.
    assert distances[0] == pytest.approx(distances[1], abs=1e-5)
    assert distances[0] == pytest.approx(0.002, abs=6e-4)
    pieces = {
        int(physics.data.geom_xpos[int(g)][0] > physics.bind(prop.body).xpos[0])
        for g in physics.bind(prop.collision_geoms).element_id
    }
    assert pieces == {0, 1}  # the bells are different pieces
    # Pressed 1 mm into each bell, both segments find the same contacts with the object
    # ("found" counts them: a capsule on a box face makes two).
    for geom, x in zip(segments, (-0.03, 0.03)):
        physics.bind(geom.parent).pos = centre + [x, 0.0, 0.01 + 0.005 - 0.001]
    physics.forward()
    readings = contacts.readings(physics)
    assert readings[0, 0] == readings[1, 0] >= 1
    assert readings[0, 1] == pytest.approx(readings[1, 1], rel=1e-3)  # the normal force

"""Props compiled alone: masses and inertias, resting contact, bad input."""

import mujoco
import numpy as np
import pytest
import trimesh
from dm_control import mjcf

from grab_suite.entities import (
    PROP_SIZES,
    Cube,
    Cylinder,
    GraspArena,
    MeshProp,
    Pyramid,
    Sphere,
    make_prop,
)
from grab_suite.entities.props import PLA_DENSITY


def _compile(prop, floor=False):
    arena = GraspArena(floor=floor)
    arena.add_free_entity(prop)
    return mjcf.Physics.from_mjcf_model(arena.mjcf_model)


def _principal(physics, prop):
    body = physics.bind(prop.body)
    return float(body.mass), np.sort(body.inertia)


@pytest.mark.parametrize("size", ["small", "medium", "large"])
def test_cube_mass_and_inertia(size):
    prop = Cube(size)
    a = PROP_SIZES["cube"][size]
    m = PLA_DENSITY * a**3
    mass, inertia = _principal(_compile(prop), prop)
    assert mass == pytest.approx(m, rel=1e-9)
    np.testing.assert_allclose(inertia, [m * a**2 / 6] * 3, rtol=1e-9)


def test_sphere_mass_and_inertia():
    prop = Sphere("medium", mass=0.42)
    r = 0.04
    mass, inertia = _principal(_compile(prop), prop)
    assert mass == pytest.approx(0.42, rel=1e-12)
    np.testing.assert_allclose(inertia, [0.4 * 0.42 * r**2] * 3, rtol=1e-9)


def test_cylinder_mass_and_inertia():
    prop = Cylinder("large", height=0.1)
    r, h = 0.06, 0.1
    m = PLA_DENSITY * np.pi * r**2 * h
    mass, inertia = _principal(_compile(prop), prop)
    assert mass == pytest.approx(m, rel=1e-9)
    expected = np.sort([m * (3 * r**2 + h**2) / 12] * 2 + [m * r**2 / 2])
    np.testing.assert_allclose(inertia, expected, rtol=1e-9)


@pytest.mark.parametrize("size", ["small", "medium", "large"])
def test_pyramid_matches_trimesh(size):
    prop = Pyramid(size)
    edge = PROP_SIZES["pyramid"][size]
    mesh = trimesh.convex.convex_hull(
        np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0], [0, 0, np.sqrt(2)]]) * edge / 2
    )
    mesh.density = PLA_DENSITY
    mass, inertia = _principal(_compile(prop), prop)
    assert mass == pytest.approx(mesh.mass, rel=1e-9)
    np.testing.assert_allclose(inertia, np.sort(mesh.principal_inertia_components), rtol=1e-6)
    # Analytic square pyramid: mass = rho * a^2 h / 3.
    assert mass == pytest.approx(PLA_DENSITY * edge**2 * (edge / np.sqrt(2)) / 3, rel=1e-9)
    assert prop.mjcf_model.find("geom", "geom").type == "mesh"


def test_large_pyramid_is_ten_centimetres():
    assert make_prop("pyramid_large").edge == pytest.approx(0.10)


@pytest.mark.parametrize(
    "factory", [lambda: Cube("medium"), lambda: Sphere("medium"), lambda: Pyramid("medium")]
)
def test_resting_on_plane_stays_at_rest(factory):
    prop = factory()
    physics = _compile(prop, floor=True)
    # Start just touching the floor.
    z_offset = _height_of_lowest_point(physics, prop)
    prop.set_pose(physics, position=[0, 0, z_offset], quaternion=[1, 0, 0, 0])
    for _ in range(500):  # settle 0.5 s
        physics.step()
    start = physics.bind(prop.body).xpos.copy()
    for _ in range(1000):
        physics.step()
    drift = np.linalg.norm(physics.bind(prop.body).xpos - start)
    assert drift < 1e-4
    assert np.linalg.norm(physics.data.qvel) < 1e-3
    # Static equilibrium: the floor carries the weight, m*g.
    normal = 0.0
    wrench = np.zeros(6)
    for i in range(physics.data.ncon):
        mujoco.mj_contactForce(physics.model.ptr, physics.data.ptr, i, wrench)
        normal += wrench[0]
    mass = physics.bind(prop.body).mass
    assert normal == pytest.approx(mass * 9.80665, rel=0.01)


def _height_of_lowest_point(physics, prop):
    """Height of the body origin that puts the prop's lowest point on the floor."""
    prop.set_pose(physics, position=[0, 0, 1.0], quaternion=[1, 0, 0, 0])
    physics.forward()
    fromto = np.zeros(6)
    floor = physics.model.name2id("floor", "geom")
    geom = physics.bind(prop.geom).element_id
    dist = mujoco.mj_geomDistance(physics.model.ptr, physics.data.ptr, floor, geom, 2.0, fromto)
    return 1.0 - dist


def test_mesh_prop_from_file(tmp_path):
    path = tmp_path / "brick.stl"
    trimesh.creation.box(extents=[0.06, 0.04, 0.02]).export(path)
    prop = MeshProp.from_file(path, mass=0.1)
    mass, inertia = _principal(_compile(prop), prop)
    assert mass == pytest.approx(0.1)
    a, b, c = 0.06, 0.04, 0.02
    expected = np.sort(
        [0.1 * (b**2 + c**2) / 12, 0.1 * (a**2 + c**2) / 12, 0.1 * (a**2 + b**2) / 12]
    )
    np.testing.assert_allclose(inertia, expected, rtol=1e-6)
    assert prop.mjcf_model.model == "brick"


def test_mesh_prop_scale(tmp_path):
    path = tmp_path / "mm.stl"
    trimesh.creation.icosphere(subdivisions=2, radius=30.0).export(path)  # in mm
    prop = MeshProp.from_file(path, scale=1e-3)
    assert prop.trimesh.bounds[1][0] == pytest.approx(0.03, rel=1e-6)


def test_a_mesh_in_millimetres_is_refused_with_the_scale_that_fixes_it(tmp_path):
    path = tmp_path / "box.stl"
    trimesh.creation.box(extents=[50.0, 50.0, 50.0]).export(path)  # a 50 mm box, in mm
    with pytest.raises(
        ValueError, match=r"box\.stl.*50 m.*scale=0\.001 \(largest extent 0\.05 m\)"
    ):
        MeshProp.from_file(path)
    prop = MeshProp.from_file(path, scale=0.001)
    assert prop.mass == pytest.approx(PLA_DENSITY * 0.05**3)  # 0.155 kg, not 1.55e8


def test_a_mesh_scaled_twice_is_refused_and_a_real_giant_can_be_allowed(tmp_path):
    path = tmp_path / "box.stl"
    trimesh.creation.box(extents=[0.05, 0.05, 0.05]).export(path)  # already in metres
    with pytest.raises(ValueError, match=r"box\.stl.*5e-05 m.*scale=1 \(largest extent 0\.05 m\)"):
        MeshProp.from_file(path, scale=0.001)
    beam = tmp_path / "beam.stl"
    trimesh.creation.box(extents=[1.5, 0.04, 0.04]).export(beam)
    with pytest.raises(ValueError, match="check_size=False"):
        MeshProp.from_file(beam)
    assert MeshProp.from_file(beam, check_size=False).trimesh.extents[0] == pytest.approx(1.5)


_BAD_VALUES = [float("nan"), 0.0, -1.0, float("inf"), "1", True]


@pytest.mark.parametrize(
    ("argument", "value"),
    [(a, v) for a in ("scale", "mass", "density") for v in _BAD_VALUES]
    + [("scale", None), ("density", None)],  # mass=None means "from the density"
)
def test_bad_scale_mass_or_density_names_the_file_and_argument(tmp_path, argument, value):
    path = tmp_path / "brick.stl"
    trimesh.creation.box(extents=[0.06, 0.04, 0.02]).export(path)
    with pytest.raises(ValueError, match=rf"brick\.stl: {argument} must be a positive"):
        MeshProp.from_file(path, **{argument: value})


def test_bad_sizes_and_names():
    with pytest.raises(ValueError, match="unknown cube size 'huge'"):
        Cube("huge")
    with pytest.raises(ValueError, match="positive length"):
        Sphere(-0.1)
    with pytest.raises(ValueError, match="mass must be positive"):
        Cube("small", mass=float("nan"))
    with pytest.raises(ValueError, match="unknown object 'mug_medium'.*cube_small"):
        make_prop("mug_medium")


def test_prop_observables_direct():
    prop = Cube("small")
    physics = _compile(prop)
    prop.set_pose(physics, position=[0.1, 0.2, 0.3], quaternion=[1, 0, 0, 0])
    physics.forward()
    np.testing.assert_allclose(prop.observables.position(physics), [0.1, 0.2, 0.3])
    np.testing.assert_allclose(prop.observables.orientation(physics), [1, 0, 0, 0])

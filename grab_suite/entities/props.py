"""The convex GRAB objects (thesis Sec. 3.5) and any user mesh as composer props.

Sizes follow the GRAB/ContactDB objects: an edge or diameter of 0.04 / 0.08 /
0.12 m for small / medium / large, except the large pyramid (0.10 m). Each
prop's body origin is its centre of mass, and the body holds the geometry and
inertia. Mass comes from a density (default: PLA, the 3-D printing material
of the ContactDB objects) or from a given mass.

Shapes whose proportions GRAB does not fix are documented and overridable:
a cylinder is as tall as it is wide, and a pyramid is a square pyramid whose
eight edges are all equal (height = edge / sqrt(2)).
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np
import trimesh
from dm_control import composer, mjcf
from dm_control.composer.observation import observable

from grab_suite import physics_defaults
from grab_suite.entities.meshes import (
    CONVEXITY_TOLERANCE,
    Decomposition,
    NonConvexMeshError,
    convexity,
    decompose,
    repaired,
)

__all__ = [
    "COLLISION_GROUP",
    "MESH_EXTENT_RANGE_M",
    "PLA_DENSITY",
    "PROP_SIZES",
    "PROP_TYPES",
    "VISUAL_GROUP",
    "Cube",
    "Cylinder",
    "Decomposition",
    "MeshProp",
    "NonConvexMeshError",
    "Prop",
    "Pyramid",
    "Sphere",
    "make_prop",
]

# Density of PLA, 1240 kg/m^3: NatureWorks Ingeo 3D850 technical data sheet.
# The ContactDB objects used by GRAB are 3-D printed. Printed parts with
# partial infill are lighter; pass `mass=` for a measured mass.
PLA_DENSITY = 1240.0

# Characteristic size in metres (edge for cubes and pyramid bases, diameter
# for spheres and cylinders), from the GRAB/ContactDB object set.
PROP_SIZES: Mapping[str, Mapping[str, float]] = {
    "cube": {"small": 0.04, "medium": 0.08, "large": 0.12},
    "cylinder": {"small": 0.04, "medium": 0.08, "large": 0.12},
    "sphere": {"small": 0.04, "medium": 0.08, "large": 0.12},
    "pyramid": {"small": 0.04, "medium": 0.08, "large": 0.10},
}

_BODY = "object"
_GEOM = "geom"
_RGBA = (0.55, 0.6, 0.7, 1.0)
# Geom groups of a decomposed mesh, as obj2mjcf and dm_control's assets set
# them: the original mesh is drawn (group 2, visible by default) and does not
# collide; its convex pieces collide and are hidden (group 3).
VISUAL_GROUP = 2
COLLISION_GROUP = 3
_VISUAL_BODY = "visual"

# Largest bounding-box extent (m) a mesh file may have in ``MeshProp.from_file``
# unless ``check_size=False``: a check on the file's units, which mesh files do
# not record. GRAB's (ContactDB) household objects are a few cm to a few tens of
# cm across, and an adult hand is about 0.19 m long (Pheasant & Haslegrave 2006,
# Bodyspace, Table 10.1; ``grab_suite.synthesis.HAND_LENGTH_MM``). Below
# 5 mm an object is much narrower than a fingertip pad (about 15-20 mm, same
# source) and no capsule finger pair can pinch it; above 1 m (five hand lengths)
# it is not held in one hand. Any object over 1 mm, 1 cm or 1 inch drawn in a
# file in millimetres, centimetres or inches lands above 1 m when read as metres.
MESH_EXTENT_RANGE_M = (0.005, 1.0)
# Length units a mesh file may be in, with the ``scale`` that turns them into
# metres, in the order ``from_file``'s size error suggests them.
_FILE_UNITS = (("millimetres", 0.001), ("centimetres", 0.01), ("inches", 0.0254), ("metres", 1.0))


def _resolve_size(shape: str, size: str | float) -> float:
    if isinstance(size, str):
        try:
            return PROP_SIZES[shape][size]
        except KeyError:
            raise ValueError(
                f"unknown {shape} size {size!r}; valid: {', '.join(PROP_SIZES[shape])} "
                f"or a length in metres"
            ) from None
    size = float(size)
    if not (np.isfinite(size) and size > 0):
        raise ValueError(f"{shape} size must be a positive length in metres, got {size!r}")
    return size


def _default_name(shape: str, size: str | float) -> str:
    return f"{shape}_{size}" if isinstance(size, str) else shape


def _check_mass(mass: float | None, density: float) -> None:
    if mass is not None and not (np.isfinite(mass) and mass > 0):
        raise ValueError(f"mass must be positive and finite, got {mass!r}")
    if not (np.isfinite(density) and density > 0):
        raise ValueError(f"density must be positive and finite, got {density!r}")


class Prop(composer.Entity):
    """Base class: one body holding the geometry, with pose observables."""

    _mjcf_root: mjcf.RootElement
    _body: mjcf.Element
    _geom: mjcf.Element

    def _make_body(self, name: str) -> mjcf.Element:
        self._mjcf_root = mjcf.RootElement(model=name)
        self._body = self._mjcf_root.worldbody.add("body", name=_BODY)
        return self._body

    def _finish(self, params: physics_defaults.PhysicsParameters) -> None:
        for geom in self.collision_geoms:
            geom.contype = physics_defaults.OBJECT_COLLISION_BIT
            geom.conaffinity = (
                physics_defaults.OBJECT_COLLISION_BIT | physics_defaults.HAND_COLLISION_BIT
            )
        physics_defaults.apply_contact(self.collision_geoms, params)

    def _build_observables(self) -> PropObservables:
        return PropObservables(self)

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self._mjcf_root

    @property
    def body(self) -> mjcf.Element:
        """The body holding the geometry; its origin is the centre of mass."""
        return self._body

    @property
    def geom(self) -> mjcf.Element:
        """The (first, largest) collision geom."""
        return self._geom

    @property
    def collision_geoms(self) -> tuple[mjcf.Element, ...]:
        """Every geom the hand collides with: the body's own geoms, in order.

        One for a primitive or a convex mesh; a decomposed mesh's convex
        pieces, largest first. The object's sensors measure against them all
        (the whole ``body``); a visual-only geom sits in a child body.
        """
        return tuple(self._body.get_children("geom"))

    @property
    def shape(self) -> str:
        raise NotImplementedError


class _Primitive(Prop):
    """A prop with a single MuJoCo primitive geom and density- or mass-based inertia."""

    _SHAPE: str
    _GEOM_TYPE: str

    def _build_geom(
        self,
        size: str | float,
        geom_size: list[float],
        mass: float | None,
        density: float,
        name: str | None,
        params: physics_defaults.PhysicsParameters,
    ) -> None:
        _check_mass(mass, density)
        self._make_body(name or _default_name(self._SHAPE, size))
        kwargs = {"mass": mass} if mass is not None else {"density": density}
        self._geom = self._body.add(
            "geom", name=_GEOM, type=self._GEOM_TYPE, size=geom_size, rgba=_RGBA, **kwargs
        )
        self._finish(params)

    @property
    def shape(self) -> str:
        return self._SHAPE


class Cube(_Primitive):
    """A cube of edge ``size`` (name or metres)."""

    _SHAPE, _GEOM_TYPE = "cube", "box"

    def _build(
        self,
        size: str | float = "medium",
        *,
        mass: float | None = None,
        density: float = PLA_DENSITY,
        name: str | None = None,
        params: physics_defaults.PhysicsParameters = physics_defaults.DEFAULT,
    ) -> None:
        self.edge = _resolve_size("cube", size)
        self._build_geom(size, [self.edge / 2] * 3, mass, density, name, params)


class Sphere(_Primitive):
    """A sphere of diameter ``size`` (name or metres)."""

    _SHAPE, _GEOM_TYPE = "sphere", "sphere"

    def _build(
        self,
        size: str | float = "medium",
        *,
        mass: float | None = None,
        density: float = PLA_DENSITY,
        name: str | None = None,
        params: physics_defaults.PhysicsParameters = physics_defaults.DEFAULT,
    ) -> None:
        self.diameter = _resolve_size("sphere", size)
        self._build_geom(size, [self.diameter / 2], mass, density, name, params)


class Cylinder(_Primitive):
    """A cylinder of diameter ``size`` and ``height`` (defaults to the diameter), axis +z."""

    _SHAPE, _GEOM_TYPE = "cylinder", "cylinder"

    def _build(
        self,
        size: str | float = "medium",
        *,
        height: float | None = None,
        mass: float | None = None,
        density: float = PLA_DENSITY,
        name: str | None = None,
        params: physics_defaults.PhysicsParameters = physics_defaults.DEFAULT,
    ) -> None:
        self.diameter = _resolve_size("cylinder", size)
        self.height = self.diameter if height is None else _resolve_size("cylinder", height)
        self._build_geom(size, [self.diameter / 2, self.height / 2], mass, density, name, params)


class MeshProp(Prop):
    """A mesh prop, convex or not, with trimesh-computed mass properties.

    The mesh is translated so that its centre of mass is the body origin; its
    orientation is kept. A convex mesh (within ``convexity_tolerance``) is one
    collision geom. A non-convex one is decomposed by CoACD into convex
    pieces (``decomposition``), each a collision geom on the body, hidden
    (group ``COLLISION_GROUP``); the original mesh is drawn by a geom that
    does not collide (group ``VISUAL_GROUP``), in a child body so that the
    body's sensors see the pieces only. Mass and inertia are always those of
    the original mesh. Use :meth:`from_file` to load a mesh file.
    """

    def _build(
        self,
        mesh: trimesh.Trimesh,
        *,
        mass: float | None = None,
        density: float = PLA_DENSITY,
        name: str = "mesh_prop",
        source: str = "<mesh>",
        shape: str = "mesh",
        decomposition: Decomposition | None = Decomposition(),
        convexity_tolerance: float = CONVEXITY_TOLERANCE,
        params: physics_defaults.PhysicsParameters = physics_defaults.DEFAULT,
    ) -> None:
        """Builds the prop.

        Args:
          mesh: A triangle mesh, in metres. One that is not closed is
            repaired, or replaced by its convex hull with a warning.
          mass: Total mass in kg; if None, ``density * volume``.
          density: Density in kg/m^3, used when ``mass`` is None.
          name: MJCF model name.
          source: Where the mesh came from, for error messages.
          shape: A label for the shape (e.g. ``"pyramid"``).
          decomposition: CoACD settings for a non-convex mesh; None refuses
            one (``NonConvexMeshError``).
          convexity_tolerance: The mesh counts as convex when its volume is
            at least ``1 - convexity_tolerance`` of its hull's.
          params: Contact parameters for the collision geoms.
        """
        _check_mass(mass, density)
        if not (np.isfinite(convexity_tolerance) and 0.0 <= convexity_tolerance < 1.0):
            raise ValueError(f"convexity_tolerance must be in [0, 1), got {convexity_tolerance!r}")
        mesh, self._repair = repaired(mesh, source)
        mesh.apply_translation(-mesh.center_mass)
        volume = float(mesh.volume)
        total_mass = float(mass) if mass is not None else density * volume
        # trimesh's moment_inertia is for unit density; scale to the mass.
        inertia = np.asarray(mesh.moment_inertia) * (total_mass / (mesh.density * volume))
        self._convexity = convexity(mesh)
        if self._convexity >= 1.0 - convexity_tolerance:
            pieces = [mesh]
        elif decomposition is None:
            raise NonConvexMeshError(
                f"{source}: mesh is not convex: its volume is {100 * self._convexity:.1f}% of "
                f"its convex hull's ({volume:.3e} vs {mesh.convex_hull.volume:.3e} m^3). MuJoCo "
                f"collides with the convex hull, so contacts would be wrong (thesis Sec. 3.5). "
                f"Pass decomposition=Decomposition() to split it into convex pieces (CoACD), "
                f"or pass its convex hull."
            )
        else:
            pieces = decompose(mesh, decomposition, source=source)
        self._trimesh = mesh
        self._pieces = pieces
        self._mass = total_mass
        self._inertia = inertia
        self._shape = shape
        self._make_body(name)
        self._body.add(
            "inertial",
            pos=[0.0, 0.0, 0.0],
            mass=total_mass,
            fullinertia=[
                inertia[0, 0],
                inertia[1, 1],
                inertia[2, 2],
                inertia[0, 1],
                inertia[0, 2],
                inertia[1, 2],
            ],
        )
        asset = self._mjcf_root.asset
        if len(pieces) == 1 and pieces[0] is mesh:
            asset.add("mesh", name=name, vertex=mesh.vertices.ravel(), face=mesh.faces.ravel())
            self._geom = self._body.add(
                "geom", name=_GEOM, type="mesh", mesh=name, rgba=_RGBA, mass=0
            )
        else:
            for i, piece in enumerate(pieces):
                mesh_name = f"{name}_piece_{i}"
                asset.add(
                    "mesh", name=mesh_name, vertex=piece.vertices.ravel(), face=piece.faces.ravel()
                )
                geom = self._body.add(
                    "geom",
                    name=_GEOM if i == 0 else f"{_GEOM}_{i}",
                    type="mesh",
                    mesh=mesh_name,
                    rgba=_RGBA,
                    mass=0,
                    group=COLLISION_GROUP,
                )
                if i == 0:
                    self._geom = geom
            asset.add(
                "mesh",
                name=f"{name}_visual",
                vertex=mesh.vertices.ravel(),
                face=mesh.faces.ravel(),
            )
            visual = self._body.add("body", name=_VISUAL_BODY)
            visual.add(
                "geom",
                name="visual",
                type="mesh",
                mesh=f"{name}_visual",
                rgba=_RGBA,
                mass=0,
                contype=0,
                conaffinity=0,
                group=VISUAL_GROUP,
            )
        self._finish(params)

    @classmethod
    def from_file(
        cls,
        path: str | os.PathLike[str],
        *,
        scale: float = 1.0,
        check_size: bool = True,
        **kwargs,
    ) -> MeshProp:
        """Loads a mesh file (STL, OBJ, PLY, ... anything trimesh reads).

        Args:
          path: The mesh file.
          scale: Multiplies the vertices, to give metres (0.001 for a file in
            mm, 0.01 in cm, 0.0254 in inches).
          check_size: Refuse a mesh whose largest extent, after ``scale``, is
            outside ``MESH_EXTENT_RANGE_M`` (5 mm to 1 m): most likely a file
            in other units than ``scale`` assumes.
          **kwargs: Passed to the constructor (mass, density, name,
            decomposition, convexity_tolerance, params).

        Raises:
          FileNotFoundError: ``path`` does not exist.
          ValueError: the file is not a readable triangle mesh; ``scale``,
            ``mass`` or ``density`` is not a positive, finite number; or the
            mesh's size is implausible for a hand-held object (the message
            gives the ``scale`` that would fix it).
          NonConvexMeshError: the mesh is not convex and ``decomposition=None``.
        """
        path = os.fspath(path)
        _check_positive(path, "scale", scale, "(e.g. 0.001 for a file in millimetres)")
        if kwargs.get("mass") is not None:
            _check_positive(path, "mass", kwargs["mass"], "in kg (or None: from the density)")
        if "density" in kwargs:
            _check_positive(path, "density", kwargs["density"], "in kg/m^3")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"mesh file not found: {path}")
        try:
            loaded = trimesh.load(path, force="mesh", process=True)
        except Exception as e:  # trimesh raises many types for bad files.
            raise ValueError(f"{path}: cannot read mesh: {type(e).__name__}: {e}") from e
        if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
            raise ValueError(f"{path}: cannot read mesh: no triangles found (an empty mesh?)")
        if check_size:
            _check_extent(path, float(np.max(loaded.extents)), float(scale))
        loaded.apply_scale(float(scale))
        name = kwargs.pop("name", None) or _model_name(path)
        return cls(loaded, name=name, source=path, **kwargs)

    @property
    def trimesh(self) -> trimesh.Trimesh:
        """The mesh, centred on its centre of mass (read-only copy)."""
        return self._trimesh.copy()

    @property
    def pieces(self) -> list[trimesh.Trimesh]:
        """The convex collision pieces (one: the mesh itself, if it is convex)."""
        return [p.copy() for p in self._pieces]

    @property
    def convexity(self) -> float:
        """The mesh's volume over its convex hull's."""
        return self._convexity

    @property
    def repair(self) -> str | None:
        """What was done to close the mesh, or None if it was closed."""
        return self._repair

    @property
    def visual_geom(self) -> mjcf.Element | None:
        """The drawn, non-colliding original mesh of a decomposed prop; None if convex."""
        body = self._body.find("body", _VISUAL_BODY)
        return None if body is None else body.get_children("geom")[0]

    @property
    def mass(self) -> float:
        return self._mass

    @property
    def inertia(self) -> np.ndarray:
        """(3, 3) inertia tensor about the centre of mass, in the body frame."""
        return self._inertia.copy()

    @property
    def shape(self) -> str:
        return self._shape


def _check_positive(source: str, name: str, value: object, hint: str) -> None:
    """ValueError naming ``source`` and ``name`` unless ``value`` is a positive, finite number."""
    try:
        ok = not isinstance(value, (bool, str)) and bool(np.isfinite(value) and value > 0)
    except (TypeError, ValueError):  # None, arrays, other objects
        ok = False
    if not ok:
        raise ValueError(
            f"{source}: {name} must be a positive, finite number {hint}, got {value!r}"
        )


def _check_extent(source: str, raw_extent: float, scale: float) -> None:
    """Refuses a mesh whose largest extent (``raw_extent * scale`` m) no hand holds."""
    low, high = MESH_EXTENT_RANGE_M
    extent = raw_extent * scale
    if low <= extent <= high:
        return
    fixes = [
        f"if the file is in {unit}, pass scale={factor:g} (largest extent "
        f"{raw_extent * factor:.3g} m)"
        for unit, factor in _FILE_UNITS
        if factor != scale and low <= raw_extent * factor <= high
    ]
    advice = "; ".join(fixes) or "check the file's units and pass the scale that gives metres"
    raise ValueError(
        f"{source}: its largest extent is {extent:.3g} m (file units x scale={scale:g}), "
        f"implausible for a hand-held object ({low * 1e3:g} mm to {high:g} m): {advice}. If "
        f"the object really is this size, pass check_size=False."
    )


def _model_name(path: str) -> str:
    stem = os.path.splitext(os.path.basename(path))[0]
    return "".join(c if c.isalnum() or c == "_" else "_" for c in stem) or "mesh_prop"


def pyramid_mesh(edge: float, height: float | None = None) -> trimesh.Trimesh:
    """A square pyramid with base ``edge`` centred on the origin, apex on +z."""
    height = edge / np.sqrt(2.0) if height is None else height
    h = edge / 2
    vertices = np.array(
        [[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0], [0.0, 0.0, height]]
    )
    return trimesh.convex.convex_hull(vertices)


class Pyramid(MeshProp):
    """A square pyramid of base edge ``size``, built as a convex trimesh mesh."""

    def _build(  # type: ignore[override]
        self,
        size: str | float = "medium",
        *,
        height: float | None = None,
        mass: float | None = None,
        density: float = PLA_DENSITY,
        name: str | None = None,
        params: physics_defaults.PhysicsParameters = physics_defaults.DEFAULT,
    ) -> None:
        edge = _resolve_size("pyramid", size)
        if height is not None:
            height = _resolve_size("pyramid", height)
        self.edge = edge
        super()._build(
            pyramid_mesh(edge, height),
            mass=mass,
            density=density,
            name=name or _default_name("pyramid", size),
            source=f"pyramid(edge={edge})",
            shape="pyramid",
            params=params,
        )


PROP_TYPES: Mapping[str, type[Prop]] = {
    "cube": Cube,
    "cylinder": Cylinder,
    "sphere": Sphere,
    "pyramid": Pyramid,
}


def make_prop(object_name: str, **kwargs) -> Prop:
    """Builds a GRAB object by name, e.g. ``make_prop('cube_medium')``."""
    shape, _, size = object_name.partition("_")
    if shape not in PROP_TYPES or size not in PROP_SIZES.get(shape, {}):
        valid = [f"{s}_{z}" for s in PROP_SIZES for z in PROP_SIZES[s]]
        raise ValueError(f"unknown object {object_name!r}; valid: {', '.join(valid)}")
    return PROP_TYPES[shape](size, **kwargs)


class PropObservables(composer.Observables):
    """Pose of a prop's body in the world frame."""

    _entity: Prop

    @composer.observable
    def position(self) -> observable.MJCFFeature:
        return observable.MJCFFeature("xpos", self._entity.body)

    @composer.observable
    def orientation(self) -> observable.MJCFFeature:
        return observable.MJCFFeature("xquat", self._entity.body)

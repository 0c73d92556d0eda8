"""Mesh preparation for props: repair, convexity, and convex decomposition (CoACD).

MuJoCo collides every mesh geom as its convex hull (MuJoCo documentation,
"Mesh" under the MJCF ``asset`` reference), so a non-convex object must be
given as several convex pieces. The documentation points to CoACD
(Wei et al. 2022, "Approximate convex decomposition for 3D meshes with
collision-aware concavity and tree search", ACM SIGGRAPH) for that; this
module runs it through the ``coacd`` package and caches its pieces under
``$GRAB_SUITE_CACHE/decompositions``, keyed by the mesh's bytes and the
settings, since one decomposition takes seconds to minutes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import warnings
import zipfile

import numpy as np
import trimesh

from grab_suite import fileio

__all__ = [
    "CONVEXITY_TOLERANCE",
    "Decomposition",
    "NonConvexMeshError",
    "convexity",
    "decompose",
    "repaired",
]

# A mesh counts as convex when its volume is at least (1 - this) of its convex
# hull's. MuJoCo collides the hull, so a mesh within it is collided with at most
# this fraction of its volume added. Tessellated boxes and ellipsoids in mesh
# files differ from their hulls by float rounding and welded seams (a
# cereal box of a robotics package: 99.98%), and real concave objects by
# percents (a milk carton's gable top: 95%; a mug, under 60%).
CONVEXITY_TOLERANCE = 0.005

# Cached decompositions: one .npz per mesh and settings, under this folder.
_CACHE_FOLDER = "decompositions"
# Bumped when what a cached decomposition holds changes.
_CACHE_VERSION = 1


class NonConvexMeshError(ValueError):
    """A mesh that MuJoCo would replace by its convex hull, refused instead."""


@dataclasses.dataclass(frozen=True)
class Decomposition:
    """CoACD settings for a non-convex mesh.

    Attributes:
      threshold: CoACD's concavity threshold, the largest concavity a piece
        may keep, relative to the mesh's bounding-box diagonal (CoACD's
        default, 0.05; Wei et al. 2022, Sec. 6 uses 0.02-0.1). Lower gives
        more, smaller pieces.
      max_pieces: Cap on the convex pieces (CoACD merges pieces down to it).
        Each piece is one more collision geom for every hand segment's
        contact test.
      max_vertices_per_piece: Cap on each piece's hull vertices (CoACD
        simplifies the hulls down to it). MuJoCo's own cap on a hull is
        unlimited, but its convex collision cost grows with the vertices.
      preprocess_resolution: Voxel resolution of CoACD's manifold
        pre-processing of meshes that are not 2-manifold (CoACD's default).
      resolution: Surface samples of CoACD's concavity metric (its default).
      mcts_iterations: Iterations of CoACD's tree search for each cut (its
        default). Fewer cut faster and less well.
      seed: CoACD's random seed (its tree search is randomised): the same
        mesh, settings and seed give the same pieces.
    """

    threshold: float = 0.05
    max_pieces: int = 32
    max_vertices_per_piece: int = 64
    preprocess_resolution: int = 50
    resolution: int = 2000
    mcts_iterations: int = 150
    seed: int = 0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.threshold) and 0.0 < self.threshold <= 1.0):
            raise ValueError(f"Decomposition.threshold must be in (0, 1], got {self.threshold!r}")
        for name in (
            "max_pieces",
            "max_vertices_per_piece",
            "preprocess_resolution",
            "resolution",
            "mcts_iterations",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"Decomposition.{name} must be a positive int, got {value!r}")
        if self.max_vertices_per_piece < 4:
            raise ValueError(
                f"Decomposition.max_vertices_per_piece must be >= 4 (a tetrahedron), got "
                f"{self.max_vertices_per_piece!r}"
            )


def repaired(mesh: trimesh.Trimesh, source: str) -> tuple[trimesh.Trimesh, str | None]:
    """A closed (watertight) copy of ``mesh``, and what was done to get it, if anything.

    Mesh files often split vertices along texture or normal seams, which
    leaves the surface open; those are welded first, then holes filled and
    the winding made consistent (trimesh's repair). A mesh still open after
    that is split into its connected parts (a mug's body and handle, a toy
    brick's studs): the closed ones are kept and each open one is replaced by
    its convex hull, with a warning that names them. Closed parts that
    overlap count their shared volume twice in the mass properties.

    Raises:
      ValueError: non-finite vertices, no triangles, or a flat mesh (no volume).
    """
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"{source}: expected a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0 or len(mesh.vertices) < 4:
        raise ValueError(f"{source}: the mesh is empty ({len(mesh.faces)} triangles)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"{source}: mesh has non-finite vertices")
    fixed = mesh.copy()
    note = None
    if not fixed.is_watertight:
        fixed.merge_vertices(merge_tex=True, merge_norm=True)
        fixed.update_faces(fixed.nondegenerate_faces())
        fixed.remove_unreferenced_vertices()
        trimesh.repair.fill_holes(fixed)
        note = "its open seams were welded and holes filled (trimesh.repair)"
    if not fixed.is_watertight:
        closed, hulls = [], []
        for i, part in enumerate(fixed.split(only_watertight=False)):
            with np.errstate(invalid="ignore", divide="ignore"):  # a part without volume
                closed_part = part.is_watertight and part.volume > 0
            if closed_part:
                closed.append(part)
                continue
            try:
                hull = part.convex_hull
            except Exception:  # qhull refuses a flat or degenerate part
                continue
            if hull.volume > 0:
                closed.append(hull)
                hulls.append(f"part {i} ({len(part.faces)} triangles)")
        if not closed:
            raise ValueError(f"{source}: the mesh is flat or degenerate: no part has a volume")
        fixed = trimesh.util.concatenate(closed)
        if hulls:
            note = f"its open parts ({', '.join(hulls)}) were replaced by their convex hulls"
            whole = mesh.convex_hull
            if fixed.volume > whole.volume:
                # Hulls of open parts that nest or overlap (the inner and outer
                # walls of a tube) would count their volume twice or more.
                fixed, note = whole, "replaced by its convex hull (its open parts overlap)"
        if hulls:
            warnings.warn(
                f"{source}: the mesh is not closed (watertight) even after trimesh's repair, "
                f"so its volume and inertia are undefined; {note}, for collision, mass and "
                f"inertia. Close the mesh in a modelling tool to keep those parts' shape.",
                stacklevel=3,
            )
    if fixed.is_watertight:
        trimesh.repair.fix_normals(fixed, multibody=True)
    if not fixed.volume > 0:
        raise ValueError(f"{source}: the mesh has no volume ({fixed.volume!r} m^3); is it flat?")
    return fixed, note


def convexity(mesh: trimesh.Trimesh) -> float:
    """Volume of a closed mesh over its convex hull's volume (1 for a convex mesh)."""
    return float(mesh.volume / mesh.convex_hull.volume)


def _cache_path(mesh: trimesh.Trimesh, settings: Decomposition) -> str:
    h = hashlib.sha256()
    h.update(f"coacd-cache-v{_CACHE_VERSION}\0{settings!r}\0".encode())
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return os.path.join(fileio.cache_dir(), _CACHE_FOLDER, h.hexdigest() + ".npz")


def _read_cached(path: str) -> list[trimesh.Trimesh] | None:
    """The pieces stored at ``path``, or None if absent or unreadable (then re-made)."""
    if not os.path.isfile(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            count = int(data["count"])
            pieces = [
                trimesh.Trimesh(data[f"vertices_{i}"], data[f"faces_{i}"], process=False)
                for i in range(count)
            ]
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as e:
        warnings.warn(
            f"{path}: unreadable cached decomposition ({e}); decomposing again", stacklevel=3
        )
        return None
    return pieces or None


def decompose(
    mesh: trimesh.Trimesh, settings: Decomposition = Decomposition(), *, source: str = "<mesh>"
) -> list[trimesh.Trimesh]:
    """Convex pieces of a closed mesh, from CoACD, cached on disk.

    Each piece is the convex hull of what CoACD returns, with at most
    ``settings.max_vertices_per_piece`` vertices; the pieces are ordered by
    volume, largest first.

    Raises:
      ImportError: the ``coacd`` package is not installed.
      ValueError: CoACD returned no piece.
    """
    path = _cache_path(mesh, settings)
    cached = _read_cached(path)
    if cached is not None:
        return cached
    try:
        import coacd
    except ImportError as e:
        raise ImportError(
            f"{source}: the mesh is not convex, and decomposing it into convex pieces needs "
            f"the 'coacd' package: pip install coacd (or pass its convex hull)"
        ) from e
    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)),
        threshold=settings.threshold,
        max_convex_hull=settings.max_pieces,
        preprocess_resolution=settings.preprocess_resolution,
        resolution=settings.resolution,
        mcts_iterations=settings.mcts_iterations,
        max_ch_vertex=settings.max_vertices_per_piece,
        decimate=True,
        seed=settings.seed,
    )
    pieces = []
    for vertices, faces in parts:
        piece = trimesh.Trimesh(vertices, faces).convex_hull
        if piece.volume > 0:
            pieces.append(piece)
    if not pieces:
        raise ValueError(f"{source}: CoACD returned no convex piece of volume > 0")
    pieces.sort(key=lambda p: -p.volume)
    arrays: dict[str, np.ndarray] = {"count": np.array(len(pieces))}
    for i, piece in enumerate(pieces):
        arrays[f"vertices_{i}"] = np.asarray(piece.vertices, dtype=np.float64)
        arrays[f"faces_{i}"] = np.asarray(piece.faces, dtype=np.int64)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fileio.write_npz(path, arrays)
    # Read back what was written, so that a fresh decomposition and a cached one are equal.
    return [trimesh.Trimesh(p.vertices, p.faces, process=False) for p in pieces]

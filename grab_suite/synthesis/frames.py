"""Candidate grasp frames over any object's surface: antipodal chords, ranked.

A precision grasp puts the thumb and the opposing fingers on the two ends of
a chord through the object. Which chords are worth closing the hand on does
not follow from the bounding box for most real objects (a ring's centre of
mass is in its hole; a mug's narrowest extent runs through its handle's
gap), so candidates are drawn over the surface: lines through the object
along the principal axes of inertia and along random directions, each cut
by ray casts against the collision geoms (MuJoCo's ``mj_ray``) from both
sides. A chord is kept when both its end surfaces face along it
(antipodal, within the friction cone: Nguyen 1988, "Constructing
force-closure grasps", IJRR 7(3)) and a hand can span it. The generator
closes the hand on the best of them and ranks the closed grasps by their
force-closure margin before any is transferred.
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np
from dm_control import mjcf

from grab_suite import physics_defaults
from grab_suite.scene import PropSpec

__all__ = ["GraspFrame", "grasp_frames"]

# Chords sampled per object: the 3 principal axes through the centre of mass,
# then random lines (uniform directions, offsets within the object's inner
# radius) up to this many.
_SAMPLES = 384
# Neighbouring rays for a surface normal, this far (m) beside a chord's end:
# well under a fingertip pad (15-20 mm; Pheasant & Haslegrave 2006, Table 10.1)
# so that the normal is the pad's, above mesh noise.
_NORMAL_PROBE = 0.0015
# Chords shorter than this (m) are too thin for opposing pads.
_MIN_WIDTH = 0.008
# Friction cone of the chord's end surfaces: the sliding coefficient of the
# suite's contacts (thesis Table 3.1, physics_defaults) reduced by transfer's
# 20% friction margin, which is the margin every grasp must hold with.
_FRICTION = physics_defaults.DEFAULT.friction[0] / 1.2
# Rank penalty per metre of lever (the chord's distance from the centre of
# mass): 1 cm of lever costs as much as 0.05 of antipodal cosine (about 18
# degrees of face tilt near square).
_LEVER_PENALTY = 5.0
# Two frames closer than this in axis angle (rad) and centre (m) are one.
_SAME_AXIS, _SAME_CENTRE = np.deg2rad(12.0), 0.006


@dataclasses.dataclass(frozen=True)
class GraspFrame:
    """A chord of the object for the thumb and the opposing fingers (prop body frame).

    Attributes:
      axis: Unit direction from the thumb's end to the fingers' end.
      centre: The chord's midpoint (m), where the pads' midpoint goes.
      width: The chord's length (m), the aperture the grasp opens to.
      antipodal: The smaller of the two ends' cosines between the surface
        normal and the chord (1: both faces square to it).
      offset: Distance (m) of the chord's line from the centre of mass: the
        lever of the object's weight about the grasp axis.
      source: ``"principal"`` (a principal axis of inertia) or ``"sampled"``.
    """

    axis: tuple[float, float, float]
    centre: tuple[float, float, float]
    width: float
    antipodal: float
    offset: float
    source: str

    @property
    def score(self) -> float:
        """Geometric rank: square end faces, and a short lever."""
        return self.antipodal - _LEVER_PENALTY * self.offset


def _perpendiculars(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(d, u)


class _Caster:
    """Rays against one prop's collision geoms, in its body frame (the world, here)."""

    def __init__(self, spec: PropSpec) -> None:
        prop = spec.build()
        self.physics = mjcf.Physics.from_mjcf_model(prop.mjcf_model)
        mujoco.mj_forward(self.physics.model.ptr, self.physics.data.ptr)
        model = self.physics.model
        ids = np.array(self.physics.bind(prop.collision_geoms).element_id)
        self.groups = np.zeros(6, dtype=np.uint8)
        self.groups[np.unique(model.geom_group[ids])] = 1
        # Geoms of other groups (a visual mesh) are not hit.
        for g in range(model.ngeom):
            if g not in ids and self.groups[model.geom_group[g]]:
                raise ValueError(
                    f"prop {spec.name!r}: geom {g} shares a group with the collision geoms "
                    f"but does not collide; grasp frames need them apart"
                )
        body = self.physics.bind(prop.body)
        self.origin = np.array(body.xpos)
        self.rot = np.array(body.xmat).reshape(3, 3)
        self.inertia_axes = np.array(body.ximat).reshape(3, 3)  # principal axes, columns
        self._geomid = np.zeros(1, dtype=np.int32)

    def hit(self, start: np.ndarray, direction: np.ndarray) -> float:
        """Distance along ``direction`` (unit) to the first collision surface, or -1."""
        m, d = self.physics.model.ptr, self.physics.data.ptr
        return mujoco.mj_ray(m, d, start, direction, self.groups, 1, -1, self._geomid)

    def surface(self, start: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
        t = self.hit(start, direction)
        return None if t < 0 else start + t * direction

    def normal(self, start: np.ndarray, direction: np.ndarray, point: np.ndarray) -> np.ndarray:
        """Outward surface normal at ``point`` (hit from ``start`` along ``direction``)."""
        u, v = _perpendiculars(direction)
        a = self.surface(start + _NORMAL_PROBE * u, direction)
        b = self.surface(start + _NORMAL_PROBE * v, direction)
        if a is None or b is None:
            return -direction  # at an edge: no better estimate than the ray's own
        n = np.cross(a - point, b - point)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            return -direction
        n /= norm
        return n if n @ direction < 0 else -n


def _chord(caster: _Caster, point: np.ndarray, d: np.ndarray, reach: float, source: str):
    """The chord along ``d`` through ``point`` (world frame), as a frame, or None."""
    start_a, start_b = point - reach * d, point + reach * d
    a = caster.surface(start_a, d)
    b = caster.surface(start_b, -d)
    if a is None or b is None:
        return None
    width = float(np.linalg.norm(b - a))
    if width < _MIN_WIDTH:
        return None
    na = caster.normal(start_a, d, a)
    nb = caster.normal(start_b, -d, b)
    antipodal = float(min(-(na @ d), nb @ d))
    centre = 0.5 * (a + b)
    lever = centre - caster.origin
    offset = float(np.linalg.norm(lever - (lever @ d) * d))
    to_body = caster.rot.T
    return GraspFrame(
        axis=tuple(float(x) for x in to_body @ d),
        centre=tuple(float(x) for x in to_body @ (centre - caster.origin)),
        width=width,
        antipodal=antipodal,
        offset=offset,
        source=source,
    )


class _ByDigest:
    """A spec that hashes and compares by its digest (its assets are a dict)."""

    def __init__(self, spec: PropSpec) -> None:
        self.spec, self.digest = spec, spec.digest()

    def __hash__(self) -> int:
        return hash(self.digest)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _ByDigest) and other.digest == self.digest


def grasp_frames(
    spec: PropSpec, max_width: float, seed: int = 0, samples: int = _SAMPLES
) -> tuple[GraspFrame, ...]:
    """Antipodal chords a hand of aperture ``max_width`` (m) can span, best first.

    A pure function of its arguments (the random lines come from ``seed``).
    Chords whose ends lie outside the friction cone (thesis Table 3.1's
    sliding coefficient less transfer's 20% margin) are dropped, and so are
    near-duplicates of a better one.

    Raises:
      ValueError: no chord of the object can be grasped (too wide or too thin).
    """
    return _grasp_frames(_ByDigest(spec), float(max_width), int(seed), int(samples))


@functools.lru_cache(maxsize=64)
def _grasp_frames(
    key: _ByDigest, max_width: float, seed: int, samples: int
) -> tuple[GraspFrame, ...]:
    spec = key.spec
    caster = _Caster(spec)
    model = caster.physics.model
    xpos, rbound = caster.physics.data.geom_xpos, model.geom_rbound
    low = np.min(xpos - rbound[:, None], axis=0)
    high = np.max(xpos + rbound[:, None], axis=0)
    reach = float(np.linalg.norm(high - low)) + 0.01
    rng = np.random.default_rng([seed, samples])
    cone = 1.0 / np.sqrt(1.0 + _FRICTION**2)  # cos of the cone's half-angle
    lines: list[tuple[np.ndarray, np.ndarray, str]] = [
        (caster.origin.copy(), caster.inertia_axes[:, i] * sign, "principal")
        for i in range(3)
        for sign in (1.0, -1.0)
    ]
    spread = 0.25 * float(np.min(high - low))
    while len(lines) < samples:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        u, v = _perpendiculars(d)
        shift = rng.uniform(-spread, spread, size=2)
        lines.append((caster.origin + shift[0] * u + shift[1] * v, d, "sampled"))
    frames = [
        frame
        for point, d, source in lines
        if (frame := _chord(caster, point, d, reach, source)) is not None
        and frame.width <= max_width
        and frame.antipodal >= cone
    ]
    frames.sort(key=lambda f: -f.score)
    kept: list[GraspFrame] = []
    for frame in frames:
        axis, centre = np.array(frame.axis), np.array(frame.centre)
        if not any(
            np.arccos(min(1.0, abs(float(axis @ np.array(k.axis))))) < _SAME_AXIS
            and np.linalg.norm(centre - np.array(k.centre)) < _SAME_CENTRE
            for k in kept
        ):
            kept.append(frame)
    if not kept:
        raise ValueError(
            f"prop {spec.name!r}: no chord of it is both antipodal (its end faces within the "
            f"friction cone) and between {_MIN_WIDTH * 1e3:.0f} mm and {max_width * 1e3:.0f} "
            f"mm long, the hand's aperture; is it too large or too thin to pinch?"
        )
    return tuple(kept)

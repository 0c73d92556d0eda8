"""Pose adaptation: hovering and over-penetrating contacts (thesis Alg. 3.1).

For each finger, its proximity to the object is MuJoCo's own signed distance
(``mj_geomDistance``) from the nearest of its capsules:

* ``0 < proximity <= margin`` (hovering): a brute-force search over joint
  changes ``{0, j_step, ..., j_max}`` for the three flexion joints (closing)
  and ``{-j_max, ..., j_max}`` for the abduction joint takes the change of
  smallest norm that brings the finger's intended segment (the capsule
  nearest the object: the fingertip pad of a hovering fingertip) into
  contact (proximity < 0), and only failing that any of its segments. The
  thesis searched ``{0 .. j_max}^4``; abduction gets both signs here because
  a hovering finger may need to move sideways either way.
  If no change on that grid reaches, the finger's nearest point is moved
  straight at the object through its contact Jacobian (``_reach``).
* ``proximity < -r_max`` (over-penetration, from the data or the search):
  the deepest contact point is moved out along the contact normal by
  ``r_step`` per iteration, through the pseudo-inverse of the finger's
  translational contact Jacobian (``mj_jac``), until the depth is <= r_max.
* Fingers farther than ``margin`` (unless the data labels them in contact),
  or in contact within ``r_max``, are left exactly as they are.

``reclose_fingers`` gives other readings of a grasp, which transfer falls
back on when the adapted grasp does not stand: each finger labelled in
contact is opened along its closing line (the line in joint space from its
open pose through its observed pose) and closed again until it first touches
the object, at ``contact_depth``. Where Alg. 3.1 moves a hovering or
penetrating finger by the smallest joint change, which may be sideways, and
pushes a penetrating one out along the contact normal, re-closing puts every
labelled finger on the surface it approached while closing, with the shape
of its observed pose. That also repairs a labelled finger observed closed
past the object (curled under it, or out the far side of a small one),
which no local move can bring back to the side it grasps from.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Sequence

import mujoco
import numpy as np

from grab_suite.entities import FINGERS
from grab_suite.scene import GraspScene

__all__ = ["AdaptationConfig", "AdaptationResult", "adapt_pose", "closing_line", "reclose_fingers"]


@dataclasses.dataclass(frozen=True)
class AdaptationConfig:
    """Parameters of Alg. 3.1.

    Attributes:
      margin: Proximity margin m (m) within which a finger should touch: the
        GRAB contact threshold of 4.5 mm (thesis Sec. 3.3).
      j_step: Joint change step (rad) of the hovering search.
      j_max: Largest joint change (rad) of the hovering search; 0.3 rad moves
        a fingertip about 15 mm on a 5 cm lever, several times the 1-4 mm
        hovering gaps seen in mocap (thesis Sec. 3.3).
      r_max: Largest accepted penetration (m): the solimp width of 1 mm
        (thesis Sec. 3.11), beyond which the contact is at full impedance.
      r_step: Step along the contact normal (m) per penetration iteration.
      max_penetration_iterations: Cap on those iterations per finger.
      contact_depth: Penetration (m) at which ``reclose_fingers`` stops a
        closing finger: half the solimp width of 1 mm (thesis Sec. 3.11; the
        half is our choice, as for the synthetic grasps), so the contact sits
        on the impedance ramp, within ``r_max``.
    """

    margin: float = 0.0045
    j_step: float = 0.025
    j_max: float = 0.3
    r_max: float = 0.001
    r_step: float = 0.0002
    max_penetration_iterations: int = 200
    contact_depth: float = 0.0005

    def __post_init__(self) -> None:
        for name in ("margin", "j_step", "j_max", "r_max", "r_step", "contact_depth"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"AdaptationConfig.{name} must be positive, got {value!r}")
        if self.j_step > self.j_max:
            raise ValueError("AdaptationConfig.j_step must not exceed j_max")
        if self.contact_depth > self.r_max:
            raise ValueError("AdaptationConfig.contact_depth must not exceed r_max")


@dataclasses.dataclass(frozen=True)
class AdaptationResult:
    """Corrected finger angles and what happened to each finger.

    Attributes:
      qpos: (20,) corrected joint angles.
      actions: finger -> one of "far" (beyond the margin, untouched), "ok"
        (in contact within r_max, untouched), "hover_fixed", "penetration_fixed",
        "hover_unresolved", "penetration_unresolved"; from ``reclose_fingers``:
        "reclosed", "not_reclosed" (no contact along its closing line: left as
        it was) and "kept" (not labelled in contact: left as it was).
      proximity_before, proximity_after: finger -> signed distance (m).
    """

    qpos: np.ndarray
    actions: dict[str, str]
    proximity_before: dict[str, float]
    proximity_after: dict[str, float]

    @property
    def fingers_in_contact(self) -> tuple[str, ...]:
        return tuple(f for f in FINGERS if self.proximity_after[f] <= 0.0)


def _search_offsets(config: AdaptationConfig) -> np.ndarray:
    """All joint changes of the hovering search, sorted by norm (ties: lexicographic)."""
    n = round(config.j_max / config.j_step)
    steps = config.j_step * np.arange(n + 1)
    abduction = config.j_step * np.arange(-n, n + 1)
    grid = np.array(list(itertools.product(abduction, steps, steps, steps)))
    order = np.lexsort((*grid.T[::-1], np.linalg.norm(grid, axis=1)))
    return grid[order][1:]  # the zero change is the current pose


def _chain(scene: GraspScene, finger: str) -> tuple[slice, np.ndarray, np.ndarray, np.ndarray]:
    """A finger's joint slice in qpos, its joint limits, and its dofs."""
    f = FINGERS.index(finger)
    joints = slice(4 * f, 4 * f + 4)
    return joints, scene.ranges[joints, 0], scene.ranges[joints, 1], scene.finger_dofs(finger)


def _nearest_geom(scene: GraspScene, q: np.ndarray, finger: str) -> int:
    """The finger's capsule nearest the object: the segment meant to touch it."""
    return min(scene.finger_geoms[finger], key=lambda g: scene.kinematic_distance(q, [g]))


def _fix_hover(scene: GraspScene, q: np.ndarray, finger: str, offsets: np.ndarray) -> bool:
    """Closes a hovering finger onto the object by the smallest joint change.

    The change is ranked first by whether the intended segment (the capsule
    nearest the object, for a fingertip hovering over its target the distal
    pad) makes the contact, then by its norm: a change that lands another
    segment (the middle phalanx swinging in first) would lose the pad
    contact and with it the opposition the grasp was built on. Only if the
    intended segment cannot reach is any segment accepted.
    """
    f = FINGERS.index(finger)
    joints = slice(4 * f, 4 * f + 4)
    lo, hi = scene.ranges[joints, 0], scene.ranges[joints, 1]
    base = q[joints].copy()
    inside = np.all((base + offsets >= lo) & (base + offsets <= hi), axis=1)
    candidates = base + offsets[inside]
    for geoms in ([_nearest_geom(scene, q, finger)], scene.finger_geoms[finger]):
        for candidate in candidates:
            trial = q.copy()
            trial[joints] = candidate
            if scene.kinematic_distance(trial, geoms) < 0.0:
                q[joints] = candidate
                return True
    return False


def _reach(scene: GraspScene, q: np.ndarray, finger: str, config: AdaptationConfig) -> bool:
    """Moves a hovering finger's nearest point straight at the object until it touches.

    The fallback when the joint-grid search cannot bridge the gap (a thumb,
    whose closing direction mixes all four joints, or a gap beyond
    ``j_max``): each iteration steps the nearest point of the finger's
    nearest capsule towards the nearest point of the object, by the gap plus
    ``r_step`` at most, through the pseudo-inverse of its translational
    Jacobian (``mj_jac``), as the penetration fix does outwards.
    """
    joints, lo, hi, dofs = _chain(scene, finger)
    model, data = scene.physics.model.ptr, scene.physics.data.ptr
    jacp = np.zeros((3, scene.physics.model.nv))
    fromto = np.zeros(6)
    for _ in range(config.max_penetration_iterations):
        scene.joints.qpos = q
        scene.physics.forward()
        best = None
        for geom in scene.finger_geoms[finger]:
            for piece in scene.object_geoms:
                d = mujoco.mj_geomDistance(model, data, geom, piece, 0.5, fromto)
                if best is None or d < best[0]:
                    best = (d, geom, fromto.copy())
        gap, geom, points = best
        if gap < 0.0:
            return True
        towards = points[3:] - points[:3]
        norm = np.linalg.norm(towards)
        if norm < 1e-12:
            return False
        mujoco.mj_jac(model, data, jacp, None, points[:3], scene.physics.model.geom_bodyid[geom])
        move = min(gap + config.r_step, 5 * config.r_step) * towards / norm
        step = np.linalg.pinv(jacp[:, dofs]) @ move
        new = np.clip(q[joints] + step, lo, hi)
        if np.allclose(new, q[joints], atol=1e-9):
            return False  # at the joint limits
        q[joints] = new
    return scene.distance(q, scene.finger_geoms[finger]) < 0.0


def _deepest_contact(scene: GraspScene, finger: str) -> tuple[np.ndarray, np.ndarray, int, float]:
    """(point, normal into the object, hand geom, distance) of the finger's deepest contact."""
    data = scene.physics.data
    best = None
    geoms = scene.finger_geoms[finger]
    for i in range(data.ncon):
        c = data.contact[i]
        if c.geom1 in scene.object_geoms and c.geom2 in geoms:
            into, geom = -c.frame[:3], c.geom2  # normal points geom1 -> geom2
        elif c.geom2 in scene.object_geoms and c.geom1 in geoms:
            into, geom = c.frame[:3], c.geom1
        else:
            continue
        if best is None or c.dist < best[3]:
            best = (np.array(c.pos), np.array(into), int(geom), float(c.dist))
    return best


def _fix_penetration(
    scene: GraspScene, q: np.ndarray, finger: str, config: AdaptationConfig
) -> bool:
    joints, lo, hi, dofs = _chain(scene, finger)
    model, data = scene.physics.model.ptr, scene.physics.data.ptr
    jacp = np.zeros((3, scene.physics.model.nv))
    for _ in range(config.max_penetration_iterations):
        scene.joints.qpos = q
        scene.physics.forward()
        if scene.distance(q, scene.finger_geoms[finger]) >= -config.r_max:
            return True
        contact = _deepest_contact(scene, finger)
        if contact is None:
            return True
        point, into, geom, _ = contact
        body = scene.physics.model.geom_bodyid[geom]
        mujoco.mj_jac(model, data, jacp, None, point, body)
        step = np.linalg.pinv(jacp[:, dofs]) @ (-config.r_step * into)
        q[joints] = np.clip(q[joints] + step, lo, hi)
    return scene.distance(q, scene.finger_geoms[finger]) >= -config.r_max


def adapt_pose(
    scene: GraspScene,
    qpos: np.ndarray,
    object_pos: np.ndarray,
    object_quat: np.ndarray,
    config: AdaptationConfig = AdaptationConfig(),
    *,
    in_contact: Sequence[str] = (),
) -> AdaptationResult:
    """Runs Alg. 3.1 on a grasp given in the wrist frame.

    ``in_contact`` names the fingers the data marks as touching the object
    (GRAB's contact labels, an episode's ``fingers_in_contact``): a hovering
    one of them is closed onto the object from any distance the search can
    bridge, not only within ``config.margin``, since the mocap error that
    lifted it off (thesis Sec. 3.3) does not make it any less a contact.
    """
    scene.set_state(qpos, object_pos, object_quat)
    q = np.array(qpos, dtype=float)
    offsets = None
    actions, before, after = {}, {}, {}
    for finger in FINGERS:
        geoms = scene.finger_geoms[finger]
        proximity = scene.distance(q, geoms)
        before[finger] = proximity
        if proximity > config.margin and finger not in in_contact:
            actions[finger] = "far"
        elif proximity > 0.0:
            if offsets is None:
                offsets = _search_offsets(config)
            ok = _fix_hover(scene, q, finger, offsets)
            if not ok:
                trial = q.copy()
                if _reach(scene, trial, finger, config):
                    q[:] = trial
                    ok = True
            actions[finger] = "hover_fixed" if ok else "hover_unresolved"
        elif proximity >= -config.r_max:
            actions[finger] = "ok"
        else:
            actions[finger] = "penetration"
        if actions[finger] in ("hover_fixed", "penetration"):
            if scene.distance(q, geoms) < -config.r_max:
                ok = _fix_penetration(scene, q, finger, config)
                if actions[finger] == "penetration":
                    actions[finger] = "penetration_fixed" if ok else "penetration_unresolved"
            elif actions[finger] == "penetration":
                actions[finger] = "penetration_fixed"
        after[finger] = scene.distance(q, geoms)
    scene.set_state(q, object_pos, object_quat)
    return AdaptationResult(qpos=q, actions=actions, proximity_before=before, proximity_after=after)


# Below this change (rad) between a finger's open and observed poses its
# closing line has no direction of its own: it closes towards full flexion.
_STRAIGHT = 0.05


def closing_line(
    scene: GraspScene, qpos: np.ndarray, finger: str
) -> tuple[Callable[[float], np.ndarray], float]:
    """A finger's closing line through its pose: ``(path, stop)``.

    ``path(s)`` gives the finger's four joint angles: its open pose at
    ``s = 0``, its pose in ``qpos`` at ``s = 1``, and beyond, up to ``stop``
    (>= 1), where the first joint that moves reaches its limit (joints are
    clipped to their ranges along the way). A finger's open pose is its pose
    with its flexion joints straight and its abduction kept; the thumb's is
    straight with its CMC in full palmar abduction (the upper end of its
    range), the thumb spread away from the palm as a hand opens to grasp.
    A finger (nearly) straight in ``qpos`` closes towards full flexion.
    """
    joints, lo, hi, _ = _chain(scene, finger)
    current = np.clip(qpos[joints], lo, hi)
    open_ = np.zeros(4)
    open_[0] = hi[0] if finger == "thumb" else current[0]
    open_ = np.clip(open_, lo, hi)
    direction = current - open_
    if np.linalg.norm(direction) < _STRAIGHT:
        direction = np.concatenate([[0.0], hi[1:] - open_[1:]])
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = np.where(
            direction > 0,
            (hi - open_) / direction,
            np.where(direction < 0, (lo - open_) / direction, np.inf),
        )
    stop = max(1.0, float(np.min(reach)))
    return (lambda s: np.clip(open_ + s * direction, lo, hi)), stop


def reclose_fingers(
    scene: GraspScene,
    qpos: np.ndarray,
    object_pos: np.ndarray,
    object_quat: np.ndarray,
    fingers: Sequence[str],
    config: AdaptationConfig = AdaptationConfig(),
) -> AdaptationResult:
    """Re-closes each of ``fingers`` along its closing line until it first touches.

    Each finger (in ``FINGERS`` order) is opened to the open end of its
    ``closing_line`` and closed along it to the first pose at which its
    capsules reach ``config.contact_depth`` into the object
    (``synthesis.closing.first_contact``, on MuJoCo's ``mj_geomDistance``).
    A finger whose open pose already touches the object, or that never
    reaches it, is left as it was ("not_reclosed"); fingers not listed are
    left as they are ("kept").
    """
    # Imported here: grab_suite.synthesis imports this module (its generator
    # adapts the fingers it leaves out of a grasp), and its closing routine is
    # the one every synthetic grasp was closed with.
    from grab_suite.synthesis.closing import first_contact

    scene.set_state(qpos, object_pos, object_quat)
    q = np.array(qpos, dtype=float)
    actions, before, after = {}, {}, {}
    for finger in FINGERS:
        geoms = scene.finger_geoms[finger]
        joints = _chain(scene, finger)[0]
        before[finger] = scene.distance(q, geoms)
        if finger not in fingers:
            actions[finger] = "kept"
        else:
            path, stop = closing_line(scene, q, finger)

            def distance_at(s: float, path=path, joints=joints, geoms=geoms) -> float:
                trial = q.copy()
                trial[joints] = path(s)
                return scene.kinematic_distance(trial, geoms)

            s = first_contact(distance_at, config.contact_depth, start=0.0, stop=stop)
            if s is None:
                actions[finger] = "not_reclosed"
            else:
                q[joints] = path(s)
                actions[finger] = "reclosed"
        after[finger] = scene.distance(q, geoms)
    scene.set_state(q, object_pos, object_quat)
    return AdaptationResult(qpos=q, actions=actions, proximity_before=before, proximity_after=after)

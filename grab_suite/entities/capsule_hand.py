"""A capsule hand generated from a subject's skeleton (thesis Sec. 3.6).

One capsule per segment (4 per finger), 4 hinge joints per finger (20 in
all), one torque motor per joint (the thesis's "joint forces"), a palm box and
a site on each of the 15 contact segments. The hand has no joint to the world:
a task adds it with ``arena.add_free_entity(hand)`` and welds
``hand.root_body`` to a mocap target.

Kinematics. Every body frame is parallel to the wrist frame at the rest pose
(all joints zero), so the capsules run exactly between the skeleton's
keypoints. Flexion axes are perpendicular to the segment and to the direction
it flexes towards (the palm for fingers; across the palm for the thumb),
abduction axes lie along the palmar normal.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping, Sequence

import numpy as np
from dm_control import composer, mjcf
from dm_control.composer.observation import observable

from grab_suite import physics_defaults
from grab_suite.entities.skeleton import (
    FINGER_JOINT_KEYPOINTS,
    FINGERS,
    KEYPOINT_NAMES,
    SEGMENT_NAMES,
    HandSkeleton,
)

__all__ = [
    "CONTACT_SEGMENTS",
    "DEFAULT_FORCE_LIMITS",
    "DEFAULT_JOINT_RANGES_DEG",
    "JOINT_NAMES",
    "CapsuleHand",
    "CapsuleHandObservables",
    "JointSpec",
    "joint_specs",
]

# Joints of each finger, proximal to distal (fingers: MCP abduction,
# MCP flexion, PIP, DIP; thumb CMC x2, MCP, IP).
_FINGER_JOINTS = ("mcp_abd", "mcp_flex", "pip", "dip")
_THUMB_JOINTS = ("cmc_abd", "cmc_flex", "mcp", "ip")
JOINT_NAMES: tuple[str, ...] = tuple(
    f"{finger}_{j}"
    for finger in FINGERS
    for j in (_THUMB_JOINTS if finger == "thumb" else _FINGER_JOINTS)
)

CONTACT_SEGMENTS: tuple[str, ...] = tuple(
    f"{finger}_{seg}" for finger in FINGERS for seg in SEGMENT_NAMES[1:]
)

# Active ranges of motion in degrees (negative = extension / ulnar side).
# Finger flexion: Hume et al. (1990), "Functional range of motion of the
# joints of the hand", J. Hand Surg. 15A:240-243 (active MCP 0-100, PIP
# 0-105, DIP 0-85 deg; thumb MCP 0-56, IP 0-73 deg), with hyperextension and
# MCP abduction of about 20 deg and thumb CMC ranges from the American Academy
# of Orthopaedic Surgeons (1965), "Joint Motion: Method of Measuring and
# Recording".
DEFAULT_JOINT_RANGES_DEG: Mapping[str, tuple[float, float]] = {
    "mcp_abd": (-20.0, 20.0),
    "mcp_flex": (-20.0, 100.0),
    "pip": (0.0, 105.0),
    "dip": (-5.0, 85.0),
    "cmc_abd": (-15.0, 60.0),
    "cmc_flex": (-15.0, 50.0),
    "mcp": (-10.0, 56.0),
    "ip": (-15.0, 73.0),
}

# Motor torque limits in N*m. Derived from a maximal fingertip force of 50 N
# (adult tip-pinch strength about 5 kgf, Mathiowetz et al. (1985), "Grip and
# pinch strength: normative data for adults", Arch. Phys. Med. Rehabil.
# 66:69-74) times the joint-to-fingertip distance of the default adult
# skeleton (index MCP 0.082 m, PIP 0.042 m, DIP 0.020 m; thumb CMC 0.106 m,
# MCP 0.060 m, IP 0.028 m), rounded. Abduction gets a third of the MCP
# flexion limit (lateral finger strength is well below flexion strength).
DEFAULT_FORCE_LIMITS: Mapping[str, float] = {
    "mcp_abd": 1.4,
    "mcp_flex": 4.1,
    "pip": 2.1,
    "dip": 1.0,
    "cmc_abd": 5.3,
    "cmc_flex": 5.3,
    "mcp": 3.0,
    "ip": 1.4,
}

# Soft-tissue density of the hand, 1160 kg/m^3: Dempster (1955), as tabulated
# in Winter, "Biomechanics and Motor Control of Human Movement", Table 4.1.
HAND_DENSITY = 1160.0

# Numerical joint parameters (not physiological): a small armature and damping
# keep the light distal segments stable at the 1 ms timestep (thesis
# Sec. 3.11) under motor torques of a few N*m.
JOINT_ARMATURE = 1e-4  # kg*m^2
JOINT_DAMPING = 0.01  # N*m*s/rad

_ROOT_BODY = "palm"
_PALM_GEOM = "palm"
_PALMAR_THUMB_BLEND = 0.5  # The thumb flexes half towards -y, half into the palm.


@dataclasses.dataclass(frozen=True)
class JointSpec:
    """A hand joint: its name, axis in the wrist frame, range (rad) and motor limit (N*m)."""

    name: str
    axis: tuple[float, float, float]
    range: tuple[float, float]
    force_limit: float


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = np.linalg.norm(v)
    if n < 1e-9:
        raise ValueError(f"cannot build a joint axis for {what}: degenerate direction {v}")
    return v / n


def _orthogonal(v: np.ndarray, to: np.ndarray, what: str) -> np.ndarray:
    return _unit(v - np.dot(v, to) * to, what)


@dataclasses.dataclass(frozen=True)
class _SpecsKey:
    """Cache key of :func:`joint_specs`: the rest pose's bytes and the limits."""

    keypoints: bytes
    force_limits: tuple[tuple[str, float], ...]
    skeleton: HandSkeleton = dataclasses.field(compare=False, hash=False)


def joint_specs(
    skeleton: HandSkeleton, force_limits: Mapping[str, float] = DEFAULT_FORCE_LIMITS
) -> dict[str, list[JointSpec]]:
    """Joint axes, ranges and motor limits for each finger, in the wrist frame.

    The first two specs of a finger act at its proximal body (in that order),
    the third and fourth at its middle and distal bodies. Results are cached
    by the rest pose's keypoints (synthesis and retargeting ask for the same
    hand's axes thousands of times); each call returns fresh lists.
    """
    key = _SpecsKey(
        keypoints=np.ascontiguousarray(skeleton.keypoints, dtype=np.float64).tobytes(),
        force_limits=tuple(sorted((k, float(v)) for k, v in force_limits.items())),
        skeleton=skeleton,
    )
    return {finger: list(specs) for finger, specs in _joint_specs(key).items()}


@functools.lru_cache(maxsize=256)
def _joint_specs(key: _SpecsKey) -> dict[str, tuple[JointSpec, ...]]:
    skeleton, force_limits = key.skeleton, dict(key.force_limits)
    palmar = skeleton.palmar_normal  # out of the palm: -z for the default hand
    specs: dict[str, tuple[JointSpec, ...]] = {}
    for finger in FINGERS:
        names = FINGER_JOINT_KEYPOINTS[finger]
        kp = [skeleton.keypoint(f"{finger}_{n}") for n in names]
        kinds = _THUMB_JOINTS if finger == "thumb" else _FINGER_JOINTS
        if finger == "thumb":
            # The thumb closes towards the fingers (-y) and into the palm.
            towards = _unit(
                _PALMAR_THUMB_BLEND * np.array([0.0, -1.0, 0.0]) + _PALMAR_THUMB_BLEND * palmar,
                "thumb",
            )
        else:
            towards = palmar
        axes = []
        # Two axes at the first joint: flexion perpendicular to the segment
        # and the closing direction, and abduction perpendicular to both.
        # Positive abduction moves a finger towards the thumb side (radial)
        # and the thumb out of the palm plane (palmar abduction).
        d0 = _unit(kp[1] - kp[0], f"{finger} proximal")
        flex0 = _unit(np.cross(d0, _orthogonal(towards, d0, finger)), finger)
        abd0 = _unit(np.cross(d0, flex0), finger)
        axes += [abd0, flex0]
        for k in (1, 2):
            d = _unit(kp[k + 1] - kp[k], f"{finger} segment {k}")
            axes.append(_unit(np.cross(d, _orthogonal(towards, d, finger)), finger))
        specs[finger] = tuple(
            JointSpec(
                name=f"{finger}_{kind}",
                axis=tuple(float(a) for a in axis),
                range=tuple(float(np.radians(r)) for r in DEFAULT_JOINT_RANGES_DEG[kind]),
                force_limit=float(force_limits[kind]),
            )
            for kind, axis in zip(kinds, axes)
        )
    return specs


class CapsuleHand(composer.Entity):
    """A capsule hand sized from a :class:`HandSkeleton`."""

    def _build(
        self,
        skeleton: HandSkeleton | None = None,
        *,
        name: str = "capsule_hand",
        force_limits: Mapping[str, float] | None = None,
        params: physics_defaults.PhysicsParameters = physics_defaults.DEFAULT,
        self_collision: bool = True,
        density: float = HAND_DENSITY,
    ) -> None:
        """Builds the hand.

        Args:
          skeleton: Rest-pose keypoints and radii; the default adult hand if None.
          name: MJCF model name.
          force_limits: Motor torque limit in N*m per joint kind (keys of
            ``DEFAULT_FORCE_LIMITS``); missing kinds keep their defaults.
          params: Contact parameters written into every hand geom.
          self_collision: If True, non-adjacent segments of the hand collide
            with each other (adjacent ones are always excluded). If False the
            hand never collides with itself.
          density: Segment density in kg/m^3.
        """
        skeleton = HandSkeleton.default() if skeleton is None else skeleton
        if not isinstance(skeleton, HandSkeleton):
            raise TypeError(f"skeleton must be a HandSkeleton, got {type(skeleton).__name__}")
        limits = dict(DEFAULT_FORCE_LIMITS)
        for kind, value in (force_limits or {}).items():
            if kind not in DEFAULT_FORCE_LIMITS:
                raise ValueError(
                    f"unknown joint kind {kind!r} in force_limits; valid: "
                    f"{', '.join(DEFAULT_FORCE_LIMITS)}"
                )
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"force limit for {kind!r} must be > 0, got {value!r}")
            limits[kind] = float(value)
        if not (np.isfinite(density) and density > 0):
            raise ValueError(f"density must be > 0, got {density!r}")
        self._skeleton = skeleton
        self._joint_specs = joint_specs(skeleton, limits)

        root = mjcf.RootElement(model=name)
        self._mjcf_root = root
        root.default.geom.density = density
        root.default.joint.armature = JOINT_ARMATURE
        root.default.joint.damping = JOINT_DAMPING
        root.default.joint.limited = True
        # See physics_defaults for the bit layout: hand geoms always touch
        # objects, and touch each other only with self_collision.
        affinity = physics_defaults.OBJECT_COLLISION_BIT
        if self_collision:
            affinity |= physics_defaults.HAND_COLLISION_BIT
        collision = dict(contype=physics_defaults.HAND_COLLISION_BIT, conaffinity=affinity)
        self._root_body = root.worldbody.add("body", name=_ROOT_BODY)
        self._wrist_site = self._root_body.add(
            "site", name="wrist", size=[0.004], rgba=[0.6, 0.2, 0.8, 1]
        )
        # Wrist velocities measured on the hand (not copied from the mocap
        # target), in the world frame.
        self._wrist_linvel = root.sensor.add(
            "framelinvel", name="wrist_linvel", objtype="site", objname=self._wrist_site
        )
        self._wrist_angvel = root.sensor.add(
            "frameangvel", name="wrist_angvel", objtype="site", objname=self._wrist_site
        )
        self._palm_geom = self._root_body.add(
            "geom",
            name=_PALM_GEOM,
            type="box",
            rgba=[0.85, 0.7, 0.6, 1],
            **collision,
            **_palm_box(skeleton),
        )

        segment_geoms, contact_geoms, sites, joints, actuators = [], [], [], [], []
        kp_index = {n: i for i, n in enumerate(KEYPOINT_NAMES)}
        for f, finger in enumerate(FINGERS):
            names = [f"{finger}_{n}" for n in FINGER_JOINT_KEYPOINTS[finger]]
            points = [np.zeros(3)] + [skeleton.keypoints[kp_index[n]] for n in names]
            radii = skeleton.radii[4 * f : 4 * f + 4]
            rgba = _FINGER_RGBA[finger]
            # Metacarpal: rigid with the palm, from the wrist to the MCP/CMC.
            segment_geoms.append(
                self._root_body.add(
                    "geom",
                    name=f"{finger}_metacarpal",
                    type="capsule",
                    fromto=np.concatenate([points[0], points[1]]),
                    size=[radii[0]],
                    rgba=rgba,
                    **collision,
                )
            )
            parent, parent_pos = self._root_body, points[0]
            specs = iter(self._joint_specs[finger])
            for s in range(1, 4):
                body = parent.add(
                    "body", name=f"{finger}_{SEGMENT_NAMES[s]}", pos=points[s] - parent_pos
                )
                for _ in range(2 if s == 1 else 1):
                    spec = next(specs)
                    joint = body.add(
                        "joint", name=spec.name, type="hinge", axis=spec.axis, range=spec.range
                    )
                    joints.append(joint)
                    actuators.append(
                        root.actuator.add(
                            "motor",
                            name=spec.name,
                            joint=joint,
                            ctrlrange=[-spec.force_limit, spec.force_limit],
                            ctrllimited=True,
                        )
                    )
                seg = points[s + 1] - points[s]
                geom = body.add(
                    "geom",
                    name=f"{finger}_{SEGMENT_NAMES[s]}",
                    type="capsule",
                    fromto=np.concatenate([np.zeros(3), seg]),
                    size=[radii[s]],
                    rgba=rgba,
                    **collision,
                )
                segment_geoms.append(geom)
                contact_geoms.append(geom)
                sites.append(
                    body.add(
                        "site",
                        name=f"{finger}_{SEGMENT_NAMES[s]}",
                        type="capsule",
                        fromto=np.concatenate([np.zeros(3), seg]),
                        size=[radii[s] * 1.05],
                        rgba=[0, 0, 0, 0],
                        group=4,
                    )
                )
                # Adjacent segments overlap at the joint by construction.
                root.contact.add("exclude", body1=parent, body2=body)
                parent, parent_pos = body, points[s]
        physics_defaults.apply_contact([self._palm_geom, *segment_geoms], params)

        self._segment_geoms = tuple(segment_geoms)
        self._contact_geoms = tuple(contact_geoms)
        self._contact_sites = tuple(sites)
        self._joints = tuple(joints)
        self._actuators = tuple(actuators)

    def _build_observables(self) -> CapsuleHandObservables:
        return CapsuleHandObservables(self)

    # -- Read-only MJCF handles ----------------------------------------------

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self._mjcf_root

    @property
    def skeleton(self) -> HandSkeleton:
        return self._skeleton

    @property
    def root_body(self) -> mjcf.Element:
        """The palm body; a task welds it to the mocap wrist target."""
        return self._root_body

    @property
    def palm_geom(self) -> mjcf.Element:
        return self._palm_geom

    @property
    def wrist_site(self) -> mjcf.Element:
        return self._wrist_site

    @property
    def wrist_linear_velocity_sensor(self) -> mjcf.Element:
        return self._wrist_linvel

    @property
    def wrist_angular_velocity_sensor(self) -> mjcf.Element:
        return self._wrist_angvel

    @property
    def joints(self) -> tuple[mjcf.Element, ...]:
        """The 20 hinge joints, ordered as ``JOINT_NAMES``."""
        return self._joints

    @property
    def actuators(self) -> tuple[mjcf.Element, ...]:
        """The 20 torque motors, one per joint, in joint order."""
        return self._actuators

    @property
    def segment_geoms(self) -> tuple[mjcf.Element, ...]:
        """The 20 segment capsules, ordered as ``skeleton.SEGMENTS``."""
        return self._segment_geoms

    @property
    def contact_geoms(self) -> tuple[mjcf.Element, ...]:
        """The 15 contact-segment capsules, ordered as ``CONTACT_SEGMENTS``."""
        return self._contact_geoms

    @property
    def contact_sites(self) -> tuple[mjcf.Element, ...]:
        """One site per contact segment, shaped like its capsule."""
        return self._contact_sites

    @property
    def joint_specs(self) -> tuple[JointSpec, ...]:
        """Axis, range and motor limit of every joint, in joint order."""
        return tuple(s for finger in FINGERS for s in self._joint_specs[finger])

    @property
    def force_limits(self) -> np.ndarray:
        """(20,) motor torque limits in N*m, in joint order."""
        return np.array([s.force_limit for s in self.joint_specs])

    def finger_joints(self, finger: str) -> tuple[mjcf.Element, ...]:
        """The 4 joints of ``finger`` (one of ``FINGERS``)."""
        if finger not in FINGERS:
            raise ValueError(f"unknown finger {finger!r}; valid: {', '.join(FINGERS)}")
        i = FINGERS.index(finger)
        return self._joints[4 * i : 4 * i + 4]

    def finger_geoms(self, finger: str) -> tuple[mjcf.Element, ...]:
        """The 3 contact capsules of ``finger``."""
        if finger not in FINGERS:
            raise ValueError(f"unknown finger {finger!r}; valid: {', '.join(FINGERS)}")
        i = FINGERS.index(finger)
        return self._contact_geoms[3 * i : 3 * i + 3]


_FINGER_RGBA = {
    "thumb": [0.85, 0.33, 0.31, 1],
    "index": [0.95, 0.65, 0.25, 1],
    "middle": [0.45, 0.75, 0.35, 1],
    "ring": [0.30, 0.55, 0.85, 1],
    "pinky": [0.60, 0.40, 0.80, 1],
}


def _palm_box(skeleton: HandSkeleton) -> dict[str, Sequence[float]]:
    """A box filling the palm between the wrist and the four finger knuckles."""
    knuckles = np.array([skeleton.keypoint(f"{f}_mcp") for f in FINGERS[1:]])
    radii = skeleton.radii[[4 * i for i in range(1, 5)]]
    dorsal = -skeleton.palmar_normal  # out of the back of the hand: box +z
    x_axis = _orthogonal(skeleton.keypoint("middle_mcp"), dorsal, "palm")
    y_axis = _unit(np.cross(dorsal, x_axis), "palm")
    along = knuckles @ x_axis
    across = knuckles @ y_axis
    half = np.array(
        [
            0.5 * along.mean(),
            0.5 * (across.max() - across.min()) + radii.mean(),
            radii.mean(),
        ]
    )
    centre = x_axis * half[0] + y_axis * 0.5 * (across.max() + across.min())
    return {"pos": centre, "size": half, "xyaxes": np.concatenate([x_axis, y_axis])}


class CapsuleHandObservables(composer.Observables):
    """Proprioception of the capsule hand (thesis Table 3.3)."""

    _entity: CapsuleHand

    @composer.observable
    def joints_pos(self) -> observable.MJCFFeature:
        """Joint angles (20, rad)."""
        return observable.MJCFFeature("qpos", self._entity.joints)

    @composer.observable
    def joints_vel(self) -> observable.MJCFFeature:
        """Joint angular velocities (20, rad/s)."""
        return observable.MJCFFeature("qvel", self._entity.joints)

    @composer.observable
    def joints_torque(self) -> observable.MJCFFeature:
        """Motor torques applied at the last step (20, N*m): the previous joint forces."""
        return observable.MJCFFeature("force", self._entity.actuators)

    @composer.observable
    def wrist_linear_velocity(self) -> observable.MJCFFeature:
        """Wrist linear velocity (3, m/s, world frame), from a framelinvel sensor."""
        return observable.MJCFFeature("sensordata", self._entity.wrist_linear_velocity_sensor)

    @composer.observable
    def wrist_angular_velocity(self) -> observable.MJCFFeature:
        """Wrist angular velocity (3, rad/s, world frame), from a frameangvel sensor."""
        return observable.MJCFFeature("sensordata", self._entity.wrist_angular_velocity_sensor)

    @composer.observable
    def segment_lengths(self) -> observable.Generic:
        """Segment lengths (20, m), constant per hand: the hand's size."""
        lengths = self._entity.skeleton.segment_lengths.astype(np.float64)
        return observable.Generic(lambda physics: lengths)

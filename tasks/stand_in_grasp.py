"""A stand-in grasp: the object under the palm, fingers closed onto it.

Until episodes come from human data (grab_suite.data, issue 3) and are made
to stand by the transfer pipeline (issue 4), a task grasps its prop this way:

1. The grasp is computed in the wrist frame; the task holds the wrist still.
2. The object is raised under the palm until it touches it with a contact
   distance of ``-penetration`` (MuJoCo's ``mj_geomDistance``).
3. Each finger moves its three flexion joints together, in proportion to
   their ranges, from full extension towards full flexion, and stops where
   one of its capsules first reaches the same contact distance with the
   object (scan, then bisection on the closing fraction). A finger that
   never touches, or touches even fully extended, keeps its rest pose and
   does not count as in contact.
4. The fingers in contact press with ``grip_fraction`` of their motor limits
   on their flexion joints; abduction joints get no torque.

Everything is computed with MuJoCo's own kinematics and distance queries.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from dm_control import mjcf

from grab_suite.entities import FINGERS, CapsuleHand, Prop
from grab_suite.geometry import min_geom_distance

__all__ = ["StandInGrasp", "close_fingers"]

# Contact distance aimed at for palm and finger contacts (m). 0.5 mm is half
# the solimp width of 1 mm (thesis Sec. 3.11), inside the impedance ramp.
DEFAULT_PENETRATION = 0.0005
# Fraction of each flexion motor's limit pressed by a finger in contact.
DEFAULT_GRIP_FRACTION = 0.03
_SCAN_STEPS = 50
_BISECTIONS = 20


@dataclasses.dataclass(frozen=True)
class StandInGrasp:
    """A grasp in the wrist frame.

    Attributes:
      qpos: (20,) finger joint angles (rad), in ``CapsuleHand.joints`` order.
      object_pos: (3,) object position in the wrist frame (m).
      object_quat: (4,) object orientation in the wrist frame (w, x, y, z).
      joint_torques: (20,) constant motor torques (N*m).
      fingers_in_contact: names of the fingers that touch the object.
    """

    qpos: np.ndarray
    object_pos: np.ndarray
    object_quat: np.ndarray
    joint_torques: np.ndarray
    fingers_in_contact: tuple[str, ...]


def close_fingers(
    physics: mjcf.Physics,
    hand: CapsuleHand,
    prop: Prop,
    *,
    object_quat: np.ndarray | None = None,
    penetration: float = DEFAULT_PENETRATION,
    grip_fraction: float = DEFAULT_GRIP_FRACTION,
) -> StandInGrasp:
    """Computes a stand-in grasp of ``prop`` on a compiled model.

    The hand's free joint and the prop's free joint are moved; callers reset
    the state afterwards (composer's ``initialize_episode`` does).
    """
    object_quat = np.array([1.0, 0, 0, 0]) if object_quat is None else np.asarray(object_quat)
    hand.set_pose(physics, position=np.zeros(3), quaternion=np.array([1.0, 0, 0, 0]))
    joints = physics.bind(hand.joints)
    joints.qpos = 0.0
    centre = physics.bind(hand.palm_geom).pos.copy()  # palm box centre, hand = world frame
    target = int(physics.bind(prop.geom).element_id)
    # The palm box and the metacarpal capsules rigid with it.
    palm_geoms = np.array(
        [physics.bind(g).element_id for g in (hand.palm_geom, *hand.segment_geoms[::4])]
    )

    def object_at(z: float) -> float:
        prop.set_pose(physics, position=[centre[0], centre[1], z], quaternion=object_quat)
        physics.forward()
        return min_geom_distance(physics, palm_geoms, target)

    # Start well below the palm, then bisect the height to the target depth.
    low, high = centre[2] - 0.3, centre[2]
    for _ in range(40):
        mid = 0.5 * (low + high)
        if object_at(mid) > -penetration:
            low = mid
        else:
            high = mid
    object_at(low)
    object_pos = np.array([centre[0], centre[1], low])

    lower = physics.bind(hand.joints).range[:, 0]
    upper = physics.bind(hand.joints).range[:, 1]
    qpos = np.zeros(len(hand.joints))
    in_contact = []
    for f, finger in enumerate(FINGERS):
        flex = np.arange(4 * f + 1, 4 * f + 4)  # the three flexion joints of this finger
        geoms = np.array([physics.bind(g).element_id for g in hand.finger_geoms(finger)])

        def angles(s: float, flex=flex) -> np.ndarray:
            # s in [-1, 1]: from full extension (lower limits) through the
            # rest pose (0) to full flexion (upper limits).
            return s * upper[flex] if s >= 0 else -s * lower[flex]

        def distance_at(s: float, flex=flex, geoms=geoms) -> float:
            q = qpos.copy()
            q[flex] = angles(s)
            joints.qpos = q
            physics.forward()
            return min_geom_distance(physics, geoms, target)

        # Scan from full extension towards flexion for the first touch, so a
        # finger that penetrates at rest is opened until it just touches.
        previous = -1.0
        found = None
        for s in np.linspace(-1.0, 1.0, 2 * _SCAN_STEPS + 1):
            if distance_at(s) <= -penetration:
                found = s
                break
            previous = s
        if found is None or found == -1.0:
            continue  # no contact reachable: keep the rest pose (no self-penetration)
        lo, hi = previous, found
        for _ in range(_BISECTIONS):
            mid = 0.5 * (lo + hi)
            if distance_at(mid) > -penetration:
                lo = mid
            else:
                hi = mid
        qpos[flex] = angles(hi)
        in_contact.append(finger)
    joints.qpos = qpos
    physics.forward()

    torques = np.zeros(len(hand.joints))
    limits = hand.force_limits
    for finger in in_contact:
        f = FINGERS.index(finger)
        flex = np.arange(4 * f + 1, 4 * f + 4)
        torques[flex] = grip_fraction * limits[flex]
    return StandInGrasp(
        qpos=qpos,
        object_pos=object_pos,
        object_quat=np.asarray(object_quat, dtype=float),
        joint_torques=torques,
        fingers_in_contact=tuple(in_contact),
    )

"""Stand-in grasps: a grasp made in code around any prop, with a still wrist.

``make_task`` gives a prop without episodes synthesised, transferred episodes
(``grab_suite.synthesis.synthesize_for_prop``: human-like grasps along
moving wrist trajectories). ``stand_in_episode`` is the simpler, instant
alternative, for tests and quick looks at a prop: one episode whose grasp is
made as follows, held on a still wrist, without transfer:

1. The hand is held still with the palm facing up (``STAND_IN_WRIST_QUAT``);
   the grasp is computed in the wrist frame.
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

from grab_suite.data import Episode
from grab_suite.entities import FINGERS, CapsuleHand, GraspArena, HandSkeleton, Prop
from grab_suite.geometry import min_geom_distance
from grab_suite.synthesis.closing import SCAN_STEPS, first_contact

__all__ = [
    "DEFAULT_GRIP_FRACTION",
    "STAND_IN_WRIST_QUAT",
    "StandInGrasp",
    "close_fingers",
    "stand_in_episode",
]

# Contact distance aimed at for palm and finger contacts (m). 0.5 mm is half
# the solimp width of 1 mm (thesis Sec. 3.11), inside the impedance ramp.
DEFAULT_PENETRATION = 0.0005
# Fraction of each flexion motor's limit pressed by a finger in contact, in a
# stand-in grasp and in an episode without transfer (a light grip, about 5-15 N
# at the fingertip for the default motor limits).
DEFAULT_GRIP_FRACTION = 0.03
# Wrist orientation (w, x, y, z): 180 deg about x, so the palm faces up and
# gravity presses the object into it while the fingers close over it.
STAND_IN_WRIST_QUAT = np.array([0.0, 1.0, 0.0, 0.0])
# Where the still wrist is (m, world frame).
STAND_IN_WRIST_POSITION = np.array([0.0, 0.0, 0.3])
# Object orientations in the wrist frame (w, x, y, z): a pyramid's base and a
# cylinder's side face the palm.
_OBJECT_QUATS = {
    "pyramid": np.array([0.0, 1.0, 0.0, 0.0]),
    "cylinder": np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0]),
}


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

    The hand's and the prop's free joints are moved; callers reset the state
    afterwards.
    """
    object_quat = np.array([1.0, 0, 0, 0]) if object_quat is None else np.asarray(object_quat)
    hand.set_pose(physics, position=np.zeros(3), quaternion=np.array([1.0, 0, 0, 0]))
    joints = physics.bind(hand.joints)
    joints.qpos = 0.0
    centre = physics.bind(hand.palm_geom).pos.copy()  # palm box centre, hand = world frame
    target = [int(i) for i in physics.bind(prop.collision_geoms).element_id]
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

        # Close from full extension (s = -1) towards full flexion (s = 1), so
        # a finger that penetrates at rest is opened until it just touches.
        # One that touches even fully extended, or never, keeps its rest pose
        # (no self-penetration) and is not in contact.
        found = first_contact(
            distance_at, penetration, start=-1.0, stop=1.0, scan_steps=2 * SCAN_STEPS
        )
        if found is None:
            continue
        qpos[flex] = angles(found)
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


def stand_in_episode(
    prop: Prop,
    skeleton: HandSkeleton | None = None,
    *,
    duration: float = 2.0,
    frame_rate: float = 120.0,
) -> Episode:
    """A still-wrist episode holding ``prop`` with a stand-in grasp.

    The prop is attached to a temporary model for the search and detached
    again, so it can then go into a task.
    """
    skeleton = HandSkeleton.default() if skeleton is None else skeleton
    arena = GraspArena()
    hand = CapsuleHand(skeleton)
    arena.add_free_entity(hand)
    arena.add_free_entity(prop)
    try:
        physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
        grasp = close_fingers(physics, hand, prop, object_quat=_OBJECT_QUATS.get(prop.shape))
    finally:
        prop.detach()
    n = round(duration * frame_rate) + 1
    name = prop.mjcf_model.model
    return Episode(
        id=f"stand_in_{name}",
        subject=skeleton.name,
        object_name=name,
        intent="hold",
        source="stand_in",
        frame_rate=frame_rate,
        skeleton=skeleton,
        initial_qpos=grasp.qpos,
        object_pos=grasp.object_pos,
        object_quat=grasp.object_quat,
        wrist_pos=np.tile(STAND_IN_WRIST_POSITION, (n, 1)),
        wrist_quat=np.tile(STAND_IN_WRIST_QUAT, (n, 1)),
        fingers_in_contact=np.array([f in grasp.fingers_in_contact for f in FINGERS]),
        corrected_qpos=grasp.qpos,
        initial_joint_forces=grasp.joint_torques,
        metadata={"grasp": "stand-in: object under an upturned palm, fingers closed onto it"},
    )

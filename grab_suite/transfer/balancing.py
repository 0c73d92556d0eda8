"""Contact constraint force balancing (thesis Sec. 3.7.1.3, Alg. 3.2).

MuJoCo's contact force depends on the contact distance (solref/solimp
impedance), so the force-closure forces (Sec. 3.7.1.1) only stand if each
contact sits at the depth where MuJoCo produces them. Alg. 3.2 iterates:

1. solve force closure on the current pose and turn it into joint torques
   (tau = J_c^T f_c, plus the fingers' own weight);
2. for each finger in contact, move it along the normal of its main contact
   (through the pseudo-inverse of that contact's Jacobian) until MuJoCo's
   normal force on the finger (summed over its touching segments), with
   those torques applied and the object free, matches the sum of the
   force-closure targets there (``mj_contactForce``);
3. repeat until the pose changes by less than ``pose_margin``.

Step 2 is a one-dimensional root search along the normal: the thesis steps
by ``r_step`` towards the sign of the force error; here the step brackets the
root and bisection then refines it to ``force_tolerance``.

Palm contacts cannot move (the palm is rigid with the wrist); they keep the
force the solver gives them, and the outer iteration re-solves force closure
around them.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from grab_suite.scene import GraspScene
from grab_suite.transfer.force_closure import (
    joint_torques as contact_joint_torques,
)
from grab_suite.transfer.force_closure import (
    object_contacts,
    solve_force_closure,
)

__all__ = [
    "BalanceConfig",
    "BalanceResult",
    "balance_grasp",
    "mujoco_normal_forces",
    "settled_force_error",
]


@dataclasses.dataclass(frozen=True)
class BalanceConfig:
    """Parameters of Alg. 3.2.

    Attributes:
      pose_margin: Stop when an outer iteration changes the finger angles by
        less than this (rad, Euclidean over the 20 joints): Alg. 3.2's m.
      r_step: Step along the contact normal (m) when bracketing a depth. The
        solimp width is 1 mm (thesis Sec. 3.11), so steps of 50 um resolve
        the impedance ramp.
      max_bracket_steps: Cap on bracketing steps per contact.
      bisections: Bisection steps per contact once bracketed.
      force_tolerance: Relative normal-force error accepted per contact
        (5%: our choice; Alg. 3.2 stops at a chosen pose-change threshold, thesis Sec. 3.7).
      force_floor: Force (N) below which errors are judged absolutely
        (a target of 0.01 N need not match to 5%).
      max_iterations: Cap on outer iterations.
      friction_margin: Force closure is solved with every friction
        coefficient divided by this, so the balanced forces hold the load
        with this margin inside the real friction cones. 1.2 is the thesis's
        20% overgrip (Sec. 4.2; humans keep 10-40%, Sec. 1.1): the grasp
        squeezes 20% harder than the least that holds the load.
    """

    pose_margin: float = 1e-4
    r_step: float = 5e-5
    max_bracket_steps: int = 40
    bisections: int = 30
    force_tolerance: float = 0.05
    force_floor: float = 0.05
    max_iterations: int = 8
    friction_margin: float = 1.2


@dataclasses.dataclass(frozen=True)
class BalanceResult:
    """Outcome of balancing.

    Attributes:
      feasible: Force closure had a solution for the returned pose.
      reason: Why not, if not.
      qpos: (20,) balanced finger angles: of all poses the iterations
        visited, the one whose MuJoCo forces matched its own force-closure
        targets best.
      joint_torques: (20,) torques that hold the balanced grasp (no overgrip).
      target_forces: hand geom id -> force-closure normal force (N).
      achieved_forces: hand geom id -> MuJoCo normal force (N) at the end.
      max_force_error: largest relative error of a finger's total normal
        force (over its segments) against the total of their targets.
      iterations: outer iterations run.
      converged: the pose margin was reached.
    """

    feasible: bool
    reason: str
    qpos: np.ndarray
    joint_torques: np.ndarray
    target_forces: dict[int, float]
    achieved_forces: dict[int, float]
    max_force_error: float
    iterations: int
    converged: bool


def mujoco_normal_forces(
    scene: GraspScene,
    qpos: np.ndarray,
    torques: np.ndarray,
    object_pos: np.ndarray,
    object_quat: np.ndarray,
) -> dict[int, float]:
    """MuJoCo's normal force (N) per hand geom touching the object, at rest with ``torques``."""
    scene.physics.data.qvel[:] = 0
    scene.actuators.ctrl = torques
    scene.set_state(qpos, object_pos, object_quat)
    return _contact_normal_forces(scene)


def _contact_normal_forces(scene: GraspScene) -> dict[int, float]:
    """MuJoCo's normal force (N) per hand geom touching the object, in the current state."""
    data = scene.physics.data
    forces: dict[int, float] = {}
    wrench = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        if c.geom1 in scene.object_geoms and c.geom2 in scene.hand_geoms:
            geom = int(c.geom2)
        elif c.geom2 in scene.object_geoms and c.geom1 in scene.hand_geoms:
            geom = int(c.geom1)
        else:
            continue
        mujoco.mj_contactForce(scene.physics.model.ptr, data.ptr, i, wrench)
        forces[geom] = forces.get(geom, 0.0) + float(wrench[0])
    return forces


def settled_force_error(
    scene: GraspScene, targets: dict[int, float], config: BalanceConfig = BalanceConfig()
) -> float:
    """Largest relative error of a finger's total normal force in the scene's current state.

    For a grasp that has been simulated until it settles: the forces it
    actually stands with, per finger (summed over its segments), against the
    totals of its segments' force-closure ``targets``.
    """
    achieved = _contact_normal_forces(scene)
    return max(
        (
            _error(_total(achieved, geoms), _total(targets, geoms), config)
            for geoms in _finger_groups(scene, targets).values()
        ),
        default=0.0,
    )


def _error(achieved: float, target: float, config: BalanceConfig) -> float:
    return abs(achieved - target) / max(target, config.force_floor)


def balance_grasp(
    scene: GraspScene,
    qpos: np.ndarray,
    object_pos: np.ndarray,
    object_quat: np.ndarray,
    wrench: np.ndarray,
    config: BalanceConfig = BalanceConfig(),
) -> BalanceResult:
    """Runs Alg. 3.2 on an adapted grasp (wrist frame; ``wrench`` in that frame)."""
    q = np.array(qpos, dtype=float)
    jacp = np.zeros((3, scene.physics.model.nv))
    best: BalanceResult | None = None
    for iteration in range(1, config.max_iterations + 1):
        # Force closure and torques for the current pose, and how well
        # MuJoCo's forces match them there: a self-consistent candidate.
        scene.set_state(q, object_pos, object_quat)
        centre = scene.physics.data.xipos[scene.object_body].copy()
        contacts = object_contacts(scene.physics, scene.object_geoms, scene.hand_geoms)
        margin = [
            dataclasses.replace(c, friction=c.friction / config.friction_margin) for c in contacts
        ]
        closure = solve_force_closure(margin, centre, wrench)
        if not closure.feasible:
            if best is None:
                return BalanceResult(
                    False, closure.reason, q, np.zeros(20), {}, {}, np.inf, iteration, False
                )
            break  # the last moves lost a needed contact: keep the best so far
        torques = contact_joint_torques(scene.physics, contacts, closure.forces, scene.dofs)
        targets: dict[int, float] = {}
        for contact, force in zip(contacts, closure.forces):
            targets[contact.hand_geom] = targets.get(contact.hand_geom, 0.0) + float(force[0])
        achieved = mujoco_normal_forces(scene, q, torques, object_pos, object_quat)
        by_finger = _finger_groups(scene, targets)
        error = max(
            (
                _error(_total(achieved, geoms), _total(targets, geoms), config)
                for geoms in by_finger.values()
            ),
            default=0.0,
        )
        candidate = BalanceResult(
            True, "", q.copy(), torques, targets, achieved, error, iteration, False
        )
        if best is None or error < best.max_force_error:
            best = candidate
        # Alg. 3.2's inner loop: each finger to its target force, worst first.
        # A finger is one kinematic chain driven by its torques, so it is
        # balanced as a whole: its total normal force against the total of
        # its segments' targets, moved along the normal of its main contact.
        # (How MuJoCo splits a finger's force between two touching segments
        # is not something its joint angles can set independently.)
        q_start = q.copy()
        for finger, geoms in sorted(
            by_finger.items(),
            key=lambda item: -_error(_total(achieved, item[1]), _total(targets, item[1]), config),
        ):
            handle = max(geoms, key=lambda g: targets[g])
            q = _balance_contact(
                scene,
                q,
                torques,
                handle,
                geoms,
                finger,
                _total(targets, geoms),
                object_pos,
                object_quat,
                jacp,
                config,
            )
        if np.linalg.norm(q - q_start) < config.pose_margin:
            return dataclasses.replace(best, iterations=iteration, converged=True)
    return dataclasses.replace(best, iterations=iteration)


def _finger_groups(scene: GraspScene, targets: dict[int, float]) -> dict[str, list[int]]:
    """Finger -> its hand geoms with a force-closure target (palm geoms left out)."""
    groups: dict[str, list[int]] = {}
    for geom in targets:
        finger = scene.finger_of_geom(geom)
        if finger is not None:
            groups.setdefault(finger, []).append(geom)
    return groups


def _total(forces: dict[int, float], geoms: list[int]) -> float:
    return float(sum(forces.get(g, 0.0) for g in geoms))


def _balance_contact(
    scene,
    q,
    torques,
    geom,
    geoms,
    finger,
    target,
    object_pos,
    object_quat,
    jacp,
    config: BalanceConfig,
) -> np.ndarray:
    """Moves a finger along the normal of its contact ``geom`` until MuJoCo's total
    normal force on its ``geoms`` is the target."""
    f = ("thumb", "index", "middle", "ring", "pinky").index(finger)
    joints = slice(4 * f, 4 * f + 4)
    lo, hi = scene.ranges[joints, 0], scene.ranges[joints, 1]
    scene.set_state(q, object_pos, object_quat)
    data = scene.physics.data
    points, normals = [], []
    for i in range(data.ncon):
        c = data.contact[i]
        if c.geom1 in scene.object_geoms and c.geom2 == geom:
            points.append(c.pos.copy())
            normals.append(-c.frame[:3])
        elif c.geom2 in scene.object_geoms and c.geom1 == geom:
            points.append(c.pos.copy())
            normals.append(c.frame[:3].copy())
    if not points:
        return q
    point = np.mean(points, axis=0)
    into = np.mean(normals, axis=0)
    into /= np.linalg.norm(into)
    mujoco.mj_jac(
        scene.physics.model.ptr, data.ptr, jacp, None, point, scene.physics.model.geom_bodyid[geom]
    )
    direction = np.linalg.pinv(jacp[:, scene.finger_dofs(finger)]) @ into  # rad per m

    def pose(s: float) -> np.ndarray:
        trial = q.copy()
        trial[joints] = np.clip(q[joints] + s * direction, lo, hi)
        return trial

    def error(s: float) -> float:  # > 0: too much force
        forces = mujoco_normal_forces(scene, pose(s), torques, object_pos, object_quat)
        return _total(forces, geoms) - target

    e0 = error(0.0)
    if _error(e0 + target, target, config) <= config.force_tolerance:
        return q
    # Bracket: step deeper if the force is too low, out if too high (Alg. 3.2).
    step = -config.r_step if e0 > 0 else config.r_step
    a, ea = 0.0, e0
    for _ in range(config.max_bracket_steps):
        b = a + step
        eb = error(b)
        if np.sign(eb) != np.sign(ea):
            break
        a, ea = b, eb
    else:
        return pose(a)  # no sign change within reach: best effort
    for _ in range(config.bisections):
        mid = 0.5 * (a + b)
        em = error(mid)
        if _error(em + target, target, config) <= config.force_tolerance / 4:
            return pose(mid)
        if np.sign(em) == np.sign(ea):
            a, ea = mid, em
        else:
            b = mid
    return pose(0.5 * (a + b))

"""Analytical force closure of a grasp: contact forces that balance an external wrench.

Thesis Sec. 3.7.1.1 (Eq. 3.9) states the problem: find contact forces ``f_c``
inside their friction cones ``K`` (Eq. 2.4 / 3.5) such that

    -F_e = G f_c,

where ``F_e`` is the external wrench on the object and ``G`` the grasp map
(Sec. 2.1, Eq. 2.5-2.6). It is a second-order cone programme (SOCP); here it is
solved with cvxpy and Clarabel, minimising the total normal force so that the
answer is the gentlest grasp that still holds the object. The thesis notes
(Sec. 3.7.1.1) that this rigid point-contact answer ignores MuJoCo's soft
contact impedance, so it is a starting point for force balancing (Sec.
3.7.1.3), not the final forces.

Conventions (all checked against MuJoCo in ``tests/test_force_closure.py``):

* MuJoCo stores ``data.contact.frame[i]`` as a 3x3 matrix row by row: row 0 is
  the contact normal, pointing from ``geom1`` to ``geom2``; rows 1 and 2 are
  the tangents, and the frame is right-handed. ``mj_contactForce`` returns the
  force and torque (about the contact point) that ``geom1`` applies to
  ``geom2``, in that frame, normal first; ``geom1`` feels the opposite.
* MuJoCo picks ``geom1``/``geom2`` itself (lower geom type first), so the
  object may be either (a sphere is geom1 against a box, a plane always
  geom1), and ``contact.friction`` holds all 5 coefficients even when
  ``condim`` < 6. :class:`ContactFrame` removes both traps: its normal
  always points *into the object* (the direction the hand pushes it), its
  ``friction`` zeroes the components the contact lacks, and every
  contact-frame force here is the force the hand applies to the object. When
  the object is ``geom1``, the normal and the first tangent are negated, which
  keeps the frame right-handed and the friction coefficients in order.
* A contact-frame force is ``[f_n, f_t1, f_t2, tau_spin, tau_roll1,
  tau_roll2]`` (condim 6, thesis Sec. 3.4.2-3.4.3): the force along the
  normal and tangents, then the moment about the normal and the tangents, at
  the contact point.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping, Sequence
from typing import Any

import cvxpy as cp
import mujoco
import numpy as np
from dm_control.mujoco.engine import Physics

__all__ = [
    "ContactFrame",
    "ForceClosureResult",
    "contact_force",
    "external_wrench",
    "grasp_map",
    "joint_torques",
    "object_contacts",
    "solve_force_closure",
]

# Size of a contact-frame force: condim 6 (thesis Sec. 3.4.2 and 3.11) gives a
# normal force, two tangential forces, a torsional and two rolling moments.
CONTACT_DIM = 6

# Acceptance tolerance on ||G f + F_e||, relative to max(1 N, ||F_e||).
# Clarabel's default feasibility and gap tolerances are 1e-8 (Clarabel
# documentation, DefaultSettings: tol_feas, tol_gap_abs, tol_gap_rel); 1e-6
# leaves two orders of magnitude for cvxpy's rescaling while still catching a
# solve that did not balance the wrench.
RESIDUAL_TOLERANCE = 1e-6

_INFEASIBLE_REASON = "infeasible: no contact forces in the friction cones balance the wrench"


@dataclasses.dataclass(frozen=True, eq=False)  # array fields: compare by identity
class ContactFrame:
    """One hand-object contact, in world coordinates.

    Attributes:
      contact_id: Index of the contact in ``data.contact``.
      hand_geom: Id of the hand (non-object) geom.
      position: (3,) contact point, ``data.contact.pos`` (MuJoCo puts it midway
        between the two surfaces).
      frame: (3, 3) right-handed rotation whose rows are the normal, pointing
        into the object (the direction the hand pushes it), and the two
        tangents.
      friction: (5,) cone coefficients (mu_t1, mu_t2, spin, roll1, roll2),
        MuJoCo's ``data.contact.friction`` order (thesis Eq. 3.2-3.5). The
        components a contact lacks (``condim`` < 6) are 0, and a 0 coefficient
        means that component of the force is 0.
      distance: Signed surface distance ``data.contact.dist`` in m (negative =
        penetration).
    """

    contact_id: int
    hand_geom: int
    position: np.ndarray
    frame: np.ndarray
    friction: np.ndarray
    distance: float


@dataclasses.dataclass(frozen=True, eq=False)  # array fields: compare by identity
class ForceClosureResult:
    """Outcome of :func:`solve_force_closure`.

    Attributes:
      feasible: Whether forces inside the friction cones balance the wrench.
      reason: Empty when feasible; otherwise why not (no contacts, solver
        status, residual too large).
      forces: (n, 6) contact-frame forces the hand applies to the object, one
        row per contact. All zeros when infeasible: check ``feasible`` first.
      total_normal_force: Sum of the normal forces in N (the minimised
        objective); 0 when infeasible.
      residual: ``||G f + F_e||`` achieved by ``forces``.
    """

    feasible: bool
    reason: str
    forces: np.ndarray
    total_normal_force: float
    residual: float


def object_contacts(
    physics: Physics, object_geom: int | Sequence[int], hand_geoms: Sequence[int]
) -> list[ContactFrame]:
    """The current contacts between the object and any of ``hand_geoms``.

    Reads ``data.contact`` as it stands, so the caller must have run
    ``physics.forward()`` (or stepped) after setting the pose. Contacts that
    MuJoCo excluded from the constraint solver (``contact.exclude != 0``: in
    the margin gap, or between bodies without degrees of freedom) carry no
    force and are skipped.

    Args:
      physics: A dm_control ``Physics`` (``mjcf.Physics`` included).
      object_geom: Geom id of the object, or the ids of its convex pieces.
      hand_geoms: Geom ids of the hand; contacts with other geoms are ignored.

    Returns:
      The contacts in ``data.contact`` order, with normals into the object.
    """
    data = physics.data.ptr
    hand = {int(g) for g in hand_geoms}
    target = {int(object_geom)} if np.ndim(object_geom) == 0 else {int(g) for g in object_geom}
    contacts = []
    for i in range(data.ncon):
        con = data.contact[i]
        g1, g2 = int(con.geom1), int(con.geom2)
        if con.exclude != 0:
            continue
        if g2 in target and g1 in hand:
            hand_geom, frame = g1, con.frame.reshape(3, 3).copy()
        elif g1 in target and g2 in hand:
            # MuJoCo's normal points from the object to the hand: negate it and
            # the first tangent, which keeps det = +1 and the coefficient order.
            hand_geom, frame = g2, con.frame.reshape(3, 3) * np.array([[-1.0], [-1.0], [1.0]])
        else:
            continue
        friction = np.array(con.friction, dtype=float)
        friction[max(int(con.dim) - 1, 0) :] = 0.0  # condim - 1 friction components exist
        contacts.append(
            ContactFrame(
                contact_id=i,
                hand_geom=hand_geom,
                position=np.array(con.pos, dtype=float),
                frame=frame,
                friction=friction,
                distance=float(con.dist),
            )
        )
    return contacts


def contact_force(physics: Physics, contact: ContactFrame) -> np.ndarray:
    """MuJoCo's solved force at ``contact``, in the conventions of this module.

    Wraps ``mujoco.mj_contactForce`` (force on ``geom2`` in MuJoCo's frame) and
    returns the (6,) force and moment the hand applies to the object, in
    ``contact.frame``, so that it is directly comparable with
    :func:`solve_force_closure`. ``data.contact`` must still be the one
    ``contact`` was read from.
    """
    model, data = physics.model.ptr, physics.data.ptr
    raw = np.zeros(CONTACT_DIM)
    mujoco.mj_contactForce(model, data, contact.contact_id, raw)
    mj_frame = data.contact.frame[contact.contact_id].reshape(3, 3)
    # World force/moment on geom2; the object feels the opposite when it is geom1.
    sign = 1.0 if int(data.contact.geom1[contact.contact_id]) == contact.hand_geom else -1.0
    force_world = sign * (mj_frame.T @ raw[:3])
    moment_world = sign * (mj_frame.T @ raw[3:])
    return np.concatenate([contact.frame @ force_world, contact.frame @ moment_world])


def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix: ``_skew(a) @ b == np.cross(a, b)``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def grasp_map(contacts: Sequence[ContactFrame], centre: np.ndarray) -> np.ndarray:
    """Grasp map G (thesis Eq. 2.6) of ``contacts`` about ``centre``.

    For contact i with frame rows R_i and point p_i, the world force is
    F_i = R_i^T f_i[:3] and the world moment M_i = R_i^T f_i[3:], so its
    contribution to the object's wrench about ``centre`` c is

        [F_i; (p_i - c) x F_i + M_i] = [[R_i^T, 0], [[p_i - c]x R_i^T, R_i^T]] f_i.

    Args:
      contacts: n contacts.
      centre: (3,) reference point of the torque, normally the object's COM.

    Returns:
      (6, 6n) matrix mapping the stacked contact-frame forces applied by the
      hand (contact-major: f_1, f_2, ...) to the net [force; torque] on the
      object, world frame.
    """
    centre = np.asarray(centre, dtype=float)
    g = np.zeros((6, CONTACT_DIM * len(contacts)))
    for i, c in enumerate(contacts):
        rt = np.asarray(c.frame, dtype=float).T
        k = CONTACT_DIM * i  # first column of contact i: its normal force
        g[:3, k : k + 3] = rt
        g[3:, k : k + 3] = _skew(np.asarray(c.position, dtype=float) - centre) @ rt
        g[3:, k + 3 : k + 6] = rt
    return g


def external_wrench(
    mass: float,
    inertia_world: np.ndarray,
    gravity: np.ndarray,
    linear_acceleration: np.ndarray,
    angular_acceleration: np.ndarray,
    *,
    angular_velocity: np.ndarray | None = None,
) -> np.ndarray:
    """External wrench F_e on the object about its COM (thesis Eq. 3.9).

    F_e is gravity plus the d'Alembert inertial load of the object following
    the wrist's initial acceleration: the grasp must supply m a - m g and
    I alpha + w x I w (Newton-Euler), i.e. -F_e, with

        F_e = [m g - m a; -(I alpha + w x I w)].

    Args:
      mass: Object mass m in kg.
      inertia_world: (3, 3) inertia tensor about the COM, world axes.
      gravity: (3,) gravitational acceleration g (e.g. ``model.opt.gravity``).
      linear_acceleration: (3,) COM acceleration a the grasp must produce.
      angular_acceleration: (3,) angular acceleration alpha.
      angular_velocity: (3,) angular velocity w for the gyroscopic term;
        None means at rest.

    Returns:
      (6,) [force; torque about the COM], world frame. Use the COM as the
      ``centre`` of :func:`grasp_map` with it.
    """
    inertia = np.asarray(inertia_world, dtype=float)
    omega = np.zeros(3) if angular_velocity is None else np.asarray(angular_velocity, dtype=float)
    force = mass * (np.asarray(gravity, dtype=float) - np.asarray(linear_acceleration, dtype=float))
    torque = -(inertia @ np.asarray(angular_acceleration, dtype=float))
    torque -= np.cross(omega, inertia @ omega)
    return np.concatenate([force, torque])


@dataclasses.dataclass(frozen=True)
class _Socp:
    """The SOCP of Eq. 3.9 for one contact layout, with its data as parameters.

    cvxpy compiles a parametrised (DPP) problem once and then maps new
    parameter values straight to the solver's matrices, which for these
    small problems is ~6x faster than building and canonicalising a fresh
    problem per call (transfer and synthesis solve thousands).
    """

    problem: cp.Problem
    x: cp.Variable
    grasp_map: cp.Parameter
    wrench: cp.Parameter
    inverse_friction: tuple[cp.Parameter | None, ...]


@functools.lru_cache(maxsize=128)
def _socp(active: tuple[tuple[bool, ...], ...]) -> _Socp:
    """The problem for contacts whose friction components ``active`` are > 0.

    Elliptic friction cones K (thesis Eq. 2.4 / 3.5) on the stacked forces x:
    f_n >= sqrt(sum_k (f_k / mu_k)^2) over the components with mu_k > 0; a
    component with mu_k = 0 is fixed at 0 (the limit of the cone as mu_k -> 0).
    """
    n = len(active)
    x = cp.Variable(CONTACT_DIM * n)
    g = cp.Parameter((6, CONTACT_DIM * n))
    wrench = cp.Parameter(6)
    constraints = [g @ x == -wrench]
    inverse: list[cp.Parameter | None] = []
    for i, mask in enumerate(active):
        base = CONTACT_DIM * i
        on = np.flatnonzero(mask)
        off = np.flatnonzero(~np.asarray(mask, dtype=bool))
        if off.size:
            constraints.append(x[base + 1 + off] == 0.0)
        if on.size:
            scale = cp.Parameter(on.size, nonneg=True)
            constraints.append(cp.SOC(x[base], cp.multiply(scale, x[base + 1 + on])))
            inverse.append(scale)
        else:
            constraints.append(x[base] >= 0.0)
            inverse.append(None)
    problem = cp.Problem(cp.Minimize(cp.sum(x[::CONTACT_DIM])), constraints)
    return _Socp(problem, x, g, wrench, tuple(inverse))


def solve_force_closure(
    contacts: Sequence[ContactFrame],
    centre: np.ndarray,
    wrench: np.ndarray,
    *,
    solver_options: Mapping[str, Any] | None = None,
) -> ForceClosureResult:
    """Smallest total normal force that balances ``wrench`` (thesis Eq. 3.9).

    Solves the SOCP

        minimise   sum_i f_n,i
        subject to G f = -F_e,   f_i in K_i  (elliptic cones, Eq. 2.4 / 3.5)

    with Clarabel. The minimiser lies on the cone boundary wherever friction
    is needed, i.e. at the slip limit: it has no safety margin.

    Args:
      contacts: The hand-object contacts (:func:`object_contacts`).
      centre: (3,) torque reference point of ``wrench``, normally the COM.
      wrench: (6,) external wrench F_e (:func:`external_wrench`).
      solver_options: Extra keyword arguments for Clarabel via
        ``cvxpy.Problem.solve`` (e.g. ``{"tol_feas": 1e-10}``).

    Returns:
      A :class:`ForceClosureResult`; ``forces`` are zeros unless ``feasible``.
    """
    wrench = np.asarray(wrench, dtype=float).reshape(6)
    n = len(contacts)
    tolerance = RESIDUAL_TOLERANCE * max(1.0, float(np.linalg.norm(wrench)))

    def failed(reason: str) -> ForceClosureResult:
        return ForceClosureResult(
            feasible=False,
            reason=reason,
            forces=np.zeros((n, CONTACT_DIM)),
            total_normal_force=0.0,
            residual=float(np.linalg.norm(wrench)),
        )

    if n == 0:
        return failed("no contacts: nothing can balance the wrench")
    g = grasp_map(contacts, centre)
    friction = [np.asarray(c.friction, dtype=float) for c in contacts]
    socp = _socp(tuple(tuple(bool(m) for m in mu > 0.0) for mu in friction))
    socp.grasp_map.value = g
    socp.wrench.value = wrench
    for scale, mu in zip(socp.inverse_friction, friction):
        if scale is not None:
            scale.value = 1.0 / mu[mu > 0.0]
    problem, x = socp.problem, socp.x
    try:
        problem.solve(solver=cp.CLARABEL, **{"warm_start": False, **dict(solver_options or {})})
    except cp.SolverError as error:
        return failed(f"solver error: {error}")
    if problem.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        return failed(f"{_INFEASIBLE_REASON} (solver status {problem.status})")
    if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or x.value is None:
        return failed(f"solver status {problem.status}")
    values = np.asarray(x.value, dtype=float)
    residual = float(np.linalg.norm(g @ values + wrench))
    if residual > tolerance:
        return failed(
            f"{_INFEASIBLE_REASON}: residual {residual:.3g} exceeds {tolerance:.3g} "
            f"(solver status {problem.status})"
        )
    forces = values.reshape(n, CONTACT_DIM)
    return ForceClosureResult(
        feasible=True,
        reason="",
        forces=forces,
        total_normal_force=float(forces[:, 0].sum()),
        residual=residual,
    )


def joint_torques(
    physics: Physics,
    contacts: Sequence[ContactFrame],
    forces: np.ndarray,
    joint_dofs: np.ndarray,
    *,
    include_bias: bool = True,
) -> np.ndarray:
    """Joint torques with which the fingers hold ``forces`` on the object.

    Static equilibrium of the hand: its equation of motion is

        M qdd + c(q, qd) = tau + tau_passive + sum_i J_i^T r_i,

    where r_i = -w_i is the reaction the object applies to the finger at
    contact i, w_i = [F_i; M_i] the world force and moment the finger applies
    to the object, and J_i = [J_p(p_i); J_r] the translational Jacobian at the
    contact point and the rotational Jacobian of the hand geom's body. At rest
    (qdd = qd = 0; the hand's joint damping then vanishes and it has no joint
    springs) this gives

        tau = sum_i J_i^T w_i + c(q, 0),

    and c(q, 0) = ``data.qfrc_bias`` is the fingers' own gravity load. Inertial
    loads from an accelerating wrist are not included.

    Args:
      physics: The physics whose ``data`` holds the pose of ``contacts``
        (after ``forward()``; ``qfrc_bias`` is read from it).
      contacts: The contacts (:func:`object_contacts`).
      forces: (n, 6) contact-frame forces the hand applies to the object
        (e.g. ``ForceClosureResult.forces`` of a feasible result).
      joint_dofs: Indices into ``qvel`` of the actuated joints.
      include_bias: Add ``qfrc_bias[joint_dofs]``.

    Returns:
      (len(joint_dofs),) generalised forces (N m for hinges). Divide by the
      actuator gear to get motor controls.
    """
    model, data = physics.model.ptr, physics.data.ptr
    dofs = np.asarray(joint_dofs, dtype=int)
    forces = np.asarray(forces, dtype=float).reshape(len(contacts), CONTACT_DIM)
    tau = np.zeros(model.nv)
    jacp = np.zeros((3, model.nv))
    jacr = np.zeros((3, model.nv))
    for c, f in zip(contacts, forces):
        frame = np.asarray(c.frame, dtype=float)
        force_world, moment_world = frame.T @ f[:3], frame.T @ f[3:]
        point = np.asarray(c.position, dtype=float)
        mujoco.mj_jac(model, data, jacp, jacr, point, int(model.geom_bodyid[c.hand_geom]))
        tau += jacp.T @ force_world + jacr.T @ moment_world
    result = tau[dofs]
    if include_bias:
        result = result + data.qfrc_bias[dofs]
    return result

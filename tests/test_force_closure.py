"""Force closure (thesis Sec. 3.7.1.1) against analytic answers and MuJoCo's own contact solution.

Every scene is a tiny MJCF model with condim-6 contacts and an elliptic cone
(thesis Sec. 3.4.2-3.4.3, Eq. 2.4 / 3.5), so that ``object_contacts`` reads
real MuJoCo contacts.
"""

import dataclasses

import mujoco
import numpy as np
import pytest
from dm_control.mujoco import Physics

from grab_suite.transfer.force_closure import (
    ContactFrame,
    contact_force,
    external_wrench,
    grasp_map,
    joint_torques,
    object_contacts,
    solve_force_closure,
)

# Test-scene values (chosen for round analytic answers, not from the thesis).
MASS = 0.3  # kg, object mass
HALF = 0.025  # m, half edge of the 5 cm cube / radius of the sphere object
MU = 0.8  # sliding friction
SPIN = 0.02  # torsional friction coefficient, m
ROLL = 1e-4  # rolling friction coefficient, m (MuJoCo's default)
TIP = 0.01  # m, fingertip radius
PENETRATION = 5e-4  # m, so that MuJoCo reports the contacts after mj_forward
G = 9.81  # m/s^2, MuJoCo's default |gravity|


def _xml(bodies: str, *, condim: int = 6, friction: str = f"{MU} {SPIN} {ROLL}", gravity=-G):
    return f"""
    <mujoco>
      <option cone="elliptic" timestep="0.001" gravity="0 0 {gravity}"/>
      <default><geom condim="{condim}" friction="{friction}"/></default>
      <worldbody>{bodies}</worldbody>
    </mujoco>"""


def _object(kind: str, pos: str = "0 0 0") -> str:
    size = f"{HALF} {HALF} {HALF}" if kind == "box" else f"{HALF}"
    return (
        f'<body name="object" pos="{pos}"><freejoint/>'
        f'<geom name="object" type="{kind}" size="{size}" mass="{MASS}"/></body>'
    )


def _finger(name: str, kind: str, x: float, y: float = 0.0) -> str:
    """A static fingertip touching the object's face at +-x (sphere tip or box pad)."""
    size = f"{TIP}" if kind == "sphere" else f"{TIP} {2 * HALF} {2 * HALF}"
    sign = np.sign(x)
    pos = f"{x + sign * (TIP - PENETRATION)} {y} 0"
    return (
        f'<body name="{name}" pos="{pos}"><geom name="{name}" type="{kind}" size="{size}"/></body>'
    )


def _com_and_wrench(physics: Physics, acceleration=(0.0, 0.0, 0.0)):
    """COM and external wrench of the 'object' body at rest."""
    body = physics.model.body("object").id
    rot = physics.data.ximat[body].reshape(3, 3)
    inertia = rot @ np.diag(physics.model.body_inertia[body]) @ rot.T
    mass = float(physics.model.body_mass[body])
    wrench = external_wrench(mass, inertia, physics.model.opt.gravity, acceleration, np.zeros(3))
    return physics.data.xipos[body].copy(), wrench


def _contacts(physics: Physics, *hand_names: str) -> list[ContactFrame]:
    hand = [physics.model.geom(n).id for n in hand_names]
    return object_contacts(physics, physics.model.geom("object").id, hand)


# Pinch scenes: a cube held by two sphere tips (MuJoCo makes the tips geom1,
# the object geom2) and a sphere held by two box pads (the object is geom1, so
# object_contacts must flip MuJoCo's normal).
PINCHES = {"cube_sphere_tips": ("box", "sphere"), "sphere_box_pads": ("sphere", "box")}


def _pinch(name: str, *, condim: int = 6, offset: float = 0.0, friction=None) -> Physics:
    obj, tip = PINCHES[name]
    kwargs = {} if friction is None else {"friction": friction}
    bodies = (
        _object(obj) + _finger("left", tip, -HALF, offset) + _finger("right", tip, HALF, offset)
    )
    physics = Physics.from_xml_string(_xml(bodies, condim=condim, **kwargs))
    physics.forward()
    return physics


@pytest.mark.parametrize("condim", [3, 6])
@pytest.mark.parametrize("name", sorted(PINCHES))
@pytest.mark.parametrize("lift", [0.0, 3.0])
def test_two_finger_pinch_needs_mg_over_two_mu(name, condim, lift):
    physics = _pinch(name, condim=condim)
    contacts = _contacts(physics, "left", "right")
    assert len(contacts) == 2
    object_is_geom1 = physics.data.contact.geom1[0] == physics.model.geom("object").id
    assert object_is_geom1 == (name == "sphere_box_pads")
    for c in contacts:
        assert np.isclose(np.linalg.det(c.frame), 1.0)
        # condim 3 has only the two sliding coefficients; the rest are 0 (dropped).
        assert np.all(c.friction[: condim - 1] > 0) and np.all(c.friction[condim - 1 :] == 0)
        # The normal points into the object: from the fingertip towards the centre.
        assert np.dot(c.frame[0], -c.position) > 0.99 * np.linalg.norm(c.position)
    centre, wrench = _com_and_wrench(physics, acceleration=(0.0, 0.0, lift))
    result = solve_force_closure(contacts, centre, wrench)
    assert result.feasible and result.reason == ""
    # Horizontal balance makes both normals equal (f_n). The moments (torsional
    # about the horizontal normal, rolling about the tangents) are pure couples
    # and add no force, so the two tangential forces alone must carry
    # m (g + a): |f_t| <= mu f_n each gives 2 mu f_n >= m (g + a). Any moment
    # component only uses up cone capacity (Eq. 2.4), and by symmetry none is
    # needed, so the minimum is f_n = m (g + a) / (2 mu) per finger.
    expected = MASS * (G + lift) / (2 * MU)
    np.testing.assert_allclose(result.forces[:, 0], expected, rtol=0.01)
    np.testing.assert_allclose(result.total_normal_force, 2 * expected, rtol=0.01)
    np.testing.assert_allclose(np.abs(result.forces[:, 3:]), 0.0, atol=1e-6)
    assert result.residual < 1e-6


def test_off_centre_pinch_needs_torsional_friction():
    # Tips offset by d from the COM: gravity's moment m g d about the contact
    # line (the common normal) can only be resisted by torsional friction
    # (thesis Sec. 3.4.3: pinch grasps "heavily rely on torsional friction").
    # Per finger f_t = m g / 2 and tau_spin = m g d / 2, so Eq. 2.4 gives
    # f_n = (m g / 2) sqrt(1 / mu^2 + d^2 / gamma^2). (Cube only: a sphere's
    # contacts always lie on a line through its centre.)
    d = 0.01
    physics = _pinch("cube_sphere_tips", offset=d)
    centre, wrench = _com_and_wrench(physics)
    result = solve_force_closure(_contacts(physics, "left", "right"), centre, wrench)
    assert result.feasible
    # The contact points sit d from the COM only up to MuJoCo's contact point on
    # a curved tip; use the measured offset.
    offset = abs(physics.data.contact.pos[0][1] - centre[1])
    expected = MASS * G / 2 * np.hypot(1 / MU, offset / SPIN)
    np.testing.assert_allclose(result.forces[:, 0], expected, rtol=0.01)
    np.testing.assert_allclose(np.abs(result.forces[:, 3]), MASS * G * offset / 2, rtol=0.01)
    # Without torsional friction (condim 3) no force can hold it.
    physics = _pinch("cube_sphere_tips", offset=d, condim=3)
    centre, wrench = _com_and_wrench(physics)
    result = solve_force_closure(_contacts(physics, "left", "right"), centre, wrench)
    assert not result.feasible and "infeasible" in result.reason


def test_reused_problem_answers_exactly_as_a_fresh_one():
    # solve_force_closure compiles one parametrised problem per contact layout
    # and reuses it; a result must not depend on what was solved before it
    # (synthesis must not depend on how jobs fall onto worker processes).
    from grab_suite.transfer import force_closure

    physics = _pinch("cube_sphere_tips", offset=0.01)
    contacts = _contacts(physics, "left", "right")
    centre, wrench = _com_and_wrench(physics, acceleration=(0.0, 0.0, 2.0))
    force_closure._socp.cache_clear()
    cold = solve_force_closure(contacts, centre, wrench)
    # Other data through the same cached problem (another load, friction
    # halved), and another layout (condim 3), then the first question again.
    halved = [dataclasses.replace(c, friction=0.5 * c.friction) for c in contacts]
    other = solve_force_closure(halved, centre, 2.0 * wrench)
    physics3 = _pinch("cube_sphere_tips", condim=3)
    solve_force_closure(_contacts(physics3, "left", "right"), *_com_and_wrench(physics3))
    warm = solve_force_closure(contacts, centre, wrench)
    assert force_closure._socp.cache_info().hits >= 2
    assert cold.feasible and other.feasible
    assert other.total_normal_force > 2.0 * cold.total_normal_force  # half the friction
    np.testing.assert_array_equal(warm.forces, cold.forces)
    assert warm.total_normal_force == cold.total_normal_force


def test_single_finger_cannot_hold_against_gravity():
    bodies = _object("box") + _finger("right", "sphere", HALF)
    physics = Physics.from_xml_string(_xml(bodies))
    physics.forward()
    contacts = _contacts(physics, "right")
    assert len(contacts) == 1
    np.testing.assert_allclose(contacts[0].frame[0], [-1.0, 0.0, 0.0], atol=1e-9)
    centre, wrench = _com_and_wrench(physics)
    result = solve_force_closure(contacts, centre, wrench)
    assert result.feasible is False and "infeasible" in result.reason
    np.testing.assert_array_equal(result.forces, np.zeros((1, 6)))


def test_no_contacts_is_infeasible():
    bodies = _object("box") + _finger("right", "sphere", HALF + 0.01)  # 1 cm away
    physics = Physics.from_xml_string(_xml(bodies))
    physics.forward()
    contacts = _contacts(physics, "right")
    assert contacts == []
    centre, wrench = _com_and_wrench(physics)
    result = solve_force_closure(contacts, centre, wrench)
    assert result.feasible is False and "no contacts" in result.reason
    assert result.forces.shape == (0, 6)
    np.testing.assert_allclose(result.residual, MASS * G)


# Resting scenes: a cube on a plane (MuJoCo: plane geom1, object geom2) and a
# sphere on a box (MuJoCo: sphere geom1, i.e. the object; normal points down).
RESTING = {
    "cube_on_plane": ('<geom name="support" type="plane" size="1 1 0.1"/>', "box", False),
    "sphere_on_box": (
        '<geom name="support" type="box" size="0.2 0.2 0.01" pos="0 0 -0.01"/>',
        "sphere",
        True,
    ),
}


@pytest.mark.parametrize("push", [False, True])
@pytest.mark.parametrize("name", sorted(RESTING))
def test_resting_object_matches_mujoco_contact_force(name, push):
    support, kind, object_is_geom1 = RESTING[name]
    # Rolling friction 0.02 m so the pushed sphere does not roll.
    physics = Physics.from_xml_string(
        _xml(support + _object(kind, f"0 0 {HALF}"), friction=f"{MU} 0.05 0.02")
    )
    body = physics.model.body("object").id
    # Horizontal push and twist, inside the friction cones (tangential 0.58 N
    # of 2.35 N, torsional 0.02 of 0.147 N m).
    applied = np.array([0.5, -0.3, 0.0, 0.0, 0.0, 0.02]) if push else np.zeros(6)
    for _ in range(1500):  # 1.5 s: the soft contacts settle (solref 0.02 s default)
        physics.data.xfrc_applied[body] = applied
        mujoco.mj_step(physics.model.ptr, physics.data.ptr)
    physics.forward()
    # Under a tangential load MuJoCo's soft friction creeps at a small constant
    # velocity (mm/s here), so static balance is checked on the acceleration.
    assert np.abs(physics.data.qacc).max() < 1e-3
    contacts = _contacts(physics, "support")
    assert contacts
    assert all(
        (physics.data.contact.geom1[c.contact_id] == physics.model.geom("object").id)
        == object_is_geom1
        for c in contacts
    )
    for c in contacts:  # the support pushes the object up
        np.testing.assert_allclose(c.frame[0], [0.0, 0.0, 1.0], atol=1e-9)
        assert np.isclose(np.linalg.det(c.frame), 1.0)
    centre, wrench = _com_and_wrench(physics)
    wrench = wrench + applied  # xfrc_applied is force and torque at the COM
    result = solve_force_closure(contacts, centre, wrench)
    assert result.feasible
    np.testing.assert_allclose(result.total_normal_force, MASS * G, rtol=1e-6)
    # MuJoCo's own solution, in our conventions, balances the same wrench.
    mj_forces = np.array([contact_force(physics, c) for c in contacts])
    np.testing.assert_allclose(mj_forces[:, 0].sum(), MASS * G, rtol=0.01)
    net = grasp_map(contacts, centre) @ mj_forces.ravel()
    np.testing.assert_allclose(net, -wrench, atol=0.01 * MASS * G)


def test_grasp_map_columns_match_hand_computation():
    t1 = np.array([0.0, 0.6, 0.8])
    normal = np.array([1.0, 0.0, 0.0])
    frame = np.stack([normal, t1, np.cross(normal, t1)])
    position, centre = np.array([0.1, -0.2, 0.3]), np.array([0.05, 0.05, -0.05])
    contact = ContactFrame(0, 0, position, frame, np.full(5, 0.5), 0.0)
    other = ContactFrame(1, 0, -position, np.eye(3), np.full(5, 0.5), 0.0)
    g = grasp_map([other, contact], centre)
    assert g.shape == (6, 12)
    r = position - centre
    for k in range(3):  # unit force along frame row k
        np.testing.assert_allclose(g[:3, 6 + k], frame[k], atol=1e-12)
        np.testing.assert_allclose(g[3:, 6 + k], np.cross(r, frame[k]), atol=1e-12)
    for k in range(3):  # unit moment about frame row k: a pure couple
        np.testing.assert_allclose(g[:3, 9 + k], 0.0, atol=1e-12)
        np.testing.assert_allclose(g[3:, 9 + k], frame[k], atol=1e-12)
    np.testing.assert_allclose(g[3:, 0], np.cross(-position - centre, [1.0, 0.0, 0.0]))


# A one-hinge finger: a capsule from the hinge (axis +y) to x = L, its tip
# resting on a static sphere centred below x = L, so the contact normal is
# vertical and the lever arm is exactly L.
LEVER = 0.04  # m
SEGMENT_MASS = 0.05  # kg
RADIUS = 0.008  # m, capsule radius


def _hinge_finger(gravity: float) -> Physics:
    z = -(RADIUS + HALF - PENETRATION)
    bodies = f"""
      <body name="finger"><joint name="hinge" type="hinge" axis="0 1 0" damping="0.05"/>
        <geom name="segment" type="capsule" fromto="0 0 0 {LEVER} 0 0" size="{RADIUS}"
              mass="{SEGMENT_MASS}"/></body>
      <body name="pad" pos="{LEVER} 0 {z}"><geom name="object" type="sphere" size="{HALF}"/></body>
    """
    xml = _xml(bodies, gravity=gravity).replace(
        "</mujoco>", '<actuator><motor name="m" joint="hinge"/></actuator></mujoco>'
    )
    physics = Physics.from_xml_string(xml)
    physics.forward()
    return physics


def test_joint_torques_lever_and_bias():
    force = 2.0  # N, normal force pressed on the object
    physics = _hinge_finger(gravity=0.0)
    contacts = object_contacts(
        physics, physics.model.geom("object").id, [physics.model.geom("segment").id]
    )
    assert len(contacts) == 1
    np.testing.assert_allclose(contacts[0].frame[0], [0.0, 0.0, -1.0], atol=1e-9)
    np.testing.assert_allclose(contacts[0].position[0], LEVER, atol=1e-12)
    dofs = np.array([physics.model.joint("hinge").dofadr[0]])
    pushes = np.array([[force, 0.0, 0.0, 0.0, 0.0, 0.0]])
    # Pushing the tip down (-z) at x = L needs +F L about +y (y x x = -z).
    tau = joint_torques(physics, contacts, pushes, dofs)
    np.testing.assert_allclose(tau, [force * LEVER], rtol=1e-12)
    # A moment M about frame row k needs M (row_k . y) of hinge torque: the
    # hinge's rotational Jacobian is its axis, +y. (Here row 1, t1, is -y.)
    for k in range(3):
        moment = np.zeros((1, 6))
        moment[0, 3 + k] = 0.3
        tau_moment = joint_torques(physics, contacts, moment, dofs, include_bias=False)
        np.testing.assert_allclose(tau_moment, [0.3 * contacts[0].frame[k, 1]], atol=1e-12)
    np.testing.assert_allclose(np.abs(contacts[0].frame[1, 1]), 1.0, atol=1e-9)

    # Gravity on: the segment's own weight at its COM (L / 2) pulls the tip
    # down, i.e. a +m g L / 2 generalised force; the actuator must add its
    # negative, qfrc_bias = -m g L / 2.
    physics = _hinge_finger(gravity=-G)
    with_bias = joint_torques(physics, contacts, pushes, dofs, include_bias=True)
    without = joint_torques(physics, contacts, pushes, dofs, include_bias=False)
    np.testing.assert_allclose(with_bias - without, [-SEGMENT_MASS * G * LEVER / 2], rtol=1e-9)
    # MuJoCo agrees: holding those torques, the settled finger presses with F.
    for _ in range(1000):
        physics.data.ctrl[:] = with_bias
        mujoco.mj_step(physics.model.ptr, physics.data.ptr)
    physics.forward()
    (settled,) = object_contacts(
        physics, physics.model.geom("object").id, [physics.model.geom("segment").id]
    )
    np.testing.assert_allclose(contact_force(physics, settled)[0], force, rtol=0.01)


def test_external_wrench_terms():
    inertia = np.diag([1.0, 2.0, 3.0])
    wrench = external_wrench(
        2.0,
        inertia,
        np.array([0.0, 0.0, -G]),
        np.array([1.0, 0.0, 3.0]),
        np.array([0.5, 0.0, 0.0]),
        angular_velocity=np.array([0.0, 1.0, 1.0]),
    )
    np.testing.assert_allclose(wrench[:3], [-2.0, 0.0, -2.0 * (G + 3.0)])
    # -(I alpha + w x I w) = -((0.5, 0, 0) + (0, 1, 1) x (0, 2, 3)) = -(1.5, 0, 0)
    np.testing.assert_allclose(wrench[3:], [-1.5, 0.0, 0.0])

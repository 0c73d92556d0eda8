"""Hand-object contact forces: the cheap solve and the vectorised sum are exact."""

import dataclasses

import mujoco
import numpy as np
import pytest

from grab_suite import physics_defaults, suite
from grab_suite.observables.contacts import hand_object_normal_force, solve_constraint_forces


def _reference_force(physics, hand_ids, object_ids) -> float:
    """The sum over ``mj_contactForce``, one contact at a time."""
    total, wrench = 0.0, np.zeros(6)
    d = physics.data.ptr
    for i in range(d.ncon):
        g1, g2 = d.contact.geom1[i], d.contact.geom2[i]
        if (g1 in object_ids and g2 in hand_ids) or (g2 in object_ids and g1 in hand_ids):
            mujoco.mj_contactForce(physics.model.ptr, d, i, wrench)
            total += wrench[0]
    return total


@pytest.mark.parametrize("cone", ["elliptic", "pyramidal"])
def test_normal_force_without_noslip_is_the_full_solve_bit_for_bit(cone):
    params = dataclasses.replace(physics_defaults.DEFAULT, cone=cone)
    env = suite.load(
        "cube_medium",
        "stabilize_constant_noslip",
        task_kwargs={"random": 0, "physics_params": params},
    )
    task = env.task
    env.reset()
    model = env.physics.model.ptr
    assert model.opt.noslip_iterations > 0  # the NoSlip solver is on
    hand, obj = set(task._hand_geom_ids.tolist()), set(task._object_geom_ids.tolist())
    in_contact = 0
    for _ in range(40):
        timestep = env.step(task.initial_joint_forces)
        solve_constraint_forces(env.physics)
        full = _reference_force(env.physics, hand, obj)
        efc_full = np.array(env.physics.data.efc_force)
        solve_constraint_forces(env.physics, noslip=False)
        assert model.opt.noslip_iterations == physics_defaults.DEFAULT.noslip_iterations
        cheap = hand_object_normal_force(env.physics, task._hand_geom_ids, task._object_geom_ids)
        assert cheap == full
        if cone == "pyramidal":  # every row mixes normal and friction: NoSlip always runs
            np.testing.assert_array_equal(env.physics.data.efc_force, efc_full)
        in_contact += full > 0
        if timestep.last():
            break
    assert in_contact >= 10


def test_contacts_outside_the_solve_carry_no_force():
    env = suite.load("sphere_medium", "stabilize_constant_noslip", task_kwargs={"random": 0})
    env.reset()
    task = env.task
    physics = env.physics
    solve_constraint_forces(physics)
    d = physics.data.ptr
    assert d.ncon > 0
    d.contact.efc_address[: d.ncon] = -1  # as for contacts in the margin, not in the solve
    assert hand_object_normal_force(physics, task._hand_geom_ids, task._object_geom_ids) == 0.0

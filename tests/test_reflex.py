"""The non-learned slip reflex (SlipReflex) against hand-worked multipliers."""

import acme
import dm_env
import numpy as np
import pytest

from grab_suite.agents.reflex import ReflexConfig, SlipReflex


def _slip_timestep(tau, torque, first=False):
    obs = {"slip_prediction": np.asarray(tau, float), "capsule_hand/joints_torque": torque}
    step = dm_env.StepType.FIRST if first else dm_env.StepType.MID
    return dm_env.TimeStep(step, None if first else 0.0, None if first else 1.0, obs)


def test_slip_reflex_against_hand_worked_multipliers():
    spec = acme.specs.EnvironmentSpec(
        observations=None,
        actions=dm_env.specs.BoundedArray((20,), np.float64, -np.ones(20), np.ones(20)),
        rewards=None,
        discounts=None,
    )
    reflex = SlipReflex(spec, ReflexConfig(gain=0.5, decay=0.5, share=0.2))
    torque = np.full(20, 0.1)
    none = np.ones(15)
    reflex.observe_first(_slip_timestep(none, np.zeros(20), first=True))
    # First step: the initial forces are unknown yet, the baseline is held.
    np.testing.assert_array_equal(reflex.select_action(none), np.zeros(20))
    reflex.observe(np.zeros(20), _slip_timestep(none, torque))
    np.testing.assert_array_equal(reflex.select_action({"slip_prediction": none}), np.zeros(20))
    # The index finger's distal segment is predicted to slip at 40% of the horizon.
    tau = none.copy()
    tau[5] = 0.4
    action = reflex.select_action({"slip_prediction": tau})
    # index: 1 + 0.5 * 0.6 = 1.3; the others take 0.2 of that raise: 1.06.
    np.testing.assert_allclose(reflex.multiplier, [1.06, 1.3, 1.06, 1.06, 1.06])
    np.testing.assert_allclose(action, 0.1 * (np.repeat(reflex.multiplier, 4) - 1.0))
    # No more slip: the raise halves per step (decay 0.5).
    reflex.select_action({"slip_prediction": none})
    np.testing.assert_allclose(reflex.multiplier, [1.03, 1.15, 1.03, 1.03, 1.03])
    with pytest.raises(KeyError, match="slip_prediction"):
        reflex.select_action({"capsule_hand/joints_torque": torque})

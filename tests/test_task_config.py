"""TaskConfig: one validated set of task options, from suite.load to the task."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from grab_suite.tasks import (
    MAX_SLIP_HORIZON,
    GraspLoss,
    TaskConfig,
    make_task,
    stand_in_episode,
)

from grab_suite import physics_defaults, suite
from grab_suite.entities import make_prop


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"slip_horizon": 10**6}, "slip_horizon must be between 2 and 1000"),
        ({"slip_horizon": 1}, "slip_horizon must be between 2"),
        ({"slip_horizon": 2.7}, "slip_horizon must be a whole number"),
        ({"slip_horizon": True}, "slip_horizon must be a whole number"),
        ({"control_timestep": "0.01"}, "control_timestep must be a positive number"),
        ({"control_timestep": float("nan")}, "control_timestep must be a positive number"),
        ({"control_timestep": 0.0105}, "multiple of the physics timestep"),
        ({"physics_params": None}, "physics_params must be a PhysicsParameters"),
        ({"grasp_loss": 0.02}, "grasp_loss must be a GraspLoss"),
        ({"reward": "linear"}, "unknown reward 'linear'"),
        ({"action_mode": "delta"}, "unknown action_mode 'delta'"),
        ({"observation_settings": "everything"}, "unknown observation settings"),
    ],
)
def test_invalid_option_names_it(options, message):
    with pytest.raises(ValueError, match=message):
        TaskConfig(**options)


def test_unknown_option_is_a_type_error_listing_fields():
    with pytest.raises(TypeError, match="unknown task options \\['horizon'\\].*slip_horizon"):
        TaskConfig.make(horizon=5)


def test_valid_values_are_normalised():
    config = TaskConfig(slip_horizon=np.int64(MAX_SLIP_HORIZON), control_timestep=0.02)
    assert type(config.slip_horizon) is int and config.slip_horizon == MAX_SLIP_HORIZON
    assert config.control_substeps == 20
    assert config.replace(reward="exponential").reward == "exponential"
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.reward = "exponential"  # type: ignore[misc]


@pytest.mark.parametrize(
    ("task_kwargs", "error", "message"),
    [
        ({"slip_horizon": 10**6}, ValueError, "slip_horizon"),
        ({"slip_horizon": 2.7}, ValueError, "slip_horizon"),
        ({"random": "x"}, ValueError, "random must be None, an integer seed"),
        ({"random": -1}, ValueError, "random seed must be between 0"),
        ({"control_timestep": "0.01"}, ValueError, "control_timestep"),
        ({"physics_params": None}, ValueError, "physics_params"),
        ({"reward": "exponential"}, TypeError, "unknown task_kwargs \\['reward'\\]"),
        ({"horizon": 3}, TypeError, "unknown task_kwargs \\['horizon'\\]"),
    ],
)
def test_suite_load_refuses_bad_task_kwargs_up_front(task_kwargs, error, message):
    with pytest.raises(error, match=message):
        suite.load("cube_medium", "stabilize_constant", task_kwargs=task_kwargs)


def test_options_flow_from_load_to_the_task():
    params = dataclasses.replace(physics_defaults.DEFAULT, timestep=0.002)
    loss = GraspLoss(max_displacement=0.03)
    env = suite.load(
        "cube_medium",
        "stabilize_exponential_noslip",
        task_kwargs={
            "random": 0,
            "action_mode": "residual",
            "control_timestep": 0.02,
            "slip_horizon": 50,
            "grasp_loss": loss,
            "physics_params": params,
        },
    )
    config = env.task.config
    assert config == TaskConfig(
        reward="exponential",
        action_mode="residual",
        control_timestep=0.02,
        observation_settings="no_slip",
        slip_horizon=50,
        grasp_loss=loss,
        physics_params=params,
    )
    assert env.physics.model.opt.timestep == 0.002
    assert env.control_timestep() == pytest.approx(0.02)


def test_make_task_and_a_config_object_agree():
    episode = stand_in_episode(make_prop("sphere_small"))
    by_name = make_task(
        make_prop("sphere_small"), episodes=[episode], reward="exponential", slip_horizon=20
    )
    by_config = make_task(
        make_prop("sphere_small"),
        episodes=[episode],
        config=TaskConfig(reward="exponential", slip_horizon=20),
    )
    assert by_name.config == by_config.config == TaskConfig(reward="exponential", slip_horizon=20)
    with pytest.raises(TypeError, match="unknown task options"):
        make_task(make_prop("sphere_small"), episodes=[episode], horizon=20)

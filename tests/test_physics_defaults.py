"""Physics defaults: values and sources, validation, what the compiled model holds, multiccd."""

import dataclasses

import mujoco
import numpy as np
import pytest
from dm_control import mjcf

from grab_suite import benchmarking, physics_defaults, suite
from grab_suite.data import load_episodes
from grab_suite.entities import Cylinder, GraspArena
from grab_suite.physics_defaults import DEFAULT, PhysicsParameters
from grab_suite.scene import GraspScene
from grab_suite.transfer import wrist_frame_loads


def test_thesis_values():
    # Thesis Sec. 3.11.
    assert DEFAULT.timestep == 0.001
    assert DEFAULT.condim == 6
    assert DEFAULT.solimp[:3] == (0.9, 0.95, 0.001) and DEFAULT.solimp[4] == 2
    assert DEFAULT.solref == (0.005, 1.0)
    # Thesis Sec. 3.4.3: torsional friction in the order of 1e-1.
    assert 0.05 <= DEFAULT.friction[1] <= 0.5


def test_options_written_to_model():
    params = dataclasses.replace(
        DEFAULT, timestep=0.002, impratio=5.0, noslip_iterations=3, noslip_tolerance=1e-9
    )
    physics = mjcf.Physics.from_mjcf_model(GraspArena(params=params).mjcf_model)
    assert physics.model.opt.timestep == 0.002
    assert physics.model.opt.impratio == 5.0
    assert physics.model.opt.noslip_iterations == 3
    assert physics.model.opt.noslip_tolerance == 1e-9
    assert physics.model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    # MuJoCo 4 turns multiccd on by default (a disable bit); older versions
    # need the enable flag. We always write the flag, so either way it is on.
    disabled = getattr(mujoco.mjtDisableBit, "mjDSBL_MULTICCD", None)
    if disabled is not None:
        assert not physics.model.opt.disableflags & disabled
    else:
        assert physics.model.opt.enableflags & mujoco.mjtEnableBit.mjENBL_MULTICCD


@pytest.mark.parametrize(
    "field,value",
    [
        ("timestep", 0.0),
        ("condim", 5),
        ("solimp", (0.9, 0.95, 0.001, 0.5)),
        ("solimp", (0.99, 0.95, 0.001, 0.5, 2)),
        ("solref", (0.005, float("nan"))),
        ("friction", (0.0, 0.1, 0.0)),
        ("cone", "round"),
        ("noslip_iterations", -1),
        ("noslip_iterations", 2.5),
        ("noslip_tolerance", -1e-6),
        ("noslip_tolerance", float("nan")),
    ],
)
def test_invalid_values_rejected(field, value):
    with pytest.raises(ValueError, match=field):
        PhysicsParameters(**{field: value})


def _chosen_options(params: PhysicsParameters) -> dict[str, object]:
    """The ``mjOption`` fields that ``params`` chooses, as MuJoCo stores them."""
    cone = getattr(mujoco.mjtCone, f"mjCONE_{params.cone.upper()}")
    return {
        "timestep": params.timestep,
        "cone": int(cone),
        "impratio": params.impratio,
        "gravity": params.gravity,
        "noslip_iterations": params.noslip_iterations,
        "noslip_tolerance": params.noslip_tolerance,
    }


def _expected_flags(params: PhysicsParameters, default: mujoco.MjOption) -> dict[str, int]:
    """disableflags/enableflags: MuJoCo's defaults with multiccd as ``params`` chooses."""
    disable, enable = int(default.disableflags), int(default.enableflags)
    dsbl = getattr(mujoco.mjtDisableBit, "mjDSBL_MULTICCD", None)  # MuJoCo >= 4
    if dsbl is not None:
        disable = disable & ~int(dsbl) if params.multiccd else disable | int(dsbl)
    else:
        enbl = int(mujoco.mjtEnableBit.mjENBL_MULTICCD)
        enable = enable | enbl if params.multiccd else enable & ~enbl
    return {"disableflags": disable, "enableflags": enable}


def _flag_names(enum: type, bits: int) -> list[str]:
    return sorted(
        name for name, bit in enum.__members__.items() if not name.startswith("mjN") and bits & bit
    )


def _task_model() -> mujoco.MjModel:
    env = suite.load("cube_medium", "stabilize_constant", task_kwargs={"random": 0})
    env.reset()  # composer recompiles on reset
    return env.physics.model.ptr


def _bare_model() -> mujoco.MjModel:
    # What the slip characterisation builds: no composer arena underneath.
    root = mjcf.RootElement()
    physics_defaults.configure(root)
    return mjcf.Physics.from_mjcf_model(root).model.ptr


@pytest.mark.parametrize("build", [_task_model, _bare_model], ids=["task", "bare"])
def test_compiled_model_inherits_no_unchosen_option(build):
    # Every field of model.opt is either chosen by physics_defaults or
    # MuJoCo's own compiled default: nothing comes from dm_control's
    # composer arena (composer/arena.xml) or any other inherited MJCF, so
    # the task and the wall study run the same options.
    opt = build().opt
    default = mujoco.MjModel.from_xml_string("<mujoco/>").opt
    fields = sorted(n for n in dir(default) if not n.startswith("_"))
    chosen = _chosen_options(DEFAULT)
    expected = {**chosen, **_expected_flags(DEFAULT, default)}
    assert set(expected) <= set(fields)  # the names above are mjOption's
    assert len(fields) > len(expected)  # and MuJoCo's defaults cover the rest
    wrong = {}
    for name in fields:
        want = expected.get(name, getattr(default, name))
        got = getattr(opt, name)
        if not np.array_equal(np.asarray(got), np.asarray(want)):
            wrong[name] = (got, want)
    flags = {"disableflags": mujoco.mjtDisableBit, "enableflags": mujoco.mjtEnableBit}
    for name, enum in flags.items():
        if name in wrong:  # name the bits
            got, want = wrong[name]
            wrong[name] = (_flag_names(enum, got), _flag_names(enum, want))
    assert not wrong, f"model.opt (compiled, expected) not chosen by physics_defaults: {wrong}"


def _static_drift(episode, params, seconds=1.0):
    """Object drift (m) of a transferred grasp held still with its forces for ``seconds``."""
    gravity, _ = wrist_frame_loads(episode, np.asarray(params.gravity))
    scene = GraspScene(episode.skeleton, episode.object_name, params=params, gravity=gravity)
    scene.actuators.ctrl = episode.initial_joint_forces
    scene.set_state(episode.corrected_qpos, episode.object_pos, episode.object_quat)
    start = scene.physics.data.xpos[scene.object_body].copy()
    for _ in range(round(seconds / params.timestep)):
        scene.physics.step()
    return float(np.linalg.norm(scene.physics.data.xpos[scene.object_body] - start))


def test_noslip_holds_the_transferred_grasps():
    # Why DEFAULT turns NoSlip on: the embedded grasps were balanced under
    # it; without it this one falls off the still hand within a second.
    episodes = load_episodes(objects=["sphere_medium"], intents=["lift"])
    (episode,) = [e for e in episodes if e.id == "syn_s10_sphere_medium_lift"]
    assert DEFAULT.noslip_iterations > 0
    assert _static_drift(episode, DEFAULT) < 0.002  # the transfer's static check
    assert _static_drift(episode, physics_defaults.without_noslip()) > 0.02  # grasp lost


def _cylinder_between_boxes(params, *, torque=0.02, seconds=3.0):
    """Thesis Fig. 3.7: a cylinder held by friction between two boxes.

    The cylinder's axis is horizontal (x); the boxes press on its sides along
    y with 20 N. After 0.5 s a torque about y (the axis through both contact
    points) is applied. Returns the cylinder's rotation (deg) and drop (m).
    """
    arena = GraspArena(params=params)
    world = arena.mjcf_model.worldbody
    bits = dict(
        contype=physics_defaults.OBJECT_COLLISION_BIT,
        conaffinity=physics_defaults.OBJECT_COLLISION_BIT,
    )
    fixed = world.add("body", name="fixed_box", pos=[0, -0.06, 0])
    g1 = fixed.add("geom", type="box", size=[0.1, 0.02, 0.1], **bits)
    pusher = world.add("body", name="pusher", pos=[0, 0.06, 0])
    pusher.add("joint", name="push", type="slide", axis=[0, 1, 0], damping=5)
    g2 = pusher.add("geom", type="box", size=[0.1, 0.02, 0.1], mass=1, **bits)
    physics_defaults.apply_contact([g1, g2], params)
    cylinder = Cylinder(0.08, height=0.1, mass=0.3, params=params)
    arena.add_free_entity(cylinder)
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    cylinder.set_pose(physics, position=[0, 0, 0], quaternion=[np.sqrt(0.5), 0, np.sqrt(0.5), 0])
    physics.forward()
    q0 = physics.bind(cylinder.body).xquat.copy()
    pusher_id = physics.bind(pusher).element_id
    body_id = physics.bind(cylinder.body).element_id
    for i in range(int(seconds / params.timestep)):
        physics.data.xfrc_applied[pusher_id] = [0, -20, 0, 0, 0, 0]
        if i * params.timestep > 0.5:
            physics.data.xfrc_applied[body_id] = [0, 0, 0, 0, torque, 0]
        physics.step()
    q = physics.bind(cylinder.body).xquat
    angle = 2 * np.degrees(np.arccos(min(1.0, abs(np.dot(q, q0)))))
    return angle, -physics.bind(cylinder.body).xpos[2]


def test_multiccd_stops_free_rotation_of_cylinder_between_boxes():
    # Torsional friction off, so that only the contact geometry resists the
    # torque about the contact normal (thesis Fig. 3.7).
    no_torsion = dataclasses.replace(DEFAULT, friction=(1.0, 0.0, 1e-4))
    single_angle, _ = _cylinder_between_boxes(dataclasses.replace(no_torsion, multiccd=False))
    multi_angle, multi_drop = _cylinder_between_boxes(no_torsion)
    assert single_angle > 10.0  # one contact point per box: free rotation
    assert multi_angle < 1.0  # line contacts resolved into two points per box
    assert multi_drop < 0.005
    # The shipped defaults hold it too.
    default_angle, default_drop = _cylinder_between_boxes(DEFAULT)
    assert default_angle < 1.0 and default_drop < 0.005


def test_bench_times_noslip_off_and_on_side_by_side():
    cost = benchmarking.noslip_cost(n_steps=200, repeats=1)
    assert cost.noslip_iterations == physics_defaults.DM_CONTROL_NOSLIP_ITERATIONS == 5
    assert cost.off_physics_steps_per_s > 0 and cost.on_physics_steps_per_s > 0
    assert cost.ratio == pytest.approx(cost.on_physics_steps_per_s / cost.off_physics_steps_per_s)
    # NoSlip ran in the "on" copy only: each step adds its iterations.
    assert cost.on_solver_iterations > cost.off_solver_iterations + 1

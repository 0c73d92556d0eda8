"""CapsuleHand compiled alone: structure, sizes, limits, free fall, observables."""

import numpy as np
import pytest
from dm_control import composer, mjcf

from grab_suite import physics_defaults
from grab_suite.entities import CONTACT_SEGMENTS, JOINT_NAMES, SEGMENTS, CapsuleHand, HandSkeleton
from grab_suite.entities.capsule_hand import DEFAULT_FORCE_LIMITS


@pytest.fixture(scope="module")
def hand():
    return CapsuleHand()


@pytest.fixture(scope="module")
def physics(hand):
    arena = composer.Arena()
    arena.add_free_entity(hand)
    return mjcf.Physics.from_mjcf_model(arena.mjcf_model)


def test_counts(hand, physics):
    assert len(hand.joints) == 20 and len(hand.actuators) == 20
    assert len(hand.segment_geoms) == 20 and len(hand.contact_geoms) == 15
    assert len(hand.contact_sites) == 15
    assert [j.name for j in hand.joints] == list(JOINT_NAMES)
    assert [g.name for g in hand.contact_geoms] == list(CONTACT_SEGMENTS)
    # 20 hinges plus the free joint the arena adds.
    assert physics.model.njnt == 21 and physics.model.nu == 20
    assert all(j.type == "hinge" for j in hand.joints)
    assert all(a.tag == "motor" for a in hand.actuators)


def test_segment_lengths_match_skeleton(hand, physics):
    lengths = 2 * physics.bind(hand.segment_geoms).size[:, 1]  # capsule half-length
    np.testing.assert_allclose(lengths, hand.skeleton.segment_lengths, rtol=0, atol=1e-9)
    radii = physics.bind(hand.segment_geoms).size[:, 0]
    np.testing.assert_allclose(radii, hand.skeleton.radii, rtol=0, atol=1e-12)


def test_rest_pose_puts_capsules_on_keypoints(hand, physics):
    physics.bind(hand.joints).qpos = 0
    physics.forward()
    kp = hand.skeleton.keypoints
    for geom, (_, s, e) in zip(hand.segment_geoms, SEGMENTS):
        g = physics.bind(geom)
        axis = g.xmat.reshape(3, 3)[:, 2]
        ends = sorted(
            [g.xpos - axis * g.size[1], g.xpos + axis * g.size[1]],
            key=lambda p: np.linalg.norm(p - kp[s]),
        )
        np.testing.assert_allclose(ends[0], kp[s], atol=1e-9)
        np.testing.assert_allclose(ends[1], kp[e], atol=1e-9)


def test_joint_ranges_and_force_limits(hand, physics):
    ranges = np.degrees(physics.bind(hand.joints).range)
    assert np.all(ranges[:, 0] < 0 + 1e-9) and np.all(ranges[:, 1] > 0)
    assert np.all(ranges[:, 1] <= 110)  # realistic: no joint flexes past ~110 deg
    ctrl = physics.bind(hand.actuators).ctrlrange
    np.testing.assert_array_equal(ctrl[:, 0], -ctrl[:, 1])
    assert ctrl[JOINT_NAMES.index("index_pip"), 1] == DEFAULT_FORCE_LIMITS["pip"]
    np.testing.assert_array_equal(ctrl[:, 1], hand.force_limits)


def test_flexion_curls_fingers_into_the_palm(hand, physics):
    physics.bind(hand.joints).qpos = 0
    physics.forward()
    tip = physics.bind(hand.contact_geoms[CONTACT_SEGMENTS.index("index_distal")])
    z_rest = tip.xpos[2]
    physics.bind(hand.finger_joints("index")).qpos = [0, 1.0, 1.0, 0.5]
    physics.forward()
    assert tip.xpos[2] < z_rest - 0.03  # palm faces -z


def test_adjacent_segments_excluded(hand):
    excludes = {(e.body1.name, e.body2.name) for e in hand.mjcf_model.contact.exclude}
    assert len(excludes) == 15
    assert ("palm", "index_proximal") in excludes
    assert ("index_proximal", "index_middle") in excludes
    assert ("index_middle", "index_distal") in excludes


def test_self_collision_flag():
    no_self = CapsuleHand(self_collision=False)
    geom = no_self.contact_geoms[0]
    assert geom.contype & geom.conaffinity == 0
    with_self = CapsuleHand()
    geom = with_self.contact_geoms[0]
    assert geom.contype & geom.conaffinity != 0


def test_contact_defaults_written(hand):
    for geom in (hand.palm_geom, *hand.segment_geoms):
        assert geom.condim == physics_defaults.DEFAULT.condim
        np.testing.assert_array_equal(geom.solref, physics_defaults.DEFAULT.solref)


def test_free_fall_matches_g_t2_over_2():
    hand = CapsuleHand()
    arena = composer.Arena()
    physics_defaults.apply_options(arena.mjcf_model)
    arena.add_free_entity(hand)
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    physics.model.disable("contact")
    g = -physics.model.opt.gravity[2]
    dt = physics.model.opt.timestep
    z0 = physics.bind(hand.root_body).xpos[2]
    n = 500
    for _ in range(n):
        physics.step()
    z = physics.bind(hand.root_body).xpos[2]
    t = n * dt
    # Semi-implicit Euler: exactly g*dt^2*n(n+1)/2 ...
    assert z0 - z == pytest.approx(g * dt**2 * n * (n + 1) / 2, abs=1e-9)
    # ... which is g*t^2/2 plus the integrator's known O(dt) term g*dt*t/2.
    assert abs((z0 - z) - g * t**2 / 2) <= g * dt * t / 2 + 1e-9
    # The fingers fall with the palm: no relative motion.
    np.testing.assert_allclose(physics.bind(hand.joints).qpos, 0, atol=1e-9)


def test_observables_direct(hand, physics):
    physics.bind(hand.joints).qpos = np.linspace(0, 0.5, 20)
    physics.forward()
    obs = hand.observables
    np.testing.assert_allclose(obs.joints_pos(physics), np.linspace(0, 0.5, 20))
    assert obs.joints_vel(physics).shape == (20,)
    np.testing.assert_allclose(obs.segment_lengths(physics), hand.skeleton.segment_lengths)


def test_scaled_skeleton_scales_hand():
    small = CapsuleHand(HandSkeleton.default().scaled(0.9))
    assert small.skeleton.segment_lengths.sum() == pytest.approx(
        0.9 * HandSkeleton.default().segment_lengths.sum()
    )


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown joint kind 'elbow'"):
        CapsuleHand(force_limits={"elbow": 1.0})
    with pytest.raises(ValueError, match="'pip'"):
        CapsuleHand(force_limits={"pip": -1.0})
    with pytest.raises(TypeError, match="HandSkeleton"):
        CapsuleHand(skeleton="big")
    with pytest.raises(ValueError, match="unknown finger"):
        CapsuleHand().finger_joints("toe")

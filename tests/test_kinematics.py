"""The numpy forward kinematics equals MuJoCo's."""

import numpy as np
from dm_control import composer, mjcf

from grab_suite.entities import SEGMENTS, CapsuleHand, HandSkeleton
from grab_suite.entities.kinematics import forward_kinematics, joint_ranges


def test_matches_mujoco():
    skeleton = HandSkeleton.default().scaled(1.07)
    hand = CapsuleHand(skeleton)
    arena = composer.Arena()
    arena.add_free_entity(hand)
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    rng = np.random.default_rng(0)
    ranges = joint_ranges(skeleton)
    for _ in range(5):
        q = rng.uniform(ranges[:, 0], ranges[:, 1])
        physics.bind(hand.joints).qpos = q
        physics.forward()
        kp = forward_kinematics(skeleton, q)
        for geom, (_, s, e) in zip(hand.segment_geoms, SEGMENTS):
            g = physics.bind(geom)
            half = g.xmat.reshape(3, 3)[:, 2] * g.size[1]
            ends = [g.xpos - half, g.xpos + half]
            # The capsule runs between keypoints s and e (either direction).
            err = min(
                np.linalg.norm(ends[0] - kp[s]) + np.linalg.norm(ends[1] - kp[e]),
                np.linalg.norm(ends[1] - kp[s]) + np.linalg.norm(ends[0] - kp[e]),
            )
            assert err < 1e-9


def test_batched_shape_and_rest_pose():
    skeleton = HandSkeleton.default()
    kp = forward_kinematics(skeleton, np.zeros((2, 3, 20)))
    assert kp.shape == (2, 3, 21, 3)
    np.testing.assert_allclose(kp[1, 2], skeleton.keypoints, atol=1e-15)

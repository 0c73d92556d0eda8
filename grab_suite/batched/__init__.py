"""The suite's grasp task for many worlds at once, on MuJoCo Warp (``pip install -e '.[warp]'``).

``grasp_groups`` reads the episodes of a named task from the CPU suite, one
group per compiled model; ``BatchedGraspEnv`` steps B worlds of a group
together (``grab_suite.batched.env``). ``grasp_groups`` needs only the base
install; the environment imports MuJoCo Warp.
"""

from grab_suite.batched.groups import GraspGroup, grasp_groups

__all__ = ["BatchedGraspEnv", "BatchedStep", "GraspGroup", "grasp_groups"]


def __getattr__(name: str):
    if name in ("BatchedGraspEnv", "BatchedStep"):
        from grab_suite.batched import env

        return getattr(env, name)
    raise AttributeError(f"module 'grab_suite.batched' has no attribute {name!r}")

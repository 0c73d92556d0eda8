"""An empty arena with gravity, lights and cameras for rendering the grasp."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from dm_control import composer, mjcf

from grab_suite import physics_defaults

__all__ = ["WORKSPACE_CENTRE", "GraspArena"]

# Where tasks put the grasp (m, world frame): 0.3 m above the floor plane so
# that a dropped object is seen falling before it lands.
WORKSPACE_CENTRE = (0.0, 0.0, 0.3)


# The grasped object sits about this far from the wrist along the fingers
# (m, world frame), so the cameras aim there.
_GRASP_OFFSET = np.array([0.06, 0.0, 0.0])


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """MJCF camera ``xyaxes`` for a camera at ``eye`` looking at ``target``, z up."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right = right / np.linalg.norm(right)
    up = np.cross(right, forward)
    return np.concatenate([right, up])


class GraspArena(composer.Arena):
    """Empty world: physics options, a skybox, lights, cameras and an optional floor."""

    def _build(
        self,
        name: str = "grasp_arena",
        *,
        params: physics_defaults.PhysicsParameters = physics_defaults.DEFAULT,
        floor: bool = False,
        workspace_centre: Sequence[float] = WORKSPACE_CENTRE,
    ) -> None:
        """Builds the arena.

        Args:
          name: MJCF model name.
          params: Physics options (timestep, cone, gravity, ...) for the world.
          floor: Add a ground plane at z = 0 (with the same contact parameters).
          workspace_centre: Point the cameras look at.
        """
        super()._build(name=name)
        physics_defaults.apply_options(self._mjcf_root, params)
        centre = np.asarray(workspace_centre, dtype=float)
        if centre.shape != (3,) or not np.all(np.isfinite(centre)):
            raise ValueError(f"workspace_centre must be 3 finite values, got {workspace_centre!r}")
        self._workspace_centre = centre
        self._mjcf_root.visual.headlight.ambient = (0.4, 0.4, 0.4)
        self._mjcf_root.visual.headlight.diffuse = (0.6, 0.6, 0.6)
        self._mjcf_root.visual.map.znear = 0.01
        self._mjcf_root.asset.add(
            "texture",
            name="skybox",
            type="skybox",
            builtin="gradient",
            rgb1=(0.45, 0.55, 0.65),
            rgb2=(0.1, 0.12, 0.15),
            width=64,
            height=64,
        )
        worldbody = self._mjcf_root.worldbody
        worldbody.add(
            "light",
            name="key",
            pos=centre + (0.4, -0.4, 0.8),
            dir=(-0.4, 0.4, -0.8),
            diffuse=(0.7, 0.7, 0.7),
            directional=False,
        )
        worldbody.add(
            "light",
            name="fill",
            pos=centre + (-0.4, 0.4, 0.6),
            dir=(0.4, -0.4, -0.6),
            diffuse=(0.3, 0.3, 0.3),
        )
        target = centre + _GRASP_OFFSET
        self._front_camera = worldbody.add(
            "camera",
            name="front",
            pos=centre + (0.55, 0.0, 0.12),
            xyaxes=_look_at(centre + (0.55, 0.0, 0.12), target),
            fovy=40,
        )
        self._close_camera = worldbody.add(
            "camera",
            name="close",
            pos=centre + (0.25, -0.2, 0.05),
            xyaxes=_look_at(centre + (0.25, -0.2, 0.05), target),
            fovy=40,
        )
        self._floor = None
        if floor:
            self._mjcf_root.asset.add(
                "texture",
                name="grid",
                type="2d",
                builtin="checker",
                width=256,
                height=256,
                rgb1=(0.3, 0.32, 0.35),
                rgb2=(0.22, 0.24, 0.26),
            )
            self._mjcf_root.asset.add(
                "material", name="grid", texture="grid", texrepeat=(8, 8), reflectance=0.1
            )
            self._floor = worldbody.add(
                "geom",
                name="floor",
                type="plane",
                size=(1, 1, 0.05),
                material="grid",
                contype=physics_defaults.OBJECT_COLLISION_BIT,
                conaffinity=physics_defaults.OBJECT_COLLISION_BIT
                | physics_defaults.HAND_COLLISION_BIT,
            )
            physics_defaults.apply_contact([self._floor], params)

    @property
    def front_camera(self) -> mjcf.Element:
        return self._front_camera

    @property
    def close_camera(self) -> mjcf.Element:
        return self._close_camera

    @property
    def floor(self) -> mjcf.Element | None:
        return self._floor

    @property
    def workspace_centre(self) -> np.ndarray:
        return self._workspace_centre.copy()

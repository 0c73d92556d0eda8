"""An empty arena with gravity, lights and cameras for rendering the grasp.

Cameras (``GraspArena.camera_names``):

* ``front`` and ``close`` follow the grasp. They are MuJoCo ``trackcom``
  cameras of the world body: each keeps a fixed orientation in the world and
  a fixed offset from the centre of mass of everything that moves (the hand
  and the object, whichever of them the episode attached), so the grasp
  stays in frame while the wrist travels along its trajectory. The world's
  centre of mass needs no name, so the cameras keep working when a task
  swaps the hand or the prop between episodes, and they add no mocap body
  (the slip predictor rolls out the task's one mocap target).
* ``overview`` is fixed in the world and wide enough to show the whole
  workspace, so one sees the trajectory itself and a dropped object fall.

MuJoCo measures a ``trackcom`` camera's offset at the model's reference
configuration (``qpos0``), where the free hand and object sit wherever their
free joints default to. :meth:`GraspArena.after_compile` therefore resets the
offsets to the positions given here relative to ``workspace_centre``: a
grasp centred on the workspace centre is seen exactly as laid out below.
The same hook sizes MuJoCo's contact decorations in metres
(``CONTACT_DISC_RADIUS`` and the like). Physics compiled without composer's
hooks (``mjcf.Physics.from_mjcf_model``) keeps MuJoCo's own values: the
tracking cameras then start at their nominal positions and move with the
centre of mass from there.

The offscreen buffer is ``MAX_RENDER_SIZE`` and the shadow map smaller than
MuJoCo's default (``SHADOW_MAP_SIZE``), which more than halves the time a
frame takes on a software renderer. None of this changes the dynamics.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from dm_control import composer, mjcf

from grab_suite import physics_defaults

__all__ = [
    "CAMERA_NAMES",
    "CONTACT_DISC_RADIUS",
    "CONTACT_DISC_THICKNESS",
    "FORCE_ARROW_M_PER_N",
    "FORCE_ARROW_RADIUS",
    "MAX_RENDER_SIZE",
    "SHADOW_MAP_SIZE",
    "WORKSPACE_CENTRE",
    "GraspArena",
]

# Where tasks put the grasp (m, world frame): 0.3 m above the floor plane so
# that a dropped object is seen falling before it lands.
WORKSPACE_CENTRE = (0.0, 0.0, 0.3)

# Shadow map resolution (pixels a side; MuJoCo's default is 4096). With
# Mesa's software renderer (EGL on llvmpipe, 2 shared cores) a 480 x 360
# frame took 0.16 s with MuJoCo's defaults (4096 maps for the key and the
# fill light) and 0.03 s without shadows; one 2048 map (the fill light casts
# none) takes 0.075 s, with shadow edges still smooth at 800 x 600 (1024:
# 0.064 s, visibly jagged). Measured once, at low load (load average ~1).
SHADOW_MAP_SIZE = 2048

# Largest image (width, height) in pixels that physics.render may be asked
# for: MuJoCo's offscreen buffer (visual/global offwidth, offheight; default
# 640 x 480) is allocated at this size. Full HD.
MAX_RENDER_SIZE = (1920, 1080)


# MuJoCo's contact decorations (mjVIS_CONTACTPOINT, mjVIS_CONTACTFORCE), in
# metres. MuJoCo sizes them relative to the model's mean body size and mass
# (visual/scale contactwidth, contactheight, forcewidth times
# statistic/meansize; force arrow length = force times visual/map/force over
# statistic/meanmass), which change with the episode's hand and object, so
# ``after_compile`` converts these. A contact is a 4 mm disc, a force an
# arrow of 1 cm per newton: the embedded grasps press a few newtons per
# contact, so the arrows stay about finger-sized.
CONTACT_DISC_RADIUS = 0.004
CONTACT_DISC_THICKNESS = 0.001
FORCE_ARROW_RADIUS = 0.0015
FORCE_ARROW_M_PER_N = 0.01


@dataclasses.dataclass(frozen=True)
class _CameraSpec:
    """A camera relative to the workspace centre (m, world frame)."""

    mode: str  # MJCF camera mode: "trackcom" follows the grasp, "fixed" does not
    eye: tuple[float, float, float]  # camera position
    target: tuple[float, float, float]  # point it looks at
    fovy: float  # vertical field of view (deg)


# The hand (about 0.2 m from wrist to fingertip) and the object together span
# up to about 0.3 m. ``front`` sees that from 0.55 m (0.4 m of view height at
# 40 deg), ``close`` the fingers and object from 0.33 m (0.24 m). The wrist
# trajectories of the embedded set stay within about 0.4 m of the centre
# horizontally and reach 0.35 m above it, which ``overview`` frames from
# about 0.9 m (0.75 m of view height at 45 deg).
_CAMERAS: dict[str, _CameraSpec] = {
    "front": _CameraSpec("trackcom", eye=(0.55, 0.0, 0.12), target=(0.0, 0.0, 0.0), fovy=40.0),
    "close": _CameraSpec("trackcom", eye=(0.25, -0.2, 0.08), target=(0.0, 0.0, 0.0), fovy=40.0),
    "overview": _CameraSpec("fixed", eye=(0.8, -0.6, 0.45), target=(0.1, -0.1, 0.1), fovy=45.0),
}
CAMERA_NAMES: tuple[str, ...] = tuple(_CAMERAS)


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
          params: Physics options for the world (timestep, cone, impratio, NoSlip,
            multiccd, gravity), written over those of dm_control's composer arena.
          floor: Add a ground plane at z = 0 (with the same contact parameters).
          workspace_centre: Where the grasp is put; the cameras are laid out
            around it.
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
            castshadow=False,
        )
        self._mjcf_root.visual.quality.shadowsize = SHADOW_MAP_SIZE
        getattr(self._mjcf_root.visual, "global").offwidth = MAX_RENDER_SIZE[0]
        getattr(self._mjcf_root.visual, "global").offheight = MAX_RENDER_SIZE[1]
        self._cameras: dict[str, mjcf.Element] = {}
        for camera_name, spec in _CAMERAS.items():
            eye = centre + spec.eye
            self._cameras[camera_name] = worldbody.add(
                "camera",
                name=camera_name,
                mode=spec.mode,
                pos=eye,
                xyaxes=_look_at(eye, centre + spec.target),
                fovy=spec.fovy,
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

    def after_compile(self, physics: mjcf.Physics, random_state: np.random.RandomState) -> None:
        """Sets the tracking cameras' offsets and the contact decorations' sizes.

        Both are visual only. The cameras: see the module docstring. The
        decorations: ``CONTACT_DISC_RADIUS`` and the other sizes above, in
        the units of this model's mean body size and mass.
        """
        del random_state  # unused
        for camera_name, spec in _CAMERAS.items():
            if spec.mode == "trackcom":
                physics.bind(self._cameras[camera_name]).poscom0 = spec.eye
        model = physics.model
        size, mass = float(model.stat.meansize), float(model.stat.meanmass)
        if size > 0:
            model.vis.scale.contactwidth = CONTACT_DISC_RADIUS / size
            model.vis.scale.contactheight = CONTACT_DISC_THICKNESS / size
            model.vis.scale.forcewidth = FORCE_ARROW_RADIUS / size
        if mass > 0:
            model.vis.map.force = FORCE_ARROW_M_PER_N * mass

    @property
    def camera_names(self) -> tuple[str, ...]:
        """Names of the arena's cameras, for ``physics.render(camera_id=...)``."""
        return CAMERA_NAMES

    @property
    def cameras(self) -> dict[str, mjcf.Element]:
        """The arena's cameras by name."""
        return dict(self._cameras)

    @property
    def front_camera(self) -> mjcf.Element:
        """Follows the grasp, seen from the front (+x) and a little above."""
        return self._cameras["front"]

    @property
    def close_camera(self) -> mjcf.Element:
        """Follows the grasp from close by: fingers and object fill the view."""
        return self._cameras["close"]

    @property
    def overview_camera(self) -> mjcf.Element:
        """Fixed wide view of the whole workspace."""
        return self._cameras["overview"]

    @property
    def floor(self) -> mjcf.Element | None:
        return self._floor

    @property
    def workspace_centre(self) -> np.ndarray:
        return self._workspace_centre.copy()

"""The mocap wrist: a mocap target on the episode's trajectory, welded to the hand.

Thesis Sec. 3.8 chose MuJoCo's mocap mechanism to replay the human wrist: an
intangible mocap body moves along the smoothed trajectory and a soft weld
constraint pulls the hand's root body onto it. The weld's solref is
``PhysicsParameters.weld_solref`` (0.005 s, 1: as stiff as the contacts,
thesis Sec. 3.11), so the hand follows within a few timesteps and still
yields to grasp disturbances, as the thesis describes.

MuJoCo requires mocap bodies to be children of the world body, which an
attached composer entity cannot be, so ``MocapWrist`` adds its body to the
arena's world body directly. The task calls :meth:`before_substep` from its
own ``before_substep`` hook: the target then takes the trajectory's pose at
the end of that substep (the spline evaluated at the physics time; the
trajectory is resampled once per episode at the physics rate).
"""

from __future__ import annotations

import numpy as np
from dm_control import mjcf

__all__ = ["MocapWrist"]


class MocapWrist:
    """A mocap target plus the weld that ties a hand's root body to it."""

    def __init__(
        self,
        arena_model: mjcf.RootElement,
        hand_root: mjcf.Element,
        *,
        solref: tuple[float, float],
        name: str = "wrist_target",
    ) -> None:
        self._body = arena_model.worldbody.add("body", name=name, mocap=True)
        self._body.add("site", name=name, size=[0.003], rgba=[1, 1, 0, 0.5])
        self._weld = arena_model.equality.add(
            "weld",
            name=f"{name}_weld",
            body1=self._body,
            body2=hand_root,
            relpose=[0, 0, 0, 1, 0, 0, 0],
            solref=solref,
        )
        self._positions = np.zeros((1, 3))
        self._quaternions = np.array([[1.0, 0.0, 0.0, 0.0]])
        self._index = 0
        self._mocap_id = -1

    @property
    def body(self) -> mjcf.Element:
        """The mocap body."""
        return self._body

    @property
    def weld(self) -> mjcf.Element:
        return self._weld

    @property
    def index(self) -> int:
        """The trajectory sample the target is at (physics steps since the start)."""
        return self._index

    def weld_to(self, hand_root: mjcf.Element) -> None:
        """Welds another hand's root body (before the next compile)."""
        self._weld.body2 = hand_root

    def set_trajectory(self, positions: np.ndarray, quaternions: np.ndarray) -> None:
        """The trajectory at the physics rate: (N, 3) positions, (N, 4) quaternions (w, x, y, z)."""
        positions = np.asarray(positions, dtype=float)
        quaternions = np.asarray(quaternions, dtype=float)
        if (
            positions.ndim != 2
            or positions.shape[1] != 3
            or quaternions.shape != (len(positions), 4)
        ):
            raise ValueError(
                f"trajectory needs (N, 3) positions and (N, 4) quaternions, got "
                f"{positions.shape} and {quaternions.shape}"
            )
        self._positions, self._quaternions = positions, quaternions
        self._index = 0

    def future(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The next ``steps`` target poses (held at the end of the trajectory)."""
        index = np.minimum(self._index + np.arange(steps), len(self._positions) - 1)
        return self._positions[index], self._quaternions[index]

    def after_compile(self, physics: mjcf.Physics) -> None:
        """Caches the target's mocap index in a newly compiled model."""
        self._mocap_id = int(physics.bind(self._body).mocapid)

    def initialize(self, physics: mjcf.Physics) -> None:
        """Puts the target at the trajectory's first pose."""
        self._mocap_id = int(physics.bind(self._body).mocapid)
        self._index = 0
        target = physics.bind(self._body)
        target.mocap_pos = self._positions[0]
        target.mocap_quat = self._quaternions[0]

    def before_substep(self, physics: mjcf.Physics) -> None:
        """Moves the target to the trajectory's next pose.

        Writes ``mjData.mocap_pos``/``mocap_quat`` directly (a binding would
        mark the physics dirty and cost a forward pass at the next binding
        write). dm_control steps ``mj_step2`` then ``mj_step1``: the coming
        step integrates with the position stage its previous ``mj_step1``
        computed, with the previous target, and the pose written here enters
        at the end of that step. The dynamics of the step from pose index i
        therefore see pose i; ``future`` gives the poses as they see them.
        """
        self._index = min(self._index + 1, len(self._positions) - 1)
        data = physics.data
        data.mocap_pos[self._mocap_id] = self._positions[self._index]
        data.mocap_quat[self._mocap_id] = self._quaternions[self._index]

    def tracking_error(self, physics: mjcf.Physics, hand_root: mjcf.Element) -> tuple[float, float]:
        """(position error in m, orientation error in rad) of the hand against the target."""
        target, hand = physics.bind(self._body), physics.bind(hand_root)
        rot = target.xmat.reshape(3, 3).T @ hand.xmat.reshape(3, 3)
        angle = float(np.arccos(np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)))
        return float(np.linalg.norm(hand.xpos - target.xpos)), angle

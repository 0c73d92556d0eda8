"""Per-segment contact and distance sensors between a hand and an object.

For each contact segment of the hand, MuJoCo's ``contact`` sensor reports the
segment's strongest contact with the object (found, force in the contact
frame with the normal first, position in the world), and its ``distance``
sensor the signed segment-object distance that the slip detector reads. The
sensors follow the hand and object they are retargeted to. They measure
against the object's body, so against every collision geom it holds: the
convex pieces of a decomposed mesh count as one object (a finger on a mug's
handle reads as a finger on its wall does).
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
from dm_control import mjcf

__all__ = [
    "DISTANCE_CUTOFF",
    "SegmentContacts",
    "hand_object_normal_force",
    "solve_constraint_forces",
]

# Distance sensors report at most this (m): beyond it a segment is simply out
# of contact for the slip detector.
DISTANCE_CUTOFF = 0.01
# Values per contact sensor reading: found (1), force (3), position (3).
_CONTACT_VALUES = 7


class SegmentContacts:
    """One contact and one distance sensor per hand segment, against one object body."""

    def __init__(
        self,
        mjcf_model: mjcf.RootElement,
        segment_geoms: Sequence[mjcf.Element],
        object_body: mjcf.Element,
        *,
        distance_cutoff: float = DISTANCE_CUTOFF,
    ) -> None:
        """Adds the sensors to ``mjcf_model`` (the arena, so that they outlive a hand swap)."""
        sensors = mjcf_model.sensor
        self._contact_sensors = [
            sensors.add(
                "contact",
                name=f"contact_{i}",
                geom1=geom,
                body2=object_body,
                num=1,
                data="found force pos",
                reduce="maxforce",
            )
            for i, geom in enumerate(segment_geoms)
        ]
        self._distance_sensors = [
            sensors.add(
                "distance",
                name=f"distance_{i}",
                geom1=geom,
                body2=object_body,
                cutoff=distance_cutoff,
            )
            for i, geom in enumerate(segment_geoms)
        ]
        self._segment_geoms = list(segment_geoms)

    @property
    def contact_sensors(self) -> tuple[mjcf.Element, ...]:
        return tuple(self._contact_sensors)

    @property
    def distance_sensors(self) -> tuple[mjcf.Element, ...]:
        return tuple(self._distance_sensors)

    def __len__(self) -> int:
        return len(self._contact_sensors)

    def retarget(
        self,
        segment_geoms: Sequence[mjcf.Element] | None = None,
        object_body: mjcf.Element | None = None,
    ) -> None:
        """Points the sensors at another hand's segments and/or another object."""
        if segment_geoms is not None:
            if len(segment_geoms) != len(self):
                raise ValueError(
                    f"the hand has {len(segment_geoms)} contact segments, the sensors {len(self)}"
                )
            self._segment_geoms = list(segment_geoms)
            for geom, c, d in zip(segment_geoms, self._contact_sensors, self._distance_sensors):
                c.geom1 = d.geom1 = geom
        if object_body is not None:
            for sensor in (*self._contact_sensors, *self._distance_sensors):
                sensor.body2 = object_body

    def distance_sensor_ids(self, physics: mjcf.Physics) -> np.ndarray:
        """Indices of the distance sensors in the compiled model, shape ``[n_segments]``."""
        return np.array([physics.bind(s).element_id for s in self._distance_sensors])

    def readings(self, physics: mjcf.Physics) -> np.ndarray:
        """``[n_segments, 7]``: found, force (contact frame, normal first), position (world).

        Computed by MuJoCo in the step's constraint stage.
        """
        data = physics.bind(self._contact_sensors).sensordata
        return np.asarray(data).reshape(-1, _CONTACT_VALUES)

    def positions(self, physics: mjcf.Physics) -> np.ndarray:
        """``[n_segments, 3]`` contact positions in each segment's body frame (m), 0 if none.

        The body frame has its origin at the segment's proximal joint and the
        axes of the hand at rest.
        """
        readings = self.readings(physics)
        bodies = physics.bind([g.parent for g in self._segment_geoms])
        rot = bodies.xmat.reshape(-1, 3, 3)
        local = np.einsum("nji,nj->ni", rot, readings[:, 4:7] - bodies.xpos)
        return np.where(readings[:, :1] > 0, local, 0.0)

    def normal_forces(self, physics: mjcf.Physics) -> np.ndarray:
        """``[n_segments]`` normal force of each segment's strongest object contact (N)."""
        readings = self.readings(physics)
        return np.where(readings[:, 0] > 0, readings[:, 1], 0.0)


def solve_constraint_forces(physics: mjcf.Physics) -> None:
    """Makes ``efc_force`` match the current contacts.

    dm_control's ``Physics.step`` runs ``mj_step2`` then ``mj_step1``: after a
    step, ``data.contact`` holds the new state's contacts while ``efc_force``
    still holds the previous solve, so ``mj_contactForce`` would read stale,
    mismatched forces. This runs the rest of the forward pass on the current
    state (actuation, acceleration, constraint solve). It does not touch
    ``qacc_warmstart``, so the next step is unchanged.
    """
    m, d = physics.model.ptr, physics.data.ptr
    mujoco.mj_fwdActuation(m, d)
    mujoco.mj_fwdAcceleration(m, d)
    mujoco.mj_fwdConstraint(m, d)


def hand_object_normal_force(
    physics: mjcf.Physics, hand_geom_ids: np.ndarray, object_geom_id: int | Sequence[int]
) -> float:
    """Total normal force (N) of all hand-object contacts, from ``mj_contactForce``.

    ``object_geom_id`` is the object's geom, or its convex pieces' geoms.
    Reads the constraint forces as they are; call ``solve_constraint_forces``
    first after a dm_control step.
    """
    objects = {int(g) for g in np.atleast_1d(object_geom_id)}  # set lookups in the loop
    total = 0.0
    wrench = np.zeros(6)
    contacts = physics.data.contact
    for i in range(physics.data.ncon):
        g1, g2 = contacts.geom1[i], contacts.geom2[i]
        if (g1 in objects and g2 in hand_geom_ids) or (g2 in objects and g1 in hand_geom_ids):
            mujoco.mj_contactForce(physics.model.ptr, physics.data.ptr, i, wrench)
            total += wrench[0]  # contact frame x is the normal
    return total

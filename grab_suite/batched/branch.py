"""Slip prediction for all worlds at once: one branch per world on a second Warp ``Data``.

The CPU task predicts slip by branching the simulation (thesis Sec. 3.9,
``observables.prediction``): the present state is copied, rolled out
``slip_horizon`` physics steps with the joint forces held and the wrist
following its trajectory, and the slip detector reads the live past followed
by the branch's contact distances. :class:`SlipBranch` does the same for B
worlds: their states are copied into a second ``Data`` of B worlds and
stepped together (a coarser copy of the model where the prediction preset's
``timestep_factor`` > 1), and the thesis detector (zero crossings of the
distances, ``SlipDetectorConfig``) runs on the (B, steps, segments) distances
in torch.

The preset's schedule is kept per world as ``PredictionSchedule`` keeps it:
a branch every ``every`` control steps of the world's own episode, the
times carried in between less the time elapsed, and "none" without a
branch while no segment touches the object (``skip_without_contact``).
Worlds out of phase share the branch rollouts: a rollout is made when any
world is due, and only the due worlds take its times.

Once episodes have ended at different steps, some world is due on almost
every step (and a step whose episodes end makes a second rollout, for the
new episodes' first observations), so the rollouts cost ``every`` times more
than the schedule asks. The ``aligned`` schedule (``groups.BRANCH_SCHEDULES``) is the
trainer's alternative: every world's branch runs on the same steps, every
``every``-th step of the environment, one rollout for all (made after that
step's resets, so that it serves the new episodes too); between them each
world carries its times less the time elapsed, and an episode that starts
between them reads "none" (1) until the next, at most ``every - 1`` steps
after its start. The CPU suite predicts on each episode's own steps
(``episode``, the default), so a policy trained on ``aligned`` sees a first
prediction up to ``every - 1`` steps late, and an episode's last
observation carries its times where the CPU suite's may branch.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import mujoco
import numpy as np
import torch

from grab_suite.batched.env import place_wrist
from grab_suite.batched.groups import BRANCH_SCHEDULES, GraspGroup, check_supported
from grab_suite.batched.groups import RING as _RING

try:
    import mujoco_warp as mjw
    import warp as wp
except ImportError as error:  # the optional extra
    raise ImportError(
        f"the batched backend needs MuJoCo Warp: pip install -e '.[warp]' ({error})"
    ) from None

__all__ = ["SlipBranch"]


@wp.kernel
def _record_distances(
    sensordata: wp.array2d(dtype=float),
    columns: wp.array(dtype=int),
    count: wp.array(dtype=int),
    ring: wp.array3d(dtype=float),
):
    """Stores each world's present contact distances at its physics step count, modulo the ring."""
    world, j = wp.tid()
    ring[world, count[world] % ring.shape[1], j] = sensordata[world, columns[j]]


@wp.kernel
def _advance(count: wp.array(dtype=int)):
    world = wp.tid()
    count[world] = count[world] + 1


@wp.kernel
def _record_row(
    sensordata: wp.array2d(dtype=float),
    columns: wp.array(dtype=int),
    row: int,
    rows: wp.array3d(dtype=float),
):
    world, j = wp.tid()
    rows[world, row, j] = sensordata[world, columns[j]]


class SlipBranch:
    """The slip branch of B worlds of one group (see the module docstring).

    Args:
      group: The grasp group (its ``config`` gives the horizon, detector and preset).
      live: The live ``mujoco_warp.Data`` (B worlds).
      trajectories: The env's device arrays: wrist positions and quaternions,
        trajectory lengths, each world's episode and wrist index.
      torch_device: Where the times are computed.
      graphs: Runs the rollout as a captured graph (``env.Graphs``; None: plainly).
      velocities: ``cvel`` and ``cdof_dot`` as the live worlds' last position
        stage read them (Warp's constraints read the previous velocity
        stage's): the branch starts from these, so that its first step is the
        live simulation's next one. None: the live ``Data``'s own.
    """

    def __init__(
        self,
        group: GraspGroup,
        live: mjw.Data,
        trajectories: tuple[wp.array, wp.array, wp.array, wp.array, wp.array],
        torch_device: torch.device,
        graphs: Any = None,
        velocities: tuple[wp.array, wp.array] | None = None,
        schedule: str = "episode",
    ) -> None:
        if schedule not in BRANCH_SCHEDULES:
            raise ValueError(
                f"unknown branch schedule {schedule!r}; valid: {', '.join(BRANCH_SCHEDULES)}"
            )
        check_supported(group.config)
        self._schedule = schedule
        config = group.config
        prediction = config.slip_prediction
        self._factor = prediction.timestep_factor
        self._every = prediction.every
        self._skip = prediction.skip_without_contact
        self._horizon = config.slip_horizon
        self._steps = math.ceil(self._horizon / self._factor)
        self._substeps = group.control_substeps
        detector = config.slip_detector
        coarse = dataclasses.replace(detector, timestep=detector.timestep * self._factor)
        self._window = coarse.window_samples
        self._history = coarse.history_samples
        self._threshold = coarse.frequency_threshold_hz
        self._dt = coarse.timestep
        model = group.model
        if self._factor > 1:
            model = copy.copy(model)
            model.opt.timestep = model.opt.timestep * self._factor
        nworld = live.nworld
        self._live = live
        self._m = mjw.put_model(model)
        self._d = mjw.put_data(
            model, mujoco.MjData(model), nworld=nworld, nconmax=live.naconmax // nworld,
            njmax=live.njmax,
        )  # fmt: skip
        columns = np.asarray(group.layout.columns.distance, dtype=np.int32)
        self._segments = len(columns)
        self._columns = wp.array(columns, dtype=int)
        self._ring_wp = wp.zeros((nworld, _RING, self._segments), dtype=float)
        self._count_wp = wp.zeros(nworld, dtype=int)
        self._rows_wp = wp.zeros((nworld, self._steps, self._segments), dtype=float)
        self._trajectories = trajectories
        self._mocap_id = group.layout.mocap_id
        self._torch_device = torch_device
        self._ring = wp.to_torch(self._ring_wp)
        self._count = wp.to_torch(self._count_wp)
        self._rows = wp.to_torch(self._rows_wp)
        # The carried prediction: the physics step it was made at and its
        # times in physics steps (PredictionSchedule.carried).
        self._carried_at = torch.full((nworld,), -1, dtype=torch.long, device=torch_device)
        self._carried = torch.zeros(
            (nworld, self._segments), dtype=torch.float64, device=torch_device
        )
        self.rollouts = 0  # branch rollouts made (every world's at once)
        self._graphs = graphs
        self._velocities = velocities or (live.cvel, live.cdof_dot)

    @property
    def segments(self) -> int:
        return self._segments

    @property
    def every(self) -> int:
        """Control steps between a world's branches (the prediction preset's ``every``)."""
        return self._every

    @property
    def schedule(self) -> str:
        return self._schedule

    def start(self, worlds: torch.Tensor) -> None:
        """New episodes in ``worlds`` (a (B,) mask): no past, no carried prediction.

        Call after the reset's forward pass: the reset state is the first row of the past.
        """
        self._count[worlds] = 0
        self._carried_at[worlds] = -1
        self._record()

    def after_physics_step(self) -> None:
        """Records every world's new state (call after each live ``step1``)."""
        wp.launch(_advance, dim=self._live.nworld, inputs=[self._count_wp])
        self._record()

    def _record(self) -> None:
        wp.launch(
            _record_distances,
            dim=(self._live.nworld, self._segments),
            inputs=[self._live.sensordata, self._columns, self._count_wp],
            outputs=[self._ring_wp],
        )

    def predict(
        self, worlds: torch.Tensor, wrist_index: torch.Tensor, branch_step: bool = True
    ) -> torch.Tensor:
        """(B, N) normalised times to slip for ``worlds`` (a mask; the others read 1).

        Args:
          worlds: Where a prediction is wanted (the others are left out of the schedule).
          wrist_index: (B,) each world's wrist index (``MocapWrist.index``).
          branch_step: The ``aligned`` schedule's: whether this is one of the
            environment's branch steps (the ``episode`` schedule ignores it).
        """
        index = wrist_index.to(torch.long)
        if self._schedule == "aligned":
            due = worlds if branch_step else torch.zeros_like(worlds)
        else:
            elapsed = index - self._carried_at
            carried = (
                worlds
                & (self._every > 1)
                & (self._carried_at >= 0)
                & (elapsed >= 0)
                & (elapsed < self._every * self._substeps)
            )
            due = worlds & ~carried
        present = self._ring[torch.arange(len(index)), self._count % _RING]  # (B, N)
        touching = present < 0.0
        branch = due & (touching.any(dim=1) if self._skip else torch.ones_like(due))
        steps = torch.full_like(self._carried, float(self._horizon))
        if bool(branch.any()):
            steps = torch.where(branch[:, None], self._branch_steps(), steps)
        horizon = float(self._horizon)
        self._carried = torch.where(due[:, None], steps, self._carried)
        self._carried_at = torch.where(due, index, self._carried_at)
        left = torch.clamp(self._carried - (index - self._carried_at)[:, None], min=0.0)
        times = torch.where(self._carried < horizon, left / horizon, 1.0)
        predicted = worlds & (self._carried_at >= 0)  # aligned: none before the first branch
        return torch.where(predicted[:, None], times, 1.0).to(torch.float32)

    def _branch_steps(self) -> torch.Tensor:
        """(B, N) physics steps to the first detected slip in each world's branch (H: none)."""
        if self._graphs is None:
            self._rollout()
        else:
            self._graphs.run("slip_branch", self._rollout)
        self.rollouts += 1
        first = self._first_flags(self._rows)
        return torch.where(
            first < self._steps,
            torch.clamp(first.to(torch.float64) * self._factor, max=float(self._horizon)),
            float(self._horizon),
        )

    def _rollout(self) -> None:
        """Copies every world's present state into the branch and rolls it out."""
        live, branch = self._live, self._d
        for name in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "time"):
            wp.copy(getattr(branch, name), getattr(live, name))
        wp.copy(branch.cvel, self._velocities[0])
        wp.copy(branch.cdof_dot, self._velocities[1])
        wp.copy(branch.mocap_pos, live.mocap_pos)
        wp.copy(branch.mocap_quat, live.mocap_quat)
        wrist_pos, wrist_quat, length, episode, index = self._trajectories
        for k in range(self._steps):
            wp.launch(
                place_wrist,
                dim=live.nworld,
                inputs=[
                    wrist_pos, wrist_quat, length, episode, index, k * self._factor, 0,
                    self._mocap_id,
                ],
                outputs=[branch.mocap_pos, branch.mocap_quat],
            )  # fmt: skip
            mjw.step(self._m, branch)
            wp.launch(
                _record_row,
                dim=(live.nworld, self._segments),
                inputs=[branch.sensordata, self._columns, k],
                outputs=[self._rows_wp],
            )

    def _first_flags(self, rows: torch.Tensor) -> torch.Tensor:
        """(B, N) the first branch row the thesis detector flags (``steps``: none).

        The detector reads the live past at the branch's period (the states
        f, 2f, ... steps before the present, at most ``history_samples`` of
        them) followed by the branch's rows (``time_to_slip``).
        """
        b, s, n = rows.shape
        p, f = self._history, self._factor
        count = self._count
        available = torch.where(count >= f, torch.div(count, f, rounding_mode="floor"), 0)
        past = torch.clamp(available, max=p)  # (B,)
        # Padded past, oldest first: slot i holds the state (p - i) * f steps back.
        back = (p - torch.arange(p, device=rows.device)) * f  # (p,)
        slots = (count[:, None] - back[None, :]) % _RING
        history = self._ring[torch.arange(b, device=rows.device)[:, None], slots]  # (B, p, N)
        sequence = torch.cat([history, rows], dim=1)  # (B, p + s, N)
        valid_from = p - past  # first valid row of each world's sequence
        contact = sequence < 0.0
        first_valid = contact[torch.arange(b), valid_from]  # (B, N)
        position = torch.arange(p + s, device=rows.device)
        padding = position[None, :] < valid_from[:, None]  # (B, p + s)
        contact = torch.where(padding[..., None], first_valid[:, None, :], contact)
        flips = (contact[:, 1:] != contact[:, :-1]).to(torch.int64)
        cumulative = torch.cat([torch.zeros_like(flips[:, :1]), torch.cumsum(flips, 1)], dim=1)
        t = position[None, :] - valid_from[:, None]  # index within the valid sequence
        start = torch.clamp(t - self._window + 1, min=0)
        start_row = (start + valid_from[:, None]).clamp(max=p + s - 1)
        at_start = torch.gather(cumulative, 1, start_row[..., None].expand(-1, -1, n))
        crossings = cumulative - at_start
        span = torch.clamp(t - start, min=1).to(torch.float64)[..., None] * self._dt
        flags = (crossings / span > self._threshold)[:, p:]  # the branch's rows
        any_flag = flags.any(dim=1)
        first = torch.argmax(flags.to(torch.int8), dim=1)
        return torch.where(any_flag, first, torch.full_like(first, s))

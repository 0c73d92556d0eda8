"""The slip characterisation study: a sphere held against a wall (thesis Figs. 3.4-3.6, 3.11).

Thesis Secs. 3.4.4, 3.4.5 and 3.9 characterise MuJoCo's soft-contact slip with
one experiment: a sphere is pressed against a vertical wall by a constant
horizontal normal force F while gravity pulls it down. Coulomb friction holds
it when the largest friction force mu*F exceeds its weight, i.e. above the
analytic threshold ``F* = m*g/mu`` (4.12 N for 0.42 kg and mu = 1; the thesis
found 4.1-4.2 N). This module repeats the experiment at the thesis's two
solref time constants (0.02 s and 0.005 s), sweeps F from 0 to 100 N, detects
which forces show non-constant slip, and refines the smallest holding force
by bisection.

Set-up (every choice here is ours unless a source is named):

* The wall is an infinite MuJoCo plane through the origin with its normal
  along +x; the sphere (:data:`SPHERE_RADIUS_M`) starts touching it (contact
  distance 0) at height 0. Both geoms get the contact values of
  :class:`~grab_suite.physics_defaults.PhysicsParameters` (condim 6, solimp,
  friction, elliptic cone, impratio, timestep, gravity) with only the solref
  time constant replaced: ``dataclasses.replace(params, solref=(T, R))``.
* The normal force is ``xfrc_applied`` at the sphere's centre, -F along x: a
  constant world-frame force with no actuator dynamics, gains or limits in
  the way, so the force held against the wall is exactly F.
* **The sphere cannot rotate.** Its body has three slide joints (x, y, z)
  instead of a free joint. A free sphere pressed to a wall rolls down it
  unless rolling friction holds it: rolling needs only (2/7)*m*g of sliding
  friction, and the rolling-friction torque omega*F (omega = 1e-4, physics
  defaults) balances the gravity torque m*g*r only above F = m*g*r/omega
  (about 2 kN here). A free sphere therefore rolls off at 5/7 g for every
  force of the thesis's range, which has no threshold at m*g/mu; the
  thesis's Figs. 3.5/3.6, in contrast, show linear creep for every force
  above 4.1 N. The clean reading of its Coulomb threshold m*g/mu is a body on
  which only sliding friction acts, i.e. one that cannot rotate.
  ``simulate_wall_sphere(..., rotate=True)`` gives the free sphere to show
  this (``tests/test_slip_characterization.py`` checks it).
* Each run first *settles*: for :data:`SETTLE_TIME_CONSTANTS` time constants
  the force F presses the sphere into the wall while an upward xfrc of m*g
  cancels gravity, so the normal contact reaches its steady penetration with
  no tangential load. Then the sphere is released (gravity compensation off)
  and the run records ``duration`` seconds. Without the settling phase the
  sphere free-falls while the normal force builds up (about 10 ms at
  T = 0.005 s, 40 ms at 0.02 s), and just above F* the small friction
  surplus mu*F - m*g needs seconds to stop that fall: the measured threshold
  would depend on the run length, not on the friction cone.

Recorded per run (one sample per physics step, from the release on):

* ``contact_distance``: MuJoCo's contact distance between sphere and wall
  (``data.contact.dist``; negative is penetration); when MuJoCo reports no
  contact, the geometric gap ``x - r`` (>= 0), which is what the contact
  distance would be (thesis Sec. 3.4.1: distance >= 0 is no contact).
* ``height``: the sphere centre's height above its release height (m).
* Zero crossings: changes of contact state, in contact (distance < 0) to out
  of contact (distance >= 0) or back; one loss and regain is two crossings,
  and a contact lost for good is one. This is the definition of
  ``grab_suite.observables``' detector. Distances within
  :data:`CONTACT_EPS_M` of zero count as zero: a sphere sliding along the
  plane out of contact shows round-off distances of -1e-17 m, which would
  count as contacts. So at F = 0 (nothing presses the sphere; it touches the
  wall at distance 0 when released) there is no crossing at all; the
  thesis's sphere evidently started in contact and counts one (Sec. 3.9:
  "the minimum number of zero crossings, 1, corresponds to a maximum friction
  force of zero and an immediate and permanent loss of contact").
  The crossing frequency is crossings / duration (Hz, thesis Fig. 3.11); the
  largest frequency in any :data:`WINDOW_S` window is reported too.

Definitions:

* **Constant slip** (thesis Secs. 3.4.5, 3.9): MuJoCo's soft friction never
  fully resists a tangential load, so every held sphere creeps down at a
  constant speed (mm/s; the height falls linearly). For the friction row
  the reference acceleration is -b*v with b = 2/(dmax*T), and the solver
  gives the friction force d*m*(g + b*v): the creep settles at
  v = (1 - d)*g / (d*b), about 2.6 mm/s at T = 0.005 s and 9 mm/s at 0.02 s
  with d near dmin = 0.9. ``slip_rate_m_s`` is the fitted constant slip
  rate: the downward slope of a straight line fitted to the height after the
  release transient (the first :data:`TRANSIENT_TIME_CONSTANTS` T).
* **Non-constant slip** (thesis Secs. 3.4.4/3.4.5, Figs. 3.4-3.6): the slip
  speed grows, i.e. the sphere accelerates downward (``accelerating``: the
  downward acceleration of a quadratic fit to the height over the same
  window exceeds :data:`ACCELERATION_TOL_M_S2`), and/or its contact distance
  oscillates up to zero with frequent crossings (crossing frequency above the
  calibrated threshold, thesis Sec. 3.9). A run has non-constant slip when
  either holds.
* **Calibrating the crossing-frequency threshold** (thesis Sec. 3.9 gives no
  value): the runs of the sweep are labelled by the acceleration criterion,
  which measures non-constant slip directly. The *gap* runs from the
  highest frequency of any holding run to the lowest frequency above it of
  any slipping run; every threshold inside it classifies the sweep equally
  well (and better than any outside it), and the calibrated threshold is its
  midpoint. The same is done for the windowed frequency. Constant slip gives
  no crossings at all after the settling, so the gap starts at 0 Hz and its
  upper end is the sweep's least-crossing slipping force: the midpoint
  depends on the grid, the gap (reported too) is the finding. Slipping runs
  at or below the threshold (slip without crossings, which happens within
  0.1% below F* at T = 0.02 s, and at F = 0) are reported as the frequency
  detector's misses.
* ``detected_threshold_N``: the smallest force of the sweep that, with every
  larger force of the sweep, shows no non-constant slip, refined by
  bisection between it and the largest slipping force below it until the
  bracket is narrower than ``refine_tol`` times the force (0.1% by default);
  the upper (holding) end of the bracket is returned.
* ``analytic_threshold_N``: m*g/mu with mu the sliding coefficient in use and
  g the magnitude of the model's gravity (9.80665 m/s^2 by default).

With and without NoSlip (``noslip_comparison`` in the JSON and
``report.md``): MuJoCo's NoSlip post-solver re-solves the friction rows as
hard constraints, which is meant to remove the constant creep. The study
repeats each sweep with it on as dm_control's composer arena sets it (5
iterations, tolerance 0; ``physics_defaults.DEFAULT``) and off (MuJoCo's
default), at the physics defaults' condim 6 and at condim 3 (sliding friction
only). Measured with MuJoCo 4.0.1: at condim 6 NoSlip leaves the locked
sphere's creep, penetration, crossings and threshold as they are; at condim 3
it removes the creep (below 1e-9 m/s, from 2.6 mm/s at T = 0.005 s) and the
threshold stays at m*g/mu, since NoSlip keeps the friction cone.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import mujoco
import numpy as np
from dm_control import mjcf

from grab_suite import fileio, physics_defaults
from grab_suite.physics_defaults import DEFAULT, PhysicsParameters

__all__ = [
    "ACCELERATION_TOL_M_S2",
    "CONTACT_EPS_M",
    "DISPLAY_FORCES_N",
    "NOSLIP_CONDIMS",
    "SPHERE_RADIUS_M",
    "THESIS_MASS_KG",
    "THESIS_THRESHOLD_RANGE_N",
    "THESIS_TIME_CONSTANTS",
    "FrequencyCalibration",
    "SlipRun",
    "SlipSweep",
    "analytic_threshold",
    "calibrate_frequency_threshold",
    "characterize",
    "default_forces",
    "detected_threshold",
    "noslip_comparison",
    "simulate_wall_sphere",
    "sweep",
]

# Thesis Sec. 3.4.5: "the minimum normal force to resist downward slip under
# gravity in this context is 4.1 to 4.2 N" (Fig. 3.11: "approximately 4.1 N").
THESIS_THRESHOLD_RANGE_N = (4.1, 4.2)
# The thesis does not state the sphere's mass; with mu = 1 (MuJoCo's default,
# physics_defaults) its 4.1-4.2 N threshold means m = F*mu/g = 0.418-0.428 kg.
# 0.42 kg gives m*g/mu = 4.12 N (physics_defaults.PhysicsParameters.friction).
THESIS_MASS_KG = 0.42
# Thesis Sec. 3.4.5, Figs. 3.5 and 3.6: the two solref time constants (s).
THESIS_TIME_CONSTANTS = (0.02, 0.005)
# Thesis Sec. 3.4.5: normal forces "ranging from 4.1 to 100 N".
THESIS_FORCE_RANGE_N = (4.1, 100.0)
# Forces drawn in Figs. 3.4-3.6: 4.1 N, the thesis's only force below the
# threshold (Sec. 3.4.5), and forces spanning its 4.1-100 N range (the
# thesis's intermediate values cannot be read from the text).
DISPLAY_FORCES_N = (4.1, 4.2, 5.0, 10.0, 25.0, 50.0, 100.0)
# Not given by the thesis. With rotation locked the radius only places the
# contact; 5 cm makes the 0.42 kg sphere about 800 kg/m^3 (wood).
SPHERE_RADIUS_M = 0.05
# Settling phase length in solref time constants (our choice): the normal
# contact is critically damped (damping ratio 1, thesis Sec. 3.11), and its
# error decays as (1 + t/T)exp(-t/T), below 1e-7 after 20 T.
SETTLE_TIME_CONSTANTS = 20.0
# Release transient excluded from the height fits, in time constants (our
# choice): the friction creep approaches its steady speed with the time
# constant 1/(d*b) = d_max*T/(2*d), about T/2, so 10 T leaves e^-20 of it.
TRANSIENT_TIME_CONSTANTS = 10.0
# Downward acceleration above which slip counts as accelerating (our
# choice): 1e-4 g, i.e. a friction deficit of 1e-4 m*g, 0.01% of the
# threshold and ten times finer than the default bisection tolerance. Held
# spheres fit |a| < 1e-8 m/s^2 (constant creep).
ACCELERATION_TOL_M_S2 = 1e-4 * 9.80665
# Contact distances within this of zero count as zero (our choice): 1 pm,
# far above the ~1e-17 m round-off of a sphere sliding out of contact and far
# below the steady penetration of the smallest swept force (~1 um at 0.25 N).
CONTACT_EPS_M = 1e-12
# Window of the windowed crossing frequency (s): 50 ms, half the ~100 ms
# human grip-force response (thesis Sec. 1.1); grab_suite.observables' slip
# detector uses the same window.
WINDOW_S = 0.05
# Bisection stops when the bracket is narrower than this fraction of the
# force (0.1%: "well under 1%" resolution).
DEFAULT_REFINE_TOL = 1e-3
# Safety cap on bisection steps (a 1e-3 tolerance from a 10% bracket takes 7).
_MAX_BISECTIONS = 40
# Contact dimensionalities of the NoSlip comparison (our choice): the physics
# defaults' (6) and 3, sliding friction only, where NoSlip acts on the
# locked sphere (module docstring).
NOSLIP_CONDIMS = (DEFAULT.condim, 3)


@dataclasses.dataclass(frozen=True)
class SlipRun:
    """One sphere-on-wall run at a constant normal force.

    Attributes:
      force_N: Normal force pressing the sphere to the wall (N).
      time_constant: solref time constant T (s).
      times: (N,) time since the release (s); ``times[0] = 0``.
      contact_distance: (N,) contact distance (m), negative in contact.
      height: (N,) sphere centre height above the release height (m).
      crossings: Zero crossings of the contact distance after the release.
      crossing_frequency_hz: ``crossings`` per second of the run.
      max_window_frequency_hz: Largest crossing frequency in a
        :data:`WINDOW_S` window.
      slip_rate_m_s: Fitted constant slip rate, downward positive (m/s).
      acceleration_m_s2: Fitted downward acceleration (m/s^2).
      accelerating: ``acceleration_m_s2 > ACCELERATION_TOL_M_S2``.
      mass: Sphere mass (kg).
      friction: Sliding friction coefficient mu.
      rotate: Whether the sphere was free to rotate.
    """

    force_N: float
    time_constant: float
    times: np.ndarray
    contact_distance: np.ndarray
    height: np.ndarray
    crossings: int
    crossing_frequency_hz: float
    max_window_frequency_hz: float
    slip_rate_m_s: float
    acceleration_m_s2: float
    accelerating: bool
    mass: float
    friction: float
    rotate: bool = False

    @property
    def friction_force_N(self) -> float:
        """Largest friction force mu*F (N): the x axis of thesis Fig. 3.11."""
        return self.friction * self.force_N

    @property
    def final_distance_m(self) -> float:
        """Mean contact distance over the last 10% of the run (m)."""
        n = max(1, len(self.contact_distance) // 10)
        return float(np.mean(self.contact_distance[-n:]))

    def non_constant_slip(self, frequency_threshold_hz: float | None = None) -> bool:
        """Whether the run slips non-constantly.

        Args:
          frequency_threshold_hz: Crossing frequency above which slip counts
            as non-constant; None uses the acceleration criterion alone.
        """
        if self.accelerating:
            return True
        return frequency_threshold_hz is not None and (
            self.crossing_frequency_hz > frequency_threshold_hz
        )

    def summary(self) -> dict[str, Any]:
        """The run without its traces, JSON-ready."""
        return {
            "force_N": self.force_N,
            "friction_force_N": self.friction_force_N,
            "crossings": self.crossings,
            "crossing_frequency_hz": self.crossing_frequency_hz,
            "max_window_frequency_hz": self.max_window_frequency_hz,
            "slip_rate_m_s": self.slip_rate_m_s,
            "acceleration_m_s2": self.acceleration_m_s2,
            "accelerating": self.accelerating,
            "final_distance_m": self.final_distance_m,
            "final_height_m": float(self.height[-1]),
        }


@dataclasses.dataclass(frozen=True)
class SlipSweep:
    """A force sweep at one time constant and its detected threshold.

    Attributes:
      time_constant: solref time constant T (s).
      runs: The sweep's runs, by increasing force.
      refinements: The bisection's runs, in the order they ran.
      calibration: The crossing-frequency thresholds calibrated on the sweep.
      frequency_misses_N: Forces that slip non-constantly (accelerate) with a
        crossing frequency at or below the threshold.
      bracket_N: (largest slipping, smallest holding) force after bisection.
      detected_threshold_N: The smallest holding force, ``bracket_N[1]``.
      analytic_threshold_N: m*g/mu.
      non_monotone_N: Sweep forces above the detected threshold's sweep
        bracket that slip anyway (empty when slip is monotone in force).
    """

    time_constant: float
    runs: tuple[SlipRun, ...]
    refinements: tuple[SlipRun, ...]
    calibration: FrequencyCalibration
    frequency_misses_N: tuple[float, ...]
    bracket_N: tuple[float, float]
    detected_threshold_N: float
    analytic_threshold_N: float
    non_monotone_N: tuple[float, ...] = ()

    @property
    def frequency_threshold_hz(self) -> float:
        """The calibrated whole-run crossing-frequency threshold (Hz)."""
        return self.calibration.threshold_hz

    @property
    def error_percent(self) -> float:
        """Detected minus analytic threshold, in % of the analytic one."""
        return 100.0 * (self.detected_threshold_N / self.analytic_threshold_N - 1.0)

    @property
    def constant_slip_rate_m_s(self) -> float:
        """Median constant slip rate of the sweep's holding runs (m/s)."""
        rates = [r.slip_rate_m_s for r in self.runs if not self._slips(r)]
        return float(np.median(rates)) if rates else float("nan")

    @property
    def constant_slip_rate_range_m_s(self) -> tuple[float, float]:
        """(min, max) constant slip rate of the sweep's holding runs (m/s)."""
        rates = [r.slip_rate_m_s for r in self.runs if not self._slips(r)]
        return (float(min(rates)), float(max(rates))) if rates else (math.nan, math.nan)

    def _slips(self, run: SlipRun) -> bool:
        return run.non_constant_slip(self.frequency_threshold_hz)

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (no traces)."""
        return {
            "time_constant_s": self.time_constant,
            "analytic_threshold_N": self.analytic_threshold_N,
            "detected_threshold_N": self.detected_threshold_N,
            "error_percent": self.error_percent,
            "bracket_N": list(self.bracket_N),
            "frequency_threshold_hz": self.calibration.threshold_hz,
            "frequency_gap_hz": _jsonable(self.calibration.gap_hz),
            "window_frequency_threshold_hz": self.calibration.window_threshold_hz,
            "window_frequency_gap_hz": _jsonable(self.calibration.window_gap_hz),
            "frequency_misses_N": list(self.frequency_misses_N),
            "non_monotone_N": list(self.non_monotone_N),
            "constant_slip_rate_m_s": self.constant_slip_rate_m_s,
            "constant_slip_rate_range_m_s": self.constant_slip_rate_range_m_s,
            "sweep": [dict(r.summary(), non_constant_slip=self._slips(r)) for r in self.runs],
            "bisection": [
                dict(r.summary(), non_constant_slip=self._slips(r)) for r in self.refinements
            ],
        }


def _jsonable(values: Sequence[float]) -> list[float | None]:
    return [None if math.isinf(v) else float(v) for v in values]


def analytic_threshold(
    mass: float = THESIS_MASS_KG, friction: float = 1.0, params: PhysicsParameters = DEFAULT
) -> float:
    """Coulomb threshold m*g/mu (N), with g the magnitude of ``params.gravity``."""
    return float(mass * np.linalg.norm(params.gravity) / friction)


def default_forces(
    mass: float = THESIS_MASS_KG,
    friction: float = 1.0,
    params: PhysicsParameters = DEFAULT,
    *,
    quick: bool = False,
) -> np.ndarray:
    """The sweep's forces (N): 0 to 100 N, denser near m*g/mu.

    A coarse grid over 0-100 N (the thesis's 4.1-100 N range, Sec. 3.4.5,
    extended down to 0 as in its Fig. 3.11), the thesis's 4.1 and 4.2 N, and
    1% steps within +-5% of the analytic threshold (2% steps within +-4% when
    ``quick``). The dense steps sit half a step off the analytic value, so
    that no grid force lies on it: the bisection, not the grid, finds the
    threshold.
    """
    f_star = analytic_threshold(mass, friction, params)
    if quick:
        coarse = [0.0, 1.0, 2.0, 3.0, 3.8, *np.geomspace(5.0, 100.0, 5)]
        dense = f_star * (1.0 + 0.02 * (np.arange(-2, 2) + 0.5))
    else:
        coarse = [0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 3.8, 4.0]
        coarse += list(np.geomspace(4.5, 100.0, 14))
        dense = f_star * (1.0 + 0.01 * (np.arange(-5, 5) + 0.5))
    forces = np.concatenate([coarse, dense, THESIS_THRESHOLD_RANGE_N])
    return np.unique(np.round(forces, 6))


def _build(
    time_constant: float, mass: float, friction: float, params: PhysicsParameters, rotate: bool
) -> mjcf.Physics:
    params = dataclasses.replace(
        params,
        solref=(time_constant, params.solref[1]),
        friction=(friction, params.friction[1], params.friction[2]),
    )
    root = mjcf.RootElement(model="slip_wall")
    # The wall: plane through the origin, normal +x (MuJoCo plane normal = z axis).
    root.worldbody.add("geom", name="wall", type="plane", size=[0, 0, 1], zaxis=[1, 0, 0])
    body = root.worldbody.add("body", name="sphere", pos=[SPHERE_RADIUS_M, 0, 0])
    if rotate:
        body.add("freejoint", name="free")
    else:
        for name, axis in (("slide_x", [1, 0, 0]), ("slide_y", [0, 1, 0]), ("slide_z", [0, 0, 1])):
            body.add("joint", name=name, type="slide", axis=axis)
    body.add("geom", name="ball", type="sphere", size=[SPHERE_RADIUS_M], mass=mass)
    physics_defaults.configure(root, params)
    return mjcf.Physics.from_mjcf_model(root)


def _state_changes(distance: np.ndarray) -> np.ndarray:
    in_contact = distance < -CONTACT_EPS_M
    return in_contact[1:] != in_contact[:-1]


def _max_window_frequency(changes: np.ndarray, timestep: float) -> float:
    # A window of w samples holds w - 1 state changes and spans (w - 1) dt.
    w = min(len(changes) + 1, max(2, round(WINDOW_S / timestep)))
    if len(changes) == 0:
        return 0.0
    counts = np.convolve(changes.astype(float), np.ones(w - 1), mode="valid")
    return float(counts.max() / ((w - 1) * timestep))


def simulate_wall_sphere(
    force_N: float,
    time_constant: float,
    *,
    mass: float = THESIS_MASS_KG,
    friction: float = 1.0,
    duration: float = 1.0,
    params: PhysicsParameters = DEFAULT,
    rotate: bool = False,
) -> SlipRun:
    """Presses the sphere to the wall with ``force_N``, releases it, records ``duration`` s.

    Args:
      force_N: Constant normal force (N), >= 0.
      time_constant: solref time constant T (s); the damping ratio is
        ``params.solref[1]``.
      mass: Sphere mass (kg).
      friction: Sliding friction coefficient mu (torsional and rolling from
        ``params``).
      duration: Recorded time after the release (s).
      params: Every other physics value.
      rotate: Free joint instead of three slide joints (see module docstring).
    """
    if not (math.isfinite(force_N) and force_N >= 0):
        raise ValueError(f"force_N must be finite and >= 0, got {force_N!r}")
    for name, value in (
        ("time_constant", time_constant),
        ("mass", mass),
        ("friction", friction),
        ("duration", duration),
    ):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be positive and finite, got {value!r}")
    gx, gy, gz = params.gravity
    if gx != 0 or gy != 0 or not gz < 0:
        raise ValueError(f"the wall study needs gravity along -z, got {params.gravity!r}")
    n = round(duration / params.timestep)
    if n < 10:
        raise ValueError(f"duration must span at least 10 timesteps, got {duration!r}")
    physics = _build(time_constant, mass, friction, params, rotate)
    model, data = physics.model.ptr, physics.data.ptr
    body = model.body("sphere").id
    ball = model.geom("ball").id
    dt = float(model.opt.timestep)

    # Settling: pressed with F, gravity cancelled by an upward m*g.
    data.xfrc_applied[body, :3] = [-force_N, 0.0, -mass * gz]
    for _ in range(round(SETTLE_TIME_CONSTANTS * time_constant / dt)):
        mujoco.mj_step(model, data)
    data.xfrc_applied[body, :3] = [-force_N, 0.0, 0.0]  # released

    distance = np.empty(n + 1)
    height = np.empty(n + 1)
    z0 = float(data.xpos[body, 2])
    for i in range(n + 1):
        if i:
            mujoco.mj_step(model, data)
        distance[i] = (
            data.contact.dist[0] if data.ncon else data.geom_xpos[ball, 0] - SPHERE_RADIUS_M
        )
        height[i] = data.xpos[body, 2] - z0
    times = np.arange(n + 1) * dt

    changes = _state_changes(distance)
    crossings = int(changes.sum())
    window = times >= min(TRANSIENT_TIME_CONSTANTS * time_constant, 0.5 * duration)
    t = times[window] - times[window][0]
    slope = np.polyfit(t, height[window], 1)[0]
    quad = np.polyfit(t, height[window], 2)[0]
    acceleration = -2.0 * float(quad)
    return SlipRun(
        force_N=float(force_N),
        time_constant=float(time_constant),
        times=times,
        contact_distance=distance,
        height=height,
        crossings=crossings,
        crossing_frequency_hz=crossings / (n * dt),
        max_window_frequency_hz=_max_window_frequency(changes, dt),
        slip_rate_m_s=-float(slope),
        acceleration_m_s2=acceleration,
        accelerating=bool(acceleration > ACCELERATION_TOL_M_S2),
        mass=float(mass),
        friction=float(friction),
        rotate=rotate,
    )


@dataclasses.dataclass(frozen=True)
class FrequencyCalibration:
    """Crossing-frequency thresholds calibrated on a sweep (module docstring).

    Attributes:
      threshold_hz: Whole-run crossing frequency above which slip counts as
        non-constant: the midpoint of ``gap_hz``.
      gap_hz: (highest frequency of a holding run, lowest higher frequency of
        an accelerating run); the upper end is inf when no slipping run
        crosses more often than every holding one.
      window_threshold_hz: The same for the largest :data:`WINDOW_S`-window
        frequency.
      window_gap_hz: Its gap.
    """

    threshold_hz: float
    gap_hz: tuple[float, float]
    window_threshold_hz: float
    window_gap_hz: tuple[float, float]


def _gap(holding: Sequence[float], slipping: Sequence[float]) -> tuple[float, float]:
    top = max(holding, default=0.0)
    return top, min((f for f in slipping if f > top), default=math.inf)


def _midpoint(gap: tuple[float, float]) -> float:
    return gap[0] if math.isinf(gap[1]) else 0.5 * (gap[0] + gap[1])


def calibrate_frequency_threshold(runs: Sequence[SlipRun]) -> FrequencyCalibration:
    """Calibrates the crossing-frequency thresholds on the acceleration labels."""
    hold = [r for r in runs if not r.accelerating]
    slip = [r for r in runs if r.accelerating]
    gap = _gap([r.crossing_frequency_hz for r in hold], [r.crossing_frequency_hz for r in slip])
    window_gap = _gap(
        [r.max_window_frequency_hz for r in hold], [r.max_window_frequency_hz for r in slip]
    )
    return FrequencyCalibration(_midpoint(gap), gap, _midpoint(window_gap), window_gap)


def sweep(
    time_constant: float,
    *,
    mass: float = THESIS_MASS_KG,
    friction: float = 1.0,
    forces: Sequence[float] | None = None,
    duration: float = 1.0,
    refine_tol: float = DEFAULT_REFINE_TOL,
    params: PhysicsParameters = DEFAULT,
    on_run: Callable[[SlipRun], None] | None = None,
) -> SlipSweep:
    """Runs the force sweep at one time constant and refines the threshold.

    Args:
      time_constant: solref time constant T (s).
      mass: Sphere mass (kg).
      friction: Sliding friction coefficient mu.
      forces: Sweep forces (N); :func:`default_forces` when None.
      duration: Recorded seconds per run.
      refine_tol: Bisection stops when the bracket is narrower than this
        fraction of its upper end.
      params: Every other physics value.
      on_run: Called with each sweep run (a progress bar's hook).

    Raises:
      ValueError: When no force of the sweep holds, or none slips below the
        smallest holding one.
    """
    if not (0 < refine_tol < 1):
        raise ValueError(f"refine_tol must be in (0, 1), got {refine_tol!r}")
    forces = default_forces(mass, friction, params) if forces is None else forces
    forces = np.unique(np.asarray(forces, dtype=float))
    if len(forces) < 2:
        raise ValueError("the sweep needs at least two forces")

    def run(force: float) -> SlipRun:
        return simulate_wall_sphere(
            float(force), time_constant, mass=mass, friction=friction, duration=duration,
            params=params,
        )  # fmt: skip

    runs = []
    for force in forces:
        runs.append(run(force))
        if on_run is not None:
            on_run(runs[-1])
    calibration = calibrate_frequency_threshold(runs)
    f_threshold = calibration.threshold_hz
    slips = [r.non_constant_slip(f_threshold) for r in runs]
    # The smallest sweep force from which every larger sweep force holds.
    first_hold = len(runs)
    while first_hold > 0 and not slips[first_hold - 1]:
        first_hold -= 1
    if first_hold == len(runs):
        raise ValueError(f"no force of the sweep holds (largest {forces[-1]:g} N)")
    if first_hold == 0:
        raise ValueError(f"every force of the sweep holds (smallest {forces[0]:g} N)")
    lo, hi = float(forces[first_hold - 1]), float(forces[first_hold])
    non_monotone = tuple(float(f) for f, s in zip(forces[:first_hold], slips) if not s)

    refinements = []
    for _ in range(_MAX_BISECTIONS):
        if hi - lo <= refine_tol * hi:
            break
        mid = 0.5 * (lo + hi)
        r = run(mid)
        refinements.append(r)
        if r.non_constant_slip(f_threshold):
            lo = mid
        else:
            hi = mid
    misses = tuple(
        r.force_N
        for r in runs + refinements
        if r.accelerating and r.crossing_frequency_hz <= f_threshold
    )
    return SlipSweep(
        time_constant=float(time_constant),
        runs=tuple(runs),
        refinements=tuple(refinements),
        calibration=calibration,
        frequency_misses_N=tuple(sorted(misses)),
        bracket_N=(lo, hi),
        detected_threshold_N=hi,
        analytic_threshold_N=analytic_threshold(mass, friction, params),
        non_monotone_N=non_monotone,
    )


def detected_threshold(
    time_constant: float,
    *,
    mass: float = THESIS_MASS_KG,
    friction: float = 1.0,
    forces: Sequence[float] | None = None,
    duration: float = 1.0,
    refine_tol: float = DEFAULT_REFINE_TOL,
    params: PhysicsParameters = DEFAULT,
) -> float:
    """The smallest force with no non-constant slip (N); see :func:`sweep`."""
    return sweep(
        time_constant, mass=mass, friction=friction, forces=forces, duration=duration,
        refine_tol=refine_tol, params=params,
    ).detected_threshold_N  # fmt: skip


def _noslip_settings(params: PhysicsParameters) -> tuple[PhysicsParameters, PhysicsParameters]:
    """(without NoSlip, with dm_control's NoSlip), otherwise ``params``."""
    off = params if params.noslip_iterations == 0 else physics_defaults.without_noslip(params)
    return off, physics_defaults.with_dm_control_noslip(params)


def _noslip_row(result: SlipSweep, params: PhysicsParameters) -> dict[str, Any]:
    slipping = [r.crossing_frequency_hz for r in result.runs if result._slips(r) and r.crossings]
    return {
        "time_constant_s": result.time_constant,
        "condim": params.condim,
        "noslip_iterations": params.noslip_iterations,
        "noslip_tolerance": params.noslip_tolerance,
        "analytic_threshold_N": result.analytic_threshold_N,
        "detected_threshold_N": result.detected_threshold_N,
        "error_percent": result.error_percent,
        "constant_slip_rate_m_s": result.constant_slip_rate_m_s,
        "constant_slip_rate_range_m_s": list(result.constant_slip_rate_range_m_s),
        "frequency_threshold_hz": result.frequency_threshold_hz,
        "frequency_gap_hz": _jsonable(result.calibration.gap_hz),
        "slipping_frequency_hz": [min(slipping), max(slipping)] if slipping else [None, None],
    }


def noslip_comparison(
    time_constant: float,
    *,
    params: PhysicsParameters = DEFAULT,
    condims: Sequence[int] = NOSLIP_CONDIMS,
    done: SlipSweep | None = None,
    **sweep_options: Any,
) -> list[dict[str, Any]]:
    """The sweep without and with dm_control's NoSlip, at each of ``condims``.

    Args:
      time_constant: As for :func:`sweep`.
      params: Every other physics value; its NoSlip setting is replaced.
      condims: Contact dimensionalities to compare at.
      done: The sweep already run with ``params`` itself (reused, not rerun).
      **sweep_options: :func:`sweep`'s other options (``mass``, ``friction``,
        ``forces``, ``duration``, ``refine_tol``, ``on_run``).

    Returns:
      One JSON-ready row per (condim, NoSlip setting): the thresholds, the
      constant slip rate (m/s), the calibrated crossing-frequency threshold
      and gap (Hz), and the range of the slipping runs' crossing frequencies.
    """
    rows = []
    for condim in dict.fromkeys(condims):
        for setting in _noslip_settings(dataclasses.replace(params, condim=condim)):
            if done is not None and setting == params:
                result = done
            else:
                result = sweep(time_constant, params=setting, **sweep_options)
            rows.append(_noslip_row(result, setting))
    return rows


def characterize(
    out_dir: str | os.PathLike[str],
    *,
    forces: Sequence[float] | None = None,
    time_constants: Sequence[float] = THESIS_TIME_CONSTANTS,
    mass: float = THESIS_MASS_KG,
    friction: float = 1.0,
    duration: float = 2.0,
    refine_tol: float = DEFAULT_REFINE_TOL,
    display_forces: Sequence[float] = DISPLAY_FORCES_N,
    params: PhysicsParameters = DEFAULT,
    noslip_condims: Sequence[int] = NOSLIP_CONDIMS,
    progress: bool = True,
) -> dict[str, Any]:
    """Runs the study; writes ``slip_characterization.json``, ``report.md`` and the figures.

    Returns the JSON's dict. Its key per time constant (``f"{T:g}"``, e.g.
    "0.02" and "0.005") holds :meth:`SlipSweep.summary` (the thresholds,
    calibrated frequency thresholds, sweep and bisection) plus the runs of
    ``display_forces`` drawn in the figures. ``noslip_comparison`` holds
    :func:`noslip_comparison`'s rows for every time constant at
    ``noslip_condims`` (empty: no comparison).
    """
    from tqdm import tqdm

    start = time.perf_counter()
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    if forces is None:
        forces = default_forces(mass, friction, params)
    forces = np.unique(np.asarray(forces, dtype=float))
    results: dict[str, SlipSweep] = {}
    shown: dict[str, list[SlipRun]] = {}
    comparison: list[dict[str, Any]] = []
    extra_sweeps = 2 * len(dict.fromkeys(noslip_condims))
    if any(_noslip_settings(dataclasses.replace(params, condim=c))[0] == params
           for c in noslip_condims):  # fmt: skip
        extra_sweeps -= 1  # the main sweep is reused
    with tqdm(
        total=len(time_constants) * ((1 + extra_sweeps) * len(forces) + len(display_forces)),
        desc="slip sweep",
        unit="run",
        disable=not progress,
    ) as bar:
        for tc in time_constants:
            key = f"{tc:g}"
            bar.set_postfix(T=key)
            results[key] = sweep(
                tc, mass=mass, friction=friction, forces=forces, duration=duration,
                refine_tol=refine_tol, params=params, on_run=lambda _: bar.update(),
            )  # fmt: skip
            shown[key] = []
            for f in display_forces:
                shown[key].append(
                    simulate_wall_sphere(
                        f, tc, mass=mass, friction=friction, duration=duration, params=params
                    )
                )
                bar.update()
            comparison += noslip_comparison(
                tc, mass=mass, friction=friction, forces=forces, duration=duration,
                refine_tol=refine_tol, params=params, condims=noslip_condims,
                done=results[key], on_run=lambda _: bar.update(),
            )  # fmt: skip

    report: dict[str, Any] = {
        "study": "sphere held against a vertical wall (thesis Secs. 3.4.4, 3.4.5, 3.9)",
        "mass_kg": mass,
        "friction": friction,
        "g_m_s2": float(np.linalg.norm(params.gravity)),
        "duration_s": duration,
        "refine_tol": refine_tol,
        "rotation": "locked (three slide joints)",
        "settle_time_constants": SETTLE_TIME_CONSTANTS,
        "transient_time_constants": TRANSIENT_TIME_CONSTANTS,
        "acceleration_tol_m_s2": ACCELERATION_TOL_M_S2,
        "window_s": WINDOW_S,
        "thesis_threshold_range_N": list(THESIS_THRESHOLD_RANGE_N),
        "physics": dataclasses.asdict(params),
        "forces_N": [float(f) for f in forces],
    }
    for key, result in results.items():
        entry = result.summary()
        entry["display"] = [
            dict(r.summary(), non_constant_slip=result._slips(r)) for r in shown[key]
        ]
        report[key] = entry
    report["noslip_comparison"] = {
        "off": "noslip_iterations 0 (MuJoCo's default)",
        "on": (
            f"noslip_iterations {physics_defaults.DM_CONTROL_NOSLIP_ITERATIONS}, "
            f"noslip_tolerance {physics_defaults.DM_CONTROL_NOSLIP_TOLERANCE:g} "
            "(dm_control's composer/arena.xml; physics_defaults.DEFAULT)"
        ),
        "rows": comparison,
    }
    report["figures"] = _plots(results, shown, out_dir, mass * report["g_m_s2"])
    report["seconds"] = time.perf_counter() - start
    fileio.write_json(os.path.join(out_dir, "slip_characterization.json"), report)
    fileio.write_text(os.path.join(out_dir, "report.md"), _report_markdown(report))
    return report


def _mm_s(value: float | None) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{1e3 * value:.3g}"


def _hz_range(values: Sequence[float | None]) -> str:
    lo, hi = values
    if lo is None:
        return "none"
    return f"{lo:.3g}-{'inf' if hi is None else f'{hi:.3g}'}"


def _report_markdown(report: dict[str, Any]) -> str:
    """The study's ``report.md``: thresholds, and the NoSlip comparison."""
    lines = [
        "# Slip characterisation: a sphere held against a vertical wall",
        "",
        f"Thesis Secs. 3.4.4, 3.4.5 and 3.9 (Figs. 3.4-3.6, 3.11): {report['mass_kg']:g} kg, "
        f"mu = {report['friction']:g}, rotation locked, {report['duration_s']:g} s per run. "
        "Figures and every run: `slip_characterization.json`.",
        "",
        "| solref T (s) | analytic m*g/mu (N) | detected threshold (N) | error (%) "
        "| crossing-frequency threshold (Hz) | constant slip (mm/s) |",
        "|---|---|---|---|---|---|",
    ]
    for key, entry in report.items():
        if isinstance(entry, dict) and "detected_threshold_N" in entry:
            lines.append(
                f"| {key} | {entry['analytic_threshold_N']:.4f} "
                f"| {entry['detected_threshold_N']:.4f} | {entry['error_percent']:+.3f} "
                f"| {entry['frequency_threshold_hz']:.3g} "
                f"| {_mm_s(entry['constant_slip_rate_m_s'])} |"
            )
    noslip = report["noslip_comparison"]
    if noslip["rows"]:
        lines += [
            "",
            "## With and without MuJoCo's NoSlip post-solver",
            "",
            f"NoSlip off: {noslip['off']}.",
            f"NoSlip on: {noslip['on']}.",
            "Constant slip: the median creep of the holding runs. Frequency gap: from the",
            "holding runs' highest crossing frequency to the slipping runs' lowest above it.",
            "",
            "| solref T (s) | condim | NoSlip iterations | detected threshold (N) | error (%) "
            "| constant slip (mm/s) | frequency gap (Hz) | slipping runs' crossings (Hz) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for row in noslip["rows"]:
            lines.append(
                f"| {row['time_constant_s']:g} | {row['condim']} | {row['noslip_iterations']} "
                f"| {row['detected_threshold_N']:.4f} | {row['error_percent']:+.3f} "
                f"| {_mm_s(row['constant_slip_rate_m_s'])} "
                f"| {_hz_range(row['frequency_gap_hz'])} "
                f"| {_hz_range(row['slipping_frequency_hz'])} |"
            )
    return "\n".join(lines) + "\n"


def _plots(
    results: dict[str, SlipSweep], shown: dict[str, list[SlipRun]], out: str, weight: float
) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(results)
    paths = []

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        with fileio.atomic_path(os.path.join(out, name)) as temporary:
            fig.savefig(temporary, dpi=110)
        plt.close(fig)
        paths.append(name)

    def pick(runs: list[SlipRun], result: SlipSweep, slipping: bool) -> SlipRun:
        cands = [r for r in runs if result._slips(r) == slipping]
        if not cands:
            cands = runs
        # The slipping force closest below, the holding force closest above.
        return max(cands, key=lambda r: r.force_N) if slipping else cands[0]

    # Fig. 3.4: (a) a stable contact, (b) a slipping one, at the last T.
    key = keys[-1]
    stable = pick(shown[key], results[key], False)
    slipping = pick(shown[key], results[key], True)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for ax, run, label in ((axes[0], stable, "(a) stable"), (axes[1], slipping, "(b) slipping")):
        ax.plot(run.times, 1e3 * run.contact_distance, lw=0.8)
        ax.axhline(0, color="k", lw=0.5)
        ax.set(
            title=f"{label}: F = {run.force_N:g} N, T = {key} s",
            xlabel="time after release (s)",
            ylabel="contact distance (mm)",
        )
    save(fig, "fig3_4_contact_distance.png")

    # Fig. 3.5: contact distance for every display force, one panel per T.
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.8), squeeze=False)
    for ax, key in zip(axes[0], keys):
        for run in shown[key]:
            ax.plot(run.times, 1e3 * run.contact_distance, lw=0.8, label=f"{run.force_N:g} N")
        ax.axhline(0, color="k", lw=0.5)
        ax.set(
            title=f"T = {key} s", xlabel="time after release (s)", ylabel="contact distance (mm)"
        )
        ax.legend(fontsize=7, ncol=2)
    save(fig, "fig3_5_contact_distance_time_constants.png")

    # Fig. 3.6: height, constant vs accelerating slip, rates annotated.
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.8), squeeze=False)
    for ax, key in zip(axes[0], keys):
        result = results[key]
        for run in shown[key]:
            kind = "accelerating" if result._slips(run) else f"{1e3 * run.slip_rate_m_s:.2f} mm/s"
            ax.plot(run.times, 1e3 * run.height, lw=0.9, label=f"{run.force_N:g} N: {kind}")
        held = [r for r in shown[key] if not result._slips(r)]
        if held:
            low = min(1e3 * r.height.min() for r in held)
            ax.set_ylim(3 * low, -0.3 * low)
        ax.set(title=f"T = {key} s", xlabel="time after release (s)", ylabel="height (mm)")
        ax.legend(fontsize=7)
    save(fig, "fig3_6_height.png")

    # Fig. 3.11: crossing frequency against the largest friction force mu*F,
    # (a) the whole sweep, (b) around the threshold.
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax in axes:
        for key in keys:
            result = results[key]
            runs = sorted(result.runs + result.refinements, key=lambda r: r.force_N)
            ax.plot(
                [r.friction_force_N for r in runs],
                [r.crossing_frequency_hz for r in runs],
                "o-",
                ms=3,
                lw=0.8,
                label=f"T = {key} s (holds from {result.detected_threshold_N:.3f} N)",
            )
        ax.axvline(weight, color="k", ls="--", lw=0.8, label=f"m g = {weight:.3f} N")
        ax.set(xlabel="maximum friction force mu F (N)", ylabel="zero-crossing frequency (Hz)")
    axes[0].set_xscale("symlog", linthresh=1.0)
    axes[0].set_xlim(0, None)
    axes[0].set_title("(a) whole sweep (cf. thesis Fig. 3.11)")
    axes[1].set_xlim(0.9 * weight, 1.1 * weight)
    axes[1].set_title("(b) near the threshold")
    axes[0].legend(fontsize=8)
    save(fig, "fig3_11_crossing_frequency.png")
    return paths

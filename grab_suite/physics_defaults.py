"""Contact and physics defaults, in one place, each naming its source.

Every value here is a field of :class:`PhysicsParameters`, so that a study can
override any of them (``dataclasses.replace(DEFAULT, solref=(0.02, 1.0))``)
without touching the model code. ``apply_options`` writes the global
``<option>`` values into a root MJCF model, and ``apply_contact`` writes the
per-geom contact values into geoms; ``configure`` does both for a whole model,
attached entities included.

Sources are cited as "thesis Sec. X" for the thesis *Use of Slip Prediction for Learning
Grasp-Stability Policies in Robotic-Grasp Simulation*.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

import numpy as np
from dm_control import mjcf

__all__ = [
    "DEFAULT",
    "DM_CONTROL_NOSLIP_ITERATIONS",
    "DM_CONTROL_NOSLIP_TOLERANCE",
    "PhysicsParameters",
    "apply_contact",
    "apply_options",
    "configure",
    "with_dm_control_noslip",
    "without_noslip",
]

# Collision bitmasks (MuJoCo collides two geoms when contype1 & conaffinity2
# or contype2 & conaffinity1 is non-zero). Objects and the arena have contype
# OBJECT and conaffinity OBJECT | HAND; hand geoms have contype HAND and
# conaffinity OBJECT, plus HAND when the hand collides with itself (then
# adjacent segments are excluded by explicit <exclude> pairs in CapsuleHand).
HAND_COLLISION_BIT = 1 << 1
OBJECT_COLLISION_BIT = 1 << 0


@dataclasses.dataclass(frozen=True)
class PhysicsParameters:
    """Simulation and contact parameters.

    Attributes:
      timestep: Physics timestep in seconds. Thesis Sec. 3.4.5 and 3.11:
        t = 0.001 s; smaller solref time constants than a few timesteps were
        unstable.
      condim: Contact dimensionality. Thesis Sec. 3.4.2 and 3.11: 6, so that
        tangential, torsional and rolling friction all act (Table 3.1).
      friction: (sliding mu, torsional gamma, rolling omega), MuJoCo's order.
        mu = 1.0: MuJoCo's default, and the value that makes the thesis's wall
        test threshold m*g/mu = 4.12 N for its 0.42 kg body (thesis Sec.
        3.4.5). gamma = 0.1: thesis Sec. 3.4.3, "almost all the human grasps
        ... were unstable without high torsional friction coefficients (in
        the order of 10^-1)". omega = 1e-4: MuJoCo's default rolling
        coefficient; the thesis keeps rolling friction small (Sec. 3.4.3).
      solimp: (dmin, dmax, width, midpoint, power). Thesis Sec. 3.11: dmin
        0.9, dmax 0.95, width 0.001, power 2. The thesis does not give the
        midpoint; 0.5 is MuJoCo's default.
      solref: (time constant T, damping ratio). Thesis Sec. 3.4.5 and 3.11:
        T = 0.005 s, damping ratio 1.
      cone: Friction cone type. "elliptic", because the thesis's cone K
        (Eq. 2.4 / 3.5) is elliptic; MuJoCo's pyramidal cone approximates it
        and makes friction direction-dependent, which would bias the slip
        threshold tests against the analytic m*g/mu.
      impratio: Ratio of frictional to normal constraint impedance. 1.0,
        MuJoCo's default: the thesis tuned solref/solimp under it (it never
        mentions impratio), and its slip characterisation (Figs. 3.4-3.6)
        depends on the frictional impedance. Raising it reduces creep.
      multiccd: Enable MuJoCo's multi-point convex collision. Thesis Sec. 3.5
        split geoms so that flat/edge contacts get two points; MuJoCo's
        ``multiccd`` flag gives several contact points per convex pair
        without changing the geometry. ``tests/test_physics_defaults.py``
        proves the choice with the thesis's own Fig. 3.7 test. (MuJoCo 4
        has it on by default; the flag is always written explicitly.)
      noslip_iterations: Iterations of MuJoCo's NoSlip post-solver, which
        re-solves the friction rows as hard constraints to suppress the
        soft-contact creep (MuJoCo's default is 0, off; the thesis does not
        mention it). 5, with ``noslip_tolerance`` 0: the values of
        dm_control's composer arena (``composer/arena.xml``), which every task
        inherited before this field chose them, and under which the embedded
        grasps were transferred and the shipped policy trained. Measured with
        MuJoCo 4.0.1 without it: the transfer accepts 1 of 103 embedded
        episodes instead of 40 (its 1 s static check fails), and 67% of the
        shipped balanced grasps fall over 2 cm in 1 s on a still wrist.
        With it the wall test (thesis Secs. 3.4.5, 3.9, Figs. 3.4-3.6, 3.11)
        gives the same threshold, creep and crossings at condim 6
        (``analysis.slip_characterization``): NoSlip does not act on that
        contact. Cost: a raw step takes about three times as long
        (``grab-suite bench``).
      noslip_tolerance: Early-termination tolerance of the NoSlip solver; 0,
        dm_control's (every iteration runs; MuJoCo's default is 1e-6).
      gravity: Gravity vector in m/s^2 (standard gravity, ISO 80000-3).
      weld_solref: solref of the mocap-to-wrist weld. (0.005, 1): the same
        stiffness as the contacts (thesis Sec. 3.11), so the wrist follows the
        mocap target within a few timesteps.
    """

    timestep: float = 0.001
    condim: int = 6
    friction: tuple[float, float, float] = (1.0, 0.1, 1e-4)
    solimp: tuple[float, float, float, float, float] = (0.9, 0.95, 0.001, 0.5, 2.0)
    solref: tuple[float, float] = (0.005, 1.0)
    cone: str = "elliptic"
    impratio: float = 1.0
    multiccd: bool = True
    noslip_iterations: int = 5
    noslip_tolerance: float = 0.0
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.80665)
    weld_solref: tuple[float, float] = (0.005, 1.0)

    def __post_init__(self) -> None:
        _check_positive("timestep", [self.timestep])
        if self.condim not in (1, 3, 4, 6):
            raise ValueError(f"condim must be 1, 3, 4 or 6, got {self.condim!r}")
        _check_shape("friction", self.friction, 3)
        _check_positive("friction", self.friction[:1])
        if any(f < 0 for f in self.friction):
            raise ValueError(f"friction must be non-negative, got {self.friction!r}")
        _check_shape("solimp", self.solimp, 5)
        dmin, dmax, width, mid, power = self.solimp
        if not (0 < dmin <= dmax < 1):
            raise ValueError(f"solimp needs 0 < dmin <= dmax < 1, got {self.solimp!r}")
        if width <= 0 or not (0 < mid < 1) or power < 1:
            raise ValueError(
                f"solimp needs width > 0, 0 < midpoint < 1, power >= 1, got {self.solimp!r}"
            )
        _check_shape("solref", self.solref, 2)
        _check_positive("solref", self.solref)
        _check_shape("weld_solref", self.weld_solref, 2)
        _check_positive("weld_solref", self.weld_solref)
        if self.cone not in ("elliptic", "pyramidal"):
            raise ValueError(f"cone must be 'elliptic' or 'pyramidal', got {self.cone!r}")
        _check_positive("impratio", [self.impratio])
        if (
            isinstance(self.noslip_iterations, bool)
            or not isinstance(self.noslip_iterations, (int, np.integer))
            or self.noslip_iterations < 0
        ):
            raise ValueError(
                f"noslip_iterations must be an integer >= 0 (0 turns the NoSlip solver "
                f"off), got {self.noslip_iterations!r}"
            )
        if not (np.isfinite(self.noslip_tolerance) and self.noslip_tolerance >= 0):
            raise ValueError(
                f"noslip_tolerance must be finite and >= 0, got {self.noslip_tolerance!r}"
            )
        _check_shape("gravity", self.gravity, 3)


def _check_shape(name: str, value: Sequence[float], n: int) -> None:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have {n} values, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")


def _check_positive(name: str, values: Iterable[float]) -> None:
    for v in values:
        if not np.isfinite(v) or v <= 0:
            raise ValueError(f"{name} must be positive and finite, got {v!r}")


DEFAULT = PhysicsParameters()

# The NoSlip solver as dm_control's composer arena (``composer/arena.xml``)
# sets it; DEFAULT chooses the same. The "on" side of the with/without
# comparisons (slip characterisation, ``grab-suite bench``).
DM_CONTROL_NOSLIP_ITERATIONS = 5
DM_CONTROL_NOSLIP_TOLERANCE = 0.0


def with_dm_control_noslip(params: PhysicsParameters = DEFAULT) -> PhysicsParameters:
    """``params`` with the NoSlip solver of dm_control's composer arena (5 iterations, tol 0)."""
    return dataclasses.replace(
        params,
        noslip_iterations=DM_CONTROL_NOSLIP_ITERATIONS,
        noslip_tolerance=DM_CONTROL_NOSLIP_TOLERANCE,
    )


def without_noslip(params: PhysicsParameters = DEFAULT) -> PhysicsParameters:
    """``params`` with the NoSlip solver off (``noslip_iterations`` 0, MuJoCo's default)."""
    return dataclasses.replace(params, noslip_iterations=0)


def apply_options(mjcf_model: mjcf.RootElement, params: PhysicsParameters = DEFAULT) -> None:
    """Writes the global ``<option>`` values of ``params`` into a root model."""
    option = mjcf_model.option
    option.timestep = params.timestep
    option.cone = params.cone
    option.impratio = params.impratio
    # Always written, over what dm_control's composer arena sets.
    option.noslip_iterations = params.noslip_iterations
    option.noslip_tolerance = params.noslip_tolerance
    option.gravity = params.gravity
    option.flag.multiccd = "enable" if params.multiccd else "disable"


def apply_contact(geoms: Iterable[mjcf.Element], params: PhysicsParameters = DEFAULT) -> None:
    """Writes ``params``' per-geom contact values into each geom."""
    for geom in geoms:
        geom.condim = params.condim
        geom.friction = params.friction
        geom.solimp = params.solimp
        geom.solref = params.solref


def configure(mjcf_model: mjcf.RootElement, params: PhysicsParameters = DEFAULT) -> None:
    """Applies ``params`` to a whole model: options and every geom, attached included."""
    apply_options(mjcf_model, params)
    apply_contact(mjcf_model.find_all("geom"), params)
    for constraint in mjcf_model.find_all("equality"):
        if constraint.tag == "weld":
            constraint.solref = params.weld_solref

"""The settings of a run: defaults, the validated steps, and their checks (one place).

Units: s for times and steps, Hz for the servo bandwidth, m/s for the wind.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import mujoco
import numpy as np

from ..aero import AERO_MODELS, check_strips
from ..constraint import DEFAULT_BANDWIDTH_HZ
from ..params import PAPER

__all__ = [
    "CONSTRAINTS",
    "AERO_UPDATES",
    "DEFAULT_TIMESTEP",
    "DEFAULT_INTEGRATOR",
    "DEFAULT_PD_TIMESTEP",
    "DEFAULT_PD_INTEGRATOR",
    "INTEGRATORS",
    "INTEGRATOR_STAGES",
    "NATIVE_PD_INTEGRATORS",
    "MAX_VALIDATED_TIMESTEP",
    "max_validated_timestep",
    "SimConfig",
    "divergence_hint",
]

CONSTRAINTS = ("exact", "pd")
"""How the hinges follow the gait: ``"exact"``, the paper's Lagrange multiplier λ (eq.
``lagrangian_multiplier``), or ``"pd"``, position servos on the gait."""

AERO_UPDATES = ("stage", "step")
"""When the air is evaluated: at every integrator stage (``"stage"``), or once per step and held
over it (``"step"``, a zero-order hold; the same physics for the one-stage integrators)."""

DEFAULT_TIMESTEP = 2e-4
"""Default step of the exact constraint, s: RK4 at 0.2 ms is converged to ~1e-5 of the gait cost
(docs/REPRODUCTION.md)."""
DEFAULT_INTEGRATOR = "RK4"
"""Default integrator of the exact constraint."""
DEFAULT_PD_TIMESTEP = 1e-4
"""Default step of PD mode, s: implicitfast is first order, and 0.2 ms leaves the 2-s gait cost
15 % from its converged value (docs/BATCH.md)."""
DEFAULT_PD_INTEGRATOR = "implicitfast"
"""Default integrator of PD mode: the servo damping must be implicit (RK4 is unstable with it)."""

INTEGRATORS = {
    "RK4": mujoco.mjtIntegrator.mjINT_RK4,
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
}
"""The integrators by name (the CLI's ``--integrator`` choices)."""

INTEGRATOR_STAGES = {"RK4": 4, "euler": 1, "implicitfast": 1, "implicit": 1}
"""Force evaluations per step: with one stage, air held over the step is the air of its stage."""

NATIVE_PD_INTEGRATORS = ("implicitfast", "implicit")
"""The integrators of native PD mode: one stage per step, so the servo law's command (the gait at
t + h/2) is exactly the Python loop's zero-order hold at mid-step; the servos' damping, as joint
damping, is implicit in both as a position actuator's kv is.  PD mode is validated only for these
two (:data:`MAX_VALIDATED_TIMESTEP`)."""

MAX_VALIDATED_TIMESTEP: dict[tuple[str, str], float] = {
    ("exact", "RK4"): 1e-3,
    ("pd", "implicitfast"): 2e-4,
    ("pd", "implicit"): 2e-4,
}
"""The largest step, s, that the convergence studies validate, per (constraint, integrator).

* exact + RK4: 1 ms (``scripts/convergence.py``, docs/convergence.json,
  docs/REPRODUCTION.md §2: 0.9 mm position and 9e-4 quaternion error after
  0.5 s against a 25-µs reference; the largest step studied).
* pd + implicitfast: 0.2 ms (docs/BATCH.md §3 and §6: first order, the 2-s cost
  15 % from its dt → 0 limit and gait ranking ρ ≈ 0.91, "will do for a coarse
  first search"; 0.5 and 1 ms are "not usable").
* pd + implicit: 0.2 ms (docs/BATCH.md §3 and §6: ranking ρ ≈ 0.84 with the
  same best gait; nothing larger was validated).

Every other pair was either never studied (exact + euler/implicit/implicitfast)
or diverges at every step studied (pd + RK4, pd + euler: docs/BATCH.md §1), so
no step of it is validated.  A step beyond the entry is refused unless the run
is made with ``allow_unvalidated_timestep=True``, which warns instead.
"""


def max_validated_timestep(constraint: str, integrator: str) -> float | None:
    """The largest validated step (s) of :data:`MAX_VALIDATED_TIMESTEP`, or None if no step is validated."""
    return MAX_VALIDATED_TIMESTEP.get((constraint, integrator))


def _check_validated_step(constraint: str, integrator: str, ts: float, allow: bool) -> bool:
    """True if ``ts`` (s) is validated for (constraint, integrator); else raise, or warn if ``allow``."""
    limit = max_validated_timestep(constraint, integrator)
    if limit is not None and ts <= limit * (1.0 + 1e-9):
        return True
    known = ", ".join(f"{i} ≤ {v:g} s" for (c, i), v in MAX_VALIDATED_TIMESTEP.items() if c == constraint)
    if limit is None:
        what = (f"integrator {integrator!r} has no validated timestep with constraint {constraint!r} "
                f"(validated: {known}; see engine.MAX_VALIDATED_TIMESTEP)")
        fix = f"use one of those, or pass allow_unvalidated_timestep=True to run {ts:g} s anyway"
    else:
        what = (f"timestep {ts:g} s is beyond the largest validated for integrator {integrator!r} with "
                f"constraint {constraint!r}: {limit:g} s (see engine.MAX_VALIDATED_TIMESTEP)")
        fix = f"use timestep <= {limit:g}, or pass allow_unvalidated_timestep=True to run it anyway"
    if not allow:
        raise ValueError(f"{what}; {fix}")
    warnings.warn(f"{what}: the result is not checked against a converged run", UserWarning, stacklevel=5)
    return False


def _number(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class SimConfig:
    """The validated settings of a run (see :func:`aerobat_mj.simulate` for their meanings).

    Attributes:
        duration: s (a batch's longest member).  constraint: ``"exact"`` or ``"pd"``.
        aero: ``"quasi-steady"``, ``"paper"`` or None.  wind: (3,) m/s, world frame.
        timestep: s.  integrator: a key of :data:`INTEGRATORS`.  n_strips: strips per wing.
        aero_update: ``"stage"`` or ``"step"``.  bandwidth_hz: PD servo bandwidth, Hz.
        timestep_validated: the step is within :data:`MAX_VALIDATED_TIMESTEP`.
    """

    duration: float
    constraint: str
    aero: str | None
    wind: tuple
    timestep: float
    integrator: str
    n_strips: int
    aero_update: str
    bandwidth_hz: float
    timestep_validated: bool = True

    @staticmethod
    def make(duration=2.0, constraint="exact", aero="quasi-steady", wind=tuple(PAPER.wind), timestep=None,
             integrator=None, n_strips=None, aero_update="stage", bandwidth_hz=DEFAULT_BANDWIDTH_HZ,
             allow_unvalidated_timestep: bool = False) -> SimConfig:
        """Validate the settings (one-line ValueErrors naming the argument); a step beyond
        :data:`MAX_VALIDATED_TIMESTEP` raises unless ``allow_unvalidated_timestep`` (then a
        UserWarning).  ``timestep``/``integrator`` None take the constraint's defaults."""
        dur = _number("duration", duration)
        if not (math.isfinite(dur) and dur > 0):
            raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
        if constraint not in CONSTRAINTS:
            raise ValueError(f"constraint must be one of {CONSTRAINTS}, got {constraint!r}")
        if aero not in (None, "none", *AERO_MODELS):
            raise ValueError(f"aero must be one of {(*AERO_MODELS, None)}, got {aero!r}")
        aero = None if aero == "none" else aero
        try:
            w = np.asarray(wind, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"wind must be 3 finite numbers (m/s, world frame), got {wind!r}") from None
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise ValueError(f"wind must be 3 finite numbers (m/s, world frame), got {wind!r}")
        exact = constraint == "exact"
        ts = (DEFAULT_TIMESTEP if exact else DEFAULT_PD_TIMESTEP) if timestep is None else _number("timestep", timestep)
        if not (math.isfinite(ts) and 0 < ts <= 0.01):
            raise ValueError(f"timestep must be in (0, 0.01] s, got {timestep!r}")
        integ = (DEFAULT_INTEGRATOR if exact else DEFAULT_PD_INTEGRATOR) if integrator is None else integrator
        if integ not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {tuple(INTEGRATORS)}, got {integrator!r}")
        if aero_update not in AERO_UPDATES:
            raise ValueError(f"aero_update must be one of {AERO_UPDATES}, got {aero_update!r}")
        n = check_strips(n_strips)
        bw = _number("bandwidth_hz", bandwidth_hz)
        if not (math.isfinite(bw) and bw > 0):
            raise ValueError(f"bandwidth_hz must be a positive number of Hz, got {bandwidth_hz!r}")
        validated = _check_validated_step(constraint, integ, ts, allow_unvalidated_timestep)
        return SimConfig(dur, constraint, aero, tuple(w.tolist()), ts, integ, n, aero_update, bw, validated)

    @property
    def n_steps(self) -> int:
        """Steps of a run of ``duration`` (rounded to the nearest step)."""
        return int(round(self.duration / self.timestep))

    @property
    def held_air_differs(self) -> bool:
        """Whether ``aero_update="step"`` is other physics than ``"stage"`` here: air on, and an
        integrator with more than one stage (RK4)."""
        return self.aero is not None and self.aero_update == "step" and INTEGRATOR_STAGES[self.integrator] > 1


def divergence_hint(cfg: SimConfig) -> str:
    """The fix a divergence message names: a smaller (validated) step or a validated integrator."""
    limit = max_validated_timestep(cfg.constraint, cfg.integrator)
    if limit is not None:
        return f"try a smaller timestep (largest validated for {cfg.integrator}: {limit:g} s)"
    ok = [f"{i!r} (≤ {v:g} s)" for (c, i), v in MAX_VALIDATED_TIMESTEP.items() if c == cfg.constraint]
    return f"try integrator {' or '.join(ok)}, or a smaller timestep"

"""The paper's two optimisation problems (Sections IV-B and IV-C) and their bounds.

Gait (eq. optimizer): minimise Σ_i z_iᵀ·Q·z_i, z = [Π; ṗ_B,z], Q = diag(5, 5, 5, 1e-5)
(:data:`aerobat_mj.params.COST_WEIGHTS`), over the 11 gait parameters k1 (degrees), in a 2-s
open-loop simulation with v_air = [−2, 0, 0] m/s.

Perching (eq. optimizer_2): minimise Σ_i (ω_B,x − φ̇_r)² over [t0, t0 + 2T] over
k2 = [t0 (s), d_p, d_m, d_e, d_f (degrees)], with T = 0.2 s, the closed-loop
constraint θ̈_c = −120(θ − θ_r) − 120(θ̇ − θ̇_r) (+ θ̈_r feed-forward by default)
and θ_r = gait + triangular offset.

A problem is the optimiser's view of the physics: bounds, a start, ``cost(x)`` (one
:func:`aerobat_mj.sim.simulate`), and what a result records.  The evaluators
(:mod:`aerobat_mj.optimize.evaluators`) compute the same costs in other ways.
Units: s, rad; parameters in degrees where the paper gives them.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from ..gait import ClosedLoopTarget, FlappingGait, PerchingGait, PerchingOffset, RollTarget
from ..params import (
    CLOSED_LOOP_KD,
    CLOSED_LOOP_KP,
    COST_WEIGHTS,
    PAPER_K1_DEG,
    PAPER_K2,
    PAPER_T0,
    PERCH_RAMP_T,
)
from ..sim import SimulationDiverged, simulate

__all__ = ["GAIT_BOUNDS_DEG", "PERCH_BOUNDS", "DIVERGED_COST", "GaitProblem", "PerchProblem"]

GAIT_BOUNDS_DEG = np.array([
    # θ̄p     θ̄m    θ̄e    θ̄f    Ap   Am   Ae   Af    φm     φe     φf
    [-120.0, -45.0, -90.0, -45.0, 0.0, 0.0, 0.0, 0.0, -180.0, -180.0, -180.0],
    [-30.0, 45.0, 0.0, 45.0, 60.0, 30.0, 45.0, 45.0, 180.0, 180.0, 180.0],
])
"""Bounds of k1, degrees (the paper gives none; docs/REPRODUCTION.md explains these)."""

PERCH_BOUNDS = np.array([[1.0, -90.0, -45.0, -60.0, -60.0], [1.1, 90.0, 45.0, 60.0, 60.0]])
"""Bounds of k2 = [t0 (s), dp, dm, de, df (deg)]; t0 ∈ [1.0, 1.1] s as in the paper."""

DIVERGED_COST = 1e6
"""Cost assigned to a parameter set whose simulation diverges."""


def _check_bounds(name: str, lower, upper, n: int) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    if lo.shape != (n,) or hi.shape != (n,):
        raise ValueError(f"{name} bounds must be two vectors of {n} values, got {lo.shape} and {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError(f"{name} bounds must be finite, got {lo.tolist()} / {hi.tolist()}")
    bad = np.flatnonzero(lo >= hi)
    if bad.size:
        raise ValueError(f"{name} lower bounds must be below the upper bounds; entries {bad.tolist()} are not")
    return lo, hi


@dataclass(frozen=True)
class GaitProblem:
    """eq. optimizer: the zero-angular-momentum gait.

    Attributes:
        lower, upper: bounds of k1, degrees (default :data:`GAIT_BOUNDS_DEG`).
        duration: simulated time per evaluation, s (paper: 2).
        aero, wind, constraint, timestep, initial, n_strips: passed to
            :func:`aerobat_mj.sim.simulate`.
        Q: the weights of z = [Π; ṗ_B,z].
    """

    lower: tuple = tuple(GAIT_BOUNDS_DEG[0])
    upper: tuple = tuple(GAIT_BOUNDS_DEG[1])
    duration: float = 2.0
    aero: str | None = "quasi-steady"
    wind: tuple = (-2.0, 0.0, 0.0)
    constraint: str = "exact"
    timestep: float | None = None
    initial: str = "momentum"
    n_strips: int | None = None
    Q: tuple = COST_WEIGHTS
    kind: str = "gait"

    def __post_init__(self) -> None:
        _check_bounds("gait (k1)", self.lower, self.upper, 11)
        if not (isinstance(self.duration, numbers.Real) and math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"duration must be a positive finite number of seconds, got {self.duration!r}")

    @property
    def names(self) -> list[str]:
        return ["mean_p", "mean_m", "mean_e", "mean_f", "amp_p", "amp_m", "amp_e", "amp_f",
                "phase_m", "phase_e", "phase_f"]

    @property
    def x0(self) -> np.ndarray:
        """The paper's k1 (clipped into the bounds), degrees."""
        return np.clip(PAPER_K1_DEG, self.lower, self.upper)

    def gait(self, k1_deg):
        return FlappingGait.from_k1(k1_deg)

    def cost(self, k1_deg) -> float:
        """The gait cost of k1 (degrees); :data:`DIVERGED_COST` if the run diverges."""
        try:
            tr = simulate(self.gait(k1_deg), self.duration, constraint=self.constraint, aero=self.aero,
                          wind=self.wind, timestep=self.timestep, initial=self.initial, n_strips=self.n_strips)
        except SimulationDiverged:
            return DIVERGED_COST
        return tr.gait_cost(self.Q)

    def to_result(self, x) -> dict:
        x = np.asarray(x, float)
        return {"k1_deg": x.tolist(), "k1_rad": np.deg2rad(x).tolist()}


@dataclass(frozen=True)
class PerchProblem:
    """eq. optimizer_2: the upside-down perching offsets.

    Attributes:
        lower, upper: bounds of k2 = [t0 (s), dp, dm, de, df (deg)].
        k1_deg: the underlying gait (default: the paper's).
        T: ramp time, s.  kp, kd: closed-loop constraint gains.
        feedforward: add θ̈_r to the closed-loop constraint (False = the paper's literal form).
        literal_rate: use the paper's printed φ̇_r (half the derivative).
        roll_sign: direction of the target roll; −1 (default) rolls towards
            −180°, the direction the paper's own k2 rolls this model and the
            paper's Fig. 7 reports.
        symmetry: offset convention (see :class:`aerobat_mj.gait.PerchingOffset`).
    """

    lower: tuple = tuple(PERCH_BOUNDS[0])
    upper: tuple = tuple(PERCH_BOUNDS[1])
    k1_deg: tuple = tuple(PAPER_K1_DEG)
    T: float = PERCH_RAMP_T
    kp: float = CLOSED_LOOP_KP
    kd: float = CLOSED_LOOP_KD
    feedforward: bool = True
    literal_rate: bool = False
    roll_sign: float = -1.0
    symmetry: str = "paper"
    aero: str | None = "quasi-steady"
    wind: tuple = (-2.0, 0.0, 0.0)
    timestep: float | None = None
    initial: str = "momentum"
    n_strips: int | None = None
    kind: str = "perch"

    def __post_init__(self) -> None:
        lo, hi = _check_bounds("perching (k2)", self.lower, self.upper, 5)
        if not (isinstance(self.T, numbers.Real) and math.isfinite(self.T) and self.T > 0):
            raise ValueError(f"T must be a positive finite number of seconds, got {self.T!r}")
        if lo[0] < 0:
            raise ValueError(f"t0 bounds must be non-negative seconds, got {lo[0]}")

    @property
    def names(self) -> list[str]:
        return ["t0", "d_p", "d_m", "d_e", "d_f"]

    @property
    def x0(self) -> np.ndarray:
        """The paper's k2 (clipped into the bounds)."""
        return np.clip([PAPER_T0, *PAPER_K2[1]], self.lower, self.upper)

    def roll_target(self, t0: float):
        return RollTarget(t0=float(t0), T=self.T, literal=self.literal_rate, sign=self.roll_sign)

    def gait(self, k2):
        k2 = np.asarray(k2, float)
        off = PerchingOffset(d=np.deg2rad(k2[1:]), t0=float(k2[0]), T=self.T, symmetry=self.symmetry)
        ref = PerchingGait(FlappingGait.from_k1(self.k1_deg), off)
        return ClosedLoopTarget(ref, kp=self.kp, kd=self.kd, feedforward=self.feedforward)

    def duration_for(self, k2) -> float:
        return float(k2[0]) + 2.0 * self.T

    def cost_of(self, traj, t0: float) -> float:
        rt = self.roll_target(t0)
        w = rt.window(traj.time)
        return float(np.sum((traj.omega_body[w, 0] - rt.rate(traj.time[w])) ** 2))

    def cost(self, k2) -> float:
        """Σ (ω_B,x − φ̇_r)² over [t0, t0 + 2T]; :data:`DIVERGED_COST` if the run diverges."""
        k2 = np.asarray(k2, float)
        try:
            tr = simulate(self.gait(k2), self.duration_for(k2), constraint="exact", aero=self.aero,
                          wind=self.wind, timestep=self.timestep, initial=self.initial, n_strips=self.n_strips)
        except SimulationDiverged:
            return DIVERGED_COST
        return self.cost_of(tr, k2[0])

    def to_result(self, x) -> dict:
        x = np.asarray(x, float)
        return {"k2": {"t0": float(x[0]), "d_deg": x[1:].tolist(), "d_rad": np.deg2rad(x[1:]).tolist()}}

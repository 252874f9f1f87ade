"""Table I of the paper and the aerodynamic constants: the one source of truth.

Every quantity here is in SI units: metres, kilograms, seconds, radians,
newtons.  The paper states masses in grams, lengths in millimetres and
inertias in g·cm²; the conversions are written out below so that a reader can
check each number against Table I (1 g = 1e-3 kg, 1 mm = 1e-3 m,
1 g·cm² = 1e-7 kg·m²).

Frames (paper eq. ``rotation_matrices``): the body frame B has x forward (the
roll axis), y to the left and z up.  Left-wing quantities are given; the right
wing is the mirror image through the body's x–z plane (y → −y).

This module imports nothing from the rest of the package.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "G_TO_KG",
    "MM_TO_M",
    "GCM2_TO_KGM2",
    "GRAVITY",
    "AerobatParams",
    "PAPER",
    "PAPER_K1_DEG",
    "PAPER_K2",
    "PAPER_T0",
    "PERCH_RAMP_T",
    "CLOSED_LOOP_KP",
    "CLOSED_LOOP_KD",
    "COST_WEIGHTS",
    "PID_PAPER_GAINS",
    "DEFAULT_N_STRIPS",
    "MAX_N_STRIPS",
    "MIRROR",
]

G_TO_KG = 1e-3
"""Grams to kilograms."""
MM_TO_M = 1e-3
"""Millimetres to metres."""
GCM2_TO_KGM2 = 1e-7
"""g·cm² to kg·m²."""
GRAVITY = 9.81
"""Gravitational acceleration, m/s², acting along the world's −z."""

MIRROR = np.diag([1.0, -1.0, 1.0])
"""Reflection through the body's x–z plane: maps the left wing onto the right."""


def _vec(*xs: float) -> np.ndarray:
    v = np.array(xs, dtype=float)
    v.setflags(write=False)
    return v


@dataclass(frozen=True)
class AerobatParams:
    """Mass, geometry and aerodynamic parameters of Aerobat (paper Table I), SI units.

    Attributes:
        m_body, m_arm, m_wing: masses of the torso, of one arm and of one wing
            plate, kg.
        I_body, I_arm, I_wing: principal inertias about each body's centre of
            mass in its own frame, kg·m², as (x, y, z).
        l1: torso centre of mass → left shoulder, body frame, m.
        l2: left shoulder → left elbow, arm frame, m.  The arm's centre of
            mass sits at ``l2 / 2``.
        l3: left elbow → left wing centre of mass, wing frame, m (paper
            eq. ``linear_position`` taken literally).
        wing_chord, wing_span: w_c and w_r of the wing plate, m.
        air_density: ρ, kg/m³.
        flap_frequency_hz: Ω of Table I, Hz (the gait uses 2π·Ω rad/s).
        wind: default air velocity in the world frame, m/s (paper Section V).
        gravity: m/s² along −z.
    """

    m_body: float = 5.0 * G_TO_KG
    m_arm: float = 0.35 * G_TO_KG
    m_wing: float = 5.6 * G_TO_KG
    I_body: np.ndarray = field(default_factory=lambda: _vec(0.625, 3.65, 3.65) * GCM2_TO_KGM2)
    I_arm: np.ndarray = field(default_factory=lambda: _vec(0.147, 0.147, 0.040) * GCM2_TO_KGM2)
    I_wing: np.ndarray = field(default_factory=lambda: _vec(1.05, 2.11, 2.11) * GCM2_TO_KGM2)
    l1: np.ndarray = field(default_factory=lambda: _vec(0.0, 25.0, 25.0) * MM_TO_M)
    l2: np.ndarray = field(default_factory=lambda: _vec(0.0, 0.0, 50.0) * MM_TO_M)
    l3: np.ndarray = field(default_factory=lambda: _vec(0.0, 0.0, 150.0) * MM_TO_M)
    wing_chord: float = 150.0 * MM_TO_M
    wing_span: float = 150.0 * MM_TO_M
    air_density: float = 1.0
    flap_frequency_hz: float = 10.0
    wind: np.ndarray = field(default_factory=lambda: _vec(-2.0, 0.0, 0.0))
    gravity: float = GRAVITY

    @property
    def total_mass(self) -> float:
        """Mass of all five bodies, kg (16.9 g for Table I)."""
        return self.m_body + 2.0 * (self.m_arm + self.m_wing)

    @property
    def omega(self) -> float:
        """Flapping angular frequency 2π·Ω, rad/s."""
        return 2.0 * np.pi * self.flap_frequency_hz

    @property
    def wing_area(self) -> float:
        """Area of one wing plate w_c·w_r, m²."""
        return self.wing_chord * self.wing_span

    def side_l1(self, side: str) -> np.ndarray:
        """Shoulder offset l1 of ``side`` ('left' or 'right') in the body frame, m."""
        if side == "left":
            return np.array(self.l1)
        if side == "right":
            return MIRROR @ self.l1
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")


PAPER = AerobatParams()
"""The parameters of Table I."""

PAPER_K1_DEG = _vec(-75.3, -16.2, -50.7, -9.2, 45.0, 17.3, 27.2, 29.1, -91.0, -112.0, -92.5)
"""The optimised gait of eq. ``optimized_parameters``, degrees:
[θ̄p, θ̄m, θ̄e, θ̄f, Ap, Am, Ae, Af, φm, φe, φf]."""

PAPER_K2 = (1.0724, _vec(-55.7, 0.0, 0.0, -16.6))
"""The perching optimum of eq. ``optimized_parameters_2``: (t0 in s, d in degrees
as [dp, dm, de, df])."""

PAPER_T0 = PAPER_K2[0]
"""t0 of the paper's perching optimum (eq. ``optimized_parameters_2``), s: when the manoeuvre starts."""

PERCH_RAMP_T = 0.2
"""T of the perching offset and of the roll target (eq. ``offset_trajectory``,
eq. ``target_angular_velocity``), s: two wingbeats at Ω = 10 Hz."""

CLOSED_LOOP_KP = 120.0
"""Position gain of the closed-loop constraint (eq. ``optimization_2_constraints``), 1/s²."""
CLOSED_LOOP_KD = 120.0
"""Rate gain of the closed-loop constraint (eq. ``optimization_2_constraints``), 1/s."""

COST_WEIGHTS = (5.0, 5.0, 5.0, 1e-5)
"""Q = diag(5, 5, 5, 1e-5) of the gait cost Σ zᵀQz, z = [Π (kg·m²/s); ṗ_B,z (m/s)] (eq. ``optimizer``)."""

PID_PAPER_GAINS = {"kp": 0.0012, "kd": 0.0012, "ki": 0.006}
"""Section V's joint PID: kp = kd = 0.0012 (N·m/rad, N·m·s/rad), ki = 0.006 (N·m/(rad·s))."""

DEFAULT_N_STRIPS = 16
"""Spanwise strips per wing of the aerodynamics, by default (the convergence study of docs/REPRODUCTION.md)."""
MAX_N_STRIPS = 4096
"""The largest strip count per wing (the native plugin ``aerobat.strip_aero``'s bound)."""

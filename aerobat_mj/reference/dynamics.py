"""Euler–Lagrange dynamics of Aerobat on SO(3) × R³ × R⁸ (paper eq. ``energy`` .. ``eom_summary``).

Pure numpy; no MuJoCo.  Units: kg, m, s, rad, N, N·m; generalized forces are
N·m on the ω_B^B and θ̇ rows and N on the ṗ_B rows.

The equations of motion are M(q)·q̇_d + h(q, q_d) = u (+ J_cᵀ λ), with q_d =
[ω_B^B, ṗ_B, θ̇] (see :mod:`.kinematics`).  With the kinetic and potential
energies of eq. ``energy``,

    T = ½ Σ_F (m_F |ṗ_F|² + ω_F^Fᵀ Î_F ω_F^F),   U = Σ_F m_F g e_zᵀ p_F,

and every body velocity linear in q_d, ṗ_F = J_F q_d and ω_F^F = Ĵ_F q_d,

    M = Σ_F (m_F J_Fᵀ J_F + Ĵ_Fᵀ Î_F Ĵ_F).

h collects the velocity-product and gravity terms.  It is evaluated in
projected Newton–Euler form (Kane's equations, which are the Euler–Lagrange /
Euler–Poincaré equations of eq. ``eom_hamiltonian`` and
``eom_euler_lagrangian`` written with the same quasi-velocities):

    h = Σ_F [ J_Fᵀ m_F (a_F + g e_z) + Ĵ_Fᵀ (Î_F α_F^F + ω_F^F × Î_F ω_F^F) ],

where a_F and α_F are the CoM and angular accelerations the bodies have when
q̇_d = 0 (the J̇·q_d terms), obtained by a forward recursion along each arm:
a hinge axis fixed in a frame spinning at Ω changes as ȧ = Ω × a, and a lever
d fixed in a body as ḋ = Ω × d.  The Euler–Poincaré form with its
Σ r_Bj × ∂L/∂r_Bj term is cross-checked against this in the tests.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..params import PAPER, AerobatParams
from .kinematics import NV, Kinematics, _as_array, _Geometry, _geometry, _kinematics, check_qd, unpack_q
from .so3 import cross

__all__ = [
    "mass_matrix",
    "bias",
    "kinetic_energy",
    "potential_energy",
    "center_of_mass",
    "com_velocity",
    "linear_momentum",
    "angular_momentum",
    "constrained_acceleration",
    "momentum_consistent_velocity",
]

class _Motion(NamedTuple):
    """Body velocities and velocity-product accelerations (q̇_d = 0) of one state, order BODIES."""

    omega: np.ndarray        # (5, 3) world angular velocity, rad/s
    omega_body: np.ndarray   # (5, 3) own-frame angular velocity, rad/s
    vel: np.ndarray          # (5, 3) CoM velocity, world, m/s
    alpha_body: np.ndarray   # (5, 3) own-frame angular acceleration at q̇_d = 0, rad/s²
    acc: np.ndarray          # (5, 3) CoM acceleration at q̇_d = 0, world, m/s²
    v_elbow: np.ndarray      # (2, 3) elbow velocity, world, m/s


def _motion(kin: Kinematics, qd: np.ndarray, geo: _Geometry) -> _Motion:
    """Forward recursion along both arms (vectorised over the sides)."""
    pd = qd[3:6]
    td = qd[geo.chain_rates].reshape(2, 4, 1)                 # hinge rates in chain order [m, p, e, f]
    ax = kin.chain_axes
    W0 = kin.R_B @ qd[0:3]
    WA = np.zeros((2, 5, 3, 2))
    Wall, Aall = WA[..., 0], WA[..., 1]
    # angular velocities after each hinge: [W0, W_M, W_A, W_E, W_W]
    Wall[:] = W0
    Wall[:, 1:] += np.cumsum(td * ax, axis=1)
    # each hinge axis is fixed in the frame before it, so d(θ̇ a)/dt|θ̈=0 = θ̇ (W_prev × a)
    Aall[:, 1:] = np.cumsum(td * cross(Wall[:, 0:4], ax), axis=1)
    # chain points [torso, shoulder, arm CoM, elbow, wing CoM]: lever from the parent point,
    # spun by [W0, W0, W_A, W_A, W_W]; v = v_parent + W × d, a = a_parent + α × d + W × (W × d)
    L = kin.levers
    Wl = Wall[:, geo.spin_index]
    c1 = cross(Wl, L)
    vp = pd + geo.chain @ c1
    ap = geo.chain @ (cross(Wl, c1) + cross(Aall[:, geo.spin_index], L))
    X = WA.reshape(10, 3, 2)[geo.body_slots]                  # (5, 3, 2): [Ω, α] of BODIES
    Xb = np.swapaxes(kin.rotation, -1, -2) @ X
    return _Motion(X[..., 0], Xb[..., 0], vp.reshape(10, 3)[geo.body_slots], Xb[..., 1],
                   ap.reshape(10, 3)[geo.body_slots], vp[:, 3])


def _stacked_jacobian(kin: Kinematics) -> np.ndarray:
    """(30, 14): the five CoM Jacobians (world) over the five own-frame angular Jacobians."""
    return np.concatenate([kin.jac_lin.reshape(15, NV), kin.jac_ang_body.reshape(15, NV)])


def _mass_matrix(kin: Kinematics, geo: _Geometry, G: np.ndarray | None = None) -> np.ndarray:
    G = _stacked_jacobian(kin) if G is None else G
    return G.T @ (geo.weights[:, None] * G)


def _bias(kin: Kinematics, mo: _Motion, geo: _Geometry, g: float, G: np.ndarray | None = None) -> np.ndarray:
    G = _stacked_jacobian(kin) if G is None else G
    f = geo.m[:, None] * (mo.acc + g * geo.ez)
    Iw = geo.I * mo.omega_body
    tau = geo.I * mo.alpha_body + cross(mo.omega_body, Iw)
    return G.T @ np.concatenate([f.ravel(), tau.ravel()])


def _terms(kin: Kinematics, qd: np.ndarray, geo: _Geometry, g: float):
    """(M, h, motion) of one state: the simulator's hot path."""
    G = _stacked_jacobian(kin)
    mo = _motion(kin, qd, geo)
    return _mass_matrix(kin, geo, G), _bias(kin, mo, geo, g, G), mo


def _momenta(kin: Kinematics, mo: _Motion, geo: _Geometry):
    """(Π about the CoM (3,), CoM (3,), CoM velocity (3,)), world frame."""
    mt = geo.m.sum()
    c = geo.m @ kin.com / mt
    spin = (kin.rotation @ (geo.I * mo.omega_body)[..., None])[..., 0]
    Pi = spin.sum(0) + geo.m @ cross(kin.com - c, mo.vel)
    return Pi, c, geo.m @ mo.vel / mt


def _state(q, qd, params: AerobatParams):
    R, p, th = unpack_q(q)
    geo = _geometry(params)
    kin = _kinematics(R, p, th, geo)
    if qd is None:
        return kin, geo
    return kin, geo, _motion(kin, check_qd(qd), geo)


def mass_matrix(q, params: AerobatParams = PAPER) -> np.ndarray:
    """M(q), (14, 14), symmetric positive definite, in q_d order [ω_B^B, ṗ_B, θ̇].

    Units: kg·m² on the rotational/hinge blocks, kg on the ṗ_B block, kg·m on the couplings.
    """
    kin, geo = _state(q, None, params)
    return _mass_matrix(kin, geo)


def bias(q, qd, *, gravity: bool = True, params: AerobatParams = PAPER) -> np.ndarray:
    """h(q, q_d), (14,): Coriolis, centrifugal, gyroscopic and (with ``gravity``) gravity terms.

    The generalized force the bodies need to move at q_d with q̇_d = 0: N·m on
    the ω_B^B and θ̇ rows, N on the ṗ_B rows (world frame).
    """
    kin, geo, mo = _state(q, qd, params)
    return _bias(kin, mo, geo, params.gravity if gravity else 0.0)


def kinetic_energy(q, qd, params: AerobatParams = PAPER) -> float:
    """T of eq. ``energy``, J, from the body velocities (not from M)."""
    kin, geo, mo = _state(q, qd, params)
    return float(0.5 * (geo.m @ np.sum(mo.vel ** 2, axis=1)) + 0.5 * np.sum(geo.I * mo.omega_body ** 2))


def potential_energy(q, *, gravity: bool = True, params: AerobatParams = PAPER) -> float:
    """U of eq. ``energy``, J: Σ m_F g z_F (0 with ``gravity=False``)."""
    kin, geo = _state(q, None, params)
    return float(params.gravity * (geo.m @ kin.com[:, 2])) if gravity else 0.0


def center_of_mass(q, params: AerobatParams = PAPER) -> np.ndarray:
    """System centre of mass p_CoM (eq. ``center_of_mass``), world, m."""
    kin, geo = _state(q, None, params)
    return geo.m @ kin.com / geo.m.sum()


def linear_momentum(q, qd, params: AerobatParams = PAPER) -> np.ndarray:
    """Total linear momentum Σ m_F ṗ_F, world frame, kg·m/s."""
    kin, geo, mo = _state(q, qd, params)
    return geo.m @ mo.vel


def com_velocity(q, qd, params: AerobatParams = PAPER) -> np.ndarray:
    """Velocity of the system centre of mass, world frame, m/s."""
    return linear_momentum(q, qd, params) / params.total_mass


def angular_momentum(q, qd, params: AerobatParams = PAPER) -> np.ndarray:
    """Π about the system CoM, world frame, kg·m²/s (eq. ``angular_momentum``).

    Π = Σ_F [R_F Î_F ω_F^F + m_F (p_F − p_CoM) × ṗ_F], with R_F the body's world
    rotation and ω_F^F its own-frame angular velocity.  (The paper prints a
    minus sign on the orbital term; this is the physical angular momentum, which
    only external forces change.)
    """
    kin, geo, mo = _state(q, qd, params)
    return _momenta(kin, mo, geo)[0]




def constrained_acceleration(M, h, u, theta_ddot_c, *, method: str = "paper") -> tuple[np.ndarray, np.ndarray]:
    """q̇_d and λ of eq. ``accel_constraint`` with J_c = [0₈ₓ₆, I₈].

    ``method='paper'``: eq. ``lagrangian_multiplier`` with the sign corrected,
    λ = (J_c M⁻¹ J_cᵀ)⁻¹ (θ̈_c − J_c M⁻¹ (u − h)), q̇_d = M⁻¹ (u − h + J_cᵀ λ).
    (The paper prints the opposite sign, which would make the joints follow
    −θ̈_c.)  ``method='reduced'``: the same solution from the free rows,
    M₁₁ a = u₁ − h₁ − M₁₂ θ̈_c, λ = M₂₁ a + M₂₂ θ̈_c + h₂ − u₂ (what the
    simulator uses: one 6×6 solve).

    Args:
        M: (14, 14) mass matrix; h: (14,) bias; u: (14,) applied generalized
            forces; theta_ddot_c: (8,) commanded hinge accelerations, rad/s².

    Returns:
        (q̇_d (14,), λ (8,) hinge torques in N·m).  The hinge rows of q̇_d are
        θ̈_c (exactly for 'reduced', to round-off for 'paper').
    """
    M = _as_array("M", M, (NV, NV))
    h = _as_array("h", h, (NV,))
    u = _as_array("u", u, (NV,))
    tc = _as_array("theta_ddot_c", theta_ddot_c, (8,))
    if method == "reduced":
        return _constrained_acceleration(M, h, u, tc)
    if method != "paper":
        raise ValueError(f"method must be 'paper' or 'reduced', got {method!r}")
    rhs = np.zeros((NV, 9))
    rhs[:, 0] = u - h
    rhs[6:, 1:] = np.eye(8)
    X = np.linalg.solve(M, rhs)                 # [M⁻¹(u − h), M⁻¹ J_cᵀ]
    lam = np.linalg.solve(X[6:, 1:], tc - X[6:, 0])
    return X[:, 0] + X[:, 1:] @ lam, lam


def _constrained_acceleration(M, h, u, tc):
    f = u - h
    a = np.linalg.solve(M[0:6, 0:6], f[0:6] - M[0:6, 6:] @ tc)
    qdd = np.concatenate([a, tc])
    lam = M[6:] @ qdd - f[6:]
    return qdd, lam


def momentum_consistent_velocity(q, theta_dot, params: AerobatParams = PAPER) -> tuple[np.ndarray, np.ndarray]:
    """(ω_B^B rad/s, ṗ_B m/s) that make Π = 0 and the CoM velocity zero for hinge rates θ̇.

    The first six rows of M·q_d are the generalized momenta of ω_B^B and ṗ_B,
    i.e. the angular momentum about p_B (body frame) and the linear momentum;
    setting both to zero gives the 6×6 solve M₁₁ x = −M₁₂ θ̇.
    """
    thd = _as_array("theta_dot", theta_dot, (8,))
    M = mass_matrix(q, params)
    x = np.linalg.solve(M[0:6, 0:6], -M[0:6, 6:] @ thd)
    return x[0:3], x[3:6]

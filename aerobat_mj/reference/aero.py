"""Strip aerodynamics of the wing plates and their generalized forces (paper eq. ``generalized_forces``,
``generalized_torque``, ``aerodynamic_formulation_2``), reimplemented for the reference simulator.

Pure numpy; no MuJoCo.  Only the fitted coefficients C_L(α), C_D(α) of eq.
``drag_lift_coefficients`` are shared with :mod:`aerobat_mj.aero`.  Units: m,
m/s, N, N·m; α in degrees.

Each plate (span w_r along e_r = z_W, chord w_c along e_c = x_W) is cut into
N spanwise strips at r̂_k = (k + ½)/N.  Strip k's force acts at
l_f,k = r̂_k w_r e_r + 0.25 w_c e_c from the elbow and its area is
S_k = w_c w_r / N.  Its airfoil velocity is the strip point's world velocity
minus the wind, v_w = v_elbow + Ω_W × (R_W l_f,k) − v_air.  The normal is
e_n = −y_W on the left wing and +y_W on the right.  With a = e_c·v_w,
b = e_n·v_w:

``"quasi-steady"``
    v_w is projected onto the (e_c, e_n) plane, |v|² = a² + b²,
    α = atan2(|b|, |a|); drag ½ρS_k|v|²C_D(α) along −v̂; lift ½ρS_k|v|²C_L(α)
    perpendicular to v̂ in that plane, with an e_n component of sign −sgn(b)
    (zero for b = 0; for a = 0 the lift points along +e_c).
``"paper"``
    α = atan2(b, a) signed, |v|² = |v_w|², F_k = f_l e_n − f_d sgn(a) e_c with
    f_l = ½ρS_k|v|²C_L(α), f_d = ½ρS_k|v|²C_D(α).

Generalized forces.  A strip force F_k at a point with velocity Jacobian J_k
contributes J_kᵀ F_k (eq. ``generalized_forces``).  Since
J_k = J_elbow − S(x_k − o_elbow)·J_Ω,W, the sum over the strips of one wing is
J_elbowᵀ F + J_Ω,Wᵀ τ with F = Σ F_k and τ = Σ (x_k − o_elbow) × F_k, which is
the B_a·u_a form of eq. ``generalized_torque`` with u_a the wing-frame
wrenches [f_L^W, τ_L^W, f_R^W, τ_R^W].
"""

from __future__ import annotations

import numpy as np

from ..coefficients import drag_coefficient, lift_coefficient
from ..params import PAPER, AerobatParams
from .dynamics import _Motion, _motion
from .kinematics import (
    NV,
    SIDE_SIGN,
    Kinematics,
    _as_array,
    _Geometry,
    _geometry,
    _kinematics,
    check_qd,
    skew,
    unpack_q,
)
from .so3 import cross

__all__ = [
    "AERO_READINGS",
    "DEFAULT_STRIPS",
    "strip_geometry",
    "strip_forces",
    "strip_wrench",
    "wing_wrenches",
    "aero_input_matrix",
    "aero_input",
    "aero_generalized_force",
    "strip_jacobians",
]

AERO_READINGS = ("quasi-steady", "paper")
DEFAULT_STRIPS = 16

_RAD2DEG = 180.0 / np.pi


def _check_reading(model: str) -> str:
    if model not in AERO_READINGS:
        raise ValueError(f"model must be one of {AERO_READINGS}, got {model!r}")
    return model


def _check_strips(n_strips) -> int:
    if isinstance(n_strips, bool) or not isinstance(n_strips, (int, np.integer)) or n_strips < 1:
        raise ValueError(f"n_strips must be a positive integer, got {n_strips!r}")
    return int(n_strips)




def _vector(name: str, value, shape=(3,)) -> np.ndarray:
    return _as_array(name, value, shape)


def strip_geometry(n_strips: int = DEFAULT_STRIPS, params: AerobatParams = PAPER) -> tuple[np.ndarray, float]:
    """(l_f,k in the wing frame (N, 3) m, strip area S_k m²)."""
    n = _check_strips(n_strips)
    r_hat = (np.arange(n) + 0.5) / n
    pts = np.zeros((n, 3))
    pts[:, 0] = 0.25 * params.wing_chord
    pts[:, 2] = r_hat * params.wing_span
    return pts, params.wing_chord * params.wing_span / n


def _strip_components(vw: np.ndarray, sign: np.ndarray, q: float, model: str) -> tuple[np.ndarray, np.ndarray]:
    """Strip forces along e_c and e_n, (fc, fn) each vw.shape[:-1], N.

    vw (S, N, 3): each strip's airfoil velocity in the wing frame, m/s;
    sign (S, 1): +1 left, −1 right; q = ½ρS_k.  In the wing frame e_c = x and
    e_n = −sign·y, so a = v_x and b = −sign·v_y.
    """
    a = vw[..., 0]
    b = -sign * vw[..., 1]
    if model == "paper":
        v2 = np.sum(vw * vw, axis=-1)
        alpha = np.arctan2(b, a) * _RAD2DEG
        return -q * v2 * drag_coefficient(alpha) * np.sign(a), q * v2 * lift_coefficient(alpha)
    v2 = a * a + b * b
    alpha = np.arctan2(np.abs(b), np.abs(a)) * _RAD2DEG
    speed = np.sqrt(v2)
    inv = np.divide(1.0, speed, out=np.zeros_like(speed), where=speed > 0.0)
    ca, cb = a * inv, b * inv                               # v̂ = ca e_c + cb e_n
    drag = q * v2 * drag_coefficient(alpha)
    lift = q * v2 * lift_coefficient(alpha) * np.sign(b) * np.where(a >= 0.0, 1.0, -1.0)
    # drag along −v̂; lift along (cb e_c − ca e_n), whose e_n part is −sgn(b)|a|/|v|
    return lift * cb - drag * ca, -lift * ca - drag * cb


class _StripTables:
    """Constant linear maps of one strip layout (wing frame).

    spin (3, 3N): ω ↦ [ω × l_f,k]_k, the rotational part of every strip's velocity.
    chord, normal (N, 6): a unit force along x_W (resp. y_W) at strip k ↦ its
    contribution to [F; Σ l_f × F] about the elbow.
    """

    def __init__(self, n: int, params: AerobatParams) -> None:
        lf, area = strip_geometry(n, params)
        self.lf = lf
        self.q = 0.5 * params.air_density * area
        eye = np.eye(3)
        self.spin = np.stack([cross(eye[j], lf) for j in range(3)]).reshape(3, 3 * n)
        self.chord = np.concatenate([np.broadcast_to(eye[0], (n, 3)), cross(lf, eye[0])], axis=1)
        self.normal = np.concatenate([np.broadcast_to(eye[1], (n, 3)), cross(lf, eye[1])], axis=1)


def _strips(geo: _Geometry, n: int) -> _StripTables:
    cache = geo.__dict__.setdefault("_strip_cache", {})
    hit = cache.get(n)
    if hit is None:
        hit = cache[n] = _StripTables(n, geo.params)
    return hit


_SIGN_COL = SIDE_SIGN[:, None]


def _wing_wrenches(kin: Kinematics, mo: _Motion, geo: _Geometry, wind: np.ndarray, model: str, n: int):
    """Both wings' (force world (2, 3) N, torque about the elbow world (2, 3) N·m, torque in the wing frame)."""
    tab = _strips(geo, n)
    RW = kin.rotation[2::2]
    u0 = ((mo.v_elbow - wind)[:, None, :] @ RW)               # (2, 1, 3): R_Wᵀ(v_elbow − v_air)
    vw = u0 + (mo.omega_body[2::2] @ tab.spin).reshape(2, n, 3)
    fc, fn = _strip_components(vw, _SIGN_COL, tab.q, model)
    wr = fc @ tab.chord - (_SIGN_COL * fn) @ tab.normal       # (2, 6): wing-frame [F; τ]
    t_w = wr[:, 3:6]
    fr = RW @ wr.reshape(2, 2, 3).swapaxes(-1, -2)
    return fr[..., 0], fr[..., 1], t_w


def _generalized_from_wrench(kin: Kinematics, force: np.ndarray, torque_wing: np.ndarray) -> np.ndarray:
    """J_elbowᵀ F + Ĵ_Wᵀ τ^W summed over both wings, (14,)."""
    B = np.concatenate([kin.jac_elbow, kin.jac_ang_body[2::2]]).reshape(12, NV)
    return B.T @ np.concatenate([force.ravel(), torque_wing.ravel()])


def strip_forces(rotation, origin, velocity, angular_velocity, side: str, *, wind=PAPER.wind,
                 model: str = "quasi-steady", n_strips: int = DEFAULT_STRIPS,
                 params: AerobatParams = PAPER) -> tuple[np.ndarray, np.ndarray]:
    """Per-strip forces on one wing plate.

    Args:
        rotation: (3, 3) world ← wing rotation R_W.
        origin: (3,) the elbow, world, m.
        velocity: (3,) the elbow's world velocity, m/s.
        angular_velocity: (3,) the wing's world angular velocity, rad/s.
        side: 'left' or 'right'.
        wind: (3,) air velocity, world, m/s.
        model: 'quasi-steady' or 'paper'.
        n_strips: number of spanwise strips.

    Returns:
        (points (N, 3) world strip points in m, forces (N, 3) in N, world frame).
    """
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    R = _vector("rotation", rotation, (3, 3))
    o = _vector("origin", origin)
    v = _vector("velocity", velocity)
    w = _vector("angular_velocity", angular_velocity)
    wnd = _vector("wind", wind)
    model = _check_reading(model)
    lf, area = strip_geometry(n_strips, params)
    sign = np.array([[1.0 if side == "left" else -1.0]])
    vw = (R.T @ (v - wnd)) + cross(R.T @ w, lf)              # (N, 3) wing frame
    fc, fn = _strip_components(vw[None], sign, 0.5 * params.air_density * area, model)
    F_w = np.zeros((lf.shape[0], 3))
    F_w[:, 0] = fc[0]
    F_w[:, 1] = -sign[0, 0] * fn[0]
    return o + lf @ R.T, F_w @ R.T


def strip_wrench(rotation, origin, velocity, angular_velocity, side: str, *, wind=PAPER.wind,
                 model: str = "quasi-steady", n_strips: int = DEFAULT_STRIPS,
                 params: AerobatParams = PAPER) -> tuple[np.ndarray, np.ndarray]:
    """(force N, torque about ``origin`` N·m), world frame, on one wing: Σ F_k and Σ (x_k − o) × F_k.

    Same arguments as :func:`strip_forces` (and as :func:`aerobat_mj.aero.wing_wrench`).
    """
    pts, F = strip_forces(rotation, origin, velocity, angular_velocity, side, wind=wind, model=model,
                          n_strips=n_strips, params=params)
    o = np.asarray(origin, dtype=float)
    return F.sum(0), cross(pts - o, F).sum(0)


def _prepare(q, qd, wind, model, n_strips, params):
    R, p, th = unpack_q(q)
    qd = check_qd(qd)
    wind = _vector("wind", wind)
    model = _check_reading(model)
    n = _check_strips(n_strips)
    geo = _geometry(params)
    kin = _kinematics(R, p, th, geo)
    return kin, _motion(kin, qd, geo), geo, wind, model, n


def wing_wrenches(q, qd, wind=PAPER.wind, model: str = "quasi-steady", n_strips: int = DEFAULT_STRIPS, *,
                  params: AerobatParams = PAPER) -> tuple[np.ndarray, np.ndarray]:
    """(force (2, 3) N, torque about each elbow (2, 3) N·m), world frame, left then right wing."""
    kin, mo, geo, wind, model, n = _prepare(q, qd, wind, model, n_strips, params)
    f, t, _ = _wing_wrenches(kin, mo, geo, wind, model, n)
    return f, t


def aero_input_matrix(q, params: AerobatParams = PAPER) -> np.ndarray:
    """B_a (14, 12) of eq. ``generalized_torque``: q_d-space force of u_a = [f_L^W, τ_L^W, f_R^W, τ_R^W].

    Column blocks per wing: J_elbowᵀ R_W (the wing-frame force applied at the
    elbow) and Ĵ_Wᵀ (the wing-frame torque about the elbow), with Ĵ_W the
    wing's own-frame angular-velocity Jacobian.
    """
    R, p, th = unpack_q(q)
    kin = _kinematics(R, p, th, _geometry(params))
    B = np.zeros((NV, 12))
    for k in range(2):
        B[:, 6 * k:6 * k + 3] = kin.jac_elbow[k].T @ kin.rotation[2 + 2 * k]
        B[:, 6 * k + 3:6 * k + 6] = kin.jac_ang_body[2 + 2 * k].T
    return B


def aero_input(q, qd, wind=PAPER.wind, model: str = "quasi-steady", n_strips: int = DEFAULT_STRIPS, *,
               params: AerobatParams = PAPER) -> np.ndarray:
    """u_a (12,) = [f_L^W, τ_L^W, f_R^W, τ_R^W]: each wing's force (N) and torque about its elbow (N·m),
    in that wing's own frame."""
    kin, mo, geo, wind, model, n = _prepare(q, qd, wind, model, n_strips, params)
    f, _, t_w = _wing_wrenches(kin, mo, geo, wind, model, n)
    f_w = (np.swapaxes(kin.rotation[2::2], -1, -2) @ f[..., None])[..., 0]
    return np.concatenate([f_w[0], t_w[0], f_w[1], t_w[1]])


def strip_jacobians(q, n_strips: int = DEFAULT_STRIPS, params: AerobatParams = PAPER) -> tuple[np.ndarray, np.ndarray]:
    """(points (2, N, 3) m, J_k (2, N, 3, 14)): world strip points and their velocity Jacobians w.r.t. q_d.

    J_k = J_elbow − S(x_k − o_elbow)·J_Ω,W, the Jacobian of a point fixed on the wing.
    """
    R, p, th = unpack_q(q)
    n = _check_strips(n_strips)
    kin = _kinematics(R, p, th, _geometry(params))
    lf, _ = strip_geometry(n, params)
    lever = np.einsum("sij,nj->sni", kin.rotation[2::2], lf)
    J = kin.jac_elbow[:, None] - skew(lever) @ kin.jac_ang[2::2][:, None]
    return kin.elbow[:, None, :] + lever, J


def aero_generalized_force(q, qd, wind=PAPER.wind, model: str = "quasi-steady",
                           n_strips: int = DEFAULT_STRIPS, *, method: str = "wrench",
                           params: AerobatParams = PAPER) -> np.ndarray:
    """B_a·u_a (14,): the aerodynamic generalized force in q_d order (N·m on ω_B^B, θ̇; N on ṗ_B).

    Args:
        q, qd: state (20,) and velocity (14,).
        wind: (3,) air velocity, world frame, m/s.
        model: 'quasi-steady' or 'paper' (module docstring).
        n_strips: spanwise strips per wing.
        method: 'wrench' (each wing's force at the elbow through J_elbow and its
            torque through Ĵ_W; the default and what the simulator uses) or
            'strips' (Σ_k J_kᵀ F_k with every strip point's own Jacobian and
            velocity J_k·q_d).  They agree to round-off.
    """
    if method not in ("wrench", "strips"):
        raise ValueError(f"method must be 'wrench' or 'strips', got {method!r}")
    kin, mo, geo, wind, model, n = _prepare(q, qd, wind, model, n_strips, params)
    if method == "wrench":
        f, _, t_w = _wing_wrenches(kin, mo, geo, wind, model, n)
        return _generalized_from_wrench(kin, f, t_w)
    _, J = strip_jacobians(q, n, params)
    _, area = strip_geometry(n, params)
    Q = np.zeros(NV)
    for k in range(2):
        RW = kin.rotation[2 + 2 * k]
        rel = (J[k] @ qd - wind) @ RW                   # each strip's airfoil velocity, wing frame
        fc, fn = _strip_components(rel[None], _SIGN_COL[k:k + 1], 0.5 * params.air_density * area, model)
        F = np.outer(fc[0], RW[:, 0]) - SIDE_SIGN[k] * np.outer(fn[0], RW[:, 1])
        Q += np.einsum("nil,ni->l", J[k], F)
    return Q

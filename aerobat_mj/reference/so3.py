"""Rotation-group helpers of the reference simulator: skew, elementary rotations, exp, dexp⁻¹.

Pure numpy.  Angles in rad, angular velocities in rad/s.  Every function
accepts leading batch axes.

Conventions: ``skew(v) @ x == cross(v, x)``; a body-frame angular velocity ω
moves a rotation as Ṙ = R·S(ω) (paper eq. ``eom_hamiltonian``); and a rotation
written R = R₀·exp(S(ξ)) has ξ̇ = dexp⁻¹(ξ)·ω, the inverse of the right
Jacobian of SO(3).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "skew",
    "cross",
    "rot_x",
    "rot_z",
    "so3_exp",
    "dexp_inv",
    "orthogonality_error",
]


def skew(v: np.ndarray) -> np.ndarray:
    """S(v), the (…, 3, 3) skew matrix with S(v)·x = v × x."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


_LEVI_CIVITA = np.zeros((9, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _LEVI_CIVITA[3 * _j + _k, _i] = 1.0
    _LEVI_CIVITA[3 * _k + _j, _i] = -1.0


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis, with broadcasting: (a ⊗ b) contracted with the Levi-Civita symbol.

    Exactly the textbook a₁b₂ − a₂b₁ etc. (each term a single product, summed in
    one matrix product), and much cheaper than ``np.cross`` on small arrays.
    """
    outer = a[..., :, None] * b[..., None, :]
    return outer.reshape(outer.shape[:-2] + (9,)) @ _LEVI_CIVITA


def rot_x(angle) -> np.ndarray:
    """R_x(θ), (…, 3, 3), θ in rad."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 0, 0] = 1.0
    out[..., 1, 1] = c
    out[..., 1, 2] = -s
    out[..., 2, 1] = s
    out[..., 2, 2] = c
    return out


def rot_z(angle) -> np.ndarray:
    """R_z(θ), (…, 3, 3), θ in rad."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 2, 2] = 1.0
    return out


def so3_exp(xi: np.ndarray) -> np.ndarray:
    """exp(S(ξ)) by Rodrigues' formula, (…, 3, 3); |ξ| is the rotation angle in rad.

    Written as I + (sin θ/θ)·K + (2 sin²(θ/2)/θ²)·K², K = S(ξ), which is free
    of cancellation for small θ and orthogonal to round-off.
    """
    xi = np.asarray(xi, dtype=float)
    if xi.shape == (3,):
        return _exp_single(xi)
    th2 = np.sum(xi * xi, axis=-1)
    th = np.sqrt(th2)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    half = np.sin(0.5 * ths) / ths
    b = np.where(small, 0.5 - th2 / 24.0, 2.0 * half * half)
    K = skew(xi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def dexp_inv(xi: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """ξ̇ for R = R₀·exp(S(ξ)) moving with body angular velocity ω, (…, 3), rad/s.

    ξ̇ = ω + ½ ξ×ω + c(θ)·ξ×(ξ×ω), c(θ) = (1 − (θ/2)·cot(θ/2))/θ², θ = |ξ|
    (the inverse right Jacobian of SO(3); c → 1/12 as θ → 0).
    """
    xi = np.asarray(xi, dtype=float)
    omega = np.asarray(omega, dtype=float)
    if xi.shape == (3,) and omega.shape == (3,):
        return _dexp_inv_single(xi, omega)
    th2 = np.sum(xi * xi, axis=-1)
    th = np.sqrt(th2)
    small = th < 1e-3
    ths = np.where(small, 1.0, th)
    half = 0.5 * ths
    c = np.where(small, 1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0,
                 (1.0 - half * np.cos(half) / np.sin(half)) / (ths * ths))
    xw = cross(xi, omega)
    return omega + 0.5 * xw + c[..., None] * cross(xi, xw)


def _exp_single(xi: np.ndarray) -> np.ndarray:
    """:func:`so3_exp` of one vector in scalar arithmetic (the integrator's hot path)."""
    x, y, z = xi.tolist()
    th2 = x * x + y * y + z * z
    if th2 < 1e-12:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        h = math.sin(0.5 * th) / th
        b = 2.0 * h * h
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    # I + a·K + b·K², K² = ξξᵀ − θ² I
    return np.array([
        [1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y],
        [b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x],
        [b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)],
    ])


def _dexp_inv_single(xi: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """:func:`dexp_inv` of one vector pair in scalar arithmetic."""
    x, y, z = xi.tolist()
    u, v, w = omega.tolist()
    th2 = x * x + y * y + z * z
    if th2 < 1e-6:
        c = 1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0
    else:
        half = 0.5 * math.sqrt(th2)
        c = (1.0 - half * math.cos(half) / math.sin(half)) / th2
    cx, cy, cz = y * w - z * v, z * u - x * w, x * v - y * u          # ξ × ω
    dx, dy, dz = y * cz - z * cy, z * cx - x * cz, x * cy - y * cx    # ξ × (ξ × ω)
    return np.array([u + 0.5 * cx + c * dx, v + 0.5 * cy + c * dy, w + 0.5 * cz + c * dz])


def orthogonality_error(R: np.ndarray) -> np.ndarray:
    """‖RᵀR − I‖ (Frobenius norm), shape R.shape[:-2]: distance of R from SO(3)'s constraint."""
    R = np.asarray(R, dtype=float)
    E = np.swapaxes(R, -1, -2) @ R - np.eye(3)
    return np.sqrt(np.sum(E * E, axis=(-2, -1)))

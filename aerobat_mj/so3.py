"""Rotations of the MuJoCo path: quaternions, rotation matrices, Rodrigues, ZYX Euler angles.

Pure numpy, vectorised: every function takes leading batch axes (…).  Angles in rad.
Quaternions are MuJoCo's (w, x, y, z); a rotation matrix maps body to world coordinates.

Every sum here is written out term by term, left to right, (a₀ + a₁) + a₂ (+ a₃): elementwise
IEEE operations, so a batch of n gives each member the numbers of a batch of one, on any machine.
These are the operations the package's callers used before this module existed (numpy's
``add.reduce`` of ≤ 4 terms, ``q @ q``, ``np.linalg.norm`` along an axis and the ``einsum``
contractions ``ji,njk->nik`` sum the same terms in the same order); tests/test_so3.py checks
bit for bit, on random inputs, that the results are those of the former forms.

The reference simulator (:mod:`aerobat_mj.reference`) has its own ``reference/so3.py`` on
purpose and does not import this module, so that the agreement of the two simulators is a
check of both.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "quat_to_mat",
    "quat_to_z_axis",
    "rotvec_to_mat",
    "relative",
    "relative_row",
    "roll_pitch",
    "euler_zyx",
    "euler_zyx_continuous",
    "SMALL_ANGLE",
]

SMALL_ANGLE = 1e-12
"""Rotation angle (rad) below which :func:`rotvec_to_mat` returns the identity exactly."""


def _sumsq(v: np.ndarray) -> np.ndarray:
    """Σ_i v[…, i]² over the last axis (3 or 4 terms), summed left to right."""
    sq = v * v
    out = sq[..., 0]
    for i in range(1, v.shape[-1]):
        out = out + sq[..., i]
    return out


def quat_to_mat(q) -> np.ndarray:
    """Rotation matrices (…, 3, 3) of quaternions (…, 4), (w, x, y, z), normalised first.

    q/‖q‖, then each entry 1 − 2(y² + z²), 2(xy − wz), … (the standard formula; a product used
    by two entries is computed once, which changes no bit: IEEE products are commutative).
    """
    w, x, y, z = _unit_quat(q)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    R = np.empty(w.shape + (3, 3))
    R[..., 0, 0] = 1 - 2 * (yy + zz)
    R[..., 0, 1] = 2 * (xy - wz)
    R[..., 0, 2] = 2 * (xz + wy)
    R[..., 1, 0] = 2 * (xy + wz)
    R[..., 1, 1] = 1 - 2 * (xx + zz)
    R[..., 1, 2] = 2 * (yz - wx)
    R[..., 2, 0] = 2 * (xz - wy)
    R[..., 2, 1] = 2 * (yz + wx)
    R[..., 2, 2] = 1 - 2 * (xx + yy)
    return R


def _unit_quat(q) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The components w, x, y, z (…) of q/‖q‖ for quaternions q (…, 4)."""
    q = np.asarray(q, dtype=float)
    q = q / np.sqrt(_sumsq(q))[..., None]
    return q[..., 0], q[..., 1], q[..., 2], q[..., 3]


def quat_to_z_axis(q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column 2 of :func:`quat_to_mat` (the body z axis in world coordinates), as three arrays (…):
    R[…, 0, 2], R[…, 1, 2], R[…, 2, 2], bit for bit those of ``quat_to_mat(q)`` (the same operations)."""
    w, x, y, z = _unit_quat(q)
    return 2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)


def rotvec_to_mat(v) -> np.ndarray:
    """exp([v]×), (…, 3, 3), of rotation vectors v (…, 3), rad, by Rodrigues' formula.

    With a = |v| and K = [v/a]×: I + sin(a)·K + (1 − cos a)·K² (K² one matrix product; a single
    vector (3,) gives one 3×3 product, a batch one product per member).  For a < :data:`SMALL_ANGLE`
    the identity exactly (the formula's result differs from it by < 1e-24 there).
    """
    v = np.asarray(v, dtype=float)
    a = np.sqrt(_sumsq(v))
    small = a < SMALL_ANGLE
    k = v / np.where(small, 1.0, a)[..., None]
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    out = np.eye(3) + np.sin(a)[..., None, None] * K + (1.0 - np.cos(a))[..., None, None] * (K @ K)
    if np.any(small):
        out[small] = np.eye(3)
    return out


def relative_row(R0, R, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row ``i`` of R0ᵀ·R as three arrays (rel[i, 0], rel[i, 1], rel[i, 2]); R0 and R (…, 3, 3) broadcast.

    rel[i, k] = Σ_j R0[j, i]·R[j, k], summed j = 0, 1, 2 in order.
    """
    a0, a1, a2 = R0[..., 0, i], R0[..., 1, i], R0[..., 2, i]
    return tuple(a0 * R[..., 0, k] + a1 * R[..., 1, k] + a2 * R[..., 2, k]  # type: ignore[return-value]
                 for k in range(3))


def relative(R0, R) -> np.ndarray:
    """R0ᵀ·R, (…, 3, 3), for R0 and R (…, 3, 3) broadcast: R's attitude in the frame of R0.

    Each entry the sum of :func:`relative_row` (j = 0, 1, 2 in order).
    """
    R0, R = np.asarray(R0, dtype=float), np.asarray(R, dtype=float)
    return np.stack([np.stack(relative_row(R0, R, i), axis=-1) for i in range(3)], axis=-2)


def roll_pitch(r20, r21, r22) -> tuple[np.ndarray, np.ndarray]:
    """ZYX roll atan2(R[2, 1], R[2, 2]) ∈ (−π, π] and pitch −asin(R[2, 0]) (clipped into [−1, 1]), rad,
    of a rotation's last row."""
    return np.arctan2(r21, r22), -np.arcsin(np.clip(r20, -1.0, 1.0))


def euler_zyx(R) -> np.ndarray:
    """Roll, pitch, yaw (…, 3) in rad of R = Rz(yaw)·Ry(pitch)·Rx(roll) (the principal solution)."""
    R = np.asarray(R)
    roll, pitch = roll_pitch(R[..., 2, 0], R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def _wrap(x: np.ndarray) -> np.ndarray:
    """The 2π-equivalent of x nearest 0, rad."""
    return (x + math.pi) % (2.0 * math.pi) - math.pi


def euler_zyx_continuous(R) -> np.ndarray:
    """Roll, pitch, yaw (N, 3), rad, continuous along a sequence of rotations (N, 3, 3).

    ZYX angles have two solutions, (φ, θ, ψ) and (φ + π, π − θ, ψ + π); the
    principal one jumps by 180° in roll and yaw whenever the pitch passes ±90°.
    This picks, sample by sample, the solution nearest the previous one and
    unwraps, so a flip or a steep pitch plots as a continuous curve (pitch may
    then leave [−90°, 90°]).  A single rotation (3, 3) gives its principal angles (3,).
    """
    a = euler_zyx(R)
    if a.ndim == 1 or len(a) == 0:
        return a
    b = np.stack([a[:, 0] + np.pi, np.pi - a[:, 1], a[:, 2] + np.pi], axis=1)

    # The nearest-solution choice depends only on which solution the previous sample took (the
    # wrapped differences do not see the unwrapping), so the four distances are vectorised and
    # only a boolean chain is sequential; ties keep the principal solution.
    def dist(x: np.ndarray, p: np.ndarray) -> np.ndarray:
        return np.abs(_wrap(x[1:] - p[:-1])).sum(axis=1)

    b_after_a = (dist(b, a) < dist(a, a)).tolist()
    b_after_b = (dist(b, b) < dist(a, b)).tolist()
    take_b = [False]  # sample 0: the principal solution is its own nearest
    for ba, bb in zip(b_after_a, b_after_b, strict=True):
        take_b.append(bb if take_b[-1] else ba)
    x = np.where(np.array(take_b)[:, None], b, a)
    out = np.empty_like(x)
    out[0] = x[0]
    out[1:] = x[0] + np.cumsum(_wrap(np.diff(x, axis=0)), axis=0)
    return out

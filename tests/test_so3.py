"""aerobat_mj.so3: the rotation helpers of the MuJoCo path, bit for bit against the forms they replace.

Each caller of so3 computed its rotations itself before (trajectory.quat_to_mat, the env's
``_quat_mat``/``_rel_row2``/``_skew_exp``, the attitude controller's ``_quat_to_mat1``/
``_rotvec_to_mat``, ``einsum`` contractions in the criterion and the env's observation).  The
committed results (the control study, the env's bit-identity tests) need each caller to get the
same numbers as before, so the former forms are spelled out below as they were, and compared
with ``array_equal`` (0 ulp) on many random inputs, in the shapes each caller uses.  Why it holds:
the former forms sum the same terms in the same order ((a₀ + a₁) + a₂ (+ a₃): numpy's
``add.reduce`` of ≤ 4 terms and ``einsum``'s contraction loop are sequential; OpenBLAS's ``ddot``
of 3–4 terms is too) with the same products, and elementwise functions (sin, cos, sqrt) give
each element the same result whatever the array's shape.

The physics checks are independent of the former forms: quat_to_mat against MuJoCo's
``mju_quat2Mat``, Rodrigues against ``mju_quat2Mat`` of the axis-angle quaternion, orthogonality,
and the ZYX angles against the matrix they were taken from.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from aerobat_mj import so3, trajectory

EPS = np.finfo(float).eps
N = 20_000


# --------------------------------------------------------------------------
# the former forms, as their callers wrote them
# --------------------------------------------------------------------------

def old_trajectory_quat_to_mat(q):
    """trajectory.quat_to_mat before so3 (also the env's ``_quat_mat``, which it was checked against)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def old_controller_quat_to_mat1(q):
    """controllers._quat_to_mat1: one quaternion, normalised by ``q @ q`` (BLAS ddot)."""
    w, x, y, z = q / np.sqrt(q @ q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def old_controller_rotvec_to_mat(v):
    """controllers._rotvec_to_mat: one rotation vector, |v| by ``v @ v``, identity below 1e-12 rad."""
    a = float(np.sqrt(v @ v))
    if a < 1e-12:
        return np.eye(3)
    k = v / a
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K)


def old_env_skew_exp(v):
    """envs/perch.py ``_skew_exp``: a batch (n, 3), |v| by ``np.linalg.norm``."""
    a = np.linalg.norm(v, axis=1)
    k = v / np.where(a > 1e-12, a, 1.0)[:, None]
    K = np.zeros((v.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(a)[:, None, None], (1.0 - np.cos(a))[:, None, None]
    return np.eye(3) + s * K + c * (K @ K)


def old_env_rel_row2(R0, R):
    """envs/perch.py ``_rel_row2``: row 2 of R0ᵀ·R for R0 (m, 3, 3) and R (m, …, 3, 3)."""
    e = (slice(None),) + (None,) * (R.ndim - 3)
    a0, a1, a2 = R0[:, 0, 2][e], R0[:, 1, 2][e], R0[:, 2, 2][e]
    return tuple(a0 * R[..., 0, k] + a1 * R[..., 1, k] + a2 * R[..., 2, k] for k in range(3))


def old_euler_zyx(R):
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(20)


def _quats(rng, shape):
    """Random non-unit quaternions (norms 0.1–3), as MuJoCo's qpos may hold between normalisations."""
    return rng.normal(size=shape + (4,)) * rng.uniform(0.1, 3.0, shape + (1,))


def _rotations(rng, n):
    return old_trajectory_quat_to_mat(_quats(rng, (n,)))


# --------------------------------------------------------------------------
# bit for bit: what each caller got before
# --------------------------------------------------------------------------

def test_quat_to_mat_is_every_former_form_bit_for_bit(rng):
    q = _quats(rng, (N // 20, 5))                  # trajectories (N, 4) and the env's (m, nsub, 4)
    assert np.array_equal(so3.quat_to_mat(q), old_trajectory_quat_to_mat(q))
    assert trajectory.quat_to_mat is so3.quat_to_mat
    for qi in _quats(rng, (2000,)):                # the controller: one quaternion at a time
        assert np.array_equal(so3.quat_to_mat(qi), old_controller_quat_to_mat1(qi))


def test_quat_to_z_axis_is_quat_to_mat_column_2_bit_for_bit(rng):
    """The tracker's R_rel[2, 2] reads R's last column from quat_to_z_axis: the numbers of quat_to_mat, for
    the env's (m, nsub, 4) batches and for one run's (nsub, 4) samples."""
    for shape in ((N // 20, 5), (1, 50), (50,), ()):
        q = _quats(rng, shape)
        R = so3.quat_to_mat(q)
        for k, col in enumerate(so3.quat_to_z_axis(q)):
            assert np.array_equal(col, R[..., k, 2]), (shape, k)


def test_rotvec_to_mat_is_the_controller_and_env_forms_bit_for_bit(rng):
    # the callers' inputs: N(0, σ²) noise rotations, σ from 1e-6 rad to 1 rad
    v = rng.normal(size=(N, 3)) * 10.0 ** rng.uniform(-6, 0, (N, 1))
    assert np.array_equal(so3.rotvec_to_mat(v), old_env_skew_exp(v))            # the env: one batch
    for vi in v[:2000]:                                                        # the controller: one by one
        assert np.array_equal(so3.rotvec_to_mat(vi), old_controller_rotvec_to_mat(vi))
    # below SMALL_ANGLE: the identity exactly (the controller's rule); the env's former formula gave
    # I + O(a²) there, within 1e-24 of it
    tiny = np.array([[3e-13, -1e-13, 2e-13], [0.0, 0.0, 0.0]])
    assert np.array_equal(so3.rotvec_to_mat(tiny), np.broadcast_to(np.eye(3), (2, 3, 3)))
    assert np.abs(old_env_skew_exp(tiny) - np.eye(3)).max() < 1e-24
    assert np.array_equal(so3.rotvec_to_mat(tiny[0]), old_controller_rotvec_to_mat(tiny[0]))


def test_relative_is_einsum_and_the_env_row_bit_for_bit(rng):
    R0, R = _rotations(rng, N), _rotations(rng, N)
    # the env's observation: one R0 per member
    assert np.array_equal(so3.relative(R0, R), np.einsum("nji,njk->nik", R0, R))
    # the criterion: one R0 for a whole trajectory
    assert np.array_equal(so3.relative(R0[0], R), np.einsum("ji,njk->nik", R0[0], R))
    # the env's tracker: row 2 for m members × nsub samples, R0 broadcast over the samples
    m, nsub = 40, 50
    Rs = R[: m * nsub].reshape(m, nsub, 3, 3)
    new = so3.relative_row(R0[:m, None], Rs, 2)
    for a, b in zip(new, old_env_rel_row2(R0[:m], Rs), strict=True):
        assert np.array_equal(a, b)
    for a, b in zip(so3.relative_row(R0[:m], R[:m], 2), old_env_rel_row2(R0[:m], R[:m]), strict=True):
        assert np.array_equal(a, b)


def test_euler_zyx_is_the_former_function_and_continuous_form_is_reexported(rng):
    R = _rotations(rng, N)
    assert np.array_equal(so3.euler_zyx(R), old_euler_zyx(R))
    assert trajectory.euler_zyx is so3.euler_zyx
    assert trajectory.euler_zyx_continuous is so3.euler_zyx_continuous


# --------------------------------------------------------------------------
# physics: against MuJoCo and the definitions
# --------------------------------------------------------------------------

def test_quat_to_mat_equals_mujoco_and_is_a_rotation(rng):
    """Against ``mju_quat2Mat`` (MuJoCo's own formula, on the unit quaternion): each entry is a few
    products and sums of unit-scale numbers after one normalisation, ≤ 10 roundings of ≤ 2: 20 eps."""
    q = _quats(rng, (500,))
    R = so3.quat_to_mat(q)
    for qi, Ri in zip(q, R, strict=True):
        ref = np.zeros(9)
        mujoco.mju_quat2Mat(ref, qi / np.linalg.norm(qi))
        assert np.abs(Ri - ref.reshape(3, 3)).max() <= 20 * EPS
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max()
    assert err <= 30 * EPS and np.all(np.abs(np.linalg.det(R) - 1) <= 30 * EPS)


def test_rotvec_to_mat_is_the_axis_angle_rotation(rng):
    """exp([v]×) against MuJoCo's matrix of the quaternion (cos(a/2), sin(a/2)·v/a): both unit scale,
    ≤ 20 roundings each: 40 eps; and it rotates v onto itself (the axis is fixed)."""
    v = rng.normal(size=(500, 3)) * rng.uniform(0.01, 3.0, (500, 1))
    E = so3.rotvec_to_mat(v)
    for vi, Ei in zip(v, E, strict=True):
        a = math.sqrt(vi @ vi)
        quat = np.concatenate([[math.cos(a / 2)], math.sin(a / 2) * vi / a])
        ref = np.zeros(9)
        mujoco.mju_quat2Mat(ref, quat)
        assert np.abs(Ei - ref.reshape(3, 3)).max() <= 40 * EPS
        assert np.abs(Ei @ vi - vi).max() <= 40 * EPS * max(1.0, a)


def test_euler_angles_rebuild_the_matrix(rng):
    """Rz(ψ)·Ry(θ)·Rx(φ) of the principal angles is R again (away from the ±90° pitch singularity,
    where atan2 of two small entries loses the digits): ≤ 30 roundings of unit terms."""
    R = _rotations(rng, 2000)
    keep = np.abs(R[:, 2, 0]) < 0.99
    roll, pitch, yaw = so3.euler_zyx(R[keep]).T
    c, s = np.cos, np.sin
    rebuilt = np.empty((keep.sum(), 3, 3))
    rebuilt[:, 0] = np.stack([c(yaw) * c(pitch), c(yaw) * s(pitch) * s(roll) - s(yaw) * c(roll),
                              c(yaw) * s(pitch) * c(roll) + s(yaw) * s(roll)], -1)
    rebuilt[:, 1] = np.stack([s(yaw) * c(pitch), s(yaw) * s(pitch) * s(roll) + c(yaw) * c(roll),
                              s(yaw) * s(pitch) * c(roll) - c(yaw) * s(roll)], -1)
    rebuilt[:, 2] = np.stack([-s(pitch), c(pitch) * s(roll), c(pitch) * c(roll)], -1)
    assert np.abs(rebuilt - R[keep]).max() <= 300 * EPS   # 1/√(1 − 0.99²) ≈ 7 amplifies the asin


def test_the_reference_simulator_keeps_its_own_rotations():
    """aerobat_mj.reference has its own reference/so3.py on purpose: importing (and running) it loads
    neither this module nor MuJoCo (a fresh interpreter)."""
    import subprocess
    import sys

    code = ("import sys, aerobat_mj.reference, aerobat_mj.reference.simulate\n"
            "print([m for m in ('aerobat_mj.so3', 'aerobat_mj.trajectory', 'mujoco') if m in sys.modules])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout

"""The joint-acceleration constraint: eq. accel_constraint and lagrangian_multiplier."""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest
from _states import random_data, roundoff

from aerobat_mj import aero
from aerobat_mj.constraint import (
    ClosedLoopTarget,
    ExactConstraint,
    effective_inertia,
    inert_actuators,
    lagrange_multiplier,
    pd_command,
    pd_gains,
    set_pd_gains,
)
from aerobat_mj.gait import FlappingGait


def _state(model, index, rng):
    d = random_data(model, index, rng, joint_range=2.0, speed=5.0, forward=False)
    d.time = rng.uniform(0, 1)
    return d


def test_lambda_matches_paper_formula_and_motion(model, index, rng):
    """The hook's λ equals eq. lagrangian_multiplier and produces J_c·q̈ = θ̈_c."""
    m = inert_actuators(model)
    g = FlappingGait.paper()
    hook_a = aero.AeroForce(m)
    hook_c = ExactConstraint(m, g)
    for _ in range(20):
        d = _state(m, index, rng)
        with aero.control_callback(hook_a, hook_c):
            mujoco.mj_forward(m, d)
        # the joints accelerate exactly as commanded
        np.testing.assert_allclose(d.qacc[index.dof_adr], g(d.time)[2], rtol=1e-9, atol=1e-6)
        # the paper's form with dense inverses (sign-corrected)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        f = hook_c.generalized_force(m, d)
        lam = lagrange_multiplier(M, f, g(d.time)[2], index.dof_adr)
        # Schur/Cholesky kernel against the dense-inverse form: both ≤ 4·nv·eps·κ(M) of the largest torque
        np.testing.assert_allclose(hook_c.lam, lam, rtol=0,
                                   atol=roundoff(4 * m.nv * np.linalg.cond(M), np.abs(lam).max() + np.abs(f).max()))
        # λ is the torque that the motion implies: M q̈ − f at the joints, 0 at the free dofs
        implied = M @ d.qacc - f
        np.testing.assert_allclose(implied[index.dof_adr], hook_c.lam, rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(implied[index.free_dof], 0.0, atol=1e-10)


def _joint_acceleration_under(m, d, index, lam):
    """MuJoCo's own forward dynamics with λ applied at the hinges: q̈ at the hinges, rad/s²."""
    d.qfrc_applied[:] = 0.0
    d.qfrc_applied[index.dof_adr] = lam
    mujoco.mj_forward(m, d)
    return d.qacc[index.dof_adr].copy()


def test_paper_printed_sign_tracks_minus_theta_ddot(model, index, rng):
    """With the paper's printed sign, the joints would follow −θ̈_c (why we correct it).

    λ from the printed formula (written out here) and from :func:`lagrange_multiplier` are applied as
    torques and MuJoCo's forward dynamics (its own sparse M solve, not numpy's) says how the joints move.
    """
    m = inert_actuators(model)
    d = _state(m, index, rng)
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    f = d.qfrc_passive - d.qfrc_bias          # u − h; no aero, inert actuators
    thdd = 100.0 * rng.normal(size=8)         # rad/s², the size of the gait's θ̈
    Minv = np.linalg.inv(M)
    A = Minv[np.ix_(index.dof_adr, index.dof_adr)]
    # the paper's eq. lagrangian_multiplier as printed: λ = (J_c M⁻¹ J_cᵀ)⁻¹ (J_c M⁻¹ (h − u) − θ̈_c)
    lam_printed = np.linalg.solve(A, Minv[index.dof_adr] @ (-f) - thdd)
    # error model: two solves with M (numpy's dense inverse, MuJoCo's factorisation), each backward stable,
    # ≤ 4·nv·eps·κ(M) relative to the accelerations involved (|θ̈_c| and the free |M⁻¹(u − h)|)
    scale = np.abs(thdd).max() + np.abs(Minv @ f).max()
    tol = roundoff(4 * m.nv * np.linalg.cond(M), scale)
    printed = _joint_acceleration_under(m, d, index, lam_printed)
    np.testing.assert_allclose(printed, -thdd, rtol=0, atol=tol)
    corrected = _joint_acceleration_under(m, d, index, lagrange_multiplier(M, f, thdd, index.dof_adr))
    np.testing.assert_allclose(corrected, thdd, rtol=0, atol=tol)
    # and the two differ by far more than the tolerance: the sign matters
    assert np.abs(printed - corrected).min() > 1e3 * tol


def test_inert_actuators_exert_nothing(model, index, rng):
    m = inert_actuators(model)
    assert model.actuator_gainprm[0, 0] > 0  # the original is untouched
    d = _state(m, index, rng)
    d.ctrl[:] = rng.normal(size=m.nu)
    mujoco.mj_forward(m, d)
    assert np.all(d.qfrc_actuator == 0)  # exact: zero gains and biases multiply to exact zeros


def test_closed_loop_target():
    g = FlappingGait.paper()
    c = ClosedLoopTarget(g, kp=120, kd=120)
    th, thd, thdd = g(0.3)
    np.testing.assert_allclose(c.acceleration(0.3, th, thd), thdd)
    lit = ClosedLoopTarget(g, feedforward=False)
    np.testing.assert_allclose(lit.acceleration(0.3, th + 0.1, thd), -12.0 * np.ones(8))
    with pytest.raises(ValueError, match="kp"):
        ClosedLoopTarget(g, kp=-1)


def test_pd_gains_from_effective_inertia(model, index):
    kp, kv, inertia = pd_gains(model, bandwidth_hz=100.0, damping_ratio=1.0)
    w = 2 * np.pi * 100.0
    # kp = I·ω², kv = 2ζ·I·ω: 2 roundings each
    np.testing.assert_allclose(kp, inertia * w * w, rtol=roundoff(4, 1.0), atol=0)
    np.testing.assert_allclose(kv, 2 * inertia * w, rtol=roundoff(4, 1.0), atol=0)
    # The physical meaning of I_j: the torque that accelerates hinge j at 1 rad/s² from rest while the torso
    # floats and the other hinges are held (θ̈ = e_j).  The exact-constraint hook computes that torque by its
    # own compiled Schur-complement Cholesky solve; MuJoCo then confirms the motion.  A "limp" inertia
    # 1/(M⁻¹)_jj (the other hinges free), 2–100× smaller, fails this.
    m = inert_actuators(model)
    m.opt.gravity[:] = 0.0
    d0 = mujoco.MjData(m)
    d0.qpos[:] = m.qpos0
    index.set_joints(d0.qpos, FlappingGait.paper().mean.tolist() * 2)
    for j in range(8):
        e_j = np.eye(8)[j]

        class UnitAcceleration:
            def __call__(self, t, e=e_j):
                return np.zeros(8), np.zeros(8), e

        hook = ExactConstraint(m, UnitAcceleration())
        d = copy.copy(d0)
        with aero.control_callback(hook):
            mujoco.mj_forward(m, d)
        # 6×6 Cholesky + 8-term rows: ≤ 4·14 roundings, times κ of M (≤ 1e6 here), of the torques involved
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        tol = roundoff(4 * m.nv * np.linalg.cond(M), np.abs(hook.lam).max())
        assert abs(hook.lam[j] - inertia[j]) <= tol, (j, hook.lam[j], inertia[j])
        np.testing.assert_allclose(d.qacc[index.dof_adr], e_j, rtol=0, atol=roundoff(4 * m.nv * np.linalg.cond(M), 1))
    # left/right symmetric, feathering far lighter than the elbow (about the span axis)
    np.testing.assert_allclose(kp[:4], kp[4:], rtol=1e-10)
    assert inertia[3] < inertia[2] / 50
    # effective inertia is the diagonal of Λ = (J M⁻¹ Jᵀ)⁻¹
    d = mujoco.MjData(model)
    d.qpos[:] = model.qpos0
    index.set_joints(d.qpos, FlappingGait.paper().mean.tolist() * 2)
    mujoco.mj_fwdPosition(model, d)
    # the same pose through the same code: the same operations, bit for bit
    np.testing.assert_array_equal(effective_inertia(model, d), inertia)
    with pytest.raises(ValueError, match="bandwidth"):
        pd_gains(model, bandwidth_hz=0)


def test_pd_command_is_servo_law(model, index, rng):
    """ctrl = θ_r + (kv/kp)θ̇_r + (I/kp)θ̈_r gives torque kp(θ_r−θ) + kv(θ̇_r−θ̇) + Iθ̈_r."""
    m = copy.copy(model)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL  # as every package run: no ctrlrange clip
    kp, kv, inertia = pd_gains(m)
    set_pd_gains(m, kp, kv)
    d = _state(m, index, rng)
    th_r, thd_r, thdd_r = rng.normal(size=(3, 8))
    d.ctrl[index.actuator_id] = pd_command(th_r, thd_r, thdd_r, kp, kv, inertia)
    mujoco.mj_forward(m, d)
    th, thd = index.joints(d.qpos), index.joint_rates(d.qvel)
    expected = kp * (th_r - th) + kv * (thd_r - thd) + inertia * thdd_r
    # ctrl's 3 terms, then MuJoCo's gain·ctrl + bias: ≤ 12 roundings of terms ≤ kp·|ctrl| + kp·|θ| + kv·|θ̇|
    scale = kp * (np.abs(d.ctrl[index.actuator_id]) + np.abs(th)) + kv * np.abs(thd) + inertia * np.abs(thdd_r)
    assert np.all(np.abs(d.actuator_force[index.actuator_id] - expected) <= roundoff(12, scale))

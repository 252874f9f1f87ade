"""The joint-acceleration constraint: eq. accel_constraint and lagrangian_multiplier."""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest
from _states import random_data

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
        np.testing.assert_allclose(hook_c.lam, lam, rtol=1e-8, atol=1e-12 * np.abs(lam).max())
        # λ is the torque that the motion implies: M q̈ − f at the joints, 0 at the free dofs
        implied = M @ d.qacc - f
        np.testing.assert_allclose(implied[index.dof_adr], hook_c.lam, rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(implied[index.free_dof], 0.0, atol=1e-10)


def test_paper_printed_sign_tracks_minus_theta_ddot(model, index, rng):
    """With the paper's printed sign, the joints would follow −θ̈_c (why we correct it)."""
    m = inert_actuators(model)
    d = _state(m, index, rng)
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    f = d.qfrc_passive - d.qfrc_bias
    thdd = rng.normal(size=8)
    Minv = np.linalg.inv(M)
    A = Minv[np.ix_(index.dof_adr, index.dof_adr)]
    lam_printed = np.linalg.solve(A, Minv[index.dof_adr] @ (-f) - thdd)
    tau = np.zeros(m.nv)
    tau[index.dof_adr] = lam_printed
    qacc = Minv @ (f + tau)
    np.testing.assert_allclose(qacc[index.dof_adr], -thdd, atol=1e-8)


def test_inert_actuators_exert_nothing(model, index, rng):
    m = inert_actuators(model)
    assert model.actuator_gainprm[0, 0] > 0  # the original is untouched
    d = _state(m, index, rng)
    d.ctrl[:] = rng.normal(size=m.nu)
    mujoco.mj_forward(m, d)
    assert np.all(d.qfrc_actuator == 0)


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
    np.testing.assert_allclose(kp, inertia * w * w)
    np.testing.assert_allclose(kv, 2 * inertia * w)
    # left/right symmetric, feathering far lighter than the elbow (about the span axis)
    np.testing.assert_allclose(kp[:4], kp[4:], rtol=1e-10)
    assert inertia[3] < inertia[2] / 50
    # effective inertia is the diagonal of Λ = (J M⁻¹ Jᵀ)⁻¹
    d = mujoco.MjData(model)
    d.qpos[:] = model.qpos0
    index.set_joints(d.qpos, FlappingGait.paper().mean.tolist() * 2)
    mujoco.mj_fwdPosition(model, d)
    np.testing.assert_allclose(effective_inertia(model, d), inertia, rtol=1e-12)
    with pytest.raises(ValueError, match="bandwidth"):
        pd_gains(model, bandwidth_hz=0)


def test_model_file_gains_are_the_documented_ones(model):
    """The servo gains in aerobat.xml are pd_gains() at the default bandwidth (scripts/update_model_gains.py)."""
    kp, kv, _ = pd_gains(model)
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], kp, rtol=1e-4)
    np.testing.assert_allclose(-model.actuator_biasprm[:, 2], kv, rtol=1e-4)
    np.testing.assert_allclose(model.actuator_biasprm[:, 1], -model.actuator_gainprm[:, 0])


def test_pd_command_is_servo_law(model, index, rng):
    """ctrl = θ_r + (kv/kp)θ̇_r + (I/kp)θ̈_r gives torque kp(θ_r−θ) + kv(θ̇_r−θ̇) + Iθ̈_r."""
    m = copy.copy(model)
    kp, kv, inertia = pd_gains(m)
    set_pd_gains(m, kp, kv)
    d = _state(m, index, rng)
    th_r, thd_r, thdd_r = rng.normal(size=(3, 8))
    d.ctrl[index.actuator_id] = pd_command(th_r, thd_r, thdd_r, kp, kv, inertia)
    mujoco.mj_forward(m, d)
    th, thd = index.joints(d.qpos), index.joint_rates(d.qvel)
    expected = kp * (th_r - th) + kv * (thd_r - thd) + inertia * thdd_r
    np.testing.assert_allclose(d.actuator_force[index.actuator_id], expected, rtol=1e-9, atol=1e-12)

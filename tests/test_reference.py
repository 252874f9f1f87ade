"""The independent SO(3) reference simulator against MuJoCo, against closed forms, and against itself.

MuJoCo appears only here, to map states into the MJCF model: the reference
package itself never imports it (checked statically below).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
from _states import roundoff

from aerobat_mj import aero as mj_aero
from aerobat_mj import reference as ref
from aerobat_mj.gait import FlappingGait
from aerobat_mj.model import load_model
from aerobat_mj.params import PAPER
from aerobat_mj.trajectory import quat_to_mat

G = PAPER.gravity
EZ = np.array([0.0, 0.0, 1.0])

# Round-off model of the comparisons below (see _states.roundoff: roundings × eps × the largest term).
KIN_OPS = 64
"""A body pose is a chain of ≤ 3 rotations from the torso (each a quaternion or Rodrigues rotation,
≈ 10 roundings, then a 3-term mat-vec and an add): ≈ 30 roundings per implementation, 2 implementations."""
N_ROWS = 30
"""Rows of the stacked body Jacobian G (5 bodies × [linear, angular]): M = Gᵀ W G sums 30 products."""


# ----------------------------------------------------------------------------
# state mapping between the reference (paper order) and MuJoCo (tree order)
# ----------------------------------------------------------------------------

def paper_to_mj(index) -> np.ndarray:
    """perm with qvel[perm] = q_d: MuJoCo's free joint is [ṗ_B, ω_B^B], then hinges in tree order."""
    return np.concatenate([[3, 4, 5, 0, 1, 2], index.dof_adr])


def random_state(rng, scale=3.0):
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    p = rng.normal(size=3)
    theta = rng.uniform(-np.pi, np.pi, size=8)
    qd = scale * rng.normal(size=14)
    return quat, p, theta, qd


def load_mj(model, index, d, quat, p, theta, qd):
    perm = paper_to_mj(index)
    d.qpos[:] = model.qpos0
    d.qpos[0:3], d.qpos[3:7] = p, quat
    index.set_joints(d.qpos, theta)
    qvel = np.zeros(model.nv)
    qvel[perm] = qd
    d.qvel[:] = qvel
    d.xfrc_applied[:] = 0.0
    mujoco.mj_forward(model, d)
    return ref.pack_q(quat_to_mat(quat), p, theta)


STRIP_REL = 1e-12
"""Relative agreement of two strip-sum codings (n_strips × ~40 roundings, see its uses); a wrong
strip point, area or angle is ≥ 1e-3 relative."""


MODEL_REL = 1e-10
"""Agreement of MuJoCo's recursive algorithms with the reference's Jacobian assembly (M, h, Π, aero).
Round-off: both are backward stable, ≤ ~100 roundings of terms no larger than the result's maximum,
≈ 2e-14; 1e-10 leaves a 5000× margin for cancellation, while a wrong inertia, lever or axis is ≥ 1e-6."""


def rel_err(a, b):
    return np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(np.max(np.abs(b)), 1e-300)


# ----------------------------------------------------------------------------
# M, h, kinematics and momenta against MuJoCo
# ----------------------------------------------------------------------------

def test_mass_matrix_and_bias_match_mujoco(model, index, rng):
    d = mujoco.MjData(model)
    perm = paper_to_mj(index)
    M_mj = np.zeros((model.nv, model.nv))
    worst_M = worst_h = 0.0
    for _ in range(100):
        quat, p, theta, qd = random_state(rng)
        q = load_mj(model, index, d, quat, p, theta, qd)
        mujoco.mj_fullM(model, d, M_mj)
        M_ref = ref.mass_matrix(q)
        h_ref = ref.bias(q, qd)
        worst_M = max(worst_M, rel_err(M_ref, M_mj[np.ix_(perm, perm)]))
        worst_h = max(worst_h, rel_err(h_ref, d.qfrc_bias[perm]))
        # M = Gᵀ W G: M_ij and M_ji sum the same 30 products rounded in different orders; by
        # Cauchy–Schwarz each product sum is ≤ sqrt(M_ii M_jj), so |M_ij − M_ji| ≤ 2·30·eps·sqrt(M_ii M_jj)
        dM = np.sqrt(np.outer(np.diag(M_ref), np.diag(M_ref)))
        assert np.all(np.abs(M_ref - M_ref.T) <= roundoff(2 * N_ROWS, 1.0) * dM)
    assert worst_M < MODEL_REL, worst_M
    assert worst_h < MODEL_REL, worst_h


def test_bias_without_gravity_matches_mujoco(index, rng):
    m0 = load_model()
    m0.opt.gravity[:] = 0.0
    d = mujoco.MjData(m0)
    perm = paper_to_mj(index)
    for _ in range(10):
        quat, p, theta, qd = random_state(rng)
        q = load_mj(m0, index, d, quat, p, theta, qd)
        assert rel_err(ref.bias(q, qd, gravity=False), d.qfrc_bias[perm]) < MODEL_REL
    # and the gravity part alone is the generalized weight
    q = ref.pack_q(np.eye(3), [0, 0, 1], np.zeros(8))
    h0 = ref.bias(q, np.zeros(14))
    # Σ m_F g over 5 bodies against (Σ m_F)·g: ≤ 2·5 roundings of non-negative terms, relative
    np.testing.assert_allclose(h0[3:6], [0, 0, PAPER.total_mass * G], rtol=roundoff(10, 1.0), atol=0)


def test_kinematics_energy_and_momenta_match_mujoco(model, index, rng):
    d = mujoco.MjData(model)
    sens = model.sensor("angular_momentum").adr[0]
    for _ in range(30):
        quat, p, theta, qd = random_state(rng)
        q = load_mj(model, index, d, quat, p, theta, qd)
        kin = ref.kinematics(q)
        # positions: KIN_OPS roundings of terms ≤ |p_B| + 0.25 m (torso offset plus the arm and wing)
        tol_x, tol_r = roundoff(KIN_OPS, np.abs(p).max() + 0.25), roundoff(KIN_OPS, 1.0)
        for i, name in enumerate(ref.BODIES):
            b = index.body[name]
            np.testing.assert_allclose(kin.com[i], d.xipos[b], rtol=0, atol=tol_x)
            np.testing.assert_allclose(kin.rotation[i], d.xmat[b].reshape(3, 3), rtol=0, atol=tol_r)
        for k, side in enumerate(ref.SIDES):
            np.testing.assert_allclose(kin.elbow[k], d.xpos[index.body[f"wing_{side}"]], rtol=0, atol=tol_x)
            np.testing.assert_allclose(kin.shoulder[k], d.xpos[index.body[f"arm_{side}"]], rtol=0, atol=tol_x)
        M = ref.mass_matrix(q)
        T = ref.kinetic_energy(q, qd)
        # T from body velocities against ½ q_dᵀ M q_d: M's 30-term sums, a 14-term mat-vec and a 14-term dot,
        # of terms ≤ ½|q_d|ᵀ|M||q_d|
        assert abs(T - 0.5 * qd @ M @ qd) <= roundoff(2 * (N_ROWS + 28), 0.5 * np.abs(qd) @ np.abs(M) @ np.abs(qd))
        Pi = ref.angular_momentum(q, qd)
        assert rel_err(Pi, d.sensordata[sens:sens + 3]) < MODEL_REL
        root = index.body["torso"]
        np.testing.assert_allclose(ref.center_of_mass(q), d.subtree_com[root], rtol=0, atol=tol_x)
        assert rel_err(ref.com_velocity(q, qd), d.subtree_linvel[root]) < MODEL_REL
        U = ref.potential_energy(q)
        # Σ m_F g z_F: z_F can cancel, so the scale is the weight times the largest height
        np.testing.assert_allclose(U, PAPER.total_mass * G * d.subtree_com[root][2], rtol=0,
                                   atol=roundoff(KIN_OPS + 10, PAPER.total_mass * G * (np.abs(p).max() + 0.25)))
        # the first six rows of M q_d are the body-frame angular momentum about p_B and P
        gm = M[0:6] @ qd
        P = ref.linear_momentum(q, qd)
        c = ref.center_of_mass(q)
        L_pB = Pi + np.cross(c - p, P)
        # row by row: the terms of each momentum component are the |M_ij q_dj| (and the lever |c − p| ≤ 0.25 m
        # times the linear ones for L_pB); the components can cancel to ~0, so the bound is not relative
        s = np.abs(M[0:6]) @ np.abs(qd)
        assert np.all(np.abs(gm[3:6] - P) <= roundoff(N_ROWS + KIN_OPS, s[3:6]))
        L_scale = s[0:3].max() + 0.25 * s[3:6].max()
        assert np.all(np.abs(gm[0:3] - quat_to_mat(quat).T @ L_pB) <= roundoff(N_ROWS + 2 * KIN_OPS, L_scale))


def test_jacobians_are_consistent(rng):
    """point_jacobian, body_jacobians and body_velocities describe the same motion."""
    for _ in range(5):
        quat, p, theta, qd = random_state(rng)
        q = ref.pack_q(quat_to_mat(quat), p, theta)
        Jl, Jw = ref.body_jacobians(q)
        Jb = ref.body_jacobians(q, frame="body")[1]
        rot, com = ref.body_poses(q)
        w, v = ref.body_velocities(q, qd)
        # velocities: a 14-term mat-vec of terms ≤ |J||q_d| plus the KIN_OPS of forming J itself
        v_scale = np.abs(Jl).max() * np.abs(qd).sum()
        np.testing.assert_allclose(v, Jl @ qd, rtol=0, atol=roundoff(KIN_OPS + 28, v_scale))
        np.testing.assert_allclose(np.einsum("bji,bj->bi", rot, w), Jb @ qd, rtol=0,
                                   atol=roundoff(KIN_OPS + 28 + 6, np.abs(Jb).max() * np.abs(qd).sum()))
        # Jacobian entries: levers x − o ≤ 0.25 m formed from positions of size |p_B|, and unit axes
        tol_j = roundoff(KIN_OPS, np.abs(p).max() + 1.0)
        np.testing.assert_allclose(ref.point_jacobian(q, "wing_left", PAPER.l3), Jl[2], rtol=0, atol=tol_j)
        np.testing.assert_allclose(ref.point_jacobian(q, "arm_right", PAPER.l2 / 2), Jl[3], rtol=0, atol=tol_j)
        np.testing.assert_allclose(ref.point_jacobian(q, "torso", np.zeros(3)), Jl[0], rtol=0, atol=tol_j)
        # velocity of a point by finite differences of the kinematics along the flow
        R, p0, th = ref.unpack_q(q)
        eps = 1e-6
        pts = []
        for e in (eps, -eps):
            qe = ref.pack_q(R @ ref.so3_exp(e * qd[0:3]), p0 + e * qd[3:6], th + e * qd[6:])
            pts.append(ref.body_poses(qe)[1])
        np.testing.assert_allclose((pts[0] - pts[1]) / (2 * eps), v, rtol=1e-7, atol=1e-8)


def _euler_poincare_bias(q, qd, eps=1e-5):
    """h of eq. eom_hamiltonian / eom_euler_lagrangian by central differences of L = T − U.

    ω rows: d/dt(∂L/∂ω) + ω × ∂L/∂ω − D_R L (D_R L·η = d/dε L(R exp(εη)), the
    paper's Σ r_Bj × ∂L/∂r_Bj term); p and θ rows: d/dt(∂L/∂q̇) − ∂L/∂q.
    d/dt(∂L/∂q_d) at q̇_d = 0 is Ṁ q_d, Ṁ differenced along the flow.
    """
    R, p, th = ref.unpack_q(q)
    w, pd, thd = qd[0:3], qd[3:6], qd[6:]

    def moved(e, dR=None, dp=None, dth=None):
        Rn = R @ ref.so3_exp(e * (w if dR is None else dR))
        return ref.pack_q(Rn, p + e * (pd if dp is None else dp), th + e * (thd if dth is None else dth))

    Mdot = (ref.mass_matrix(moved(eps)) - ref.mass_matrix(moved(-eps))) / (2 * eps)
    h = Mdot @ qd
    h[0:3] += np.cross(w, (ref.mass_matrix(q) @ qd)[0:3])

    def lag(qq):
        return ref.kinetic_energy(qq, qd) - ref.potential_energy(qq)

    zero3, zero8 = np.zeros(3), np.zeros(8)
    for j in range(14):
        e_j = np.zeros(14)
        e_j[j] = 1.0
        args = dict(dR=e_j[0:3], dp=e_j[3:6], dth=e_j[6:])
        if j < 3:
            args.update(dp=zero3, dth=zero8)
        elif j < 6:
            args.update(dR=zero3, dth=zero8)
        else:
            args.update(dR=zero3, dp=zero3)
        h[j] -= (lag(moved(eps, **args)) - lag(moved(-eps, **args))) / (2 * eps)
    return h


def test_bias_equals_euler_poincare_form(rng):
    """The projected Newton–Euler h equals the paper's SO(3) Euler–Lagrange form (independent derivation)."""
    for _ in range(4):
        quat, p, theta, qd = random_state(rng)
        q = ref.pack_q(quat_to_mat(quat), p, theta)
        assert rel_err(ref.bias(q, qd), _euler_poincare_bias(q, qd)) < 1e-6


# ----------------------------------------------------------------------------
# aerodynamics
# ----------------------------------------------------------------------------

@pytest.mark.parametrize("reading", ["quasi-steady", "paper"])
def test_wing_wrench_matches_aero_module(reading, rng):
    for _ in range(40):
        R = ref.so3_exp(rng.normal(size=3) * 2)
        o, v, w = rng.normal(size=3), 3 * rng.normal(size=3), 30 * rng.normal(size=3)
        wind = rng.normal(size=3)
        n = int(rng.integers(1, 24))
        for side in ("left", "right"):
            f0, t0 = mj_aero.wing_wrench(R, o, v, w, side, wind=wind, model=reading, n_strips=n)
            f1, t1 = ref.strip_wrench(R, o, v, w, side, wind=wind, model=reading, n_strips=n)
            # two codings of the same strip sum: ≤ 24 strips × ~40 roundings each ≈ 1e3·eps of the largest
        # strip term; the 1e-12 bound (4500·eps) leaves a factor 4 for strips partly cancelling the total
        assert rel_err(f1, f0) < STRIP_REL and rel_err(t1, t0) < STRIP_REL


@pytest.mark.parametrize("reading", ["quasi-steady", "paper"])
def test_aero_generalized_force_matches_mujoco(model, index, rng, reading):
    """Σ_k J_kᵀ F_k of the reference equals MuJoCo's Jᵀ of the AeroForce xfrc_applied."""
    d = mujoco.MjData(model)
    perm = paper_to_mj(index)
    wind = np.array([-2.0, 0.3, 0.1])
    for _ in range(20):
        quat, p, theta, qd = random_state(rng)
        q = load_mj(model, index, d, quat, p, theta, qd)
        hook = mj_aero.AeroForce(model, wind=wind, aero_model=reading, n_strips=16)
        hook(model, d)
        qf = np.zeros(model.nv)
        for b in hook.body_ids:
            mujoco.mj_applyFT(model, d, d.xfrc_applied[b, 0:3].copy(), d.xfrc_applied[b, 3:6].copy(),
                              d.xipos[b].copy(), int(b), qf)
        Q = ref.aero_generalized_force(q, qd, wind, reading, 16)
        assert rel_err(Q, qf[perm]) < MODEL_REL
        f, t = ref.wing_wrenches(q, qd, wind, reading, 16)
        assert rel_err(f, hook.force) < STRIP_REL and rel_err(t, hook.torque) < STRIP_REL
        # the three routes to the generalized force agree
        Qs = ref.aero_generalized_force(q, qd, wind, reading, 16, method="strips")
        Qb = ref.aero_input_matrix(q) @ ref.aero_input(q, qd, wind, reading, 16)
        assert rel_err(Qs, Q) < STRIP_REL and rel_err(Qb, Q) < STRIP_REL


def test_quasi_steady_aero_does_no_positive_work(rng):
    """With no wind the quasi-steady strips only dissipate: u_aᵀ q_d ≤ 0."""
    for _ in range(30):
        quat, p, theta, qd = random_state(rng)
        q = ref.pack_q(quat_to_mat(quat), p, theta)
        # each strip's power F_k·v_k ≤ 0 exactly; Q·q_d regroups it with round-off ≤ (30 + 14)·eps·Σ|Q_i q_di|
        Q = ref.aero_generalized_force(q, qd, np.zeros(3))
        assert Q @ qd <= roundoff(N_ROWS + 14, np.abs(Q) @ np.abs(qd))


# ----------------------------------------------------------------------------
# simulation: invariants and closed forms
# ----------------------------------------------------------------------------

SO3_OPS_PER_STEP = 16
"""R_{n+1} = R_n·exp(S(ξ)): a Rodrigues exponential (≈ 10 roundings) and a 3-term mat-mat product
(≈ 5), each adding ≤ eps to ‖RᵀR − I‖."""


def so3_bound(n_steps: int) -> float:
    """Worst-case ‖RᵀR − I‖ after n RKMK4 steps: linear growth of the per-step round-off."""
    return roundoff(SO3_OPS_PER_STEP * (n_steps + 1), 1.0)


def _series(tr, fn):
    return np.array([fn(tr.q(i), tr.qd(i)) for i in range(len(tr))])


def test_locked_rigid_body_conserves_energy_and_momenta(rng):
    init = dict(R=ref.so3_exp(rng.normal(size=3)), p=[0, 0, 1], theta=rng.uniform(-1, 1, 8),
                omega_body=[3.0, -2.0, 5.0], pdot=[0.1, 0.2, -0.3], theta_dot=np.zeros(8))
    tr = ref.simulate_reference(None, 0.2, aero=None, gravity=False, constraint="locked", initial=init)
    assert len(tr) == 1001
    E = _series(tr, ref.kinetic_energy)
    P = _series(tr, ref.linear_momentum)
    Pi = tr.angular_momentum
    assert np.max(np.abs(E - E[0])) < 1e-9 * E[0]
    assert np.max(np.abs(Pi - Pi[0])) < 1e-9 * np.max(np.abs(Pi[0]))
    assert np.max(np.abs(P - P[0])) < 1e-9 * np.max(np.abs(P[0]))
    # bit identity: locked joints have θ̇ = θ̈ = 0 exactly, so every RK4 increment of θ is an exact 0
    np.testing.assert_array_equal(tr.theta, np.broadcast_to(init["theta"], tr.theta.shape))
    assert tr.so3_error.max() < so3_bound(len(tr) - 1)


def test_flapping_conserves_angular_momentum_falling_cat():
    """Internal joint torques cannot change Π about the CoM; the torso still reorients."""
    gait = FlappingGait.paper()
    init = ref.initial_state(gait)
    init["omega_body"] = init["omega_body"] + [2.0, 0.0, 1.0]      # add a roll/yaw spin: Π ≠ 0
    out = {}
    for h in (4e-4, 2e-4):
        tr = ref.simulate_reference(gait, 0.1, timestep=h, aero=None, gravity=False, initial=init)
        Pi0 = tr.angular_momentum[0]
        assert np.linalg.norm(Pi0) > 5e-4
        out[h] = (np.max(np.abs(tr.angular_momentum - Pi0)), np.max(np.abs(tr.com_vel - tr.com_vel[0])),
                  np.max(np.abs(tr.theta - gait(tr.time)[0])))
    drift_pi, drift_v, drift_th = out[2e-4]
    # the joints follow the gait: θ integrates the exact θ̈_c(t), so the error is RK4 quadrature error
    # (a wrong λ, which leaves θ̈ ≠ θ̈_c, gives errors of order θ̈·t² ≈ rad)
    assert drift_th < 1e-8
    assert drift_pi < 1e-6 * np.linalg.norm(Pi0) and drift_v < 1e-6
    # ... and all three drifts are RK4 truncation error: halving h divides them by ~2⁴ (> 10 allows for the
    # next-order term; a first- or second-order error source would give 2 or 4)
    assert out[4e-4][0] / drift_pi > 10 and out[4e-4][1] / drift_v > 10 and out[4e-4][2] / drift_th > 10
    # from the momentum-consistent default start Π stays ≈ 0 while the torso pitches
    tr = ref.simulate_reference(gait, 0.1, aero=None, gravity=False)
    # Π(0) = 0 and v_CoM(0) = 0 come from a 6×6 solve of the torso rows of M q_d: the residual is round-off
    # of the terms |M_ij q_dj| (the wings' momenta), ≤ 4·14 roundings (solve + mat-vec), plus the lever
    # |c − p_B| ≤ 0.25 m that moves the linear terms into Π
    s = np.abs(ref.mass_matrix(tr.q(0))[0:6]) @ np.abs(tr.qd(0))
    assert np.max(np.abs(tr.angular_momentum[0])) <= roundoff(4 * 14 + KIN_OPS, s[0:3].max() + 0.25 * s[3:6].max())
    assert np.max(np.abs(tr.com_vel[0])) <= roundoff(4 * 14 + KIN_OPS, s[3:6].max() / PAPER.total_mass)
    # then Π stays 0 up to RK4 truncation: relative to the wing momentum scale s, the falling-cat drift
    # above (≤ 1e-6 relative at this step, and of RK4 order) bounds it
    assert np.max(np.abs(tr.angular_momentum)) < 1e-6 * s[0:3].max()
    assert np.max(np.abs(tr.omega_body[:, 1])) > 10.0


def _parabola_errors(tr) -> np.ndarray:
    """Largest deviation of (v_CoM, p_CoM, Π) from the free-fall parabola (m/s, m, kg·m²/s)."""
    t = tr.time[:, None]
    return np.array([np.max(np.abs(tr.com_vel + G * t * EZ)),
                     np.max(np.abs(tr.com_pos - tr.com_pos[0] + 0.5 * G * t**2 * EZ)),
                     np.max(np.abs(tr.angular_momentum))])


def test_free_fall_is_exactly_parabolic():
    """Gravity only: the CoM falls with exactly g whatever the wings do, and Π is unchanged."""
    gait = FlappingGait.paper()
    errs = {h: _parabola_errors(ref.simulate_reference(gait, 0.2, timestep=h, aero=None, gravity=True))
            for h in (4e-4, 2e-4)}
    # Flapping: the only deviation is the RK4 truncation of the joint motion, which is 4th order: halving h
    # must divide each error by ≈ 16 (> 8 allows the next-order term).  A gravity force or moment that does
    # not cancel exactly (wrong lever, wrong mass) gives an error that does not shrink with h.
    assert np.all(errs[4e-4] / errs[2e-4] > 8), errs
    assert np.all(errs[2e-4] < [1e-6, 1e-7, 1e-9]), errs     # and it is small: ≤ 1 µm/s, 0.1 µm
    # Locked joints at rest: a non-rotating rigid body.  RK4 integrates its quadratic fall exactly, so only
    # round-off is left: per step the RK4 update adds 4 stage increments to v (size ≤ g·T) and to p (size
    # ≤ |p|), each rounding once, and the CoM average adds 2·5 roundings at the end.
    tr = ref.simulate_reference(gait, 0.2, aero=None, gravity=True, constraint="locked", initial="rest")
    n = len(tr) - 1
    t = tr.time[:, None]
    np.testing.assert_allclose(tr.com_vel, -G * t * EZ, rtol=0, atol=roundoff(4 * n + 10, G * tr.time[-1]))
    np.testing.assert_allclose(tr.com_pos, tr.com_pos[0] - 0.5 * G * t**2 * EZ, rtol=0,
                               atol=roundoff(4 * n + 10, np.abs(tr.com_pos).max()))
    # ω_B stays 0 in exact arithmetic: gravity's moments about p_B (the wings' weights, ≈ m_w g × 0.2 m) are
    # cancelled by the torso's fall through M_ωp·p̈.  In floating point, each stage's ω̇ carries the round-off
    # of a backward-stable 6×6 solve M₁₁ a = b (|δa| ≤ 2·6·eps·‖M₁₁⁻¹‖·‖b‖, forming b included) and the four
    # stage weights sum to 1, so |ω(T)| ≤ T·12·eps·‖M₁₁⁻¹‖·‖h₁‖ with h the gravity bias at the start pose.
    # A moment that does not cancel (a wrong lever or mass) gives |ω| ~ m_w g l T / I ≫ 1 rad/s.
    q0 = tr.q(0)
    M11 = ref.mass_matrix(q0)[0:6, 0:6]
    h1 = ref.bias(q0, np.zeros(14))[0:6]
    omega_bound = tr.time[-1] * roundoff(12, np.linalg.norm(np.linalg.inv(M11), 2) * np.linalg.norm(h1))
    assert np.max(np.abs(tr.omega_body)) <= omega_bound, (np.max(np.abs(tr.omega_body)), omega_bound)


def test_attitude_stays_on_so3_with_aero_and_mirror_symmetry():
    gait = FlappingGait.paper()
    tr = ref.simulate_reference(gait, 0.3)           # quasi-steady aero, wind, gravity
    assert tr.so3_error.max() < so3_bound(len(tr) - 1)
    # det(RᵀR) − 1 ≈ trace(RᵀR − I) ≤ 3‖RᵀR − I‖, so |det R − 1| ≤ 1.5·‖RᵀR − I‖ plus the det's 12 roundings
    np.testing.assert_allclose(np.linalg.det(tr.R), 1.0, rtol=0, atol=1.5 * so3_bound(len(tr) - 1) + roundoff(12, 1))
    # symmetric gait, wind along x: no roll, no yaw, no sideslip.  Only round-off breaks the mirror symmetry:
    # each stage's torso acceleration has the round-off of the 6×6 solve, ≤ 12·eps·‖M₁₁⁻¹‖·‖b‖ with
    # b = h₁ + M₁₂θ̈_c (largest over the run), integrated once for ω and twice for p over T.
    T = tr.time[-1]
    acc_scale = 0.0
    for i in range(0, len(tr), 25):
        M = ref.mass_matrix(tr.q(i))
        b = ref.bias(tr.q(i), tr.qd(i))[0:6] + M[0:6, 6:] @ gait(tr.time[i])[2]
        acc_scale = max(acc_scale, np.linalg.norm(np.linalg.inv(M[0:6, 0:6]), 2) * np.linalg.norm(b))
    assert np.max(np.abs(tr.omega_body[:, [0, 2]])) < T * roundoff(12, acc_scale)
    assert np.max(np.abs(tr.p[:, 1])) < 0.5 * T**2 * roundoff(12, acc_scale)
    # the two wings' side forces cancel up to the round-off of two 16-strip sums (≈ 40 roundings a strip)
    Fy = tr.aero_force[:, :, 1]
    assert np.max(np.abs(Fy[:, 0] + Fy[:, 1])) < roundoff(2 * 16 * 40, np.abs(Fy).max())
    assert np.all(np.isfinite(tr.lam)) and np.max(np.abs(tr.aero_force)) > 1e-3
    z = np.concatenate([tr.angular_momentum, tr.pdot[:, 2:3]], axis=1)[1:]
    # sums of len(z) non-negative terms in two orders: relative error ≤ 2·(len(z) + 3)·eps
    rel = roundoff(2 * (len(z) + 3), 1.0)
    assert tr.gait_cost() == pytest.approx(float(np.sum(z * z * [5, 5, 5, 1e-5])), rel=rel, abs=0)
    assert tr.gait_cost((1, 0, 0, 0)) == pytest.approx(float(np.sum(z[:, 0] ** 2)), rel=rel, abs=0)


def test_rkmk4_is_fourth_order():
    """Attitude and rate errors of a tumbling rigid robot shrink by ~16 when h halves."""
    init = dict(R=np.eye(3), p=[0, 0, 0], theta=np.array([0.3, -0.2, 0.5, 0.1, -0.4, 0.6, -0.3, 0.2]),
                omega_body=[20.0, -15.0, 30.0], pdot=[0.0, 0.0, 0.0], theta_dot=np.zeros(8))

    def run(h):
        tr = ref.simulate_reference(None, 0.05, timestep=h, aero=None, gravity=False, constraint="locked",
                                    initial=init)
        return tr.R[-1], tr.omega_body[-1]

    R_ref, w_ref = run(0.05 / 320)
    errs = []
    for h in (0.05 / 20, 0.05 / 40):
        R, w = run(h)
        errs.append(np.linalg.norm(R - R_ref) + np.linalg.norm(w - w_ref) / np.linalg.norm(w_ref))
    assert 12.0 < errs[0] / errs[1] < 20.0, errs


def test_closed_loop_constraint_matches_its_linear_ode():
    """θ̈_c = −kp e − kd ė + θ̈_r makes e = θ − θ_r obey ë + kd ė + kp e = 0 exactly."""
    gait = FlappingGait.paper()
    e0 = np.linspace(-0.1, 0.1, 8)
    th0, thd0, _ = gait(0.0)
    tr = ref.simulate_reference(gait, 0.1, aero="paper", constraint="closed-loop", feedforward=True,
                                initial=dict(theta=th0 + e0, theta_dot=thd0))
    kp = kd = 120.0
    r1, r2 = np.roots([1.0, kd, kp])
    a = -e0 * r2 / (r1 - r2)
    b = e0 - a
    t = tr.time[:, None]
    e_exact = a * np.exp(r1 * t) + b * np.exp(r2 * t)
    np.testing.assert_allclose(tr.theta - gait(tr.time)[0], e_exact, atol=1e-10)
    # without feed-forward the joints lag the gait; 'locked' holds them still
    tr2 = ref.simulate_reference(gait, 0.05, aero=None, constraint="closed-loop")
    assert np.max(np.abs(tr2.theta - gait(tr2.time)[0])) > 1e-3
    tr3 = ref.simulate_reference(gait, 0.02, constraint="locked")
    # bit identity: locked means θ̈_c = 0 and θ̇(0) = 0, so θ's RK4 increments are exact zeros
    np.testing.assert_array_equal(tr3.theta, np.broadcast_to(th0, tr3.theta.shape))
    np.testing.assert_array_equal(tr3.theta_dot, 0.0)


def test_constraint_solve_forms_agree(rng):
    for _ in range(10):
        quat, p, theta, qd = random_state(rng)
        q = ref.pack_q(quat_to_mat(quat), p, theta)
        M, h = ref.mass_matrix(q), ref.bias(q, qd)
        u = ref.aero_generalized_force(q, qd)
        tc = rng.normal(size=8) * 100
        a1, l1 = ref.constrained_acceleration(M, h, u, tc)
        a2, l2 = ref.constrained_acceleration(M, h, u, tc, method="reduced")
        assert rel_err(a2, a1) < 1e-9 and rel_err(l2, l1) < 1e-9
        np.testing.assert_allclose(a1[6:], tc, rtol=1e-9)
        # eq. accel_constraint holds: M q̇_d + h = u + J_cᵀ λ.  The residual of a backward-stable solve
        # and a 14-term mat-vec is ≤ 4·14·eps·(|M||a| + |h| + |u|), row by row (the rows cancel to ~0).
        lhs = M @ a2 + h - u
        scale = np.abs(M) @ np.abs(a2) + np.abs(h) + np.abs(u)
        assert np.all(np.abs(lhs[0:6]) <= roundoff(4 * 14, scale[0:6]))
        assert np.all(np.abs(lhs[6:] - l2) <= roundoff(4 * 14, scale[6:]))


# ----------------------------------------------------------------------------
# inputs and independence
# ----------------------------------------------------------------------------

def test_bad_inputs_raise_value_errors():
    q = ref.pack_q(np.eye(3), [0, 0, 1], np.zeros(8))
    qd = np.zeros(14)
    bad_q = q.copy()
    bad_q[12] = np.nan
    with pytest.raises(ValueError, match="q"):
        ref.mass_matrix(bad_q)
    with pytest.raises(ValueError, match="shape"):
        ref.mass_matrix(q[:19])
    with pytest.raises(ValueError, match="rotation"):
        ref.mass_matrix(np.concatenate([2 * np.eye(3).ravel(), q[9:]]))
    with pytest.raises(ValueError, match="qd"):
        ref.bias(q, np.full(14, np.inf))
    with pytest.raises(ValueError, match="qd"):
        ref.angular_momentum(q, qd[:13])
    with pytest.raises(ValueError, match="wind"):
        ref.aero_generalized_force(q, qd, wind=[0, 0])
    with pytest.raises(ValueError, match="model"):
        ref.aero_generalized_force(q, qd, model="unsteady")
    with pytest.raises(ValueError, match="n_strips"):
        ref.aero_generalized_force(q, qd, n_strips=0)
    gait = FlappingGait.paper()
    with pytest.raises(ValueError, match="duration"):
        ref.simulate_reference(gait, -1.0)
    with pytest.raises(ValueError, match="timestep"):
        ref.simulate_reference(gait, 0.1, timestep=float("nan"))
    with pytest.raises(ValueError, match="constraint"):
        ref.simulate_reference(gait, 0.1, constraint="soft")
    with pytest.raises(ValueError, match="aero"):
        ref.simulate_reference(gait, 0.1, aero="vortex")
    with pytest.raises(ValueError, match="unknown keys"):
        ref.simulate_reference(gait, 0.1, initial={"theta_dotdot": np.zeros(8)})
    with pytest.raises(ValueError, match="omega_body"):
        ref.simulate_reference(gait, 0.1, initial={"omega_body": np.zeros(3)})
    with pytest.raises(ValueError, match="theta"):
        ref.simulate_reference(gait, 0.1, initial={"theta": np.zeros(7)})
    with pytest.raises(ValueError, match="gait"):
        ref.simulate_reference(None, 0.1)


ALLOWED_IMPORTS = {"__future__", "math", "typing", "dataclasses", "collections.abc", "numpy", "scipy"}


def test_reference_package_shares_no_dynamics_code():
    """Static check: reference/ imports only numpy (+ stdlib), params, gait and the two C_L/C_D fits."""
    pkg = Path(ref.__file__).parent
    for path in sorted(pkg.glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    assert alias.name.split(".")[0] in ALLOWED_IMPORTS, (path.name, alias.name)
            elif isinstance(node, ast.ImportFrom):
                if node.level == 0:
                    assert node.module in ALLOWED_IMPORTS or node.module.split(".")[0] in ALLOWED_IMPORTS, \
                        (path.name, node.module)
                elif node.level == 2:   # from ..X import …
                    assert node.module in ("params", "gait", "coefficients"), (path.name, node.module)
                    if node.module == "coefficients":
                        assert {a.name for a in node.names} <= {"lift_coefficient", "drag_coefficient"}
                else:
                    assert node.level == 1, (path.name, node.module)
        assert "mujoco" not in path.read_text().replace("MuJoCo", ""), path.name
    assert set(ref.__all__) <= set(dir(ref))


def test_reference_does_not_load_mujoco():
    """The reference path is MuJoCo-free: importing it in a fresh interpreter loads no mujoco."""
    code = "import sys, aerobat_mj.reference; print('mujoco' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"

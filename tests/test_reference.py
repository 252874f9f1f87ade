"""The independent SO(3) reference simulator against MuJoCo, against closed forms, and against itself.

MuJoCo appears only here, to map states into the MJCF model: the reference
package itself never imports it (checked statically below).
"""

from __future__ import annotations

import ast
from pathlib import Path

import mujoco
import numpy as np
import pytest

from aerobat_mj import aero as mj_aero
from aerobat_mj import reference as ref
from aerobat_mj.gait import FlappingGait
from aerobat_mj.params import PAPER
from aerobat_mj.trajectory import quat_to_mat

G = PAPER.gravity
EZ = np.array([0.0, 0.0, 1.0])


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
        np.testing.assert_allclose(M_ref, M_ref.T, rtol=0, atol=1e-18)
    assert worst_M < 1e-10, worst_M
    assert worst_h < 1e-10, worst_h


def test_bias_without_gravity_matches_mujoco(index, rng):
    from aerobat_mj.model import load_model

    m0 = load_model()
    m0.opt.gravity[:] = 0.0
    d = mujoco.MjData(m0)
    perm = paper_to_mj(index)
    for _ in range(10):
        quat, p, theta, qd = random_state(rng)
        q = load_mj(m0, index, d, quat, p, theta, qd)
        assert rel_err(ref.bias(q, qd, gravity=False), d.qfrc_bias[perm]) < 1e-10
    # and the gravity part alone is the generalized weight
    q = ref.pack_q(np.eye(3), [0, 0, 1], np.zeros(8))
    h0 = ref.bias(q, np.zeros(14))
    np.testing.assert_allclose(h0[3:6], [0, 0, PAPER.total_mass * G], rtol=1e-14)


def test_kinematics_energy_and_momenta_match_mujoco(model, index, rng):
    d = mujoco.MjData(model)
    sens = model.sensor("angular_momentum").adr[0]
    for _ in range(30):
        quat, p, theta, qd = random_state(rng)
        q = load_mj(model, index, d, quat, p, theta, qd)
        kin = ref.kinematics(q)
        for i, name in enumerate(ref.BODIES):
            b = index.body[name]
            np.testing.assert_allclose(kin.com[i], d.xipos[b], atol=1e-13)
            np.testing.assert_allclose(kin.rotation[i], d.xmat[b].reshape(3, 3), atol=1e-13)
        for k, side in enumerate(ref.SIDES):
            np.testing.assert_allclose(kin.elbow[k], d.xpos[index.body[f"wing_{side}"]], atol=1e-13)
            np.testing.assert_allclose(kin.shoulder[k], d.xpos[index.body[f"arm_{side}"]], atol=1e-13)
        M = ref.mass_matrix(q)
        T = ref.kinetic_energy(q, qd)
        assert abs(T - 0.5 * qd @ M @ qd) <= 1e-12 * T
        Pi = ref.angular_momentum(q, qd)
        assert rel_err(Pi, d.sensordata[sens:sens + 3]) < 1e-10
        root = index.body["torso"]
        np.testing.assert_allclose(ref.center_of_mass(q), d.subtree_com[root], atol=1e-13)
        assert rel_err(ref.com_velocity(q, qd), d.subtree_linvel[root]) < 1e-10
        U = ref.potential_energy(q)
        np.testing.assert_allclose(U, PAPER.total_mass * G * d.subtree_com[root][2], rtol=1e-12)
        # the first six rows of M q_d are the body-frame angular momentum about p_B and P
        gm = M[0:6] @ qd
        P = ref.linear_momentum(q, qd)
        c = ref.center_of_mass(q)
        L_pB = Pi + np.cross(c - p, P)
        np.testing.assert_allclose(gm[3:6], P, rtol=1e-10, atol=1e-16)
        np.testing.assert_allclose(gm[0:3], quat_to_mat(quat).T @ L_pB, rtol=1e-9, atol=1e-15)


def test_jacobians_are_consistent(rng):
    """point_jacobian, body_jacobians and body_velocities describe the same motion."""
    for _ in range(5):
        quat, p, theta, qd = random_state(rng)
        q = ref.pack_q(quat_to_mat(quat), p, theta)
        Jl, Jw = ref.body_jacobians(q)
        Jb = ref.body_jacobians(q, frame="body")[1]
        rot, com = ref.body_poses(q)
        w, v = ref.body_velocities(q, qd)
        np.testing.assert_allclose(v, Jl @ qd, atol=1e-14)
        np.testing.assert_allclose(np.einsum("bji,bj->bi", rot, w), Jb @ qd, atol=1e-13)
        np.testing.assert_allclose(ref.point_jacobian(q, "wing_left", PAPER.l3), Jl[2], atol=1e-14)
        np.testing.assert_allclose(ref.point_jacobian(q, "arm_right", PAPER.l2 / 2), Jl[3], atol=1e-14)
        np.testing.assert_allclose(ref.point_jacobian(q, "torso", np.zeros(3)), Jl[0], atol=1e-14)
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
            assert rel_err(f1, f0) < 1e-12 and rel_err(t1, t0) < 1e-12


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
        assert rel_err(Q, qf[perm]) < 1e-10
        f, t = ref.wing_wrenches(q, qd, wind, reading, 16)
        assert rel_err(f, hook.force) < 1e-12 and rel_err(t, hook.torque) < 1e-12
        # the three routes to the generalized force agree
        Qs = ref.aero_generalized_force(q, qd, wind, reading, 16, method="strips")
        Qb = ref.aero_input_matrix(q) @ ref.aero_input(q, qd, wind, reading, 16)
        assert rel_err(Qs, Q) < 1e-12 and rel_err(Qb, Q) < 1e-12


def test_quasi_steady_aero_does_no_positive_work(rng):
    """With no wind the quasi-steady strips only dissipate: u_aᵀ q_d ≤ 0."""
    for _ in range(30):
        quat, p, theta, qd = random_state(rng)
        q = ref.pack_q(quat_to_mat(quat), p, theta)
        assert ref.aero_generalized_force(q, qd, np.zeros(3)) @ qd <= 1e-15


# ----------------------------------------------------------------------------
# simulation: invariants and closed forms
# ----------------------------------------------------------------------------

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
    np.testing.assert_array_equal(tr.theta, np.broadcast_to(init["theta"], tr.theta.shape))
    assert tr.so3_error.max() < 1e-12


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
        out[h] = (np.max(np.abs(tr.angular_momentum - Pi0)), np.max(np.abs(tr.com_vel - tr.com_vel[0])))
        # joints follow the gait
        assert np.max(np.abs(tr.theta - gait(tr.time)[0])) < 1e-8
    drift_pi, drift_v = out[2e-4]
    assert drift_pi < 1e-6 * np.linalg.norm(Pi0) and drift_v < 1e-6
    # ... and the drift is RK4 truncation error: halving h divides it by ~2⁴
    assert out[4e-4][0] / drift_pi > 10 and out[4e-4][1] / drift_v > 10
    # from the momentum-consistent default start Π stays ≈ 0 while the torso pitches
    tr = ref.simulate_reference(gait, 0.1, aero=None, gravity=False)
    assert np.max(np.abs(tr.angular_momentum[0])) < 1e-15 and np.max(np.abs(tr.com_vel[0])) < 1e-14
    assert np.max(np.abs(tr.angular_momentum)) < 1e-9
    assert np.max(np.abs(tr.omega_body[:, 1])) > 10.0


def test_free_fall_is_exactly_parabolic():
    """Gravity only: the CoM falls with exactly g whatever the wings do, and Π is unchanged."""
    gait = FlappingGait.paper()
    tr = ref.simulate_reference(gait, 0.2, aero=None, gravity=True)
    t = tr.time[:, None]
    np.testing.assert_allclose(tr.com_vel, -G * t * EZ, rtol=0, atol=1e-6)
    np.testing.assert_allclose(tr.com_pos, tr.com_pos[0] - 0.5 * G * t**2 * EZ, rtol=0, atol=1e-8)
    assert np.max(np.abs(tr.angular_momentum)) < 1e-9
    # locked joints at rest: a non-rotating rigid body, whose quadratic fall RK4 integrates exactly
    tr = ref.simulate_reference(gait, 0.2, aero=None, gravity=True, constraint="locked", initial="rest")
    np.testing.assert_allclose(tr.com_vel, -G * t * EZ, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.com_pos, tr.com_pos[0] - 0.5 * G * t**2 * EZ, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.omega_body, 0.0, atol=1e-15)


def test_attitude_stays_on_so3_with_aero_and_mirror_symmetry():
    gait = FlappingGait.paper()
    tr = ref.simulate_reference(gait, 0.3)           # quasi-steady aero, wind, gravity
    assert tr.so3_error.max() < 1e-12
    np.testing.assert_allclose(np.linalg.det(tr.R), 1.0, atol=1e-12)
    # symmetric gait, wind along x: no roll, no yaw, no sideslip
    assert np.max(np.abs(tr.omega_body[:, [0, 2]])) < 1e-9
    assert np.max(np.abs(tr.p[:, 1])) < 1e-12
    assert np.max(np.abs(tr.aero_force[:, 0, 1] + tr.aero_force[:, 1, 1])) < 1e-12
    assert np.all(np.isfinite(tr.lam)) and np.max(np.abs(tr.aero_force)) > 1e-3
    z = np.concatenate([tr.angular_momentum, tr.pdot[:, 2:3]], axis=1)[1:]
    assert tr.gait_cost() == pytest.approx(float(np.sum(z * z * [5, 5, 5, 1e-5])), rel=1e-12)
    assert tr.gait_cost((1, 0, 0, 0)) == pytest.approx(float(np.sum(z[:, 0] ** 2)), rel=1e-12)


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
        # eq. accel_constraint holds: M q̇_d + h = u + J_cᵀ λ
        lhs = M @ a2 + h - u
        np.testing.assert_allclose(lhs[0:6], 0.0, atol=1e-12 * np.max(np.abs(h)))
        np.testing.assert_allclose(lhs[6:], l2, rtol=1e-10, atol=1e-15)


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
    import subprocess
    import sys

    code = "import sys, aerobat_mj.reference; print('mujoco' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"

"""Strip aerodynamics: closed forms, convergence, symmetry, and the MuJoCo glue (eq. generalized_forces)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from _states import random_data

from aerobat_mj import aero
from aerobat_mj.params import PAPER

S = PAPER.wing_area
RHO = PAPER.air_density
EC = np.array([1.0, 0.0, 0.0])  # x_W
EN_LEFT = np.array([0.0, -1.0, 0.0])  # -y_W


def _translating(alpha_deg, V=3.0, model="quasi-steady"):
    """Left wing (identity frame) translating through still air at angle of attack alpha."""
    a = np.deg2rad(alpha_deg)
    # airfoil velocity with chord and normal parts (V cos a, -V sin a): the air hits the -e_n face
    v = V * (np.cos(a) * EC - np.sin(a) * EN_LEFT)
    if model == "paper":  # the literal reading's first quadrant: (a, b) = (V cos α, V sin α)
        v = V * (np.cos(a) * EC + np.sin(a) * EN_LEFT)
    f, t = aero.wing_wrench(np.eye(3), np.zeros(3), v, np.zeros(3), "left", wind=np.zeros(3), model=model)
    return v, f, t


@pytest.mark.parametrize("alpha", [5.0, 20.0, 45.0, 70.0, 88.0])
def test_translation_quasi_steady_closed_form(alpha):
    V = 3.0
    v, f, _ = _translating(alpha, V)
    q = 0.5 * RHO * S * V * V
    vhat = v / V
    drag = -f @ vhat
    lift_vec = f + drag * vhat
    np.testing.assert_allclose(drag, q * aero.drag_coefficient(alpha), rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(lift_vec), q * aero.lift_coefficient(alpha), rtol=1e-12)
    assert abs(lift_vec @ vhat) < 1e-15
    assert lift_vec @ EN_LEFT > 0  # lift pushes the wing away from the face the air hits
    assert f @ v <= 0  # a translating plate can only lose energy


@pytest.mark.parametrize("alpha", [5.0, 20.0, 45.0, 70.0])
def test_translation_paper_reading_closed_form(alpha):
    V = 2.5
    v, f, _ = _translating(alpha, V, model="paper")
    q = 0.5 * RHO * S * V * V
    np.testing.assert_allclose(f @ EN_LEFT, q * aero.lift_coefficient(alpha), rtol=1e-12)
    np.testing.assert_allclose(-f @ EC, q * aero.drag_coefficient(alpha), rtol=1e-12)
    assert abs(f[2]) < 1e-15


def test_paper_reading_can_inject_energy():
    """The literal equations put lift along +e_n while the plate moves along +e_n: positive power."""
    v, f, _ = _translating(60.0, 3.0, model="paper")
    assert f @ v > 0
    _, fq, _ = _translating(60.0, 3.0, model="quasi-steady")
    assert fq @ _translating(60.0, 3.0)[0] < 0


def test_random_translation_never_gains_energy(rng):
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = _quat2mat(q)
        v = rng.normal(size=3) * 3
        f, _ = aero.wing_wrench(R, rng.normal(size=3), v, np.zeros(3), rng.choice(["left", "right"]),
                                wind=np.zeros(3))
        assert f @ v <= 1e-15


def _revolving(omega, alpha_deg, n):
    """Left wing revolving about its root (the elbow) about an axis ⟂ the span.

    The wing frame is pitched about its span axis so each strip meets the air at alpha.
    """
    a = np.deg2rad(alpha_deg)
    # rotate about z_W (span) so that the chord makes angle alpha with the motion direction
    c, s = np.cos(a), np.sin(a)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T  # world <- wing
    # spin about an axis ⟂ the span so each strip moves along world x, in the chord-normal plane
    w_axis = -np.cross(R[:, 2], np.array([1.0, 0.0, 0.0]))
    w_axis /= np.linalg.norm(w_axis)
    wvec = omega * w_axis
    # shift the force point to the rotation axis' line: evaluate with the quarter-chord at the axis,
    # i.e. pass an origin velocity that cancels ω × (c e_c)
    cvec = 0.25 * PAPER.wing_chord * R[:, 0]
    v0 = -np.cross(wvec, cvec)
    f, _ = aero.wing_wrench(R, np.zeros(3), v0, wvec, "left", wind=np.zeros(3), n_strips=n)
    speed_dir = np.cross(w_axis, R[:, 2])
    return f, speed_dir


def test_revolving_wing_converges_to_closed_form():
    """∫ ½ρ c (ω r)² C dr = ½ρ C ω² c R³/3, midpoint error ≈ 1/(4N²) of it."""
    omega, alpha = 40.0, 30.0
    R_span, c = PAPER.wing_span, PAPER.wing_chord
    exact_drag = 0.5 * RHO * aero.drag_coefficient(alpha) * omega**2 * c * R_span**3 / 3
    errs = []
    for n in (4, 8, 16, 32, 64):
        f, u = _revolving(omega, alpha, n)
        drag = -f @ u
        errs.append(abs(drag - exact_drag) / exact_drag)
        np.testing.assert_allclose(errs[-1], 1.0 / (4 * n * n), rtol=1e-9)
    assert all(e1 / e2 > 3.9 for e1, e2 in zip(errs, errs[1:]))


def test_left_right_mirror_symmetry(rng):
    Sm = np.diag([1.0, -1.0, 1.0])
    for model in aero.AERO_MODELS:
        for _ in range(50):
            q = rng.normal(size=4)
            R = _quat2mat(q / np.linalg.norm(q))
            o, v, w = rng.normal(size=3), rng.normal(size=3) * 2, rng.normal(size=3) * 20
            wind = rng.normal(size=3)
            f, t = aero.wing_wrench(R, o, v, w, "left", wind=wind, model=model)
            # mirror: positions and velocities reflect, angular velocity is a pseudo-vector (det S = -1)
            fr, tr = aero.wing_wrench(Sm @ R @ Sm, Sm @ o, Sm @ v, -Sm @ w, "right", wind=Sm @ wind, model=model)
            np.testing.assert_allclose(fr, Sm @ f, atol=1e-14)
            np.testing.assert_allclose(tr, -Sm @ t, atol=1e-14)


def test_zero_relative_velocity_gives_zero_force():
    for model in aero.AERO_MODELS:
        wind = np.array([-2.0, 0.3, 0.1])
        f, t = aero.wing_wrench(np.eye(3), np.ones(3), wind, np.zeros(3), "left", wind=wind, model=model)
        assert np.all(f == 0) and np.all(t == 0)


def test_batch_equals_single(rng):
    B = 7
    q = rng.normal(size=(B, 4))
    R = np.stack([_quat2mat(x / np.linalg.norm(x)) for x in q])
    o, v, w = rng.normal(size=(B, 3)), rng.normal(size=(B, 3)), rng.normal(size=(B, 3)) * 10
    sides = np.array(["left", "right"] * 3 + ["left"])
    for model in aero.AERO_MODELS:
        fb, tb = aero.wing_wrench_batch(R, o, v, w, sides, model=model)
        for i in range(B):
            f, t = aero.wing_wrench(R[i], o[i], v[i], w[i], str(sides[i]), model=model)
            np.testing.assert_allclose(fb[i], f, atol=1e-15)
            np.testing.assert_allclose(tb[i], t, atol=1e-15)


def test_kernel_matches_strip_by_strip_loop(rng):
    """The affine-in-r̂ kernel equals a plain per-strip evaluation of eq. aerodynamic_formulation_2."""
    for model in aero.AERO_MODELS:
        for side, sgn in (("left", 1.0), ("right", -1.0)):
            q = rng.normal(size=4)
            R = _quat2mat(q / np.linalg.norm(q))
            o, v, w, wind = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3) * 10, rng.normal(size=3)
            n = 9
            f, t = aero.wing_wrench(R, o, v, w, side, wind=wind, model=model, n_strips=n)
            ec, en = R[:, 0], -sgn * R[:, 1]
            F = np.zeros(3)
            T = np.zeros(3)
            for k in range(n):
                lf = ((k + 0.5) / n) * PAPER.wing_span * R[:, 2] + 0.25 * PAPER.wing_chord * ec
                vw = v + np.cross(w, lf) - wind
                a, b = vw @ ec, vw @ en
                dS = S / n
                if model == "paper":
                    al = np.degrees(np.arctan2(b, a))
                    fk = 0.5 * RHO * dS * (vw @ vw) * (aero.lift_coefficient(al) * en
                                                       - aero.drag_coefficient(al) * np.sign(a) * ec)
                else:
                    vp = a * ec + b * en
                    V = np.linalg.norm(vp)
                    al = np.degrees(np.arctan2(abs(b), abs(a)))
                    drag = -0.5 * RHO * dS * V * V * aero.drag_coefficient(al) * vp / V
                    ldir = np.cross(np.cross(vp, -np.sign(b) * en), vp)
                    ldir /= np.linalg.norm(ldir)
                    fk = drag + 0.5 * RHO * dS * V * V * aero.lift_coefficient(al) * ldir
                F += fk
                T += np.cross(lf, fk)
            np.testing.assert_allclose(f, F, atol=1e-13)
            np.testing.assert_allclose(t, T, atol=1e-14)


def test_bad_inputs_name_the_input():
    good = dict(rotation=np.eye(3), origin=np.zeros(3), velocity=np.ones(3), angular_velocity=np.zeros(3))
    for name in good:
        bad = dict(good)
        arr = np.array(good[name], dtype=float)
        arr.flat[0] = np.nan
        bad[name] = arr
        with pytest.raises(ValueError, match=name):
            aero.wing_wrench(side="left", **bad)
        bad[name] = np.zeros(5)
        with pytest.raises(ValueError, match=name):
            aero.wing_wrench(side="left", **bad)
    with pytest.raises(ValueError, match="wind"):
        aero.wing_wrench(side="left", wind=[np.inf, 0, 0], **good)
    with pytest.raises(ValueError, match="side"):
        aero.wing_wrench(side="middle", **good)
    with pytest.raises(ValueError, match="aero model"):
        aero.wing_wrench(side="left", model="cfd", **good)
    with pytest.raises(ValueError, match="n_strips"):
        aero.wing_wrench(side="left", n_strips=0, **good)


# --- MuJoCo glue ------------------------------------------------------------

def _random_data(model, index, rng):
    return random_data(model, index, rng, speed=3.0)


@pytest.mark.parametrize("fast", [True, False])
def test_hook_wrench_equals_wing_wrench(model, index, rng, fast):
    for aero_model in aero.AERO_MODELS:
        hook = aero.AeroForce(model, aero_model=aero_model, fast=fast)
        for _ in range(10):
            d = _random_data(model, index, rng)
            hook(model, d)
            for k, side in enumerate(("left", "right")):
                b = index.body[f"wing_{side}"]
                R = d.xmat[b].reshape(3, 3)
                vel = np.zeros(6)
                mujoco.mj_objectVelocity(model, d, mujoco.mjtObj.mjOBJ_XBODY, b, vel, 0)
                f, t = aero.wing_wrench(R, d.xpos[b], vel[3:], vel[:3], side, model=aero_model)
                np.testing.assert_allclose(hook.force[k], f, atol=1e-13)
                np.testing.assert_allclose(hook.torque[k], t, atol=1e-14)
                # xfrc is referred to the CoM: same force, torque shifted by (o - c) x F
                np.testing.assert_allclose(d.xfrc_applied[b, :3], f, atol=1e-13)
                np.testing.assert_allclose(d.xfrc_applied[b, 3:], t + np.cross(d.xpos[b] - d.xipos[b], f),
                                           atol=1e-14)


def test_generalized_force_is_sum_of_strip_jacobians(model, index, rng):
    """eq. generalized_forces: MuJoCo's Jᵀ·xfrc equals Σ_k J_k(strip point)ᵀ·F_k."""
    for aero_model in aero.AERO_MODELS:
        hook = aero.AeroForce(model, aero_model=aero_model, fast=False)
        for _ in range(10):
            d = _random_data(model, index, rng)
            d.xfrc_applied[:] = 0.0
            hook(model, d)
            qfrc_mj = np.zeros(model.nv)
            for b in range(model.nbody):
                if np.any(d.xfrc_applied[b]):
                    mujoco.mj_applyFT(model, d, d.xfrc_applied[b, :3].copy(), d.xfrc_applied[b, 3:].copy(),
                                      d.xipos[b].copy(), b, qfrc_mj)
            # strip by strip
            qfrc_ref = np.zeros(model.nv)
            pts = aero.strip_points(hook.n_strips)
            for k, side in enumerate(("left", "right")):
                b = index.body[f"wing_{side}"]
                R = d.xmat[b].reshape(3, 3)
                _, _, fa, fb = aero._wrench_kernel(
                    R[None], *_origin_twist(model, d, b), np.array([1.0 if side == "left" else -1.0]),
                    PAPER.wind[None], aero_model, hook.r, hook.c, hook.q)
                en = -(1.0 if side == "left" else -1.0) * R[:, 1]
                for j in range(hook.n_strips):
                    Fk = fa[0, j] * R[:, 0] + fb[0, j] * en
                    p = d.xpos[b] + R @ pts[j]
                    jacp = np.zeros((3, model.nv))
                    mujoco.mj_jac(model, d, jacp, None, p, b)
                    qfrc_ref += jacp.T @ Fk
            np.testing.assert_allclose(qfrc_mj, qfrc_ref, atol=1e-13, rtol=1e-10)


def _origin_twist(model, d, b):
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(model, d, mujoco.mjtObj.mjOBJ_XBODY, b, vel, 0)
    return vel[None, 3:], vel[None, :3]


def test_callback_writes_only_wing_rows_and_uninstalls(model, index, rng):
    d = _random_data(model, index, rng)
    d.xfrc_applied[:] = 0.0
    with aero.aero_callback(model) as hook:
        assert mujoco.get_mjcb_control() is hook
        mujoco.mj_forward(model, d)
    assert mujoco.get_mjcb_control() is None
    wings = [index.body["wing_left"], index.body["wing_right"]]
    others = [b for b in range(model.nbody) if b not in wings]
    assert np.all(d.xfrc_applied[others] == 0)
    assert np.all(np.abs(d.xfrc_applied[wings]) > 0)
    np.testing.assert_array_equal(d.xfrc_applied[wings, :3], hook.force)


def test_callback_uninstalled_on_error(model):
    d = mujoco.MjData(model)

    class Boom(Exception):
        pass

    with pytest.raises(Boom):
        with aero.aero_callback(model):
            mujoco.mj_forward(model, d)
            raise Boom
    assert mujoco.get_mjcb_control() is None


def test_second_callback_is_refused(model):
    with aero.aero_callback(model):
        with pytest.raises(aero.CallbackBusyError, match="process-global"):
            with aero.aero_callback(model):
                pass
        assert mujoco.get_mjcb_control() is not None
    assert mujoco.get_mjcb_control() is None
    # a foreign callback installed by someone else is not clobbered either
    mujoco.set_mjcb_control(lambda m, d: None)
    try:
        with pytest.raises(aero.CallbackBusyError):
            with aero.aero_callback(model):
                pass
    finally:
        mujoco.set_mjcb_control(None)


def test_callback_runs_at_every_rk4_stage(model):
    m = __import__("copy").copy(model)
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    d = mujoco.MjData(m)
    calls = []
    hook = aero.AeroForce(m)

    def spy(mm, dd):
        calls.append(dd.time)
        hook(mm, dd)

    with aero.control_callback(spy):
        mujoco.mj_step(m, d)
    dt = m.opt.timestep
    np.testing.assert_allclose(calls, [0.0, dt / 2, dt / 2, dt])


def _quat2mat(q):
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])

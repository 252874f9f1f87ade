"""Strip aerodynamics: closed forms, convergence, symmetry, and the MuJoCo glue (eq. generalized_forces)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from _states import random_data, roundoff

from aerobat_mj import aero
from aerobat_mj.params import PAPER

S = PAPER.wing_area
RHO = PAPER.air_density
EC = np.array([1.0, 0.0, 0.0])  # x_W
EN_LEFT = np.array([0.0, -1.0, 0.0])  # -y_W

# Round-off model of the strip forces.  C_SCALE bounds |C_L| + |C_D| (≤ 1.81 + 3.47) plus their slope
# in α (≤ 1.58·2.13 ≈ 3.4 per rad): an error δα·|v| in the velocity direction moves a strip force by
# q·|v|²·|C'|·δα, so a strip force's round-off is a few eps × q·g²·C_SCALE with g the gross airfoil
# speed (the sum of the magnitudes of the terms forming it, not the result, which may cancel).
C_SCALE = 9.0
# roundings per strip along one path: velocity (~5), two dot products (3 each), |v|² (3), arctan2 and
# the degree conversion (2), the coefficient (8), the strip force (~6) and, in the reference loops, the
# lift direction (~10): ~40.  Two independent paths: 80, plus the sum over ≤ 16 strips.
AERO_OPS = 96


def _strip_scales(speed: float, omega: float, wind: float, n: int) -> tuple[float, float]:
    """(Σ_k |F_k|, Σ_k |l_k|·|F_k|) bounds, N and N·m, for a wing whose origin moves at ``speed`` m/s,
    turns at ``omega`` rad/s in air moving at ``wind`` m/s (gross magnitudes), with ``n`` strips."""
    lever = (np.arange(n) + 0.5) / n * PAPER.wing_span + 0.25 * PAPER.wing_chord
    g = speed + omega * lever + wind
    f = 0.5 * RHO * S / n * g**2 * C_SCALE
    return float(f.sum()), float((f * lever).sum())


# eq. drag_lift_coefficients evaluated from the paper's printed constants in 40-digit decimal arithmetic
# (Taylor series, not numpy), α in degrees: (α, C_L, C_D)
PAPER_COEFFICIENTS = [
    (0.0, 0.026973490968399292, 0.39270994260370389),
    (20.0, 1.1402642523014326, 0.59111210244530279),
    (45.0, 1.8045614397444409, 1.7037459200785058),
    (70.0, 1.1999166827223829, 2.9767016932700621),
    (90.0, 0.10103462875000499, 3.4608754670044488),
]


@pytest.mark.parametrize("alpha, cl, cd", PAPER_COEFFICIENTS)
def test_lift_and_drag_coefficients_are_the_papers_numbers(alpha, cl, cd):
    """C_L = 0.225 + 1.58 sin(2.13α − 7.2°), C_D = 1.92 − 1.55 cos(2.04α − 9.82°) at a few angles.

    Error model: deg→rad, the affine argument, sin/cos (≤ 1 ulp) and the affine result: ≤ 8 roundings of
    terms ≤ 1.58·(2.13·90 + 9.82)·π/180 ≈ 5.6 (the argument's error passes through |sin'| ≤ 1 times 1.58).
    A wrong constant in the 3rd digit gives ≥ 1e-3.
    """
    tol = roundoff(8, 6.0)
    assert abs(float(aero.lift_coefficient(alpha)) - cl) <= tol
    assert abs(float(aero.drag_coefficient(alpha)) - cd) <= tol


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
    # AERO_OPS roundings of the strip force's scale (all strips equal here); a wrong ½, ρ, S or V² or
    # a swapped C_L/C_D is off by ≥ 10 %
    tol = roundoff(AERO_OPS, q * C_SCALE)
    assert abs(drag - q * aero.drag_coefficient(alpha)) <= tol
    assert abs(np.linalg.norm(lift_vec) - q * aero.lift_coefficient(alpha)) <= tol
    # lift ⟂ velocity: exact in the kernel's algebra, so only the ~16 roundings of (ua·ub − ub·ua), the
    # strip sum and the two dot products here remain, of |f|; a lift tilted by 1e-12 rad fails
    assert abs(lift_vec @ vhat) <= roundoff(32, np.linalg.norm(f))
    assert lift_vec @ EN_LEFT > 0  # lift pushes the wing away from the face the air hits
    assert f @ v <= 0  # a translating plate can only lose energy


@pytest.mark.parametrize("alpha", [5.0, 20.0, 45.0, 70.0])
def test_translation_paper_reading_closed_form(alpha):
    V = 2.5
    v, f, _ = _translating(alpha, V, model="paper")
    q = 0.5 * RHO * S * V * V
    tol = roundoff(AERO_OPS, q * C_SCALE)  # as in the quasi-steady test above
    assert abs(f @ EN_LEFT - q * aero.lift_coefficient(alpha)) <= tol
    assert abs(-f @ EC - q * aero.drag_coefficient(alpha)) <= tol
    # exact: f = F_a·e_c + F_b·e_n and both unit vectors have a zero z component (x·0 = 0 exactly)
    assert f[2] == 0.0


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
        # drag dissipates q·|v|³·C_D ≥ 0.37·q·|v|³; lift does no work up to round-off (AERO_OPS roundings
        # of |f|·|v|).  A lift with a component along v, or drag along +v, gives positive power
        assert f @ v <= roundoff(AERO_OPS, np.linalg.norm(f) * np.linalg.norm(v))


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
        # the midpoint rule's error on r² is exactly 1/(12N²) of ∫ = 1/3, i.e. 1/(4N²) relative: only the
        # round-off of the strip sum (AERO_OPS + N roundings of the drag, relative) is left.  A strip
        # placed off its midpoint, or a wrong strip width, changes the error's N² coefficient.
        assert abs(errs[-1] - 1.0 / (4 * n * n)) <= roundoff(AERO_OPS + n, 1.0)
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
            # bit-identical: the mirrored inputs are exact sign flips (products with ±1 and 0), and the
            # kernel then performs the same operations on the same magnitudes; round-to-nearest is
            # symmetric under negation, so every intermediate is the exact mirror image
            np.testing.assert_array_equal(fr, Sm @ f)
            np.testing.assert_array_equal(tr, -Sm @ t)


def test_zero_relative_velocity_gives_zero_force():
    for model in aero.AERO_MODELS:
        wind = np.array([-2.0, 0.3, 0.1])
        f, t = aero.wing_wrench(np.eye(3), np.ones(3), wind, np.zeros(3), "left", wind=wind, model=model)
        # exact: A = v0 − wind = 0 exactly, so |v|² = 0 and every strip force is 0·(…) = 0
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
            # bit-identical: wing_wrench is the batch kernel on a batch of one (same operations per row)
            np.testing.assert_array_equal(fb[i], f)
            np.testing.assert_array_equal(tb[i], t)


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
            # two independent evaluations (affine-in-r̂ kernel vs per-strip vectors): AERO_OPS roundings
            # of the summed strip-force magnitudes.  A strip at a wrong radius or a lift of the wrong
            # sign is off by ~|F|
            sf, st = _strip_scales(np.linalg.norm(v), np.linalg.norm(w), np.linalg.norm(wind), n)
            np.testing.assert_allclose(f, F, rtol=0, atol=roundoff(AERO_OPS, sf))
            np.testing.assert_allclose(t, T, rtol=0, atol=roundoff(AERO_OPS, st))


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


def test_hook_wrench_equals_wing_wrench(model, index, rng):
    for aero_model in aero.AERO_MODELS:
        hook = aero.AeroForce(model, aero_model=aero_model)
        for _ in range(10):
            d = _random_data(model, index, rng)
            hook(model, d)
            for k, side in enumerate(("left", "right")):
                b = index.body[f"wing_{side}"]
                R = d.xmat[b].reshape(3, 3)
                vel = np.zeros(6)
                mujoco.mj_objectVelocity(model, d, mujoco.mjtObj.mjOBJ_XBODY, b, vel, 0)
                f, t = aero.wing_wrench(R, d.xpos[b], vel[3:], vel[:3], side, model=aero_model)
                # the hook shifts cvel (at the subtree CoM) to the wing origin itself, MuJoCo's
                # mj_objectVelocity does it its own way: the origin speed's gross terms are |v_c| and
                # |ω|·(|x_o| + |x_com|) (world positions).  AERO_OPS roundings of the strip-force magnitudes
                root = model.body_rootid[b]
                w_norm = np.linalg.norm(d.cvel[b, :3])
                gross = np.linalg.norm(d.cvel[b, 3:]) + w_norm * (np.linalg.norm(d.xpos[b])
                                                                  + np.linalg.norm(d.subtree_com[root]))
                sf, st = _strip_scales(gross, w_norm, np.linalg.norm(PAPER.wind), hook.n_strips)
                np.testing.assert_allclose(hook.force[k], f, rtol=0, atol=roundoff(AERO_OPS, sf))
                np.testing.assert_allclose(hook.torque[k], t, rtol=0, atol=roundoff(AERO_OPS, st))
                # xfrc is referred to the CoM: same force, torque shifted by (o - c) x F (the shift's
                # cross product is formed from world positions: lever |x_o| + |x_c|)
                lever = np.linalg.norm(d.xpos[b]) + np.linalg.norm(d.xipos[b])
                np.testing.assert_allclose(d.xfrc_applied[b, :3], f, rtol=0, atol=roundoff(AERO_OPS, sf))
                np.testing.assert_allclose(d.xfrc_applied[b, 3:], t + np.cross(d.xpos[b] - d.xipos[b], f),
                                           rtol=0, atol=roundoff(AERO_OPS, st + lever * sf))


def test_generalized_force_is_sum_of_strip_jacobians(model, index, rng):
    """eq. generalized_forces: MuJoCo's Jᵀ·xfrc equals Σ_k J_k(strip point)ᵀ·F_k."""
    for aero_model in aero.AERO_MODELS:
        hook = aero.AeroForce(model, aero_model=aero_model)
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
            scale = np.zeros(model.nv)  # Σ_k |J_k|ᵀ|F_k| + |J_r|ᵀ·|p_k − c|·|F_k|: the terms summed, N or N·m
            pts = aero.strip_points(hook.n_strips)
            for k, side in enumerate(("left", "right")):
                b = index.body[f"wing_{side}"]
                R = d.xmat[b].reshape(3, 3)
                _, _, fa, fb = aero._wrench_kernel(
                    R[None], *_origin_twist(model, d, b), np.array([1.0 if side == "left" else -1.0]),
                    PAPER.wind[None], aero_model, hook.r, hook.c, hook.q)
                en = -(1.0 if side == "left" else -1.0) * R[:, 1]
                jacr = np.zeros((3, model.nv))
                mujoco.mj_jac(model, d, None, jacr, d.xipos[b], b)
                for j in range(hook.n_strips):
                    Fk = fa[0, j] * R[:, 0] + fb[0, j] * en
                    p = d.xpos[b] + R @ pts[j]
                    jacp = np.zeros((3, model.nv))
                    mujoco.mj_jac(model, d, jacp, None, p, b)
                    qfrc_ref += jacp.T @ Fk
                    scale += np.abs(jacp).T @ np.abs(Fk) + np.abs(jacr).T @ (np.linalg.norm(p - d.xipos[b])
                                                                           * np.abs(Fk))
            # Jacobian entries (~3 roundings of world lever arms), Jᵀ·F (3), the sum over 2 × 16 strips
            # on one side; force and torque sums (16 + 18), the CoM shift (3) and Jᵀ (6) on the other:
            # 64 roundings of the summed terms.  A strip force applied at the wrong point (e.g. the CoM
            # instead of its strip) moves the hinge torques by |F|·lever ≫ this
            err = np.abs(qfrc_mj - qfrc_ref)
            assert np.all(err <= roundoff(64, scale)), np.max(err / scale)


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
    assert np.all(d.xfrc_applied[others] == 0)  # exact: rows the hook does not write stay 0.0
    assert np.all(np.abs(d.xfrc_applied[wings]) > 0)
    np.testing.assert_array_equal(d.xfrc_applied[wings, :3], hook.force)  # bit-identical: the same numbers copied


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

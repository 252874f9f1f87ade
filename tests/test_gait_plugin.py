"""The native exact constraint ``aerobat.gait_constraint`` and the native engine, against the
Python references (constraint.ExactConstraint, gait.py, simulate(backend="python")).

Error model for λ: both paths solve the same 8×8 SPD system S·λ = θ̈_c − J·M⁻¹·f, in different
forms (the C plugin: columns of M⁻¹ by MuJoCo's sparse LDLᵀ solves, then an 8×8 Cholesky; the
reference: a Schur complement with a 6×6 Cholesky of the dense M).  Backward-stable solves give a
relative error ≤ c·n·eps·κ, κ the condition number of M (the wing's 1e-7 kg·m² inertias against the
16.9-g body make κ ≈ 1e5 here), n = 14: ≈ 14·2e-16·1e5 ≈ 3e-10 in the worst case; LAM_REL = 1e-8
leaves a factor 30 for c, while a wrong term (a missing force, a sign) is an O(1) error.
"""

from __future__ import annotations

import mujoco
import mujoco.rollout
import numpy as np
import pytest

import aerobat_mj as ab
from aerobat_mj import native
from aerobat_mj.batch import simulate_batch
from aerobat_mj.constraint import ClosedLoopTarget, ExactConstraint, gait_state, inert_actuators
from aerobat_mj.gait import FlappingGait, PerchingGait, PerchingOffset
from aerobat_mj.model import (
    AerobatIndex,
    flight_model_xml,
    flight_scene_xml,
    gait_instance,
    load_aero_model,
    load_flight_model,
    model_path,
)
from aerobat_mj.optimize import BatchEvaluator, GaitProblem

pytestmark = pytest.mark.skipif(not native.available(), reason=f"native plugins: {native.status()}")

LAM_REL = 1e-8
"""λ plugin vs reference, relative to max|λ| (module docstring)."""
QPOS_2S = 1e-9
"""Native vs Python exact run, paper gait, 2 s at RK4 0.2 ms (the issue's bound): λ differs by
~1e-12 relative per stage (measured 7.5e-13, bounded above), so each step differs by ~1e-12·h²·|q̈|
plus round-off of q, and 10⁴ steps accumulate ≤ 1e-11 before the trajectory's sensitivity growth
(≤ 30 over 2 s, docs/VALIDATION.md): ≈ 3e-10."""

GAITS = [
    FlappingGait.paper(),
    PerchingGait.paper(),
    ClosedLoopTarget(PerchingGait.paper()),
    ClosedLoopTarget(PerchingGait(FlappingGait.paper(), PerchingOffset(d=np.deg2rad([10, 5, -3, 2]), t0=0.2,
                                                                         symmetry="mirror")),
                     kp=50, kd=30, feedforward=False),
]


@pytest.mark.parametrize("k", range(len(GAITS)))
def test_lambda_equals_the_python_reference_and_the_hinges_follow_the_command(k):
    g = GAITS[k]
    fm, am = load_flight_model(), inert_actuators(load_aero_model())
    fd, ad = mujoco.MjData(fm), mujoco.MjData(am)
    ix = AerobatIndex(fm)
    adr = fm.plugin_stateadr[gait_instance(fm)]
    hook = ExactConstraint(am, g)
    rng = np.random.default_rng(100 + k)
    for _ in range(250):
        q = fm.qpos0.copy()
        quat = rng.normal(size=4)
        q[3:7] = quat / np.linalg.norm(quat)
        q[7:] = rng.uniform(-2, 2, 8)
        v = rng.normal(size=14) * 5
        t = rng.uniform(0, 1.6)
        for d in (fd, ad):
            d.qpos[:], d.qvel[:], d.time = q, v, t
        fd.plugin_state[adr:adr + 24] = gait_state(g)
        fd.xfrc_applied[2] = ad.xfrc_applied[2] = rng.normal(size=6) * 0.01
        mujoco.mj_forward(fm, fd)
        mujoco.mj_forward(am, ad)
        hook(am, ad)
        scale = np.abs(hook.lam).max()
        assert np.abs(fd.actuator_force - hook.lam).max() <= LAM_REL * scale
        # the whole point: the hinges accelerate exactly as commanded (same error model, on q̈)
        acc = fd.qacc[ix.dof_adr]
        assert np.abs(acc - hook.theta_ddot_c).max() <= LAM_REL * max(1.0, np.abs(hook.theta_ddot_c).max())


def test_user_applied_forces_are_part_of_tau():
    """qfrc_applied on the free joint changes λ so that the hinges still follow θ̈_c."""
    fm = load_flight_model()
    d = mujoco.MjData(fm)
    ix = AerobatIndex(fm)
    mujoco.mj_resetDataKeyframe(fm, d, fm.key("paper_gait").id)
    mujoco.mj_forward(fm, d)
    lam0, acc0 = d.actuator_force.copy(), d.qacc[ix.dof_adr].copy()
    d.qfrc_applied[0:6] = [0.05, -0.02, 0.1, 1e-3, -2e-3, 5e-4]
    mujoco.mj_forward(fm, d)
    assert np.abs(d.actuator_force - lam0).max() > 1e-4
    assert np.abs(d.qacc[ix.dof_adr] - acc0).max() <= LAM_REL * np.abs(acc0).max()


def test_native_exact_run_equals_the_python_reference_over_two_seconds():
    a = ab.simulate(None, 2.0)
    b = ab.simulate(None, 2.0, backend="python")
    assert a.meta["constraint_backend"] == "plugin" and b.meta["constraint_backend"] == "python"
    assert np.abs(a.qpos - b.qpos).max() <= QPOS_2S
    assert np.abs(a.torque - b.torque).max() <= 1e3 * QPOS_2S * np.abs(b.torque).max()
    assert a.gait_cost() == pytest.approx(b.gait_cost(), rel=1e3 * QPOS_2S)


def test_falling_cat_conserves_angular_momentum_natively():
    """No air, no gravity torque about the CoM: Π stays at its initial 0 up to RK4's O(h⁴) error;
    halving h must cut the drift by ~16 (here > 8: the order, not a CPU's number)."""
    drift = []
    for h in (4e-4, 2e-4):
        tr = ab.simulate(None, 0.3, aero=None, timestep=h)
        assert tr.meta["constraint_backend"] == "plugin"
        drift.append(np.abs(tr.angular_momentum).max())
    assert drift[1] < drift[0] / 8
    assert drift[1] < 1e-9  # kg·m²/s, against |Π| of the flapping bodies ~1e-3


def test_batch_member_equals_the_single_run_bit_for_bit():
    rng = np.random.default_rng(0)
    gaits = [FlappingGait.paper()] + [FlappingGait.from_k1(ab.params.PAPER_K1_DEG + rng.normal(size=11))
                                      for _ in range(2)] + [ClosedLoopTarget(PerchingGait.paper())]
    r = simulate_batch(gaits, 0.2, constraint="exact", nthread=2, wind=[(-2, 0, 0)] * 3 + [(-1, 0.5, 0)])
    assert not r.failed
    for k in (0, 2, 3):
        s = ab.simulate(gaits[k], 0.2, wind=r.trajectories[k].meta["wind"])
        for f in ("qpos", "qvel", "torque", "aero_force", "angular_momentum", "com_pos"):
            assert np.array_equal(getattr(s, f), getattr(r.trajectories[k], f)), (k, f)
    costs = simulate_batch(gaits, 0.2, constraint="exact", nthread=1, returns="costs",
                           wind=[(-2, 0, 0)] * 3 + [(-1, 0.5, 0)]).costs
    # the same members in costs mode, one thread: the same sums up to their summation order
    assert np.allclose(costs, [t.gait_cost() for t in r.trajectories], rtol=1e-13, atol=0)


def test_batch_evaluator_runs_the_exact_constraint_and_matches_the_serial_cost():
    p = GaitProblem(duration=0.1)
    ev = BatchEvaluator(p, nthread=2)
    assert ev.constraint == "exact"
    x = [p.x0, p.x0 + 0.5]
    got = ev(x)
    ref = [p.cost(xi) for xi in x]
    assert np.allclose(got, ref, rtol=1e-12, atol=0)


def test_a_python_callable_gait_falls_back_with_a_note(capsys, monkeypatch):
    monkeypatch.setattr(ab.engine.plan, "_NOTED", set())  # the note is once per process: as if first
    base = FlappingGait.paper()

    def custom(t):
        return base(t)

    tr = ab.simulate(custom, 0.01)
    assert tr.meta["constraint_backend"] == "python"
    assert "not expressible" in capsys.readouterr().err
    with pytest.raises(ValueError, match="cannot express"):
        ab.simulate(custom, 0.01, backend="native")


@pytest.mark.parametrize("change, fragment", [
    ('<geom name="torso_visual" class="torso_visual"/>',
     '<geom name="torso_visual" class="torso_visual" contype="1" conaffinity="1"/>'),
])
def test_models_the_exact_lambda_cannot_serve_are_refused(change, fragment):
    xml = flight_model_xml().replace(change, fragment)
    with pytest.raises(ValueError, match="collide"):
        mujoco.MjData(mujoco.MjModel.from_xml_string(xml))


def test_limits_and_equalities_are_refused():
    xml = flight_model_xml().replace('<joint name="elbow_left" class="elbow"/>',
                                     '<joint name="elbow_left" class="elbow" limited="true" range="-1 1"/>')
    with pytest.raises(ValueError, match="limited"):
        mujoco.MjData(mujoco.MjModel.from_xml_string(xml))
    xml = flight_model_xml().replace("  <sensor>", '  <equality><joint joint1="elbow_left" joint2="elbow_right"/>'
                                     "</equality>\n  <sensor>", 1)
    with pytest.raises(ValueError, match="equality"):
        mujoco.MjData(mujoco.MjModel.from_xml_string(xml))


@pytest.mark.parametrize("key, value", [("k1", "1 2 3"), ("frequency", "0"), ("perching", "maybe"),
                                        ("target", "pid"), ("kp", "-1"), ("d", "x y z w")])
def test_bad_gait_config_is_refused_naming_key_and_value(key, value):
    import re

    xml, n = re.subn(f'<config key="{key}" value="[^"]*"/>', f'<config key="{key}" value="{value}"/>',
                     flight_model_xml())
    assert n == 1
    with pytest.raises(ValueError) as err:
        mujoco.MjData(mujoco.MjModel.from_xml_string(xml))
    assert f'{key}="{value}"' in str(err.value)


def test_committed_flight_files_match_their_generators():
    assert model_path().with_name("aerobat_flight.xml").read_text() == flight_model_xml()
    assert model_path().with_name("scene_flight.xml").read_text() == flight_scene_xml()


def test_the_flight_scene_flaps_and_flies_in_plain_mujoco():
    """Opened from the file alone (rollout, no package code in the loop), from rest at the paper-gait
    keyframe: the closed-loop target pulls the hinges onto the paper's gait, as the linear law
    ë = −kp·e − kd·ė says (e = θ − θ_r, kp = kd = 120): once its fast mode (rate ≈ 119/s) has died,
    every joint's error decays as exp(−λ₁·t), λ₁ = (kd − √(kd² − 4kp))/2 ≈ 1.008/s.  RK4 at 0.2 ms
    integrates that ODE to ~(λ·h)⁴ ≈ 1e-15 relative, so the ratio e(2 s)/e(1 s) is exp(−λ₁) to
    the round-off of e (|θ| ≈ 1 rad against |e| ≈ 0.1: ~1e-14); 1e-6 allows for the aero and
    inertial forces, which the exact λ cancels only to round-off.  The air acts, and MuJoCo raises
    no warning."""
    m = mujoco.MjModel.from_xml_path(str(model_path().with_name("scene_flight.xml")))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("paper_gait").id)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    s0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, s0, spec)
    n = int(round(1.0 / m.opt.timestep))
    state, _ = mujoco.rollout.rollout(m, d, s0[None], nstep=2 * n)
    assert np.isfinite(state).all()
    ix = AerobatIndex(m)
    g = FlappingGait.paper()

    def error(row):
        return ix.joints(row[1:1 + m.nq]) - g(float(row[0]))[0]

    e1, e2 = error(state[0, n - 1]), error(state[0, 2 * n - 1])
    lam1 = (120 - np.sqrt(120 ** 2 - 4 * 120)) / 2
    big = np.abs(e1) > 1e-3  # joints that started off their gait rate
    assert big.sum() >= 4
    np.testing.assert_allclose(e2[big] / e1[big], np.exp(-lam1), rtol=1e-6)
    d2 = mujoco.MjData(m)
    mujoco.mj_setState(m, d2, state[0, -1], spec)
    mujoco.mj_forward(m, d2)
    assert np.abs(d2.qfrc_passive).max() > 1e-3  # air on the wings
    assert all(d2.warning[i].number == 0 for i in range(len(d2.warning)))

"""The native exact constraint ``aerobat.gait_constraint`` and the native engine, against the
Python references (constraint.ExactConstraint, gait.py, simulate(backend="python")).

Error model for λ: both paths evaluate the same block-row formula (the hinges' accelerations a are
given, so M_oo·q̈_o = f_o − M_oh·a over the six free-joint dofs o, then λ = M_ho·q̈_o + M_hh·a − f_h),
each with one dense Cholesky solve of the 6×6 block M_oo (the plugin: MuJoCo's mju_cholFactor and
mju_cholSolve; the reference: the numba kernel's own loops), in different operation orders.  A
Cholesky solve is backward stable with an error that depends on the condition number of the
diagonally scaled block, κ(D⁻¹M_ooD⁻¹) (D² = diag M_oo; van der Sluis), not on its mixed units
(kg for translation, kg·m² for rotation): so q̈_o carries a relative error ≤ c·6·eps·κ, and λ's
14-term sums add ~14·eps, both relative to the largest term S of the sums.  Over this file's random
states κ ≤ 229 and S ≤ 4.5e3·max|λ| (measured), so |Δλ| ≤ (6·229 + 14)·eps·4.5e3·max|λ| ≈ 1.4e-9·max|λ|;
LAM_REL = 1e-8 leaves a factor 7 for c, while a wrong term (a missing force, a sign) is an O(1) error.
The agreement measured is 2e-14.
"""

from __future__ import annotations

import copy
import ctypes
import json
import re
import subprocess
import sys
from pathlib import Path

import mujoco
import mujoco.rollout
import numpy as np
import pytest

import aerobat_mj as ab
from aerobat_mj import engine, native
from aerobat_mj.batch import simulate_batch
from aerobat_mj.constraint import (
    GAIT_STATE_SIZE,
    ClosedLoopTarget,
    ExactConstraint,
    gait_state,
    inert_actuators,
    pd_gains,
)
from aerobat_mj.gait import FlappingGait, PerchingGait, PerchingOffset, PhaseShiftedGait
from aerobat_mj.model import (
    GAIT_PLUGIN_STATE_SIZE,
    SERVO_STATE_OFFSET,
    AerobatIndex,
    flight_model_xml,
    flight_scene_xml,
    gait_instance,
    load_aero_model,
    load_flight_model,
    model_path,
)
from aerobat_mj.native import build as native_build
from aerobat_mj.native import layout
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
        fd.plugin_state[adr:adr + GAIT_STATE_SIZE] = gait_state(g)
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
    xml, n = re.subn(f'<config key="{key}" value="[^"]*"/>', f'<config key="{key}" value="{value}"/>',
                     flight_model_xml())
    assert n == 1
    with pytest.raises(ValueError) as err:
        mujoco.MjData(mujoco.MjModel.from_xml_string(xml))
    assert f'{key}="{value}"' in str(err.value)


def test_committed_flight_files_match_their_generators():
    assert model_path().with_name("aerobat_flight.xml").read_text() == \
        flight_model_xml(airspeed=native.FILE_AIRSPEED["aerobat_flight.xml"])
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


# --- the state layout: one table (aerobat_mj/native/layout.py) --------------------------------------

def test_the_library_was_built_from_the_layout_table():
    """The library embeds the layout of the header it was compiled with (generated from the table by
    build.py); the model's state size and the Python constants are the table's."""
    lib = ctypes.CDLL(native.status().library)
    built = ctypes.string_at(ctypes.addressof(ctypes.c_char.in_dll(lib, "aerobat_gait_state_layout"))).decode()
    assert built == layout.signature()
    info = json.loads((Path(native.status().library).parent / native_build.BUILD_INFO_NAME).read_text())
    assert info["gait_state_layout"] == layout.signature()
    fm = load_flight_model()
    assert fm.plugin_statenum[gait_instance(fm)] == layout.NSTATE == GAIT_PLUGIN_STATE_SIZE
    assert SERVO_STATE_OFFSET == layout.OFFSET["servo_kp"] and GAIT_STATE_SIZE == layout.GAIT_SIZE
    # the table is contiguous, and the header states every offset it holds
    ends = [layout.OFFSET[f.name] + f.size for f in layout.FIELDS]
    assert [layout.OFFSET[f.name] for f in layout.FIELDS[1:]] == ends[:-1] and ends[-1] == layout.NSTATE
    header = layout.header_text()
    for f in layout.FIELDS:
        assert re.search(rf"^  {f.c_name} = +{layout.OFFSET[f.name]},", header, re.M), f.name


def test_the_layout_imports_without_mujoco():
    code = ("import sys, aerobat_mj.native, aerobat_mj.native.layout as L\n"
            "assert 'mujoco' not in sys.modules, 'mujoco was imported'\n"
            "print(L.NSTATE, L.GAIT_SIZE)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [str(layout.NSTATE), str(layout.GAIT_SIZE)]


def test_pack_and_unpack_are_inverse_and_refuse_bad_fields_in_one_line():
    g = ClosedLoopTarget(PerchingGait(PhaseShiftedGait(FlappingGait.paper(), 0.02), PerchingOffset.paper()))
    fields = layout.unpack(gait_state(g), layout.GAIT_FIELDS)
    assert fields["shift"] == 0.02 and fields["perching"] == 1.0 and fields["closed"] == 1.0
    np.testing.assert_array_equal(layout.pack(fields), gait_state(g))
    with pytest.raises(ValueError, match="missing fields \\['shift'\\]") as err:
        layout.pack({k: v for k, v in fields.items() if k != "shift"})
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="'d' must be 4 finite"):
        layout.pack(fields | {"d": [1.0, 2.0]})
    with pytest.raises(ValueError, match=f"{layout.NSTATE} numbers"):
        layout.unpack(np.zeros(3))


def test_gait_state_packs_the_shift_and_refuses_what_the_shift_cannot_express():
    """The plugin shifts the flapping base only; a shift around a perching offset or a closed loop
    (which Python would shift too) has no native form, so it runs in Python."""
    f = FlappingGait.paper()
    assert layout.unpack(gait_state(PhaseShiftedGait(PhaseShiftedGait(f, 0.01), 0.02)))["shift"] == 0.01 + 0.02
    assert gait_state(PhaseShiftedGait(PerchingGait.paper(), 0.01)) is None
    assert gait_state(PhaseShiftedGait(ClosedLoopTarget(f), 0.01)) is None
    assert gait_state(PerchingGait(ClosedLoopTarget(f), PerchingOffset.paper())) is None
    assert gait_state(ClosedLoopTarget(PerchingGait(PhaseShiftedGait(f, 0.01), PerchingOffset.paper()))) is not None


# --- from the MJCF config to the state ----------------------------------------------------------------

_K1_DEG = [-60.0, -10.0, -40.0, -5.0, 40.0, 12.0, 20.0, 25.0, -80.0, -100.0, -70.0]
CONFIG = {"k1": " ".join(map(str, _K1_DEG)), "frequency": "7.5", "perching": "on", "t0": "0.31",
          "T": "0.17", "d": "10 -5 3 2", "symmetry": "mirror", "target": "closed", "kp": "50", "kd": "30",
          "feedforward": "false", "shift": "0.0123"}
"""Every gait key away from its default (degrees in the config, seconds, the other choice)."""
CONFIG_GAIT = ClosedLoopTarget(
    PerchingGait(PhaseShiftedGait(FlappingGait.from_k1(_K1_DEG, 7.5), 0.0123),
                 PerchingOffset(d=np.deg2rad([10.0, -5.0, 3.0, 2.0]), t0=0.31, T=0.17, symmetry="mirror")),
    kp=50.0, kd=30.0, feedforward=False)
"""The same gait in Python."""


def _configured_flight_xml(config: dict) -> str:
    xml = flight_model_xml()
    for key, value in config.items():
        row = f'<config key="{key}" value="{value}"/>'
        xml, n = re.subn(f'<config key="{key}" value="[^"]*"/>', row, xml)
        if n == 0:  # a key the generator leaves at its default: add it to the gait instance
            xml = xml.replace('      <instance name="gait">\n', f'      <instance name="gait">\n        {row}\n', 1)
    return xml


def test_the_config_reaches_the_state_away_from_the_defaults():
    """Degrees → radians (both sides multiply by the same double π/180, so the states are equal bit
    for bit), symmetry=mirror, feedforward=false, perching=on, target=closed and shift land in the
    fields gait_state writes for the same gait in Python; and the λ the plugin then applies is the
    Python reference's (the module's error model)."""
    fm = mujoco.MjModel.from_xml_string(_configured_flight_xml(CONFIG))
    fd = mujoco.MjData(fm)
    adr = fm.plugin_stateadr[gait_instance(fm)]
    state = fd.plugin_state[adr:adr + layout.NSTATE].copy()
    np.testing.assert_array_equal(state[:GAIT_STATE_SIZE], gait_state(CONFIG_GAIT))
    fields = layout.unpack(state)
    assert fields["right_sign"] == 1.0 and fields["feedforward"] == 0.0 and fields["shift"] == 0.0123
    fd.plugin_state[adr:adr + layout.NSTATE] = 0.0
    mujoco.mj_resetData(fm, fd)  # reset: the config stored at init, again
    np.testing.assert_array_equal(fd.plugin_state[adr:adr + layout.NSTATE], state)
    am = inert_actuators(load_aero_model())
    ad = mujoco.MjData(am)
    hook = ExactConstraint(am, CONFIG_GAIT)
    rng = np.random.default_rng(41)
    for _ in range(50):
        q = fm.qpos0.copy()
        quat = rng.normal(size=4)
        q[3:7] = quat / np.linalg.norm(quat)
        q[7:] = rng.uniform(-2, 2, 8)
        v, t = rng.normal(size=14) * 5, rng.uniform(0, 0.8)
        for d in (fd, ad):
            d.qpos[:], d.qvel[:], d.time = q, v, t
        mujoco.mj_forward(fm, fd)
        mujoco.mj_forward(am, ad)
        hook(am, ad)
        assert np.abs(fd.actuator_force - hook.lam).max() <= LAM_REL * np.abs(hook.lam).max()


def test_without_gait_config_the_state_is_the_papers_open_loop_gait():
    """The plugin's own defaults (when a key is unset) are the paper's constants of params.py."""
    xml = re.sub(r'\s*<config key="(k1|frequency|perching|t0|T|d|symmetry|target|kp|kd|feedforward)"[^\n]*', "",
                 flight_model_xml())
    fm = mujoco.MjModel.from_xml_string(xml)
    fd = mujoco.MjData(fm)
    adr = fm.plugin_stateadr[gait_instance(fm)]
    expect = layout.unpack(gait_state(FlappingGait.paper()), layout.GAIT_FIELDS) | \
        {"d": np.deg2rad(ab.params.PAPER_K2[1])}  # the offset's default amplitudes, unused while perching is off
    got = layout.unpack(fd.plugin_state[adr:adr + layout.NSTATE])
    for name, value in expect.items():
        np.testing.assert_array_equal(got[name], value, err_msg=name)
    assert not got["servo_kp"].any() and not got["servo_inertia"].any()


# --- the phase-shifted base natively -------------------------------------------------------------------

SHIFTED = PerchingGait(PhaseShiftedGait(FlappingGait.paper(), 0.037), PerchingOffset.paper())
"""A perching gait on a phase-shifted base (the control study's and the env's kind of gait)."""


@pytest.mark.parametrize("closed", [False, True])
def test_a_phase_shifted_perching_gait_runs_natively_as_in_python(closed):
    """SHIFTED over 1.5 s (through the whole offset, t0 = 1.07 s), open loop and in the closed loop
    (where the offset acts: in open loop θ̈_c = θ̈_r, and the triangle's θ̈ is 0): native vs the
    Python reference within QPOS_2S (its error model holds for any run up to 2 s of these gaits); the
    shift of the base, and in the closed loop the offset's timing, matter by far more than that."""
    wrap = ClosedLoopTarget if closed else (lambda g: g)
    a = ab.simulate(wrap(SHIFTED), 1.5)
    b = ab.simulate(wrap(SHIFTED), 1.5, backend="python")
    assert a.meta["constraint_backend"] == "plugin" and b.meta["constraint_backend"] == "python"
    assert np.abs(a.qpos - b.qpos).max() <= QPOS_2S
    unshifted = ab.simulate(wrap(PerchingGait(FlappingGait.paper(), PerchingOffset.paper())), 1.5)
    assert np.abs(unshifted.qpos - a.qpos).max() > 1e6 * QPOS_2S
    if closed:  # the offset is not shifted: shifting it too is another run
        both = ab.simulate(wrap(PhaseShiftedGait(PerchingGait(FlappingGait.paper(), PerchingOffset.paper()), 0.037)),
                           1.5, backend="python")
        assert np.abs(both.qpos - a.qpos).max() > 1e6 * QPOS_2S


# --- integrators and copies ------------------------------------------------------------------------------

def _servo_model() -> mujoco.MjModel:
    """The flight model on the servo law with PD mode's gains (320 Hz), 4 strips: implicitfast, 0.1 ms."""
    kp, kv, inertia = pd_gains(load_flight_model(n_strips=4), bandwidth_hz=320.0)
    return mujoco.MjModel.from_xml_string(flight_model_xml(law="servo", servo_kp=kp, servo_kv=kv,
                                                           servo_inertia=inertia, n_strips=4))


@pytest.mark.parametrize("integrator, flags", [("RK4", 0), ("euler", int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP))])
def test_the_servo_law_refuses_an_integrator_it_cannot_run_on(integrator, flags, capfd, tmp_path, monkeypatch):
    """RK4 (four stages; the servos' damping, joint damping, explicit) diverges within 3 steps at
    0.1 ms, Euler without its implicit joint damping within 6: init refuses both, naming what it
    found and what it needs, when the model compiles or an MjData is made."""
    monkeypatch.chdir(tmp_path)  # MuJoCo logs warnings to ./MUJOCO_LOG.TXT
    m = _servo_model()
    m.opt.integrator = engine.INTEGRATORS[integrator]
    m.opt.disableflags |= flags
    with pytest.raises(mujoco.FatalError, match="plugin->init failed"):
        mujoco.MjData(m)
    line = [ln for ln in capfd.readouterr().err.splitlines() if "aerobat.gait_constraint" in ln][-1]
    name = {"RK4": "RK4", "euler": "Euler"}[integrator]
    assert "servo law" in line and f"found integrator {name}" in line and "needs implicitfast or implicit" in line
    if integrator == "RK4":
        xml = flight_model_xml(law="servo", servo_kp=np.full(8, 1e-3), servo_kv=np.full(8, 1e-5)).replace(
            'integrator="implicitfast"', 'integrator="RK4"', 1)
        with pytest.raises(ValueError, match="found integrator RK4; it needs implicitfast or implicit"):
            mujoco.MjModel.from_xml_string(xml)


def test_the_servo_law_on_euler_is_implicitfast_bit_for_bit():
    """Euler's implicit joint damping solves (M + h·D)·q̈ = f, the system implicitfast forms when the
    joint damping is the model's only velocity derivative (an actuator plugin and a passive plugin
    contribute none), so both integrators give the same numbers: Euler is admitted."""
    runs = []
    for integrator in ("euler", "implicitfast"):
        m = _servo_model()
        m.opt.integrator = engine.INTEGRATORS[integrator]
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = engine.initial_state(m, FlappingGait.paper())
        for _ in range(300):
            mujoco.mj_step(m, d)
        runs.append(np.concatenate([d.qpos, d.qvel]))
    assert np.isfinite(runs[0]).all() and np.array_equal(runs[0], runs[1])


def test_a_copied_mjdata_carries_its_own_copy_of_the_plugin_data():
    """mj_copyData into a new MjData, and into one made for a model with another config of the same
    size (aero: another strip count, so another block size; gait: another law-free config): the
    copies step exactly as the original, and outlive it."""
    fm = load_flight_model()
    src = mujoco.MjData(fm)
    mujoco.mj_resetDataKeyframe(fm, src, fm.key("paper_gait").id)
    for _ in range(20):
        mujoco.mj_step(fm, src)
    other = load_flight_model(n_strips=7, density=2.0, target="open", k1_deg=_K1_DEG)
    copies = [copy.copy(src), mujoco.MjData(other)]
    mujoco.mj_copyData(copies[1], fm, src)
    ref = copy.deepcopy(src)
    del src
    for _ in range(50):
        mujoco.mj_step(fm, ref)
        for c in copies:
            mujoco.mj_step(fm, c)
    for c in copies:
        np.testing.assert_array_equal(c.qpos, ref.qpos)
        np.testing.assert_array_equal(c.actuator_force, ref.actuator_force)
    mujoco.mj_resetData(fm, copies[1])  # the copied config, not the other model's, sets the reset value
    fresh = mujoco.MjData(fm)
    np.testing.assert_array_equal(copies[1].plugin_state, fresh.plugin_state)


def test_the_docs_hold_the_layout_table():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "PLUGINS.md").read_text()
    block = doc.split("<!-- layout:begin -->\n", 1)[1].split("<!-- layout:end -->", 1)[0]
    assert block == layout.markdown_table()

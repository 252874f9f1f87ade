"""The engine (aerobat_mj.engine): the run plan, the native engine's pieces against independent paths.

Most comparisons are bit for bit: they hold because the compared paths perform the same floating-point
operations on the same inputs (the reason is stated at each assertion), so any difference is a defect of
the shared code, not round-off.  The one tolerance (the vectorised guard's peaks) has its error model
written where it is used.
"""

from __future__ import annotations

import copy
import json as _json

import mujoco
import mujoco.rollout
import numpy as np
import pytest
from _states import roundoff

from aerobat_mj import engine, native
from aerobat_mj.batch import simulate_batch
from aerobat_mj.constraint import GAIT_STATE_SIZE, gait_state
from aerobat_mj.control import simulate_controlled
from aerobat_mj.gait import (
    JOINT_ORDER,
    ClosedLoopTarget,
    FlappingGait,
    PerchingGait,
    PerchingOffset,
    PhaseShiftedGait,
    RollTarget,
    RollTargets,
    describe_gait,
)
from aerobat_mj.model import (
    AerobatIndex,
    aero_instance,
    flight_model_xml,
    gait_instance,
    load_aero_model,
    load_model,
)
from aerobat_mj.sim import simulate
from aerobat_mj.trajectory import euler_zyx_continuous, quat_to_mat

needs_native = pytest.mark.skipif(not native.available(), reason="native plugins not built")

G = FlappingGait.paper()
PERCH = PerchingGait(G, PerchingOffset(d=np.deg2rad([5.0, -3.0, 4.0, 2.0]), t0=0.004, T=0.005))
FIELDS = ("time", "qpos", "qvel", "joints", "joint_rates", "target", "omega_body", "euler", "angular_momentum",
          "com_pos", "com_vel", "torque", "aero_force", "aero_torque")


def _same(a, b, fields=FIELDS) -> None:
    for f in fields:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape and np.array_equal(x, y), f


@needs_native
def test_trajectory_assembly_equals_an_independent_rollout_of_the_flight_model():
    """simulate() (native) against this test's own rollout of the flight model and its own reading
    of the state and sensor rows (the assembly the native paths had before the engine)."""
    duration, wind = 0.01, np.array([-1.0, 0.5, 0.0])
    tr = simulate(PERCH, duration, wind=wind)
    cfg = engine.SimConfig.make(duration, "exact", "quasi-steady", wind, None, None, None, "stage", 1.0)
    m = copy.copy(engine.native_exact_model(cfg.aero, cfg.n_strips))
    m.opt.timestep, m.opt.integrator = cfg.timestep, mujoco.mjtIntegrator.mjINT_RK4
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    d = mujoco.MjData(m)
    ga, aa = m.plugin_stateadr[gait_instance(m)], m.plugin_stateadr[aero_instance(m)]
    d.plugin_state[ga:ga + GAIT_STATE_SIZE] = gait_state(PERCH)
    d.plugin_state[aa:aa + 3] = wind
    d.qpos[:], d.qvel[:] = engine.initial_state(m, PERCH)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    x0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, x0, spec)
    n = int(round(duration / cfg.timestep))
    st, sd = mujoco.rollout.rollout(m, d, x0[None], nstep=n)
    states = np.vstack([x0, st[0]])
    mujoco.mj_setState(m, d, states[-1], spec)
    mujoco.mj_forward(m, d)
    sens = np.vstack([sd[0], d.sensordata])

    def col(name):
        i = m.sensor(name).id
        return sens[:, m.sensor_adr[i]:m.sensor_adr[i] + m.sensor_dim[i]]

    ix = AerobatIndex(m)
    qp, qv = states[:, 1:1 + m.nq], states[:, 1 + m.nq:1 + m.nq + m.nv]
    wrench = col("wing_wrench").reshape(-1, 2, 6)
    # bit-identical: the same rollout (same model, state and plugin state), read by index
    expect = {"time": states[:, 0], "qpos": qp, "qvel": qv, "joints": ix.joints(qp), "joint_rates": ix.joint_rates(qv),
              "target": PERCH(states[:, 0])[0], "omega_body": qv[:, 3:6],
              "euler": euler_zyx_continuous(quat_to_mat(qp[:, 3:7])), "angular_momentum": col("angular_momentum"),
              "com_pos": col("com_pos"), "com_vel": col("com_vel"),
              "torque": np.column_stack([col(f"lambda_{j}")[:, 0] for j in JOINT_ORDER]),
              "aero_force": wrench[:, :, 0:3], "aero_torque": wrench[:, :, 3:6]}
    for f, v in expect.items():
        assert np.array_equal(getattr(tr, f), v), f
    assert tr.meta["backend"] == "native" and tr.meta["constraint_backend"] == "plugin"


@needs_native
def test_a_batch_of_one_is_simulate_and_chunks_do_not_matter():
    gaits = [PERCH, ClosedLoopTarget(G)]
    singles = [simulate(g, 0.01) for g in gaits]
    for k, g in enumerate(gaits):
        one = simulate_batch([g], 0.01, constraint="exact")
        _same(one[0], singles[k])  # bit-identical: the same engine call (run_native) on the same member
    both = simulate_batch(gaits, 0.01, constraint="exact", nthread=2)
    for k in range(2):
        _same(both[k], singles[k])  # members do not interact; the threads run the same code per member
    cfg = engine.SimConfig.make(0.01, "exact", "quasi-steady", (-2, 0, 0), None, None, None, "stage", 1.0)
    runs = [engine.run_native(cfg, gaits, [0.01, 0.006], [(-2, 0, 0)] * 2, [None] * 2, chunk_steps=c,
                              cost_weights=(5, 5, 5, 1e-5)) for c in (7, 50)]
    # bit-identical: the rollout continues from the full physics state, so where it is cut is invisible
    assert np.array_equal(runs[0].state, runs[1].state, equal_nan=True)
    assert np.array_equal(runs[0].sens, runs[1].sens, equal_nan=True)
    assert list(runs[0].steps) == [50, 30] and not runs[0].failures
    short = runs[0].trajectory(1)
    assert len(short) == 31 and short.meta["duration"] == 0.006
    _same(short, simulate(ClosedLoopTarget(G), 0.006))  # a member stops after its own duration
    # costs: per sample the same z·Q·z in the same order, the chunks only split the sum ... up to the
    # grouping of the per-chunk sums: ≤ (samples + chunks) roundings of the total
    assert runs[0].costs == pytest.approx(runs[1].costs, rel=float(roundoff(50 + 8, 1.0)), abs=0)


@needs_native
@pytest.mark.filterwarnings("ignore:timestep .* is beyond the largest validated")
def test_one_failure_record_for_simulate_and_the_batch(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs the blow-up's warnings to ./MUJOCO_LOG.TXT
    wild = FlappingGait.from_k1([0, 0, 0, 0, 100, 100, 100, 100, 0, 0, 0])
    kw = dict(timestep=5e-3, allow_unvalidated_timestep=True)
    with pytest.raises(engine.SimulationDiverged) as err:
        simulate(wild, 0.5, **kw)
    res = simulate_batch([G, wild], 0.5, constraint="exact", **kw)
    assert list(res.failed) == [1] and not res.ok[1] and res.ok[0]
    # the same engine scan on the same samples: the same time and the same one-line message
    assert res.failed[1] == err.value.time and res.messages[1] == str(err.value)
    assert "\n" not in res.messages[1] and np.isnan(res.costs[1])
    tr = res[1]
    assert tr.time[-1] < err.value.time and tr.meta["failed"]["time"] == err.value.time
    _same(res[0], simulate(G, 0.5, **kw))  # the good member runs on, unaffected


def test_vectorised_guard_scan_agrees_with_the_sample_check():
    rng = np.random.default_rng(4)
    n = 40
    t = np.arange(n) * 1e-3
    com_pos = np.array([0.0, 0.0, 1.0]) + rng.normal(scale=1e-3, size=(n, 3))
    com_vel = rng.normal(scale=0.1, size=(n, 3))
    torso_vel = com_vel + rng.normal(scale=1.0, size=(n, 3))
    torso_vel[25] = com_vel[25] + [500.0, 0.0, 0.0]        # a relative speed far beyond the bound
    make = lambda: engine.DivergenceGuard(G, com_pos[0], com_vel[0], (-2, 0, 0), 9.81, hint="fix")  # noqa: E731
    vec, one = make(), make()
    hit = vec.scan(t, torso_vel, com_pos, com_vel)
    for i in range(n):
        try:
            one.check(float(t[i]), torso_vel[i], com_vel[i][None], com_pos[i], com_vel[i])
        except engine.SimulationDiverged as e:
            assert hit is not None and hit[0] == i == 25 and hit[1] == str(e)
            break
    else:
        pytest.fail("the sample check missed the violation")
    # peaks: each ratio is √(a 3-term sum of squares)/limit: the two evaluations sum in different orders
    # (≤ 2 roundings of the sum of non-negative terms, halved by the root) plus the root and the division:
    # ≤ 4 roundings of the ratio
    for k, v in one.peaks.items():
        assert vec.peaks[k] == pytest.approx(v, rel=float(roundoff(4, 1.0)), abs=0), k
    assert engine.DivergenceGuard(G, com_pos[0], com_vel[0], (-2, 0, 0), 9.81).scan(
        t[:20], torso_vel[:20], com_pos[:20], com_vel[:20]) is None


def test_roll_targets_evaluate_each_target_s_own_formula():
    targets = [RollTarget(), RollTarget(t0=0.01, T=0.02, literal=True, sign=-1)]
    rts = RollTargets(targets)
    for t in (0.0, 0.0041, 0.0072, 0.012, 1.1, 1.25):
        tt = np.full(2, t)
        rate, win = rts.rate(tt), rts.window(tt)
        for k, r in enumerate(targets):
            # bit-identical: the same gait.py functions on the member's own parameters and time
            assert rate[k] == r.rate(tt[k:k + 1])[0] and win[k] == r.window(tt[k:k + 1])[0]


# Error model of native PD (the gait plugin's servo law) against the reference loop's servos with the
# plugin's air.  The two runs perform the same physics with differently ordered round-offs: the servo
# force kp·(u − θ) with the damping −kv·θ̇ as joint damping instead of inside the actuator's bias, and
# the gait's cos/sin from libm instead of numpy.  Each step
# then adds at most PD_STEP_OPS roundings of each recorded quantity's magnitude; the servo-damped runs
# do not amplify it (linear accumulation over the 0.1 s here), so a field differs by at most
# n_steps·PD_STEP_OPS roundings of its largest value (the torque: of its largest term, kv·θ̇ or kp·u).
# A wrong gain, a command one step late (t instead of t + h/2) or the air held from another state is
# off by ≥ 1e-6.
PD_STEP_OPS = 16


@needs_native
@pytest.mark.parametrize("aero_update", ["step", "stage"])
def test_native_pd_agrees_with_the_reference_loop(aero_update):
    """The reference loop runs the bundled servos with the plugin's air (aero_backend="plugin"), so the
    two differ only by the servo law's own round-off; "step" and "stage" are the same physics with one
    stage per step."""
    gaits, dur = [G, PERCH, ClosedLoopTarget(G)], 0.1
    winds = [(-2.0, 0.0, 0.0), (-1.0, 0.5, 0.2), (-2.0, 0.0, 0.0)]
    nat = simulate_batch(gaits, dur, wind=winds, constraint="pd", aero_update=aero_update)
    assert nat.meta["backend"] == "native" and not nat.failed
    ref = [simulate(g, dur, wind=w, constraint="pd", backend="python", aero_backend="plugin")
           for g, w in zip(gaits, winds)]
    n = nat.n_steps
    for a, b in zip(nat, ref):
        assert a.meta["constraint_backend"] == "servo plugin" and a.meta["pd"]["kp"] == b.meta["pd"]["kp"]
        np.testing.assert_array_equal(a.meta["pd"]["kv"], b.meta["pd"]["kv"])
        np.testing.assert_array_equal(a.time, b.time)
        np.testing.assert_array_equal(a.target, b.target)  # the same gait formula at the same times
        for f in ("qpos", "qvel", "angular_momentum", "com_pos", "com_vel", "aero_force", "aero_torque"):
            x, y = getattr(a, f), getattr(b, f)
            assert np.abs(x - y).max() <= roundoff(n * PD_STEP_OPS, np.abs(y).max()), f
        kv = np.asarray(a.meta["pd"]["kv"])
        scale = max(np.abs(b.torque).max(), np.abs(kv * b.joint_rates).max())
        assert np.abs(a.torque - b.torque).max() <= roundoff(n * PD_STEP_OPS, scale)
    costs = simulate_batch(gaits, dur, wind=winds, constraint="pd", aero_update=aero_update, returns="costs")
    np.testing.assert_allclose(costs.costs, [t.gait_cost() for t in ref],
                               rtol=float(2 * roundoff(n * PD_STEP_OPS, 1.0) + roundoff(n + 64, 1.0)), atol=0)


@needs_native
def test_native_pd_single_run_is_a_batch_of_one_and_the_guard_covers_pd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the blow-up's MuJoCo warnings go to ./MUJOCO_LOG.TXT
    one = simulate(PERCH, 0.02, constraint="pd", wind=(-1.0, 0.5, 0.0))
    assert one.meta["backend"] == "native" and one.meta["constraint_backend"] == "servo plugin"
    huge = FlappingGait(G.mean, G.amplitude * 200.0, G.phase)
    res = simulate_batch([G, huge, PERCH], 0.02, constraint="pd", wind=[(-2, 0, 0), (-2, 0, 0), (-1.0, 0.5, 0.0)])
    _same(res[2], one)  # bit-identical: the same engine call on the same member
    assert list(res.failed) == [1] and "diverged" in res.messages[1] and np.isnan(res.costs[1])
    # the guard (speed bounds) stops the member before any NaN, at a time on the step grid
    assert np.isfinite(res[1].qpos).all() and 0 < res.failed[1] < 0.02
    with pytest.raises(engine.SimulationDiverged):
        simulate(huge, 0.02, constraint="pd")


def _cfg(**kw):
    base = dict(duration=0.01, constraint="exact", aero="quasi-steady", wind=(-2, 0, 0))
    return engine.SimConfig.make(**(base | kw))


@needs_native
@pytest.mark.filterwarnings("ignore:integrator 'euler' has no validated timestep")
def test_the_plan_says_which_engine_runs_and_why():
    """Each reason of the reference loop, one at a time; the native engine otherwise."""
    plan = engine.plan_run
    native_exact = plan(_cfg(), [G])
    assert (native_exact.engine, native_exact.air, native_exact.hinges) == ("native", "plugin", "constraint plugin")
    assert plan(_cfg(constraint="pd"), [G]).hinges == "servo plugin"
    assert plan(_cfg(aero=None), [G]).air == "none"
    assert plan(_cfg(constraint="pd", aero_update="step"), [G]).native  # one stage: held air = stage air
    cases = [
        (dict(cfg=_cfg(), backend="python"), "backend='python'", "plugin"),
        (dict(cfg=_cfg(), aero_backend="python"), "aero_backend='python'", "python"),
        (dict(cfg=_cfg(constraint="pd", integrator="euler", allow_unvalidated_timestep=True)), "'euler'", "plugin"),
        (dict(cfg=_cfg(aero_update="step")), "aero_update='step' with RK4", "python"),
        (dict(cfg=_cfg(), gaits=[lambda t: G(t)]), "cannot express gait 0", "plugin"),
        (dict(cfg=_cfg(), models=[load_aero_model()]), "plugins of its own", "plugin"),
        (dict(cfg=_cfg(), controlled=True), "a controller runs", "plugin"),
    ]
    for kw, reason, air in cases:
        kw = dict(kw)
        p = plan(kw.pop("cfg"), kw.pop("gaits", [G]), **kw)
        assert p.engine == "reference" and reason in p.reasons[0] and p.air == air, (reason, p)
        assert p.as_meta()["backend"] == "python" and p.as_meta()["plan"]["reasons"] == list(p.reasons)
    with pytest.raises(ValueError, match=r"backend='native' cannot serve this run: aero_update='step'"):
        plan(_cfg(aero_update="step"), [G], backend="native")
    with pytest.raises(ValueError, match="apply the air twice"):
        plan(_cfg(), [G], models=[load_aero_model()], aero_backend="python")
    with pytest.raises(ValueError, match="aero=None"):
        plan(_cfg(aero=None), [G], models=[load_aero_model()])
    with pytest.raises(ValueError, match="backend must be one of"):
        plan(_cfg(), [G], backend="gpu")
    with pytest.raises(ValueError, match="all carry the aerobat.strip_aero plugin or none"):
        plan(_cfg(), [G, G], models=[load_aero_model(), load_model()], backend="python")


def test_one_guard_schedule_for_both_engines():
    """No two guard checks more than GUARD_INTERVAL apart, on every step size (the issue: 0.6 ms gave
    every 2nd step on one path and every step on the other)."""
    for dt, every in ((2e-4, 5), (1e-4, 10), (6e-4, 1), (2.5e-4, 4), (1e-3, 1), (5e-3, 1)):
        assert engine.guard_every(dt) == every
        if dt <= engine.GUARD_INTERVAL:  # the longest interval that fits, else every step
            assert every * dt <= engine.GUARD_INTERVAL * (1 + 1e-9) < (every + 1) * dt


@needs_native
def test_native_pd_refuses_what_it_cannot_serve():
    def unvalidated():
        return pytest.warns(UserWarning, match="no validated timestep")

    with pytest.raises(ValueError, match="backend='native'.*PD mode with 'euler'"), unvalidated():
        simulate_batch([G], 0.001, constraint="pd", integrator="euler", backend="native",
                       allow_unvalidated_timestep=True)
    with pytest.raises(ValueError, match="backend='native'.*PD mode with 'euler'"), unvalidated():
        simulate(G, 0.001, constraint="pd", integrator="euler", backend="native", allow_unvalidated_timestep=True)
    # what it cannot serve runs on the reference loop when no backend is named
    with unvalidated():
        eu = simulate_batch([G], 0.001, constraint="pd", integrator="euler", allow_unvalidated_timestep=True)
    assert eu.meta["backend"] == "python"


@needs_native
def test_servo_law_force_is_the_pd_command():
    """At random states the plugin's servo torque equals kp·(pd_command(gait(t + h/2)) − θ), the
    command the Python loop writes to ctrl, to the round-off of a few operations on kp·u."""
    from aerobat_mj.constraint import pd_command, pd_gains

    m = copy.copy(engine.native_servo_model("quasi-steady", 4, 320.0))
    kp, kv, inertia = pd_gains(engine.native_exact_model("quasi-steady", 4))
    ix = AerobatIndex(m)
    np.testing.assert_array_equal(m.dof_damping[ix.dof_adr], kv)  # the servos' damping, on the hinges
    d = mujoco.MjData(m)
    rng = np.random.default_rng(11)
    ga = m.plugin_stateadr[gait_instance(m)]
    for _ in range(20):
        mujoco.mj_resetData(m, d)
        d.plugin_state[ga:ga + GAIT_STATE_SIZE] = gait_state(PERCH)
        d.time = rng.uniform(0.0, 0.02)
        d.qpos[:] = engine.initial_state(m, G)[0]
        ix.set_joints(d.qpos, rng.uniform(-1.5, 1.5, 8))
        d.qvel[:] = rng.standard_normal(m.nv)
        mujoco.mj_forward(m, d)
        u = pd_command(*PERCH(d.time + 0.5 * m.opt.timestep), kp, kv, inertia)
        expect = kp * (u - ix.joints(d.qpos))
        got = d.actuator_force[ix.actuator_id]
        assert np.abs(got - expect).max() <= roundoff(8, np.abs(kp * u).max())
    bad = flight_model_xml(law="servo", servo_kp=kp, servo_kv=kv).replace(
        '<config key="servo_kp"', '<config key="servo_kp_unused"')
    with pytest.raises(ValueError):
        mujoco.MjModel.from_xml_string(bad)
    with pytest.raises(ValueError, match="servo_kp"):
        flight_model_xml(law="servo", servo_kv=kv)
    with pytest.raises(ValueError, match="servo_kp must be eight"):
        flight_model_xml(law="servo", servo_kp=-kp, servo_kv=kv)


class _Probe:
    """A PD servo law that logs when it is called (the control-rate contract)."""

    ki = 0.0

    def __init__(self) -> None:
        self.kp, self.kd, self.reference = 0.05, 0.002, G
        self.calls: list[tuple[str, float, float]] = []

    def reset(self) -> None:
        self.calls.clear()

    def observe(self, t, qpos, qvel) -> None:
        self.calls.append(("observe", t, 0.0))

    def command(self, t, theta):
        self.calls.append(("command", t, 0.0))
        return self.reference(t)[0]

    def advance(self, t, theta, dt) -> None:
        self.calls.append(("advance", t, dt))


def test_controller_runs_only_at_its_control_rate():
    dt = 1e-4
    every = simulate_controlled(_Probe(), 0.002, aero=None, timestep=dt)
    p = _Probe()
    slow = simulate_controlled(p, 0.002, aero=None, timestep=dt, control_rate_hz=2500.0)
    ticks = [t for kind, t, _ in p.calls if kind == "observe"]
    assert len(ticks) == 6 and len(slow) == len(every) == 21        # steps 0, 4, ..., 20 of 20
    assert ticks == pytest.approx([4 * i * dt for i in range(6)], abs=float(roundoff(21, 0.002)))
    adv = [dtc for kind, _, dtc in p.calls if kind == "advance"]
    assert len(adv) == 5 and all(x == 4 * dt for x in adv)   # one period each; none after the last sample
    assert slow.meta["control_rate_hz"] == pytest.approx(2500.0) and every.meta["control_rate_hz"] == 1e4
    assert not np.array_equal(slow.qpos, every.qpos)                  # the held command acts
    with pytest.raises(ValueError, match=r"control_rate_hz = 3000 Hz .* whole number"):
        simulate_controlled(_Probe(), 0.002, aero=None, timestep=dt, control_rate_hz=3000.0)


@needs_native
def test_controlled_air_backends_and_refusals():
    tr = simulate_controlled(_Probe(), 0.002, timestep=1e-4)
    assert tr.meta["aero_backend"] == "plugin" and np.abs(tr.aero_force).max() > 0
    py = simulate_controlled(_Probe(), 0.002, timestep=1e-4, backend="python")
    assert py.meta["aero_backend"] == "python"
    with pytest.raises(ValueError, match="apply the air twice"):
        simulate_controlled(_Probe(), 0.002, model=load_aero_model(), backend="python")


def test_describe_gait_covers_every_gait_the_package_builds():
    """Trajectory metadata must be JSON for every gait form, including the controllers' phase-shifted base."""
    g = PerchingGait(PhaseShiftedGait(FlappingGait.paper(), 0.013), PerchingOffset.paper())
    d = _json.loads(_json.dumps(describe_gait(g)))
    assert d["type"] == "PerchingGait" and d["base"]["shift"] == 0.013
    assert d["base"]["base"]["k1_deg"] == FlappingGait.paper().k1_degrees.tolist()
    assert describe_gait(PerchingGait.paper())["k1_deg"] == FlappingGait.paper().k1_degrees.tolist()

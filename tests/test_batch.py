"""The Python PD loop of simulate_batch() (``backend="python"``, :func:`aerobat_mj.engine.run_pd`):
equality with simulate(constraint="pd", aero_update="step", backend="python"), failures, costs, inputs.

The native PD batch (the gait plugin's servo law on the rollout engine, the default) is tested against
this loop in tests/test_engine.py."""

from __future__ import annotations

import copy
import functools

import mujoco
import mujoco.batch
import numpy as np
import pytest
from _states import roundoff

from aerobat_mj import batch as _batch
from aerobat_mj.batch import BatchDiverged, BatchResult, GaitStack, roll_rate_cost
from aerobat_mj.constraint import ClosedLoopTarget
from aerobat_mj.gait import FlappingGait, PerchingGait, PerchingOffset, RollTarget
from aerobat_mj.model import load_model
from aerobat_mj.sim import SimulationDiverged, simulate

# every batch here is the Python PD loop
simulate_batch = functools.partial(_batch.simulate_batch, backend="python")

G = FlappingGait.paper()
G2 = FlappingGait(G.mean * 0.8, G.amplitude * 0.9, G.phase + 0.1, 11.0)
PERCH = PerchingGait(G, PerchingOffset(d=np.deg2rad([5.0, -3.0, 4.0, 2.0]), t0=0.04, T=0.05))
DUR = 0.2
FIELDS = ("time", "qpos", "qvel", "joints", "target", "torque", "aero_force", "aero_torque",
          "angular_momentum", "com_pos", "com_vel", "omega_body")

# Error model of batch-vs-single comparisons whose runs do not perform identical operations (the numpy
# aero kernel, or momenta and costs evaluated by the batch's own sample kernel):
# - drift: at every step the two runs' inputs differ by round-off (the aero kernels' AERO_OPS ~ 96
#   roundings of |F| ~ 1 N change q̇ by dt·δF/m ~ 1e-16 m/s, below one rounding of |q̇| itself), so each step
#   adds at most STEP_OPS roundings of each recorded quantity's own magnitude; the servo-damped 0.2-s
#   runs do not amplify it (assumption of the model: linear accumulation, no exponential growth), so a
#   field differs by ≤ n_steps·STEP_OPS roundings of its largest value.
# - costs are sums of non-negative squares: relative error ≤ 2× the drift of what is squared, plus one
#   rounding per summed sample, plus 2 × MOMENTUM_OPS for Π evaluated by another operation sequence
#   (the count of tests/test_momentum.py).
# The bounds are ~1e-11 of |q| and |q̇| and ~1e-11 relative on costs: a member simulated with another
# member's wind, gait or model, or its aerodynamics applied one step late, is off by ≥ 1e-6.
STEP_OPS = 8
MOMENTUM_OPS = 64


def _drift(tr, field: str) -> float:
    """Bound on |batch − single| of one recorded field (its units) after len(tr) − 1 steps."""
    return float(roundoff((len(tr) - 1) * STEP_OPS, np.abs(getattr(tr, field)).max()))


def _cost_rel(tr, *, drift: bool) -> float:
    """Relative bound on a cost summed over tr's samples (with the numpy kernel's drift if ``drift``)."""
    rel = roundoff(len(tr) + 2 * MOMENTUM_OPS, 1.0)
    return float(rel + (2 * roundoff((len(tr) - 1) * STEP_OPS, 1.0) if drift else 0.0))


class _ScalarOnly:
    """A user gait that only takes float times (forces the non-vectorised path)."""

    def __call__(self, t):
        assert isinstance(t, float)
        return G(t)


def _single(gait, duration=DUR, **kw):
    return simulate(gait, duration, constraint="pd", aero_update="step", backend="python", **kw)


@pytest.fixture(scope="module")
def singles():
    return {"paper": _single(G), "g2": _single(G2, wind=(-1.0, 0.5, 0.2)), "perch": _single(PERCH)}


@pytest.fixture(scope="module")
def mixed_batch():
    gaits = [G, G2, PERCH, G]
    wind = [(-2.0, 0.0, 0.0), (-1.0, 0.5, 0.2), (-2.0, 0.0, 0.0), (-2.0, 0.0, 0.0)]
    return {k: simulate_batch(gaits, DUR, wind=wind, aero_kernel=k) for k in ("numpy", "numba")}


def test_identical_members_equal_each_other_and_single(singles):
    res = simulate_batch([G] * 4, DUR)
    ref = singles["paper"]
    assert isinstance(res, BatchResult) and len(res) == 4 and not res.failed
    for tr in res:
        # bit-identical: identical members run the same operations on the same inputs, and the default
        # numba aero kernel is the single path's compiled kernel
        assert np.array_equal(tr.qpos, res[0].qpos) and np.array_equal(tr.qvel, res[0].qvel)
        assert tr.qpos.shape == ref.qpos.shape
        np.testing.assert_array_equal(tr.qpos, ref.qpos)
        np.testing.assert_array_equal(tr.qvel, ref.qvel)


@pytest.mark.parametrize("kernel", ["numpy", "numba"])
def test_batch_equals_single_pd_step_mode(singles, mixed_batch, kernel):
    res = mixed_batch[kernel]
    for k, name in enumerate(["paper", "g2", "perch", "paper"]):
        ref, tr = singles[name], res[k]
        # the numpy kernel drifts (module error model); with numba only Π and ṗ_CoM differ, being
        # evaluated by the batch's sample kernel: far inside the same bound
        for f in ("qpos", "qvel", "torque", "aero_force", "com_vel", "angular_momentum"):
            np.testing.assert_allclose(getattr(tr, f), getattr(ref, f), rtol=0, atol=_drift(ref, f), err_msg=f)
        # bit-identical: the same time grid and the same gait evaluated at the same times
        assert np.array_equal(tr.time, ref.time) and np.array_equal(tr.target, ref.target)
        assert tr.gait_cost() == pytest.approx(ref.gait_cost(), rel=_cost_rel(ref, drift=True), abs=0)
        if kernel == "numba":  # the single path's compiled kernel: bit-identical
            for f in ("qpos", "qvel", "torque", "aero_force", "aero_torque", "com_pos", "joints"):
                assert np.array_equal(getattr(tr, f), getattr(ref, f)), f


def test_other_gait_kinds_and_per_member_models():
    heavy = load_model()
    heavy.body_mass[heavy.body("wing_left").id] *= 1.1
    base = load_model()
    closed = ClosedLoopTarget(G)
    gaits = [closed, _ScalarOnly(), G]
    res = simulate_batch(gaits, 0.05, models=[base, base, heavy], aero_kernel="numba")
    # a ClosedLoopTarget commands its reference in PD mode.  Bit-identical: both members evaluate G at the
    # same times with the same operations (the gait stack's scalar and array paths agree bit for bit,
    # test_gait_stack_bit_identical_to_each_gait)
    assert np.array_equal(res[0].qpos, res[1].qpos)
    ref = _single(G, 0.05, model=heavy)
    # bit-identical: the numba kernel is the single path's kernel, on the member's own model
    assert np.array_equal(res[2].qpos, ref.qpos) and np.array_equal(res[2].qvel, ref.qvel)
    assert res[2].meta["pd"]["kp"] == ref.meta["pd"]["kp"] != res[0].meta["pd"]["kp"]
    assert not np.array_equal(res[2].qpos, res[0].qpos)


@pytest.mark.parametrize("kw", [{"aero": None}, {"aero": "paper"}, {"integrator": "implicit"},
                                {"timestep": 2e-4, "n_strips": 4, "bandwidth_hz": 200.0}])
def test_options_match_single(kw):
    ref = _single(G, 0.04, **kw)
    calls = []
    res = simulate_batch([G], 0.04, aero_kernel="numba", progress=calls.append, **kw)
    # bit-identical: the same MuJoCo steps and the same compiled aero kernel
    assert np.array_equal(res[0].qpos, ref.qpos) and np.array_equal(res[0].qvel, ref.qvel)
    assert len(calls) == res.n_steps == len(ref) - 1 and calls[-1] == pytest.approx(0.04)
    if kw.get("aero", "x") is None:
        assert not res[0].aero_force.any()


def test_gait_stack_bit_identical_to_each_gait():
    gaits = [G, G2, PERCH, ClosedLoopTarget(PERCH), PerchingGait.paper()]
    stack = GaitStack(gaits)
    assert stack.vectorised and not GaitStack([G, _ScalarOnly()]).vectorised
    for t in (0.0, 0.0301, 0.05, 0.0625, 0.09, 0.14, 0.2501, 1.7):
        th, thd, thdd = stack(np.full(len(gaits), t))
        for k, g in enumerate(gaits):
            a = g(float(t))
            # bit-identical: the stack performs each gait's own operations on the same float time
            assert np.array_equal(th[k], a[0]) and np.array_equal(thd[k], a[1]) and np.array_equal(thdd[k], a[2])


def test_diverging_member_reported_others_kept(singles, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs the blow-up's warnings to ./MUJOCO_LOG.TXT
    huge = FlappingGait(G.mean, G.amplitude * 200.0, G.phase)
    with pytest.raises(SimulationDiverged) as single_err:
        _single(huge, 0.05)
    res = simulate_batch([G, huge, G], DUR, wind=[(-2, 0, 0), (-2, 0, 0), (-2, 0, 0)], aero_kernel="numba")
    assert list(res.failed) == [1]
    # bit-identical: the member runs the single path's operations, so it fails at the same step and time
    assert res.failed[1] == single_err.value.time
    assert 0 < res.failed[1] < DUR and "NaN" in res.messages[1]
    assert res.ok.tolist() == [True, False, True]
    assert np.isnan(res.costs[1]) and np.isfinite(res.costs[[0, 2]]).all()
    bad = res[1]
    assert 1 <= len(bad) < len(res[0]) and np.isfinite(bad.qpos).all() and bad.meta["failed"]["time"] == res.failed[1]
    for k in (0, 2):
        assert np.array_equal(res[k].qpos, singles["paper"].qpos)  # bit-identical (numba kernel)
    with pytest.raises(BatchDiverged, match="member 1"):
        res.raise_if_failed()
    costs = simulate_batch([huge, G], DUR, returns="costs", failed_cost=np.inf)
    assert list(costs.failed) == [0] and costs.costs[0] == np.inf
    # the same states (numba), the cost summed by the batch's sample kernel instead of gait_cost()
    assert costs.costs[1] == pytest.approx(singles["paper"].gait_cost(), rel=_cost_rel(singles["paper"], drift=False),
                                           abs=0)


def test_mujoco_error_in_one_member_is_reported(monkeypatch):
    """A SimulationError from the batch freezes only the members it names."""

    class FailingBatch(mujoco.batch.Batch):
        calls = 0

        def step(self, ids=None, nstep=1, stage=0):
            FailingBatch.calls += 1
            if FailingBatch.calls == 20:
                sel = np.arange(self.nsim) if ids is None else np.asarray(ids)
                super().step(sel[sel != 1].astype(np.int32), nstep, stage)
                raise mujoco.batch.SimulationError(np.array([1]), "injected failure")
            return super().step(ids, nstep, stage)

    monkeypatch.setattr(mujoco.batch, "Batch", FailingBatch)
    res = simulate_batch([G, G, G], 0.01, returns="costs")
    assert list(res.failed) == [1] and res.failed[1] == pytest.approx(19 * 1e-4)  # PD default step 0.1 ms
    assert "injected failure" in res.messages[1]
    assert res.costs[0] == res.costs[2] and np.isnan(res.costs[1])


def test_costs_mode_equals_trajectory_costs(mixed_batch):
    gaits = [G, G2, PERCH, G]
    wind = [(-2.0, 0.0, 0.0), (-1.0, 0.5, 0.2), (-2.0, 0.0, 0.0), (-2.0, 0.0, 0.0)]
    target = RollTarget(t0=0.05, T=0.05)
    res = simulate_batch(gaits, DUR, wind=wind, returns="costs", cost_fn=roll_rate_cost(target))
    trajs = mixed_batch["numpy"]
    assert res.trajectories is None and np.asarray(res).shape == (4,) and list(res) == list(res.costs)
    # res ran the numba kernel, trajs the numpy one: drift plus the sample kernel's own summation
    np.testing.assert_allclose(res.costs, [t.gait_cost() for t in trajs],
                               rtol=max(_cost_rel(t, drift=True) for t in trajs), atol=0)
    for k, tr in enumerate(trajs):
        w = target.window(tr.time)
        expect = np.sum((tr.omega_body[w, 0] - target.rate(tr.time[w])) ** 2)
        # a sum of squares of the body roll rate (the drift of ω) minus the same target rates
        assert res.user_costs[k] == pytest.approx(expect, rel=_cost_rel(tr, drift=True), abs=0)
    both = simulate_batch([G], 0.02, cost_fn=lambda t, q, v, L: np.ones_like(t))
    assert both.user_costs[0] == len(both[0])  # called at every sample, t = 0 included
    with pytest.raises(ValueError, match="cost_fn must return"):
        simulate_batch([G, G], 0.002, cost_fn=lambda t, q, v, L: np.ones(3))


def test_deterministic_across_runs_threads_and_persistence():
    gaits = [G, G2, PERCH]
    ref = simulate_batch(gaits, 0.05, nthread=1)
    for kw in ({"nthread": 1}, {"nthread": 2}, {"nthread": 0, "persistent": False}):
        other = simulate_batch(gaits, 0.05, **kw)
        for a, b in zip(ref, other):
            for f in FIELDS:
                # bit-identical: members are independent, so threads only change who runs which member
                assert np.array_equal(getattr(a, f), getattr(b, f)), (kw, f)


def test_initial_states_per_member():
    s0 = simulate_batch([G], 0.01)[0]
    pert = {"qpos": s0.qpos[0], "qvel": s0.qvel[0] + 1e-9}
    res = simulate_batch([G, G], 0.01, initial=["momentum", pert])
    assert np.array_equal(res[0].qpos, s0.qpos)  # bit-identical: the same run
    # the initial state is stored as given (a copy, no arithmetic)
    assert np.array_equal(res[1].qvel[0], pert["qvel"]) and not np.array_equal(res[1].qpos, s0.qpos)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"gaits": []}, "empty"),
        ({"gaits": G}, "list of gaits"),
        ({"gaits": [G, 3]}, r"gaits\[1\]"),
        ({"wind": np.zeros((3, 3))}, r"wind must have shape \(3,\) or \(nsim, 3\) = \(2, 3\)"),
        ({"wind": (1.0, np.nan, 0.0)}, "NaN"),
        ({"returns": "everything"}, "returns"),
        ({"aero_kernel": "cuda"}, "aero_kernel"),
        ({"model": load_model(), "models": [load_model()] * 2}, "not both"),
        ({"models": [load_model()]}, "one model per member"),
        ({"initial": ["rest"]}, "one per member"),
        ({"timestep": -1.0}, "timestep"),
        ({"duration": 0.0}, "duration"),
        ({"duration": [0.01, 0.02, 0.03]}, r"one per member, shape \(2,\)"),
        ({"duration": [0.01, -1.0]}, "positive"),
        ({"aero": "viscous"}, "aero"),
        ({"nthread": -2}, "nthread"),
        ({"cost_fn": 3}, "cost_fn"),
        ({"cost_weights": (1.0, 2.0)}, "cost_weights"),
    ],
)
def test_bad_inputs(kwargs, match):
    kw = {"gaits": [G, G], "duration": 0.01, **kwargs}
    with pytest.raises(ValueError, match=match):
        simulate_batch(kw.pop("gaits"), kw.pop("duration"), **kw)


def test_models_must_share_structure():
    other = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><freejoint/><geom size='.1'/></body>"
                                           "</worldbody></mujoco>")
    with pytest.raises(ValueError, match="structure"):
        simulate_batch([G, G], 0.01, models=[load_model(), other])


def test_model_is_not_modified():
    m = load_model()
    before = copy.copy(m)
    simulate_batch([G], 0.01, model=m)
    assert m.opt.timestep == before.opt.timestep
    assert np.array_equal(m.actuator_gainprm, before.actuator_gainprm)  # exact: untouched, not recomputed


def test_numpy_sample_fallback_matches_compiled():
    from aerobat_mj import batch as B

    rng = np.random.default_rng(3)
    cinert, cvel = rng.standard_normal((5, 6, 10)), rng.standard_normal((5, 6, 6))
    qpos, qvel = rng.standard_normal((5, 15)), rng.standard_normal((5, 14))
    qvel[3, 2] = np.nan
    qvel[4, 0] = np.inf  # a member that is no longer live: neither checked nor costed
    live = np.array([True, True, True, True, False])
    tree, Q = np.arange(1, 6), np.array(B.DEFAULT_COST_WEIGHTS)
    out = []
    for fn in (B._sample_numpy, B._sample_kernel()):
        costs, h, bad = np.ones(5), np.zeros((5, 7)), np.zeros(5, dtype=bool)
        fn(cinert, cvel, qpos, qvel, tree, Q, True, live, costs, h, bad)
        out.append((costs, h, bad))
    # h = Σ_b cinert_b·cvel_b mapped by the 0/±1 matrix _INERT_MAP: bilinear, so its gross terms are
    # the same map of |cinert|·|cvel|.  Each side: a 10-term product per body (10), the 5-body sum (5)
    # and the map's sum (≤ 10): 2 × 25 = 50 roundings of them.  A wrong map entry or body is off by O(1)
    gross = (np.matmul(np.abs(cinert[:, tree]).transpose(0, 2, 1), np.abs(cvel[:, tree])).reshape(5, 60)
             @ np.abs(B._INERT_MAP))
    dh = roundoff(50, gross)
    dmass = roundoff(5, np.abs(cinert[:, tree, 9]).sum(axis=1))  # the 5-body mass sum, each side
    ok = live & np.isfinite(qvel).all(axis=1)  # the compiled kernel skips the other members entirely
    assert np.all(np.abs(out[0][1] - out[1][1])[ok, :6] <= dh[ok])
    assert np.all(np.abs(out[0][1] - out[1][1])[ok, 6] <= 2 * dmass[ok])
    # cost = 1 + Σ Q_i Π_i² + Q_3 v_z²: each Π_i² moves by ≤ 2|Π_i|·δΠ_i + δΠ_i², plus 8 roundings of it
    pi, dpi = out[0][1][:, :3], dh[:, :3]
    dcost = (2 * np.abs(pi) * dpi + dpi**2) @ Q[0:3] + roundoff(8, out[0][0])
    assert np.all(np.abs(out[0][0] - out[1][0])[ok] <= dcost[ok])
    np.testing.assert_array_equal(out[0][0][~ok], out[1][0][~ok])  # exact: not costed, both left at 1.0
    assert out[0][0][3] == out[0][0][4] == 1.0
    assert out[0][2].tolist() == out[1][2].tolist() == [False, False, False, True, False]


def test_per_member_durations():
    res = simulate_batch([G, PERCH, G2], [0.03, 0.08, 0.05], aero_kernel="numba")
    assert [len(t) for t in res] == [301, 801, 501] and not res.failed
    for tr, g, d in zip(res, [G, PERCH, G2], [0.03, 0.08, 0.05]):
        ref = _single(g, d)
        # bit-identical: a member stops at its own duration, running the single path's operations
        assert np.array_equal(tr.qpos, ref.qpos) and np.array_equal(tr.torque, ref.torque)
        assert tr.meta["duration"] == d
    costs = simulate_batch([G, PERCH, G2], [0.03, 0.08, 0.05], returns="costs", aero_kernel="numba")
    # the same states (numba): only the sample kernel's summation differs from gait_cost()
    for c, t in zip(costs.costs, res):
        assert c == pytest.approx(t.gait_cost(), rel=_cost_rel(t, drift=False), abs=0)


def test_roll_rate_cost_per_member_targets_bit_identical():
    targets = [RollTarget(t0=0.01, T=0.02), RollTarget(t0=0.03, T=0.01, literal=True, sign=-1.0)]
    many, ones = roll_rate_cost(targets), [roll_rate_cost(t) for t in targets]
    rng = np.random.default_rng(5)
    for t in (0.0, 0.012, 0.025, 0.031, 0.05, 0.0500000001):
        qvel = rng.standard_normal((2, 14))
        tt = np.full(2, t)
        got = many(tt, None, qvel, None)
        for k in range(2):
            # bit-identical: per member, the same target and the same operations
            assert got[k] == ones[k](tt[k:k + 1], None, qvel[k:k + 1], None)[0]
    with pytest.raises(ValueError, match="RollTarget"):
        roll_rate_cost([3])

"""simulate_batch(): simulate()'s defaults, members equal to their single runs, per-member models on the
native engine, the reference loop's batches, costs, failures and inputs.

Most comparisons are bit for bit: they hold because the compared runs are the same engine call on the
same member (the reason is stated at each assertion).  Where the native engine is compared with the
reference loop, the error model is stated beside the tolerance.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest
from _states import roundoff

from aerobat_mj import native
from aerobat_mj.batch import BatchResult, roll_rate_cost, simulate_batch
from aerobat_mj.gait import ClosedLoopTarget, FlappingGait, PerchingGait, PerchingOffset, RollTarget
from aerobat_mj.model import BODY_NAMES, load_aero_model, load_model
from aerobat_mj.sim import simulate

needs_native = pytest.mark.skipif(not native.available(), reason="native plugins not built")

G = FlappingGait.paper()
G2 = FlappingGait(G.mean * 0.8, G.amplitude * 0.9, G.phase + 0.1, 11.0)
PERCH = PerchingGait(G, PerchingOffset(d=np.deg2rad([5.0, -3.0, 4.0, 2.0]), t0=0.01, T=0.01))
DUR = 0.04
FIELDS = ("time", "qpos", "qvel", "joints", "joint_rates", "target", "torque", "aero_force", "aero_torque",
          "angular_momentum", "com_pos", "com_vel", "omega_body", "euler")

# Error model of the native engine against the reference loop (exact constraint): λ differs by ~1e-12
# relative per stage between the plugin's and the Python solve (tests/test_gait_plugin.py), so each step
# moves q by ~1e-12·h²·|q̈| plus the round-off of q itself; NATIVE_STEP_M = 1e-13 m per step bounds both
# with a factor ≥ 10 (|q̈| ≤ 1e4 m/s² here, h = 2e-4 s), and the 0.04-s runs do not amplify it.  A model
# whose inertias were not used is off by > 1e-6 m after 0.04 s (asserted).
NATIVE_STEP_M = 1e-13
# Error model of native PD (the gait plugin's servo law) against the reference loop's servos with the
# same plugin air: the servo force kp·(u − θ) with the damping −kv·θ̇ as joint damping instead of inside
# the actuator's bias, and the gait's cos/sin from libm instead of numpy: each step adds at most
# PD_STEP_OPS roundings of each quantity's magnitude, accumulating linearly over the short run.
PD_STEP_OPS = 16


def _same(a, b, fields=FIELDS) -> None:
    for f in fields:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape and np.array_equal(x, y), f


def _heavy(model: mujoco.MjModel, mass: float = 1.3, inertia: float = 1.5) -> mujoco.MjModel:
    """A copy of ``model`` with both wings' mass × mass and inertia × inertia."""
    m = copy.copy(model)
    for side in ("left", "right"):
        b = m.body(f"wing_{side}").id
        m.body_mass[b] *= mass
        m.body_inertia[b] *= inertia
    return m


# --------------------------------------------------------------------------
# one set of defaults
# --------------------------------------------------------------------------

@needs_native
def test_a_batch_of_one_is_simulate_with_no_extra_arguments():
    """The defaults agree (the issue: a batch of one gave 0.456 where simulate() gave 0.229)."""
    for g in (G, PERCH):
        single = simulate(g, DUR)
        res = simulate_batch([g], DUR)
        _same(res[0], single)  # bit-identical: the same engine call (run_native) on the same member
        assert res.meta["constraint"] == single.meta["constraint"] == "exact"
        assert res.meta["plan"] == single.meta["plan"] and res.meta["aero_update"] == "stage"
        # costs: the same z·Q·z per sample; the batch sums per chunk: ≤ (samples + chunks) roundings
        n = len(single)
        assert res.costs[0] == pytest.approx(single.gait_cost(), rel=float(roundoff(n + 8, 1.0)), abs=0)
        pd = simulate_batch([g], DUR, constraint="pd")
        _same(pd[0], simulate(g, DUR, constraint="pd"))  # PD is one argument away, on both
        assert pd[0].meta["plan"]["hinges"] == "servo plugin"


@needs_native
def test_members_do_not_interact_and_threads_do_not_matter():
    gaits, winds = [G, G2, PERCH], [(-2.0, 0.0, 0.0), (-1.0, 0.5, 0.2), (0.0, 0.0, 0.0)]
    singles = [simulate(g, DUR, wind=w) for g, w in zip(gaits, winds)]
    for nthread in (0, 1, 2):
        res = simulate_batch(gaits, DUR, wind=winds, nthread=nthread)
        for k in range(3):
            # bit-identical: members are independent, so threads only change who runs which member
            _same(res[k], singles[k])
        assert res[1].meta["member"] == 1 and res.meta["nsim"] == 3


@needs_native
def test_per_member_durations_and_initial_states():
    res = simulate_batch([G, PERCH, G2], [0.01, 0.03, 0.02])
    assert [len(t) for t in res] == [51, 151, 101] and not res.failed
    for tr, g, d in zip(res, [G, PERCH, G2], [0.01, 0.03, 0.02]):
        _same(tr, simulate(g, d))  # bit-identical: a member stops after its own duration
        assert tr.meta["duration"] == d
    s0 = res[0]
    pert = {"qpos": s0.qpos[0], "qvel": s0.qvel[0] + 1e-9}
    two = simulate_batch([G, G], 0.01, initial=["momentum", pert])
    _same(two[0], s0)
    # the initial state is stored as given (a copy, no arithmetic)
    assert np.array_equal(two[1].qvel[0], pert["qvel"]) and not np.array_equal(two[1].qpos, s0.qpos)


# --------------------------------------------------------------------------
# per-member models on the native engine
# --------------------------------------------------------------------------

@needs_native
def test_per_member_models_run_natively_and_match_the_reference_loop():
    base = load_model()
    heavy = _heavy(base)
    res = simulate_batch([G, G], DUR, models=[base, heavy])
    assert res.meta["plan"]["engine"] == "native" and res.meta["plan"]["member_models"]
    # bit-identical: the bundled robot's own inertias copied into the variant are the variant's own
    _same(res[0], simulate(G, DUR))
    one = simulate(G, DUR, model=heavy)
    assert one.meta["plan"]["engine"] == "native"
    _same(res[1], one)  # bit-identical: the same engine call with the same member model
    ref = simulate(G, DUR, model=heavy, backend="python")
    n = len(ref) - 1
    assert np.abs(res[1].qpos - ref.qpos).max() <= n * NATIVE_STEP_M
    assert np.abs(res[1].qpos - res[0].qpos).max() > 1e-6  # the heavier wings are really used
    # an aero model (it carries its own plugin) is not "the bundled robot up to its inertias"
    aero_heavy = _heavy(load_aero_model())
    alt = simulate_batch([G], 0.004, models=[aero_heavy])
    assert alt.meta["plan"]["engine"] == "reference" and "plugins of its own" in alt.meta["plan"]["reasons"][0]


@needs_native
def test_per_member_models_in_pd_mode_get_their_own_servo_gains():
    base = load_model()
    heavy = _heavy(base, mass=1.0, inertia=2.0)
    res = simulate_batch([G, G], DUR, constraint="pd", models=[base, heavy])
    assert res.meta["plan"]["engine"] == "native"
    _same(res[0], simulate(G, DUR, constraint="pd"))
    kp0, kp1 = np.array(res[0].meta["pd"]["kp"]), np.array(res[1].meta["pd"]["kp"])
    assert np.all(kp1 > kp0)  # heavier wing inertia → larger effective inertia → stiffer servo
    ref = simulate(G, DUR, constraint="pd", model=heavy, backend="python", aero_backend="python")
    ref_plugin_air = simulate_batch([G], DUR, constraint="pd", models=[_heavy(load_aero_model(), 1.0, 2.0)])[0]
    assert ref_plugin_air.meta["plan"]["engine"] == "reference" and ref_plugin_air.meta["aero_backend"] == "plugin"
    np.testing.assert_array_equal(ref.meta["pd"]["kp"], kp1)  # the same gain formula on the same inertias
    np.testing.assert_array_equal(ref_plugin_air.meta["pd"]["kv"], res[1].meta["pd"]["kv"])
    n = len(ref) - 1
    for f in ("qpos", "qvel", "angular_momentum"):
        x, y = getattr(res[1], f), getattr(ref_plugin_air, f)
        assert np.abs(x - y).max() <= roundoff(n * PD_STEP_OPS, np.abs(y).max()), f


@needs_native
def test_models_other_than_the_bundled_robot_run_on_the_reference_loop():
    m = load_model()
    m.body_pos[m.body("arm_left").id, 1] += 0.001  # a longer shoulder: not an inertia change
    res = simulate_batch([G, G2], 0.004, models=[m, m], backend=None)
    plan = res.meta["plan"]
    assert plan["engine"] == "reference" and "body_pos" in plan["reasons"][0]
    for k, g in enumerate([G, G2]):
        # bit-identical: the reference loop runs the member exactly as simulate() does
        _same(res[k], simulate(g, 0.004, model=m))
    with pytest.raises(ValueError, match="backend='native' cannot serve this run: a given model"):
        simulate_batch([G], 0.004, models=[m], backend="native")


# --------------------------------------------------------------------------
# the reference loop's batches
# --------------------------------------------------------------------------

class _ScalarOnly:
    """A user gait the native plugin cannot express (it only takes float times)."""

    def __call__(self, t):
        assert isinstance(t, float)
        return G(t)


def test_reference_loop_members_equal_their_single_runs():
    gaits, winds = [G, PERCH], [(-2.0, 0.0, 0.0), (-1.0, 0.5, 0.0)]
    res = simulate_batch(gaits, 0.01, wind=winds, backend="python")
    assert res.meta["backend"] == "python" and res.meta["plan"]["reasons"] == ["backend='python' was asked for"]
    for k, g in enumerate(gaits):
        single = simulate(g, 0.01, wind=winds[k], backend="python")
        _same(res[k], single)  # bit-identical: the same loop on the same member
        # costs: the same z·Q·z per sample, summed per sample first: ≤ (samples + 4) roundings
        assert res.costs[k] == pytest.approx(single.gait_cost(), rel=float(roundoff(len(single) + 4, 1.0)), abs=0)
    mixed = simulate_batch([G, _ScalarOnly()], 0.004)
    assert mixed.meta["plan"]["engine"] == "reference" and "cannot express gait 1" in mixed.meta["plan"]["reasons"][0]
    _same(mixed[1], simulate(_ScalarOnly(), 0.004))


@pytest.mark.filterwarnings("ignore:integrator 'euler' has no validated timestep")
def test_pd_with_euler_runs_on_the_reference_loop():
    res = simulate_batch([G], 0.002, constraint="pd", integrator="euler", allow_unvalidated_timestep=True)
    assert res.meta["plan"]["engine"] == "reference" and "euler" in res.meta["plan"]["reasons"][0]
    with pytest.raises(ValueError, match="backend='native' cannot serve this run: PD mode with 'euler'"):
        simulate_batch([G], 0.002, constraint="pd", integrator="euler", allow_unvalidated_timestep=True,
                       backend="native")


# --------------------------------------------------------------------------
# costs
# --------------------------------------------------------------------------

@pytest.mark.parametrize("backend", [None, "python"])
def test_user_costs_are_the_sum_over_samples_one_to_steps(backend):
    if backend is None and not native.available():
        pytest.skip("native plugins not built")
    targets = [RollTarget(t0=0.002, T=0.004), RollTarget(t0=0.004, T=0.002, literal=True, sign=-1.0)]
    gaits, durations = [G, PERCH], [0.012, 0.008]
    res = simulate_batch(gaits, durations, cost_fn=roll_rate_cost(targets), backend=backend)
    for k, tr in enumerate(res):
        t = targets[k]
        e = tr.qvel[1:, 3] - t.rate(tr.time[1:])
        expect = float(np.sum(np.where(t.window(tr.time[1:]), e * e, 0.0)))
        # the same squares per sample, summed in another order: ≤ samples roundings of the sum
        assert res.user_costs[k] == pytest.approx(expect, rel=float(roundoff(len(tr), 1.0)), abs=0)
        assert expect > 0  # the window holds samples: the test can fail
    costs = simulate_batch(gaits, durations, returns="costs", backend=backend)
    assert costs.trajectories is None and np.asarray(costs).shape == (2,)
    for c, tr in zip(costs.costs, res):
        assert c == pytest.approx(tr.gait_cost(), rel=float(roundoff(len(tr) + 8, 1.0)), abs=0)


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


# --------------------------------------------------------------------------
# results and inputs
# --------------------------------------------------------------------------

@needs_native
def test_batch_result_is_a_sequence_of_its_output():
    res = simulate_batch([G, ClosedLoopTarget(G)], 0.004)
    assert isinstance(res, BatchResult) and len(res) == 2 and list(res) == res.trajectories
    with pytest.raises(TypeError, match="not an array"):
        np.asarray(res)
    costs = simulate_batch([G, ClosedLoopTarget(G)], 0.004, returns="costs")
    np.testing.assert_array_equal(np.asarray(costs), costs.costs)
    assert costs.ok.all() and costs.n_steps == 20
    costs.raise_if_failed()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"gaits": []}, "empty"),
        ({"gaits": G}, "list of gaits"),
        ({"gaits": [G, 3]}, r"gaits\[1\]"),
        ({"wind": np.zeros((3, 3))}, r"wind must have shape \(3,\) or \(nsim, 3\) = \(2, 3\)"),
        ({"wind": (1.0, np.nan, 0.0)}, "NaN"),
        ({"returns": "everything"}, "returns"),
        ({"model": load_model(), "models": [load_model()] * 2}, "not both"),
        ({"models": [load_model()]}, "one model per member"),
        ({"initial": ["rest"]}, "one per member"),
        ({"timestep": -1.0}, "timestep"),
        ({"duration": 0.0}, "duration"),
        ({"duration": [0.01, 0.02, 0.03]}, r"one per member, shape \(2,\)"),
        ({"duration": [0.01, -1.0]}, "positive"),
        ({"aero": "viscous"}, "aero"),
        ({"constraint": "soft"}, "constraint"),
        ({"nthread": -2}, "nthread"),
        ({"cost_fn": 3}, "cost_fn"),
        ({"cost_weights": (1.0, 2.0)}, "cost_weights"),
        ({"backend": "gpu"}, "backend"),
        ({"n_strips": 5000}, r"n_strips must be an integer in \[1, 4096\]"),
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


def test_models_are_not_modified():
    m = _heavy(load_model())
    before = copy.copy(m)
    simulate_batch([G, G], 0.004, models=[m, m], constraint="pd")
    simulate_batch([G], 0.004, model=m)
    assert m.opt.timestep == before.opt.timestep
    for f in ("actuator_gainprm", "dof_damping", *(f"body_{x}" for x in ("mass", "inertia", "ipos", "iquat"))):
        assert np.array_equal(getattr(m, f), getattr(before, f)), f  # exact: untouched, not recomputed
    assert len(BODY_NAMES) == 5

"""No silent nonsense (issue #14 §5) and the process-global hook (§6).

§5: a step beyond the validated one is refused (or, opted in, warned about),
and a run whose speeds leave what any gait can produce raises
SimulationDiverged.  §6: the control callback acts only on the model and
data it was installed for, and simulate_batch refuses a Python callback
before any set-up.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest
from _states import EPS, random_data, roundoff

import aerobat_mj.batch as batch_mod
from aerobat_mj import aero
from aerobat_mj.batch import simulate_batch
from aerobat_mj.constraint import ExactConstraint, inert_actuators
from aerobat_mj.gait import FlappingGait
from aerobat_mj.model import load_model
from aerobat_mj.params import PAPER
from aerobat_mj.sim import (
    FLAP_RATE_PAPER,
    GUARD_INTERVAL,
    MAX_VALIDATED_TIMESTEP,
    SPEED_SAFETY,
    WING_REACH,
    DivergenceGuard,
    SimulationDiverged,
    simulate,
)

G = FlappingGait.paper()
DOCS = Path(__file__).resolve().parents[1] / "docs"


# --- §5 (b): the validated-step table -----------------------------------------

def test_issue_euler_case_is_refused_and_diverges_when_forced():
    """simulate(paper, 0.2, integrator="euler", timestep=0.01) used to return a CoM at −82 km."""
    with pytest.raises(ValueError, match=r"'euler'.*no validated timestep.*allow_unvalidated_timestep=True"):
        simulate(G, 0.2, integrator="euler", timestep=0.01)
    # forced, it warns, and the physical bounds stop it (no NaN is needed)
    with pytest.warns(UserWarning, match="euler"):
        with pytest.raises(SimulationDiverged, match=r"t = \d+\.\d+ s: .*(centre of mass|centre-of-mass)") as err:
            simulate(G, 0.2, integrator="euler", timestep=0.01, allow_unvalidated_timestep=True)
    assert 0.0 < err.value.time <= 0.2


def test_rk4_beyond_the_validated_step_is_refused_with_the_numbers():
    with pytest.raises(ValueError, match=r"timestep 0\.01 s .*'RK4'.*0\.001 s.*timestep <= 0\.001"):
        simulate(G, 0.2, timestep=0.01)
    with pytest.raises(ValueError, match=r"timestep 0\.0005 s .*'implicitfast'.*0\.0002 s"):
        simulate_batch([G], 0.01, constraint="pd", timestep=5e-4, returns="costs")
    # the largest validated step itself runs, and is recorded as validated
    tr = simulate(G, 0.003, timestep=1e-3, aero=None)
    assert tr.meta["timestep_validated"] is True and len(tr) == 4
    # opted in: a warning, and the trajectory says it is unvalidated
    with pytest.warns(UserWarning, match=r"0\.002 s .*'RK4'"):
        tr = simulate(G, 0.004, timestep=2e-3, aero=None, allow_unvalidated_timestep=True)
    assert tr.meta["timestep_validated"] is False


def test_rk4_table_entry_is_the_largest_step_of_the_convergence_study():
    """The table is read off docs/convergence.json (scripts/convergence.py), not chosen here."""
    study = json.loads((DOCS / "convergence.json").read_text())["timestep"]
    largest = max(study, key=lambda r: r["dt"])
    assert MAX_VALIDATED_TIMESTEP[("exact", "RK4")] == largest["dt"]
    # "validated": below a millimetre after 0.5 s against the 25-µs reference
    assert largest["pos_err_m"] < 1e-3
    # every table entry lies within the range the package's defaults use
    assert all(0 < v <= 1e-3 for v in MAX_VALIDATED_TIMESTEP.values())


# --- §5 (a): the physical bounds ---------------------------------------------

def test_speed_bound_is_the_flapping_tip_speed_times_the_safety_factor():
    # an independent evaluation of the documented formula: Σ A_j·2πΩ · (|l1| + |l2| + diag) · 3
    rate = np.deg2rad(45.0 + 17.3 + 27.2 + 29.1) * 2 * math.pi * 10.0
    reach = math.hypot(25e-3, 25e-3) + 50e-3 + math.hypot(150e-3, 150e-3)
    # relative round-off (sums of positive terms and products only, so relative bounds add up):
    # the rate is 3 sums, a degree conversion and 3 products on each side (≤ 6 + 6 roundings); the
    # reach is 3 norms (~4 each) and 2 sums on each side (≤ 16 in all); the limit adds 2 products per
    # side.  A wrong safety factor, a missing 2π or a missing segment is off by ≥ 10 %.
    rate_rel, reach_rel = roundoff(12, 1.0), roundoff(16, 1.0)
    assert FLAP_RATE_PAPER == pytest.approx(rate, rel=rate_rel, abs=0)
    assert WING_REACH == pytest.approx(reach, rel=reach_rel, abs=0)
    g = DivergenceGuard(G, np.zeros(3), np.zeros(3), PAPER.wind, 9.81)
    assert g.speed_limit == pytest.approx(SPEED_SAFETY * rate * reach, rel=rate_rel + reach_rel + roundoff(4, 1.0),
                                          abs=0)
    # a gait with twice the paper's amplitudes gets twice the bound.  Bit-identical: doubling is exact in
    # binary, so Σ|2A|·2πf and every product after it are exactly twice the paper's
    big = FlappingGait(mean=G.mean, amplitude=2 * G.amplitude, phase=G.phase)
    assert DivergenceGuard(big, np.zeros(3), np.zeros(3), PAPER.wind, 9.81).speed_limit == 2 * g.speed_limit


def test_guard_trips_exactly_at_each_bound():
    """Each bound passes just below and trips just above (±1e-9 relative ≫ the ~10 eps of the formulas)."""
    p0, v0, wind, grav = np.array([0.0, 0.0, 1.0]), np.array([0.3, 0.0, -0.4]), np.array(PAPER.wind), 9.81
    g = DivergenceGuard(G, p0, v0, wind, grav)
    V = g.speed_limit
    t = 0.37
    vlim = 0.5 + 2.0 + V + grav * t                  # |v0| + |wind| + V + g·t
    plim = (0.5 + 2.0 + V) * t + 0.5 * grav * t * t
    ex = np.array([1.0, 0.0, 0.0])
    still = np.zeros((6, 3))
    lo, hi = 1 - 1e-9, 1 + 1e-9

    def check(torso=ex * 0, sub=still, pos=p0, vel=np.zeros(3)):
        g.check(t, torso, sub + vel, pos, vel)

    check(torso=ex * V * lo)
    check(vel=ex * vlim * lo, torso=ex * vlim * lo)
    check(pos=p0 + ex * plim * lo)
    with pytest.raises(SimulationDiverged, match=r"relative to the centre of mass is .* m/s"):
        check(torso=ex * V * hi)
    sub = still.copy()
    sub[4] = ex * V * hi
    with pytest.raises(SimulationDiverged, match="relative to the centre of mass"):
        check(sub=sub)
    with pytest.raises(SimulationDiverged, match="centre-of-mass speed"):
        check(vel=ex * vlim * hi, torso=ex * vlim * hi)
    with pytest.raises(SimulationDiverged, match=r"centre-of-mass displacement is .* m") as err:
        check(pos=p0 + ex * plim * hi)
    assert err.value.time == t
    with pytest.raises(SimulationDiverged):
        check(torso=np.array([np.nan, 0.0, 0.0]))
    assert max(g.peaks.values()) < 1.0


def test_paper_gait_passes_the_bounds_with_margin():
    """A sound run stays below a third of every bound (the bound is not tight), the euler run above
    (the bound is not loose: test_issue_euler_case_...)."""
    for kw in ({}, {"aero": "paper"}, {"constraint": "pd"}):
        tr = simulate(G, 0.25, **kw)
        peaks = tr.meta["divergence_guard"]["peak_ratios"]
        assert set(peaks) == {"relative_speed", "com_speed", "com_displacement"}
        assert all(0.0 < p < 1.0 / 3.0 for p in peaks.values()), (kw, peaks)
        # the peak covers the torso origin's speed relative to the CoM at every checked sample
        # (the same float64 numbers, other operation order: ≤ ~8 roundings each way)
        every = int(GUARD_INTERVAL / tr.meta["timestep"] + 1e-9)
        rel = np.linalg.norm(tr.qvel[::every, 0:3] - tr.com_vel[::every], axis=1).max()
        assert rel <= peaks["relative_speed"] * tr.meta["divergence_guard"]["speed_limit_m_s"] * (1 + 16 * EPS)


# --- §6: the process-global hook -------------------------------------------

def _moving_state(model, index, rng) -> mujoco.MjData:
    """A state whose wings move through the air, so the Aerobat hooks would write forces."""
    return random_data(model, index, rng, joint_range=1.0, speed=3.0, forward=False)


def test_foreign_model_in_progress_callback_gets_no_aerobat_forces(index, rng):
    m2 = load_model()
    d2 = _moving_state(m2, index, rng)
    tiny = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>")
    dt = mujoco.MjData(tiny)
    # positive controls: under their own callbacks this state gets aero forces and λ
    with aero.aero_callback(m2):
        mujoco.mj_forward(m2, d2)
    assert np.abs(d2.xfrc_applied).max() > 0
    mi = inert_actuators(m2)
    di = _moving_state(mi, index, rng)
    with aero.control_callback(ExactConstraint(mi, G), model=mi, data=di):
        mujoco.mj_forward(mi, di)
    assert np.abs(di.qfrc_applied).max() > 0

    seen = []

    def progress(t: float) -> None:
        for m, d in ((m2, d2), (tiny, dt)):
            d.xfrc_applied[:] = 0.0
            d.qfrc_applied[:] = 0.0
            mujoco.mj_forward(m, d)
            seen.append((np.abs(d.xfrc_applied).max(), np.abs(d.qfrc_applied).max()))

    for kw in ({}, {"constraint": "pd"}):
        seen.clear()
        tr = simulate(G, 0.001, progress=progress, **kw)
        assert len(seen) == 2 * (len(tr) - 1) > 0
        assert all(x == 0.0 and q == 0.0 for x, q in seen), seen
        assert np.abs(tr.aero_force).max() > 0  # the run itself did get its aerodynamics


def test_hooks_act_only_on_their_own_model_and_data(model, index, rng):
    m = copy.copy(model)
    d_own = _moving_state(m, index, rng)
    d_other = _moving_state(m, index, rng)      # same model, another MjData
    hook = aero.AeroForce(m)
    with aero.control_callback(hook, model=m, data=d_own):
        mujoco.mj_forward(m, d_other)
        assert np.abs(d_other.xfrc_applied).max() == 0.0  # exact: the hook did not write this data at all
        mujoco.mj_forward(m, d_own)
        assert np.abs(d_own.xfrc_applied).max() > 0
    # the hooks themselves ignore any model but their own (a copy is another mjModel)
    other = copy.copy(m)
    d3 = _moving_state(other, index, rng)
    mujoco.mj_forward(other, d3)
    hook(other, d3)
    ExactConstraint(m, G)(other, d3)
    assert np.abs(d3.xfrc_applied).max() == 0.0 and np.abs(d3.qfrc_applied).max() == 0.0
    assert hook.owns(m, d_own) and not hook.owns(other, d3)


def test_install_checks_the_data_against_the_model(model):
    tiny = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><freejoint/><geom size='.1'/></body>"
                                          "</worldbody></mujoco>")
    with pytest.raises(ValueError, match=r"data\.\w+ has shape .* pass the MjData made for this model"):
        with aero.control_callback(aero.AeroForce(model), model=model, data=mujoco.MjData(tiny)):
            pass
    with pytest.raises(ValueError, match="wing_left"):
        aero.AeroForce(tiny)
    with pytest.raises(ValueError):
        ExactConstraint(tiny, G)


def test_simulate_batch_refuses_a_python_callback_before_any_set_up(monkeypatch, model):
    def must_not_run(*a, **k):
        raise AssertionError("simulate_batch set up a batch although a Python callback is installed")

    for name in ("_check_gaits", "plan_run", "run_native"):
        monkeypatch.setattr(batch_mod, name, must_not_run)
    mujoco.set_mjcb_control(lambda m, d: None)
    try:
        with pytest.raises(aero.CallbackBusyError, match=r"Python MuJoCo control callback.*set_mjcb_control\(None\)"):
            simulate_batch([G], 0.01, model=model, returns="costs")
    finally:
        mujoco.set_mjcb_control(None)
    # control: without the callback the patched set-up is reached, so the patch is on the path
    with pytest.raises(AssertionError, match="set up a batch"):
        simulate_batch([G], 0.01, model=model, returns="costs")

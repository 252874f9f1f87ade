"""limit_cycle(): the paper's k1 cycle, analytic oracles on constructed trajectories, bad input.

Error models (each test states its own):

* A constructed trajectory is sampled exactly from trigonometric polynomials, so its wingbeat
  samples on a whole-number grid repeat to round-off, and the trapezoidal mean over whole periods
  of a trigonometric polynomial of degree < steps per period is exact up to round-off
  (n·ε·max|x| for n summed samples).
* The paper's k1 run (quasi-steady air, exact constraint, RK4 0.2 ms, 16 strips, momentum start,
  4 s): its periodicity is judged by limit_cycle's own error model (module docstring of
  aerobat_mj.limit_cycle: truncation from the run's (p+1)-th differences, the grid, round-off);
  its planarity by round-off seeded at ε per step and integrated twice, n²·ε relative to the
  in-plane scale.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import aerobat_mj
from aerobat_mj.cli.commands import summary
from aerobat_mj.gait import FlappingGait, PerchingGait
from aerobat_mj.limit_cycle import (
    DEFAULT_CONTRACTION,
    EPS,
    LimitCycle,
    limit_cycle,
    wingbeat_distances,
    wingbeat_samples,
    wrap_deg,
)
from aerobat_mj.sim import simulate
from aerobat_mj.trajectory import Trajectory

F = 10.0                 # Hz, the paper's flapping frequency
T = 1.0 / F              # s
W = 2.0 * math.pi * F    # rad/s


# -- constructed trajectories ------------------------------------------------------------------

def constructed(duration: float = 4.0, h: float = 2e-4, *, pitch0_deg: float = 235.0, amp_deg: float = 20.0,
                harmonic_deg: float = 0.0, transient_deg: float = 0.0, rho: float = 1.0,
                integrator: str = "RK4", gait: dict | None = None, flap: bool = True,
                vx_amp: float = 0.5) -> Trajectory:
    """A planar, periodic flight record built from closed forms (no simulation).

    Pitch θ(t) = θ0 + A·sin(Ωt) + B·cos(2Ωt + 0.3) + C·ρ^(t/T) (deg), rotation about world y only;
    ω_B = (0, θ̇, 0); ṗ_B = CoM velocity = (−1 + 0.5 sin Ωt, 0, −2.75 + 0.8 cos Ωt) m/s;
    Π = (0, −4.6e-4 + 2e-3 sin Ωt, 0) kg·m²/s; hinges on the paper's gait.  Exactly periodic with
    period T when C = 0.
    """
    n = int(round(duration / h))
    t = h * np.arange(n + 1)
    th = np.deg2rad(pitch0_deg + amp_deg * np.sin(W * t) + harmonic_deg * np.cos(2 * W * t + 0.3)
                    + transient_deg * rho ** (t / T))
    thd = np.deg2rad(amp_deg * W * np.cos(W * t) - harmonic_deg * 2 * W * np.sin(2 * W * t + 0.3)
                     + transient_deg * rho ** (t / T) * math.log(rho) / T)
    z = np.zeros_like(t)
    vel = np.stack([-1.0 + vx_amp * np.sin(W * t), z, -2.75 + 0.8 * np.cos(W * t)], axis=1)
    pos = np.stack([-t - vx_amp / W * (np.cos(W * t) - 1), z, 1.0 - 2.75 * t + 0.8 / W * np.sin(W * t)], axis=1)
    quat = np.stack([np.cos(th / 2), z, np.sin(th / 2), z], axis=1)
    g = FlappingGait.paper()
    joints, rates, _ = g(t)
    if not flap:
        joints, rates = np.broadcast_to(joints.mean(axis=0), joints.shape).copy(), np.zeros_like(rates)
    return Trajectory(
        time=t, qpos=np.concatenate([pos, quat, np.zeros((len(t), 8))], axis=1),
        qvel=np.concatenate([vel, np.stack([z, thd, z], axis=1), np.zeros((len(t), 8))], axis=1),
        joints=joints, joint_rates=rates, target=joints, omega_body=np.stack([z, thd, z], axis=1),
        euler=np.stack([z, th, z], axis=1),
        angular_momentum=np.stack([z, -4.6e-4 + 2e-3 * np.sin(W * t), z], axis=1),
        com_pos=pos, com_vel=vel, torque=np.zeros((len(t), 8)),
        aero_force=np.zeros((len(t), 2, 3)), aero_torque=np.zeros((len(t), 2, 3)),
        meta={"gait": g.describe() if gait is None else gait, "integrator": integrator, "timestep": h,
              "constraint": "exact", "aero": "quasi-steady"})


def ratio_rel_tol(c_deg: float, rho: float, n: int = 40, theta_max_deg: float = 265.0) -> float:
    """Round-off bound on the ratio of two successive wingbeat changes of :func:`constructed`'s pitch
    with a transient C·ρ^(t/T): each sample's θ (a sum of three terms in degrees, a sine, a power and
    the conversion to rad) is within 5 ulp of its largest magnitude, 5·ε·θ_max; a change is the
    difference of two samples, 10·ε·θ_max; the ratio of two changes is off by at most twice that
    over the smallest change, C·ρ^(n−1)·(1 − ρ)."""
    smallest = math.radians(c_deg * rho ** (n - 1) * (1 - rho))
    return 2 * 10 * EPS * math.radians(theta_max_deg) / smallest


def test_constructed_cycle_means_and_period_are_exact():
    """Oracle: θ0 = 235°, so the other branch is 180° − 235° = −55°; the pitch stays in (90°, 270°),
    where the principal branch is π − θ, so its mean is −55° too; Π and the CoM velocity average to
    their constant parts.  Error model: trapezoidal mean of a trigonometric polynomial of degree 2
    over whole periods of 500 samples is exact up to round-off, ≤ n·ε·max|x| (n = 5000 samples)."""
    tr = constructed(harmonic_deg=7.0)
    lc = limit_cycle(tr)
    assert isinstance(lc, LimitCycle)
    assert lc.period_s == pytest.approx(T, rel=1e-15) and lc.n_wingbeats == 10
    assert (lc.start_s, lc.end_s) == pytest.approx((3.0, 4.0), abs=1e-12)
    assert lc.grid_aligned and lc.steps_per_wingbeat == pytest.approx(500.0, abs=1e-9)
    n = 5000
    tol_deg = n * EPS * 260.0
    assert lc.mean_pitch_deg == pytest.approx(235.0, abs=tol_deg)
    assert lc.mean_pitch_other_branch_deg == pytest.approx(-55.0, abs=tol_deg)
    assert lc.mean_principal_pitch_deg == pytest.approx(-55.0, abs=tol_deg)
    assert lc.mean_roll_deg == 0.0 and lc.mean_yaw_deg == 0.0
    assert lc.mean_angular_momentum == pytest.approx((0.0, -4.6e-4, 0.0), abs=n * EPS * 2.5e-3)
    assert lc.mean_com_velocity_m_s == pytest.approx((-1.0, 0.0, -2.75), abs=n * EPS * 4.0)
    # the pitch range over the window: the closed form's max − min (sampled at 0.2 ms, within
    # the sampling's h²·max|θ''|/2 of the continuous extremes)
    s = np.deg2rad(np.linspace(0, 360, 100001))
    exact = 20 * np.sin(s) + 7 * np.cos(2 * s + 0.3)
    bound = np.rad2deg(0.5 * (2e-4) ** 2 * np.deg2rad(20 + 28) * W ** 2) * 2
    assert lc.pitch_range_deg == pytest.approx(float(np.ptp(exact)), abs=bound + 1e-6)
    assert lc.settled and lc.planar and lc.out_of_plane_deg == 0.0
    json.dumps(lc.to_dict())  # JSON-serialisable as it is


def test_constructed_cycle_truncation_term_is_the_closed_form():
    """Oracle for the truncation estimate: for x = A·sin(Ωt + φ) sampled at step h, the (p+1)-th
    difference is A·(2 sin(Ωh/2))^(p+1) times a unit sinusoid.  In this constructed run every moving
    component is one sinusoid of range 2A (the hinges held): the pitch ∝ sin, ω_y and ṗ_z ∝ cos, so
    the local error vector's largest relative component at a step is
    (2 sin(Ωh/2))^(p+1)·max(|sin|, |cos|)/(2·(p+1)!), and over n = T/h steps it sums to n·(2√2/π)
    times that amplitude, up to the Riemann sum of max(|sin|, |cos|) (error ≤ its total variation
    8(1 − 1/√2) < 4 over a period, relative ≤ 4/(n·2√2/π) < 2π/n); times the default error memory
    1/(1 − 0.75) = 4 (a periodic run shows no contraction)."""
    for integrator, p in (("RK4", 4), ("euler", 1)):
        for h in (2e-4, 1e-4):
            lc = limit_cycle(constructed(h=h, integrator=integrator, flap=False, vx_amp=0.0))
            nb = T / h
            amplitude = (2 * math.sin(W * h / 2)) ** (p + 1) / (2.0 * math.factorial(p + 1))
            expected = (1.0 / (1.0 - DEFAULT_CONTRACTION)) * nb * (2 * math.sqrt(2) / math.pi) * amplitude
            assert lc.contraction_per_wingbeat is None and lc.error_memory_wingbeats == 4.0
            assert lc.truncation_term == pytest.approx(expected, rel=2 * math.pi / nb), (integrator, h)
            assert lc.settled


def test_off_grid_samples_are_interpolated_within_the_grid_term():
    """0.1 s is 333.3 steps of 0.3 ms: the samples are cubic interpolants, whose error is below
    h⁴·max|θ''''|/24 (nodal polynomial of four unit-spaced nodes < 1 in magnitude); the
    constructed pitch has max|θ''''| = A·Ω⁴.  The run stays settled and its mean exact up to the
    end pieces of the trapezoidal rule (≤ h³·max|θ''|/4 over the window) and round-off."""
    h = 3e-4
    tr = constructed(h=h, duration=4.0 - h / 3)  # 13333 steps: the run ends between samples
    times, x = wingbeat_samples(tr)
    th_exact = np.deg2rad(235.0 + 20.0 * np.sin(W * times))
    bound = h ** 4 * np.deg2rad(20.0) * W ** 4 / 24
    assert np.abs(x[:, 1] - th_exact).max() <= bound
    lc = limit_cycle(tr)
    assert not lc.grid_aligned and lc.grid_term > 0.0 and lc.settled
    # the run ends at 3.9999 s: its last whole wingbeat from t = 0 ends at 3.9 s
    assert (lc.start_s, lc.end_s, lc.n_wingbeats) == pytest.approx((2.9, 3.9, 10), abs=1e-9)
    quad = h ** 3 * np.deg2rad(20.0) * W ** 2 / 4 / (lc.end_s - lc.start_s)
    assert lc.mean_pitch_deg == pytest.approx(235.0, abs=np.rad2deg(quad) + 5000 * EPS * 260)


def test_a_transient_is_not_settled_and_its_contraction_is_measured():
    """θ gets C·ρ^(t/T) with ρ = 0.8: successive wingbeat differences are C·ρ^k·(1 − ρ), whose
    ratio is ρ exactly; over [3, 4) s the samples spread by C·ρ³⁰·(1 − ρ¹⁰) = 1.1e-3 of C = 10°,
    far above the tolerance, so the run is not settled.  Error model for ρ: see
    :func:`ratio_rel_tol` (the least-squares slope of equally spaced points is a weighted mean of
    the successive log-ratios, with positive weights, so it is no further off than the worst)."""
    lc = limit_cycle(constructed(transient_deg=10.0, rho=0.8))
    assert lc.contraction_per_wingbeat == pytest.approx(0.8, rel=ratio_rel_tol(10.0, 0.8))
    # 1/(1 − ρ): a relative error δ in ρ becomes ρ·δ/(1 − ρ) in it
    assert lc.error_memory_wingbeats == pytest.approx(5.0, rel=ratio_rel_tol(10.0, 0.8) * 0.8 / 0.2)
    assert not lc.settled and lc.settling_time_s is None
    spread = 10.0 * 0.8 ** 30 * (1 - 0.8 ** 10)
    assert lc.pitch_spread_deg == pytest.approx(spread, rel=1e-9)
    assert lc.spread > 10 * lc.tolerance
    # the transient gone by the end: a window from 0 s is not settled either, an earlier one less so
    early = limit_cycle(constructed(transient_deg=10.0, rho=0.8), 0.0)
    assert early.spread > lc.spread


def test_a_tumble_is_not_settled():
    """A body that pitches a whole turn per wingbeat (θ̇ = 2π/T on top of the flapping) repeats its
    rotation matrix but not its continuous pitch: not settled, its mean pitch growing with t."""
    tr = constructed()
    tr.euler[:, 1] += W * tr.time
    lc = limit_cycle(tr)
    assert not lc.settled and lc.pitch_spread_deg == pytest.approx(3600.0, rel=1e-9)


@pytest.mark.parametrize(("angle", "wrapped"), [
    (180.0, 180.0), (-180.0, 180.0), (540.0, 180.0), (-540.0, 180.0), (0.0, 0.0), (-55.3, -55.3),
    (235.3, 235.3 - 360.0), (-179.5, -179.5), (359.0, -1.0), (-181.0, 179.0)])
def test_wrap_deg_is_half_open_at_minus_180(angle, wrapped):
    """(−180°, 180°]: both ±180° land on +180°; exact for these binary-exact inputs (fmod is exact)."""
    assert wrap_deg(angle) == pytest.approx(wrapped, abs=1e-12)


@pytest.mark.parametrize(("pitch0", "other"), [(0.0, 180.0), (360.0, 180.0), (-180.0, 0.0), (270.0, -90.0),
                                               (450.0, 90.0), (90.0, 90.0), (180.0 + 1e-6, -1e-6)])
def test_other_branch_wraps_at_180(pitch0, other):
    """A constant pitch θ0 (no flapping) is 180° − θ0 on the other branch, always inside
    (−180°, 180°].  Error model: the trapezoidal mean of n = 5000 equal samples is θ0 within
    n·ε·|θ0|, and the branch is that close to 180° − θ0 modulo 360°.  θ0 = 0 sums zeros, so its
    mean is exactly 0 and the other branch exactly +180°, not −180°."""
    lc = limit_cycle(constructed(pitch0_deg=pitch0, amp_deg=0.0))
    tol = 5000 * EPS * abs(pitch0)
    assert lc.mean_pitch_deg == pytest.approx(pitch0, abs=tol)
    b = lc.mean_pitch_other_branch_deg
    assert -180.0 < b <= 180.0
    assert abs(wrap_deg(b - other)) <= tol
    if pitch0 == 0.0:
        assert b == 180.0


def test_the_function_is_callable_through_the_package_either_way():
    """``aerobat_mj.limit_cycle`` may be the function (lazy export) or, once the submodule is
    imported, the module: both calls give the same result."""
    tr = constructed(duration=0.5)
    import aerobat_mj.limit_cycle as mod

    assert aerobat_mj.limit_cycle(tr) == mod.limit_cycle(tr) == mod(tr)


def test_period_from_wrapped_gaits_and_explicit():
    """The period follows a phase shift's base and a closed loop's reference; an explicit period
    wins; a perching gait or a callable needs one."""
    base = FlappingGait.paper().describe()
    for desc in ({"type": "PhaseShiftedGait", "shift": 0.01, "base": base},
                 {"type": "ClosedLoopTarget", "kp": 120, "kd": 120, "reference": base}):
        assert limit_cycle(constructed(duration=0.5, gait=desc)).period_s == pytest.approx(T)
    for desc in (PerchingGait.paper().describe(), {"type": "function"}):
        tr = constructed(duration=0.5, gait=desc)
        with pytest.raises(ValueError, match=r"pass period="):
            limit_cycle(tr)
        assert limit_cycle(tr, period=0.1).n_wingbeats == 5


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"period": -0.1}, r"period must be a positive number of seconds, got -0.1"),
    ({"period": float("nan")}, r"period must be a positive"),
    ({"period": True}, r"period must be a positive"),
    ({"start": 0.45}, r"start=0.45 s leaves 0.05 s up to 0.5 s, under 2 whole wingbeats .*start <= 0.3"),
    ({"start": -1.0}, r"start=-1 s is outside the run \[0, 0.5\] s"),
    ({"start": "1"}, r"start must be a time in seconds"),
    ({"end": 0.7}, r"end=0.7 s is outside the run"),
    ({"end": 0.15}, r"under 2 whole wingbeats"),
    ({"period": 0.3}, r"under 2 whole wingbeats of 0.3 s; simulate at least 0.6 s"),
])
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        limit_cycle(constructed(duration=0.5), **kwargs)


def test_bad_trajectories():
    with pytest.raises(ValueError, match=r"under 2 whole wingbeats of 0.1 s; simulate at least 0.2 s"):
        limit_cycle(constructed(duration=0.15))
    tr = constructed(duration=0.5)
    tr.time[100:] += 1e-5
    with pytest.raises(ValueError, match=r"not uniformly spaced"):
        limit_cycle(tr)


# -- the paper's k1 ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def k1_run() -> Trajectory:
    """The paper's k1 on the defaults for 4 s (native: a few seconds)."""
    return simulate(FlappingGait.paper(), 4.0)


def test_paper_k1_settles_into_a_periodic_planar_cycle(k1_run):
    """Over the last second (10 wingbeats) the wingbeat samples repeat to within limit_cycle's error
    model (on this whole-number grid, 500 steps per wingbeat, the spread is the transient still
    contracting); over the first second they do not (the tumble to the inverted cycle).  The cycle
    contracts geometrically (a Floquet multiplier ρ < 1 is measured).  Planarity: out-of-plane
    quantities are round-off, seeded at ε per step and integrated twice: ≤ n²·ε of the in-plane
    scale (n = 20000 steps)."""
    lc = limit_cycle(k1_run)
    assert lc.grid_aligned and lc.settled, lc
    assert lc.spread <= lc.tolerance and lc.settling_time_s is not None and lc.settling_time_s <= 3.0
    assert 0.0 < lc.contraction_per_wingbeat < 1.0
    assert not limit_cycle(k1_run, 0.0, end=1.0).settled
    assert lc.planar
    n2eps = 20000 ** 2 * EPS
    pi_scale = np.abs(k1_run.angular_momentum[:, 1]).max()
    v_scale = np.abs(k1_run.com_vel).max()
    assert abs(lc.mean_angular_momentum[0]) <= n2eps * pi_scale
    assert abs(lc.mean_angular_momentum[2]) <= n2eps * pi_scale
    assert abs(lc.mean_com_velocity_m_s[1]) <= n2eps * v_scale
    assert abs(lc.mean_roll_deg) <= np.rad2deg(n2eps) and abs(lc.mean_yaw_deg) <= np.rad2deg(n2eps)


def test_paper_k1_mean_pitch_agrees_between_windows(k1_run):
    """[2, 3) and [3, 4) s: each settled window's samples are within its tolerance (relative to the
    attitude scale, the pitch range) of the cycle, so its mean is too, and the two means differ by
    at most the sum.  The mean is the paper's 55° on the other ZYX branch, to the paper's 1°."""
    a = limit_cycle(k1_run, 2.0, end=3.0)
    b = limit_cycle(k1_run, 3.0)
    assert (a.start_s, a.end_s, b.start_s, b.end_s) == pytest.approx((2.0, 3.0, 3.0, 4.0), abs=1e-9)
    assert a.settled and b.settled
    bound = a.tolerance * a.pitch_range_deg + b.tolerance * b.pitch_range_deg
    assert abs(a.mean_pitch_deg - b.mean_pitch_deg) <= bound
    assert b.mean_pitch_other_branch_deg == pytest.approx(wrap_deg(180.0 - b.mean_pitch_deg), abs=1e-12)
    assert abs(abs(b.mean_pitch_other_branch_deg) - 55.0) <= 0.5
    assert 180.0 < b.mean_pitch_deg < 270.0  # inverted, nose above the horizon towards −x


def test_simulate_summary_prints_the_cycle_for_runs_of_2_s_or_more(k1_run):
    text = summary(k1_run)
    lines = text.splitlines()
    assert lines[0].startswith("simulated 4.000 s") and any(ln.startswith("gait cost") for ln in lines)
    cycle = [ln for ln in lines if ln.startswith("limit cycle")]
    assert len(cycle) == 1 and "settled since" in cycle[0]
    lc = limit_cycle(k1_run)
    assert f"mean pitch {lc.mean_pitch_deg:+.2f} deg continuous, {lc.mean_pitch_other_branch_deg:+.2f} deg" in text
    assert "limit cycle" not in summary(constructed(duration=1.9))
    no_freq = constructed(duration=2.0, gait={"type": "function"})
    assert "limit cycle       not analysed: traj.meta['gait'] (type function)" in summary(no_freq)


def test_wingbeat_distances_measure_the_settling():
    """The changes since the previous wingbeat of θ* + C·ρ^(t/T) are C·ρ^k·(1 − ρ) relative to the
    attitude scale, so successive ones shrink by exactly ρ (to :func:`ratio_rel_tol`);
    the distances to the last sample of a settled run are all within the tolerance from the
    settling time on, and one before it is not."""
    tr = constructed(transient_deg=10.0, rho=0.8)
    t, d = wingbeat_distances(tr, relative_to="previous")
    assert len(t) == 40 and t[0] == pytest.approx(T)
    assert d[1:] / d[:-1] == pytest.approx(np.full(39, 0.8), rel=ratio_rel_tol(10.0, 0.8))
    settled = constructed(transient_deg=1e-3, rho=0.5)
    lc = limit_cycle(settled)
    assert lc.settled and lc.settling_time_s is not None
    t, d = wingbeat_distances(settled)
    assert np.all(d[t >= lc.settling_time_s - 1e-9] <= lc.tolerance)
    before = t < lc.settling_time_s - 1e-9
    assert before.any() and d[before][-1] > lc.tolerance
    with pytest.raises(ValueError, match=r"relative_to must be 'last' or 'previous', got 'first'"):
        wingbeat_distances(tr, relative_to="first")

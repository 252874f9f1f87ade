"""The perching controllers and the success criterion (docs/CONTROL.md)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from aerobat_mj import control, so3
from aerobat_mj.cli.control import CONTROLLERS, make_controller
from aerobat_mj.constraint import pd_gains
from aerobat_mj.control import (
    PID_PAPER_GAINS,
    AttitudeParams,
    JointPID,
    PerchingAttitudeController,
    PhaseShiftedGait,
    controllers,
    criterion,
    perching_outcome,
    relative_attitude,
    runs,
    simulate_controlled,
)
from aerobat_mj.gait import FlappingGait, PerchingGait, RollTarget
from aerobat_mj.trajectory import Trajectory, euler_zyx_continuous

T0 = 1.0724
DURATION = T0 + 1.45


# --------------------------------------------------------------------------
# the package: one home per name
# --------------------------------------------------------------------------

def test_aerobat_mj_control_re_exports_exactly_its_modules_public_names():
    """``aerobat_mj.control`` is the union of controllers, criterion and runs (no name defined twice,
    none missing), each the very object its module defines."""
    parts = (controllers, criterion, runs)
    names = [n for mod in parts for n in mod.__all__]
    assert len(names) == len(set(names)), names
    assert sorted(control.__all__) == sorted(names)
    for mod in parts:
        for n in mod.__all__:
            obj = getattr(mod, n)
            assert getattr(control, n) is obj, n
            if isinstance(obj, type) or callable(obj):  # defined there, not imported from elsewhere
                assert obj.__module__ == mod.__name__, (n, obj.__module__)


# --------------------------------------------------------------------------
# synthetic trajectories for the criterion
# --------------------------------------------------------------------------

def _mat_to_quat(R: np.ndarray) -> np.ndarray:
    w = np.sqrt(max(1e-12, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    if w > 1e-3:
        return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2.0
    q = np.zeros(4)
    q[0] = (R[k, j] - R[j, k]) / s
    q[1 + i] = s / 4.0
    q[1 + j] = (R[j, i] + R[i, j]) / s
    q[1 + k] = (R[k, i] + R[i, k]) / s
    return q / np.linalg.norm(q)


def _rot(axis: str, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def synthetic(t: np.ndarray, attitude, R0: np.ndarray | None = None, meta: dict | None = None) -> Trajectory:
    """A Trajectory whose torso attitude is R0·attitude(t) (3×3); ω_B by finite differences, rad/s."""
    R0 = np.eye(3) if R0 is None else R0
    R = np.array([R0 @ attitude(tt) for tt in t])
    n = len(t)
    qpos = np.zeros((n, 15))
    qpos[:, 3:7] = [_mat_to_quat(r) for r in R]
    Rd = np.gradient(R, t, axis=0)
    W = np.einsum("nji,njk->nik", R, Rd)
    omega = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=1)
    qvel = np.zeros((n, 14))
    qvel[:, 3:6] = omega
    z8, z3, z23 = np.zeros((n, 8)), np.zeros((n, 3)), np.zeros((n, 2, 3))
    return Trajectory(time=t, qpos=qpos, qvel=qvel, joints=z8, joint_rates=z8, target=z8, omega_body=omega,
                      euler=euler_zyx_continuous(R), angular_momentum=z3, com_pos=z3, com_vel=z3, torque=z8,
                      aero_force=z23, aero_torque=z23, meta=meta or {})


def _smooth_angle(t, t_start, duration, total):
    u = np.clip((t - t_start) / duration, 0.0, 1.0)
    return total * u * u * u * (10 - 15 * u + 6 * u * u)


TIME = np.arange(0.0, 2.6, 1e-3)
TARGET = RollTarget(t0=T0, sign=-1)
TILTED = _rot("y", 0.4) @ _rot("z", 0.7)     # an arbitrary attitude at t0: the criterion is relative to it


def _soft_roll(t, t_start=T0):
    """165° in 0.2 s, then the last 15° slowly (≤ 1.2 rad/s): the band is entered gently, rad."""
    return _smooth_angle(t, t_start, 0.2, np.deg2rad(165.0)) + _smooth_angle(t, t_start + 0.2, 0.4, np.deg2rad(15.0))


def test_pure_roll_then_hold_is_a_success():
    tr = synthetic(TIME, lambda t: _rot("x", -_soft_roll(t)), R0=TILTED)
    out = perching_outcome(tr, TARGET)
    assert out.success, out
    assert T0 + 0.2 < out.t_reached < T0 + 0.4
    assert out.max_rate_after < 2.0 and out.max_tilt_after <= 10.0 + 1e-6


def test_either_roll_direction_counts_and_too_late_fails():
    tr = synthetic(TIME, lambda t: _rot("x", _soft_roll(t)))
    assert perching_outcome(tr, TARGET).success
    late = synthetic(TIME, lambda t: _rot("x", _soft_roll(t, T0 + 0.3)))
    out = perching_outcome(late, TARGET)
    assert not out.reached and not out.success


def test_spinning_fails():
    tr = synthetic(TIME, lambda t: _rot("x", -10.0 * max(t - T0, 0.0)))
    out = perching_outcome(tr, TARGET)
    assert out.reached and not out.held
    assert out.max_rate_after == pytest.approx(10.0, rel=1e-3)


def test_fast_arrival_fails_the_rate_limit():
    # a smooth 180° roll in 0.3 s still turns at ~7 rad/s when it enters the ±10° band: the hold starts there
    tr = synthetic(TIME, lambda t: _rot("x", -_smooth_angle(t, T0, 0.3, np.pi)))
    out = perching_outcome(tr, TARGET)
    assert out.reached and not out.held and out.max_rate_after > 2.0


def test_wobble_after_reaching_fails_the_tilt_limit():
    def att(t):
        return _rot("x", -_soft_roll(t)) @ _rot("y", np.deg2rad(20.0) * np.sin(1.5 * max(t - T0 - 0.6, 0)))
    out = perching_outcome(synthetic(TIME, att), TARGET)
    assert out.reached and not out.held and out.max_tilt_after > 15.0


def test_short_or_diverged_runs_cannot_hold():
    short = synthetic(TIME[TIME < T0 + 0.8], lambda t: _rot("x", -_soft_roll(t)))
    assert not perching_outcome(short, TARGET).held
    div = synthetic(TIME, lambda t: _rot("x", -_soft_roll(t)), meta={"diverged_at": 2.0})
    assert not perching_outcome(div, TARGET).held


def test_pitch_wobble_through_90_degrees_is_not_a_roll():
    # the torso of the flapping model pitches by ~100° in every wingbeat; the world
    # Euler roll then jumps by 180° although the body never turns over
    tr = synthetic(TIME, lambda t: _rot("y", np.deg2rad(100.0) * np.sin(2 * np.pi * 10.0 * (t - T0))))
    roll, pitch, tilt, _ = relative_attitude(tr, T0)
    assert np.abs(roll).max() > np.deg2rad(170.0)      # the ZYX roll does jump …
    assert not perching_outcome(tr, TARGET).reached    # … but it is not counted as a flip
    assert tilt[TIME >= T0].min() > 60.0


def test_criterion_rejects_bad_hold_and_t0():
    tr = synthetic(TIME, lambda t: np.eye(3))
    with pytest.raises(ValueError, match="hold"):
        perching_outcome(tr, TARGET, hold=-1.0)
    with pytest.raises(ValueError, match="outside"):
        perching_outcome(tr, RollTarget(t0=5.0))


# --------------------------------------------------------------------------
# controller settings
# --------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    ({"k_att": -1.0}, "k_att"),
    ({"k_rate": float("nan")}, "k_rate"),
    ({"t_stop": 0.0}, "t_stop"),
    ({"rate_max": -0.5}, "rate_max"),
    ({"roll_sign": 0.5}, "roll_sign"),
    ({"hold_sym": (0.0, 0.1, 0.2)}, "hold_sym"),
    ({"flip_anti": (0.0, np.nan, 0.0, 0.0)}, "flip_anti"),
    ({"phase_table": ((0.5, 0.0), (0.2, 0.1))}, "phase_table"),
    ({"phase_table": ((0.0, 0.0),)}, "phase_table"),
    ({"gimbal_max": "wide"}, "gimbal_max"),
])
def test_bad_attitude_params_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AttitudeParams(**kwargs)


def test_bad_controller_arguments_raise(model):
    g = FlappingGait.paper()
    with pytest.raises(ValueError, match="noise_rate"):
        PerchingAttitudeController(g, model=model, noise_rate=-0.1)
    with pytest.raises(ValueError, match="noise_attitude"):
        PerchingAttitudeController(g, model=model, noise_attitude=float("nan"))
    with pytest.raises(ValueError, match="update_every"):
        PerchingAttitudeController(g, model=model, update_every=0)
    with pytest.raises(ValueError, match="t0"):
        PerchingAttitudeController(g, t0=float("inf"), model=model)
    with pytest.raises(ValueError, match="reference"):
        PerchingAttitudeController("paper", model=model)
    with pytest.raises(ValueError, match="params"):
        PerchingAttitudeController(g, params={"k_att": 1.0}, model=model)
    with pytest.raises(ValueError, match="gain"):
        JointPID(PerchingGait.paper(), kp=-1.0)
    with pytest.raises(ValueError, match="shift"):
        PhaseShiftedGait(g, float("nan"))


class _BadGains:
    def __init__(self, kp, kd):
        self.reference, self.kp, self.kd, self.ki = FlappingGait.paper(), kp, kd, 0.0

    def reset(self):
        pass

    def command(self, t, theta):
        return self.reference(t)[0]

    def advance(self, t, theta, dt):
        pass


@pytest.mark.parametrize("kp, kd, match", [
    (np.ones(5), 1.0, "kp"), (1.0, -np.ones(8), "kd"), (float("nan"), 1.0, "kp"), ("x", 1.0, "kp")])
def test_simulate_controlled_rejects_bad_gains(kp, kd, match):
    with pytest.raises(ValueError, match=match):
        simulate_controlled(_BadGains(kp, kd), 0.01, aero=None)


def test_unknown_controller_name_raises():
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("mpc-that-does-not-exist", argparse.Namespace())
    assert {"pid", "attitude"} <= set(CONTROLLERS)


def test_per_joint_gains_state_hook_and_t_start(model):
    """simulate_controlled: (8,) gains, the observe(t, qpos, qvel) hook and a resumed start time."""
    seen = []

    class Probe(_BadGains):
        def observe(self, t, qpos, qvel):
            seen.append((t, qpos.shape, qvel.shape))

    kp, kv, _ = pd_gains(model)
    tr = simulate_controlled(Probe(kp, kv), 0.002, aero=None, t_start=0.5, model=model)
    assert tr.time[0] == pytest.approx(0.5) and tr.time[-1] == pytest.approx(0.502)
    assert len(seen) == len(tr.time) and seen[0] == (pytest.approx(0.5), (15,), (14,))
    assert tr.meta["gains"]["kp"] == pytest.approx(kp.tolist())


def test_phase_shifted_gait_and_phase_feedforward(model):
    g = FlappingGait.paper()
    sg = PhaseShiftedGait(g, 0.025)
    np.testing.assert_allclose(sg(1.0)[0], g(1.025)[0])
    c0 = PerchingAttitudeController(g, T0, model=model)
    c1 = PerchingAttitudeController(sg, T0, model=model)
    assert c0.phase0 == pytest.approx(0.724, abs=1e-9)
    assert c1.phase0 == pytest.approx(0.974, abs=1e-9)
    assert c0.trim0 != c1.trim0


# --------------------------------------------------------------------------
# closed loop on the paper's scenario
# --------------------------------------------------------------------------

def test_attitude_controller_lands_the_flip_nominal(model):
    """Paper k1, t0 = 1.0724 s, quasi-steady aero, wind [−2, 0, 0]: flip within 0.4 s and hold 1 s."""
    ctrl = PerchingAttitudeController(FlappingGait.paper(), T0, model=model)
    tr = simulate_controlled(ctrl, DURATION, model=model)
    out = perching_outcome(tr, TARGET)
    assert out.success, out
    assert out.t_reached - T0 < 0.4 and out.max_rate_after < 2.0 and out.max_tilt_after <= 15.0
    assert tr.meta.get("diverged_at") is None
    # only joint targets were commanded, tracked by the servos
    assert np.rad2deg(np.abs(tr.joints - tr.target).max()) < 15.0
    # deterministic: a second run is identical (bit identity: same operations in the same order)
    tr2 = simulate_controlled(ctrl, T0 + 0.3, model=model)
    np.testing.assert_array_equal(tr2.qpos, tr.qpos[: len(tr2)])


def test_paper_pid_fails_on_the_same_scenario(model):
    """The paper's PID (kp = kd = 0.0012, ki = 0.006) fails the way Section V / Fig. 7 reports.

    The paper: the torso does reach −180° of roll, then goes unstable, and the joints track poorly.  A
    simulation that merely breaks (NaN, no motion, a torso that never turns over) fails this test.
    """
    ctrl = JointPID(PerchingGait.paper(), **PID_PAPER_GAINS)
    tr = simulate_controlled(ctrl, DURATION, model=model, stop_on_divergence=False)
    assert tr.meta.get("diverged_at") is None and np.all(np.isfinite(tr.qpos))
    out = perching_outcome(tr, TARGET)
    assert not out.success and not out.reached          # no flip within the criterion's 0.4 s
    _, _, tilt, i0 = relative_attitude(tr, T0)
    after = tr.time >= T0
    # it does turn over: the torso comes within 10° of inverted relative to t0 …
    inverted = np.flatnonzero(after & (tilt < 10.0))
    assert inverted.size, tilt[after].min()
    k = inverted[0]
    assert tr.time[k] - T0 > 0.4                          # … late (the criterion's window is 0.4 s) …
    # … and then it does not stay there: within the following second it tilts away by more than 40°
    hold = (tr.time > tr.time[k]) & (tr.time <= tr.time[k] + 1.0)
    assert tilt[hold].max() > 40.0
    # the joints track poorly (the paper: large tracking errors), unlike the servo-tracked 15° of the
    # attitude controller
    assert np.rad2deg(np.abs(tr.joints - tr.target).max()) > 30.0


# --------------------------------------------------------------------------
# the criterion as one object: the judge on a trajectory and the sample-by-sample tracker
# --------------------------------------------------------------------------

CASES = {
    "success": lambda t: _rot("x", -_soft_roll(t)),
    "either direction": lambda t: _rot("x", _soft_roll(t)),
    "too late": lambda t: _rot("x", _soft_roll(t, T0 + 0.3)),
    "spinning": lambda t: _rot("x", -10.0 * max(t - T0, 0.0)),
    "fast arrival": lambda t: _rot("x", -_smooth_angle(t, T0, 0.3, np.pi)),
    "wobble": lambda t: _rot("x", -_soft_roll(t)) @ _rot("y", np.deg2rad(20.0) * np.sin(1.5 * max(t - T0 - 0.6, 0))),
    "pitch wobble": lambda t: _rot("y", np.deg2rad(100.0) * np.sin(2 * np.pi * 10.0 * (t - T0))),
}


def _track(tr: Trajectory, criterion, chunk: int) -> dict:
    """Feed a trajectory to a FlipAndHoldTracker ``chunk`` samples at a time, as the env does; the time of
    its decision is the last sample of the chunk in which success or failure was first set."""
    trk = criterion.tracker(1, T0)
    ids = np.array([0])
    decided = None
    for k in range(0, len(tr.time), chunk):
        sl = slice(k, k + chunk)
        out = trk.update(ids, tr.time[None, sl], tr.qpos[None, sl, 3:7], tr.qvel[None, sl, 3:6], np.array([False]))
        if decided is None and (out["success"][0] or out["failed"][0]):
            decided = tr.time[sl][-1]
    return {"success": bool(trk.success[0]), "failed": bool(trk.failed[0]), "reached": bool(trk.reached[0]),
            "t_reached": float(trk.t_reached[0]), "decided": decided}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("chunk", [1, 50, 997])
def test_tracker_decides_as_the_judge_on_the_same_samples(name, chunk):
    """Two evaluations of FLIP_AND_HOLD, independent in their code paths (whole arrays vs running state
    over chunks): the same reached, the same t_reached (bit for bit: the same sample), the same verdict,
    whatever the chunking; a success is decided at the sample that covers the hold, a failure no later than
    the sample that makes success impossible (the hold broken, or the reach window passed)."""
    crit = criterion.FLIP_AND_HOLD
    tr = synthetic(TIME, CASES[name], R0=TILTED)
    want = crit.judge(tr, TARGET)
    got = _track(tr, crit, chunk)
    assert got["reached"] == want.reached
    assert (got["t_reached"] == want.t_reached) if want.reached else np.isnan(got["t_reached"])
    assert got["success"] == want.success and got["failed"] == (not want.success)
    step = TIME[1] - TIME[0]
    if want.success:
        first_cover = TIME[np.argmax(TIME >= want.t_reached + crit.hold - 1e-9)]
        assert got["decided"] - first_cover < chunk * step + 1e-9
    elif not want.reached:
        assert got["decided"] <= T0 + crit.reach_window + chunk * step + 1e-9
    else:  # broken hold: decided before the hold ended
        assert got["decided"] <= want.t_reached + crit.hold + chunk * step + 1e-9


def test_thresholds_are_the_criterion_objects_and_both_evaluations_use_them():
    """FLIP_AND_HOLD holds the thresholds of the controller issue once; a criterion with other
    thresholds changes the verdict of the judge and of the tracker alike."""
    c = criterion.FLIP_AND_HOLD
    assert (c.reach_window, c.roll_band_deg, c.pitch_band_deg, c.hold, c.hold_rate, c.hold_tilt_deg) == \
        (0.4, 170.0, 10.0, 1.0, 2.0, 15.0)
    assert control.FLIP_AND_HOLD is c and c.tracker(2, T0).criterion is c
    wobble = synthetic(TIME, CASES["wobble"])          # max tilt ≈ 20° after reaching
    late = synthetic(TIME, CASES["too late"])          # enters the band ≈ 0.5 s after t0
    fast = synthetic(TIME, CASES["fast arrival"])      # ≈ 7 rad/s when entering the band
    loose = criterion.FlipAndHold(hold_tilt_deg=25.0, reach_window=0.7, hold_rate=8.0, hold=0.8)
    for tr in (wobble, late, fast):
        assert not c.judge(tr, TARGET).success and not _track(tr, c, 50)["success"]
        assert loose.judge(tr, TARGET).success and _track(tr, loose, 50)["success"]
    assert perching_outcome(wobble, TARGET, criterion=loose).success
    # a shorter hold is judged over a shorter window
    assert perching_outcome(synthetic(TIME[TIME < T0 + 0.8], CASES["success"]), TARGET, hold=0.3).success
    for bad in ({"hold": 0.0}, {"reach_window": -1.0}, {"roll_band_deg": 190.0}, {"hold_rate": float("nan")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            criterion.FlipAndHold(**bad)


def test_tracker_fails_a_diverged_run_at_once():
    tr = synthetic(TIME, CASES["success"])
    trk = criterion.FLIP_AND_HOLD.tracker(2, T0)
    sl = slice(0, 1200)  # up to ≈ t0 + 0.13 s: not yet decided
    out = trk.update(np.array([0, 1]), np.repeat(tr.time[None, sl], 2, 0), np.repeat(tr.qpos[None, sl, 3:7], 2, 0),
                     np.repeat(tr.qvel[None, sl, 3:6], 2, 0), np.array([False, True]))
    assert out["failed"].tolist() == [False, True] and not out["success"].any()


# the tracker's pre-filter (FlipAndHold.band_rel22_bound) and its one-run path, at the band's edge
EDGE_CRITERIA = [criterion.FLIP_AND_HOLD, criterion.FlipAndHold(roll_band_deg=150.0, pitch_band_deg=30.0),
                 criterion.FlipAndHold(roll_band_deg=179.0, pitch_band_deg=1.0)]


@pytest.mark.parametrize("crit", EDGE_CRITERIA, ids=lambda c: f"{c.roll_band_deg:g}-{c.pitch_band_deg:g}")
def test_band_bound_is_above_every_attitude_in_the_band_and_tight(crit):
    """Every relative attitude in the roll band has R_rel[2, 2] ≤ band_rel22_bound(), on attitudes sampled
    at and around the band's corner (|roll| = band, |pitch| = band, any yaw); and the bound is tight there
    (within 1e-5 of the band's largest R_rel[2, 2]): a bound without the pitch factor, cos(roll band),
    would be below in-band attitudes."""
    rng = np.random.default_rng(3)
    n = 200_000
    rb, pb = np.deg2rad(crit.roll_band_deg), np.deg2rad(crit.pitch_band_deg)
    d = np.deg2rad(0.02)
    roll = rng.choice([-1.0, 1.0], n) * np.where(rng.random(n) < 0.5, rng.uniform(rb - d, rb + d, n),
                                                 rng.uniform(rb - d, np.pi, n))
    pitch = rng.choice([-1.0, 1.0], n) * np.where(rng.random(n) < 0.5, rng.uniform(pb - d, pb + d, n),
                                                  rng.uniform(0.0, pb + d, n))
    yaw = rng.uniform(-np.pi, np.pi, n)
    (cr, sr), (cp, sp), (cy, sy) = ((np.cos(a / 2), np.sin(a / 2)) for a in (roll, pitch, yaw))
    rel = np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,     # Rz(yaw)·Ry(pitch)·Rx(roll)
                    cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=-1)
    q0 = _mat_to_quat(TILTED)
    q = np.stack([q0[0] * rel[:, 0] - q0[1:] @ rel[:, 1:].T,                    # the world attitude q0 ⊗ rel,
                  *(q0[0] * rel[:, 1:] + rel[:, :1] * q0[1:] + np.cross(q0[1:], rel[:, 1:])).T], axis=-1)
    R = so3.quat_to_mat(q)                                                       # as the tracker sees it
    r20, r21, r22 = so3.relative_row(so3.quat_to_mat(q0), R, 2)
    inb = crit.in_band(*so3.roll_pitch(r20, r21, r22))
    assert 0.2 * n < inb.sum() < 0.9 * n
    bound = crit.band_rel22_bound()
    assert r22[inb].max() <= bound
    assert r22[inb].max() > bound - 1e-5 > np.cos(rb)
    assert criterion.FlipAndHold(roll_band_deg=90.0).band_rel22_bound() == np.inf  # no pre-filter then


def test_one_run_coarse_filter_is_r_rel22_as_a_quadratic_form():
    """The one-run tracker's coarse pre-filter (criterion._may_reach_bound) evaluates R_rel[2, 2] as
    qᵀMq/qᵀq: on random attitudes and non-unit quaternions it lets a sample through for a bound at its
    R_rel[2, 2] (as the tracker computes it) and holds it back 1e-5 below; NaN never passes; +inf always."""
    rng = np.random.default_rng(11)
    q = rng.normal(size=(3000, 4)) * rng.uniform(0.1, 3.0, (3000, 1))
    for R0 in (TILTED, so3.quat_to_mat(rng.normal(size=4)), np.eye(3)):
        c0, c1, c2 = so3.quat_to_z_axis(q)
        rel22 = R0[0, 2] * c0 + R0[1, 2] * c1 + R0[2, 2] * c2
        for qi, r in zip(q, rel22, strict=True):
            assert criterion._may_reach_bound(R0, qi[None], r)
            assert not criterion._may_reach_bound(R0, qi[None], r - 1e-5)
    assert not criterion._may_reach_bound(TILTED, np.full((2, 4), np.nan), 0.5)
    assert criterion._may_reach_bound(TILTED, np.full((2, 4), np.nan), np.inf)


def _edge_roll(roll_deg: float, pitch_deg: float, wobble_deg: float):
    """An attitude (relative to t0) that settles at ``roll_deg`` and ``pitch_deg`` with a wobble of
    ±``wobble_deg`` in each (13 and 17 Hz): its samples cross the band's edges (and the bound's) back and forth."""
    def f(t):
        s = _smooth_angle(t, T0, 0.15, 1.0)
        roll = s * np.deg2rad(roll_deg + wobble_deg * np.sin(2 * np.pi * 13.0 * (t - T0)))
        pitch = s * np.deg2rad(pitch_deg + wobble_deg * np.sin(2 * np.pi * 17.0 * (t - T0)))
        return _rot("y", pitch) @ _rot("x", -roll)
    return f


EDGE_CASES = {"crosses the corner": (170.0, 10.0, 0.3), "roll just short": (169.95, 9.0, 0.04),
              "pitch just over": (171.0, 10.05, 0.04), "deep in the band": (175.0, 2.0, 0.3)}


@pytest.mark.parametrize("name", list(EDGE_CASES))
@pytest.mark.parametrize("chunk", [1, 50])
def test_prefiltered_tracker_decides_as_the_judge_at_the_band_edge(name, chunk):
    """The tracker (with its pre-filter, one run and a batch) against the judge (the unfiltered rule) on
    trajectories whose samples cross the roll band's edges: the same reached, t_reached bit for bit, verdict."""
    crit = criterion.FLIP_AND_HOLD
    tr = synthetic(TIME, _edge_roll(*EDGE_CASES[name]), R0=TILTED)
    want = crit.judge(tr, TARGET)
    got = _track(tr, crit, chunk)
    assert got["reached"] == want.reached
    assert (got["t_reached"] == want.t_reached) if want.reached else np.isnan(got["t_reached"])
    assert got["success"] == want.success
    trk = crit.tracker(2, T0)
    both = np.array([0, 1])
    for k in range(0, len(TIME), chunk):
        sl = slice(k, k + chunk)
        trk.update(both, np.repeat(tr.time[None, sl], 2, 0), np.repeat(tr.qpos[None, sl, 3:7], 2, 0),
                   np.repeat(tr.qvel[None, sl, 3:6], 2, 0), np.array([False, False]))
    assert trk.reached.tolist() == [want.reached] * 2 and trk.success.tolist() == [want.success] * 2
    assert np.array_equal(trk.t_reached, np.full(2, got["t_reached"]), equal_nan=True)


def test_one_run_tracker_is_a_row_of_a_batch():
    """The tracker's one-run path (n = 1) and its batch path give the same bits: every case of the
    criterion's tests and the band-edge ones tracked together (members starting at different chunks, one
    diverging) and one by one: R0, reached, t_reached, the running maxima, success and failed."""
    trajs = [synthetic(TIME, f, R0=TILTED) for f in CASES.values()]
    trajs += [synthetic(TIME, _edge_roll(*a), R0=TILTED) for a in EDGE_CASES.values()]
    m, chunk = len(trajs), 50
    batch = criterion.FLIP_AND_HOLD.tracker(m, T0)
    ones = [criterion.FLIP_AND_HOLD.tracker(1, T0) for _ in trajs]
    t = np.stack([tr.time for tr in trajs])
    q = np.stack([tr.qpos[:, 3:7] for tr in trajs])
    w = np.stack([tr.qvel[:, 3:6] for tr in trajs])
    for c, k in enumerate(range(0, len(TIME), chunk)):
        sl = slice(k, k + chunk)
        ids = np.arange(m) if c % 3 else np.arange(0, m, 2)        # some chunks: every other member only
        div = (ids == 3) & (k >= 1500)                               # member 3 diverges from sample 1500
        out = batch.update(ids, t[ids, sl], q[ids, sl], w[ids, sl], div)
        for r, i in enumerate(ids):
            one = ones[i].update(np.array([0]), t[i:i + 1, sl], q[i:i + 1, sl], w[i:i + 1, sl], div[r:r + 1])
            for key in ("success", "failed", "reached", "t_reached"):
                assert np.array_equal(out[key][r:r + 1], one[key], equal_nan=True), (i, k, key)
    for i, one in enumerate(ones):
        for key in ("R0", "has_R0", "reached", "t_reached", "max_rate", "max_tilt", "success", "failed"):
            assert np.array_equal(getattr(batch, key)[i:i + 1], getattr(one, key), equal_nan=True), (i, key)
    assert batch.success.any() and batch.failed.any() and batch.failed[3]


def test_cli_controllers_are_the_study_registry():
    """``aerobat control <name>`` and ``aerobat study control --controller`` offer the study's built-in
    controllers (aerobat_mj.studies.CONTROLLERS), no more, no fewer."""
    from aerobat_mj import studies

    assert set(CONTROLLERS) == set(studies.CONTROLLERS)

"""The flip-and-hold criterion of the perching manoeuvre (docs/CONTROL.md): one object, two evaluations.

:class:`FlipAndHold` holds the criterion's thresholds (defined here only) and its rules:
within ``reach_window`` (0.4 s) of t0 a roll of 180° ± 10° relative to the attitude at t0
(|roll| ≥ 170° with |pitch| ≤ 10°), then ``hold`` (1 s) held inverted: |ω_B| < 2 rad/s
(strict) and a tilt from inverted ≤ 15° at every sample.  It is evaluated

* on a recorded :class:`~aerobat_mj.trajectory.Trajectory` by :meth:`FlipAndHold.judge`
  (:func:`perching_outcome`), whichever controller (or none) produced it: the study's judge,
  the CLI, the env's episode outcome;
* sample by sample on n runs at once by :class:`FlipAndHoldTracker` (the Gymnasium env's
  ``terminated``), which decides as soon as the outcome is certain and, on the same samples,
  reaches the same decisions at the same sample times.

Pure numpy (no simulator import).  Units: s, rad, rad/s; angles named ``_deg`` and the tilt in deg.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..so3 import quat_to_mat, quat_to_z_axis, relative_row, roll_pitch
from ..trajectory import Trajectory

__all__ = ["FlipAndHold", "FLIP_AND_HOLD", "FlipAndHoldTracker", "PerchingOutcome", "perching_outcome",
           "relative_attitude", "tilt_from_inverted"]

_COVER_TOL = 1e-9
"""s: a run covers the hold if its last sample is at ≥ t_reached + hold − this (sample-time round-off)."""

_BAND_MARGIN = 1e-6
"""Margin added to the exact bound of :meth:`FlipAndHold.band_rel22_bound` (dimensionless): far above
the round-off of R_rel's entries and of atan2/asin (≲ 1e-14), so no attitude in the band is above it."""


@dataclass(frozen=True)
class PerchingOutcome:
    """The flip-and-hold criterion evaluated on a trajectory (:meth:`FlipAndHold.judge`).

    Attributes:
        reached: within the reach window of t0 the torso's attitude relative to t0 entered the
            roll band (180° ± 10° of roll with |pitch| ≤ 10°).
        t_reached: the first such sample, s (nan if never).
        held: after reaching, |ω_B| < 2 rad/s and the attitude within 15° of inverted for the
            following hold time (1 s), covered without diverging.
        max_rate_after, max_tilt_after: the worst rate (rad/s) and tilt from inverted (deg) over
            that time.
        tracking_rms: RMS of ω_B,x − φ̇_r over [t0, t0 + 2T], rad/s.
    """

    reached: bool
    t_reached: float
    held: bool
    max_rate_after: float
    max_tilt_after: float
    tracking_rms: float

    @property
    def success(self) -> bool:
        return self.reached and self.held


def tilt_from_inverted(rel22):
    """Angle between the body z axis and −z of the t0 attitude, deg, from R_rel[2, 2] (R_rel = R(t0)ᵀ·R)."""
    return np.rad2deg(np.arccos(np.clip(-rel22, -1.0, 1.0)))


@dataclass(frozen=True)
class FlipAndHold:
    """The flip-and-hold success criterion: its thresholds and its rules (see the module docstring).

    Attributes:
        reach_window: s after t0 within which the roll band must be entered.
        roll_band_deg: |roll| relative to t0 at or above which the torso has flipped, deg.
        pitch_band_deg: |pitch| relative to t0 at or below which the roll angle counts, deg.
        hold: s the inverted hold is judged over, after the first sample in the band.
        hold_rate: |ω_B| must stay strictly below this during the hold, rad/s.
        hold_tilt_deg: the tilt from inverted must stay at or below this during the hold, deg.
    """

    reach_window: float = 0.4
    roll_band_deg: float = 170.0
    pitch_band_deg: float = 10.0
    hold: float = 1.0
    hold_rate: float = 2.0
    hold_tilt_deg: float = 15.0

    def __post_init__(self) -> None:
        for name in ("reach_window", "roll_band_deg", "pitch_band_deg", "hold", "hold_rate", "hold_tilt_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                unit = "deg" if name.endswith("_deg") else ("rad/s" if name == "hold_rate" else "s")
                raise ValueError(f"{name} must be a positive finite number ({unit}), got {v!r}")
        if self.roll_band_deg > 180.0:
            raise ValueError(f"roll_band_deg must be at most 180, got {self.roll_band_deg!r}")

    # -- the rules (elementwise on arrays; shared by judge and the tracker) ---------------
    def in_band(self, roll, pitch):
        """Whether attitudes relative to t0 (roll, pitch, rad) are flipped: |roll| ≥ band, |pitch| ≤ band."""
        return (np.abs(roll) >= np.deg2rad(self.roll_band_deg)) & (np.abs(pitch) <= np.deg2rad(self.pitch_band_deg))

    def band_rel22_bound(self) -> float:
        """A bound b on R_rel[2, 2] (dimensionless) with R_rel[2, 2] ≤ b at every attitude in the roll band
        (:meth:`in_band`): rows with all samples above it cannot be in the band (the tracker's pre-filter).

        Derivation (exact math, R_rel's last row (r20, r21, r22) of norm 1): roll = atan2(r21, r22) gives
        r22 = ρ·cos(roll) with ρ = √(r21² + r22²) ≥ 0, and pitch = −asin(r20) gives ρ = √(1 − r20²) =
        cos(pitch).  In the band |roll| ≥ roll_band, so cos(roll) ≤ cos(roll_band) < 0 when roll_band
        > 90°, and |pitch| ≤ pitch_band < 90°, so ρ ≥ cos(pitch_band); hence r22 ≤ cos(roll_band)·
        cos(pitch_band).  :data:`_BAND_MARGIN` is added for the round-off (the row's norm is 1 to
        ~1e-15, atan2 and asin are within a few ulps).  +inf (no pre-filter) unless roll_band > 90° and
        pitch_band < 90°.
        """
        if not (self.roll_band_deg > 90.0 and self.pitch_band_deg < 90.0):
            return math.inf
        return math.cos(math.radians(self.roll_band_deg)) * math.cos(math.radians(self.pitch_band_deg)) \
            + _BAND_MARGIN

    def in_reach_window(self, t, t0):
        """Whether sample times t (s) lie in [t0, t0 + reach_window]."""
        return (t >= t0) & (t <= t0 + self.reach_window)

    def reach_expired(self, t, t0):
        """Whether at time t (s) the reach window of t0 has passed."""
        return t > t0 + self.reach_window

    def in_hold(self, t, t_reached):
        """Whether sample times t (s) lie in the hold (t_reached, t_reached + hold]."""
        return (t > t_reached) & (t <= t_reached + self.hold)

    def holds(self, max_rate, max_tilt):
        """Whether the worst rate (rad/s) and tilt (deg) so far keep the hold."""
        return (max_rate < self.hold_rate) & (max_tilt <= self.hold_tilt_deg)

    def hold_covered(self, t_last, t_reached):
        """Whether samples up to t_last (s) cover the whole hold after t_reached (s)."""
        return t_last >= t_reached + self.hold - _COVER_TOL

    # -- text for reports -----------------------------------------------------------------
    def reach_text(self) -> str:
        """The reach rule in words."""
        return f"roll 180±{180.0 - self.roll_band_deg:g} deg within {self.reach_window:g} s of t0"

    def hold_text(self) -> str:
        """The hold rule in words."""
        return (f"held for {self.hold:g} s (|ω| < {self.hold_rate:g} rad/s, within {self.hold_tilt_deg:g} deg "
                f"of inverted)")

    # -- evaluations ----------------------------------------------------------------------
    def judge(self, traj: Trajectory, roll_target) -> PerchingOutcome:
        """The criterion on a recorded trajectory, from ``roll_target.t0`` (s).

        "Reached" is the first sample in the reach window at which the attitude relative to t0
        (:func:`relative_attitude`) is in the roll band (either direction of roll counts, extra
        full turns are not distinguished); the hold is then judged over the following ``hold`` s,
        which the run must cover without diverging (``traj.meta["diverged_at"]`` None).

        The roll is measured relative to the t0 attitude, not as a difference of world-frame
        Euler angles: in this model the torso pitches by ~100° within every wingbeat, through ±90°
        where the world ZYX roll jumps by 180°, which a difference of Euler angles would score as a
        completed flip.
        """
        t = traj.time
        t0 = roll_target.t0
        roll, pitch, tilt, _ = relative_attitude(traj, t0)
        hit = np.flatnonzero(self.in_reach_window(t, t0) & self.in_band(roll, pitch))
        reached = hit.size > 0
        t_reached = float(t[hit[0]]) if reached else float("nan")
        w = roll_target.window(t)
        rms = float(np.sqrt(np.mean((traj.omega_body[w, 0] - roll_target.rate(t[w])) ** 2))) if w.any() \
            else float("nan")
        if not reached:
            return PerchingOutcome(False, t_reached, False, float("nan"), float("nan"), rms)
        after = self.in_hold(t, t_reached)
        covered = self.hold_covered(t[-1], t_reached) and (traj.meta.get("diverged_at") is None)
        rate = np.linalg.norm(traj.omega_body[after], axis=1)
        max_rate = float(rate.max()) if rate.size else float("inf")
        max_tilt = float(tilt[after].max()) if rate.size else float("inf")
        held = bool(covered and self.holds(max_rate, max_tilt))
        return PerchingOutcome(True, t_reached, held, max_rate, max_tilt, rms)

    def tracker(self, n: int, t0: float) -> FlipAndHoldTracker:
        """A :class:`FlipAndHoldTracker` of this criterion for n runs with manoeuvre start t0 (s)."""
        return FlipAndHoldTracker(n, t0, self)


FLIP_AND_HOLD = FlipAndHold()
"""The criterion of the controller issue, the study and the env (the defaults of :class:`FlipAndHold`)."""


def relative_attitude(traj: Trajectory, t0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Roll, pitch and tilt of the torso relative to its attitude at t0.

    The relative rotation R_rel(t) = R_B(t0)ᵀ·R_B(t) is split in the ZYX order
    of :func:`aerobat_mj.so3.euler_zyx` (yaw about the t0 body z, then
    pitch, then roll): roll = atan2(R_rel[2, 1], R_rel[2, 2]) ∈ (−π, π] is the
    rotation about the t0 body x axis and pitch = −asin(R_rel[2, 0]).  The tilt
    is the angle between the body z axis and −z_B(t0) ("inverted relative to
    t0"), deg.  "At t0" is the first sample at or after t0.

    Returns:
        (roll (N,) rad, pitch (N,) rad, tilt (N,) deg, i0) with i0 the first sample at or after t0.
    """
    t = traj.time
    if not (np.isfinite(t0) and t[0] <= t0 <= t[-1]):
        raise ValueError(f"t0 = {t0!r} s is outside the trajectory's time span [{t[0]}, {t[-1]}] s")
    i0 = int(np.searchsorted(t, t0))
    R = traj.rotation
    r20, r21, r22 = relative_row(R[i0], R, 2)
    roll, pitch = roll_pitch(r20, r21, r22)
    return roll, pitch, tilt_from_inverted(r22), i0


def perching_outcome(traj: Trajectory, roll_target, *, hold: float | None = None,
                     criterion: FlipAndHold = FLIP_AND_HOLD) -> PerchingOutcome:
    """Judge a perching run: ``criterion.judge(traj, roll_target)`` (see :meth:`FlipAndHold.judge`).

    Args:
        roll_target: its ``t0`` (s) is the manoeuvre's start; its rate gives ``tracking_rms``.
        hold: s of the hold, if other than the criterion's (1 s).
        criterion: the thresholds (default :data:`FLIP_AND_HOLD`).
    """
    if hold is not None:
        criterion = replace(criterion, hold=hold)  # validated by FlipAndHold
    return criterion.judge(traj, roll_target)


_FILTER_TOL = 1e-6
"""Tolerance of :func:`_may_reach_bound` on R_rel[2, 2] (dimensionless): far above its round-off (≲ 1e-14)."""


def _may_reach_bound(R0: np.ndarray, quat: np.ndarray, bound: float) -> bool:
    """Whether any of the quaternions quat (k, 4) may have R_rel[2, 2] ≤ ``bound`` relative to R0 (3, 3):
    False only if none can (a conservative test; True when bound is +inf).

    With c = R0[:, 2] and q = (w, x, y, z), R(q/‖q‖)[:, 2]·c = qᵀ·M·q / qᵀ·q (the last column of
    :func:`~aerobat_mj.so3.quat_to_mat` is (2(xz + wy), 2(yz − wx), w² − x² − y² + z²)/‖q‖², a quadratic
    form), M symmetric 4×4 from c.  Evaluated with different round-off than the tracker's R_rel[2, 2]
    (both within ~1e-14 of the exact value for unit-scale c and q), so a sample counts as a candidate
    when qᵀMq ≤ (bound + :data:`_FILTER_TOL`)·qᵀq: a row with none has every R_rel[2, 2] > bound (a NaN
    in either form is never ≤).
    """
    if bound == math.inf:
        return True
    c0, c1, c2 = R0[:, 2].tolist()
    M = np.array([[c2, -c1, c0, 0.0], [-c1, -c2, 0.0, c0], [c0, 0.0, -c2, c1], [0.0, c0, c1, c2]])
    num = ((quat @ M) * quat).sum(axis=-1)
    return bool((num <= (bound + _FILTER_TOL) * (quat * quat).sum(axis=-1)).any())


class FlipAndHoldTracker:
    """:class:`FlipAndHold` sample by sample, for n runs at once (the env's incremental criterion).

    Per run: R0 = R_B at the first sample with time ≥ t0; "reached" at the first sample in the
    reach window whose attitude relative to R0 is in the roll band; then the running maxima of
    |ω_B| and of the tilt from inverted over the hold after t_reached; "success" once a sample
    covering the hold exists with the hold kept; "failed" as soon as success is impossible
    (the reach window passed unreached, the hold broken, or the run diverged).  These are the
    rules and the numbers of :meth:`FlipAndHold.judge` on the same samples (tests/test_envs.py).

    Attributes (per run, arrays of n): R0 (n, 3, 3), has_R0, reached, t_reached (s, nan before),
    max_rate (rad/s), max_tilt (deg), success, failed.
    """

    def __init__(self, n: int, t0: float, criterion: FlipAndHold = FLIP_AND_HOLD) -> None:
        self.t0, self.criterion = float(t0), criterion
        self.R0 = np.tile(np.eye(3), (n, 1, 1))
        self.has_R0 = np.zeros(n, dtype=bool)
        self.reached = np.zeros(n, dtype=bool)
        self.t_reached = np.full(n, np.nan)
        self.max_rate = np.full(n, -np.inf)
        self.max_tilt = np.full(n, -np.inf)
        self.success = np.zeros(n, dtype=bool)
        self.failed = np.zeros(n, dtype=bool)

    def reset(self, ids: np.ndarray) -> None:
        """Start runs ``ids`` afresh."""
        self.R0[ids] = np.eye(3)
        self.has_R0[ids] = False
        self.reached[ids] = False
        self.t_reached[ids] = np.nan
        self.max_rate[ids] = -np.inf
        self.max_tilt[ids] = -np.inf
        self.success[ids] = False
        self.failed[ids] = False

    def update(self, ids: np.ndarray, times: np.ndarray, quat: np.ndarray, omega: np.ndarray,
               diverged: np.ndarray) -> dict:
        """Advance runs ``ids`` over their new samples; returns their success, failed, reached, t_reached.

        times (m, k) s, torso quaternions quat (m, k, 4) (w, x, y, z), body rates omega (m, k, 3)
        rad/s, diverged (m,) bool.  All runs at once: every quantity is computed row by row with
        elementwise operations (the same numbers as run by run), and the decisions follow the
        rules of the class docstring in order (R0, reached, then the hold).  One run (m = 1) takes
        the same operations without gathering its rows.
        """
        ids = np.asarray(ids, dtype=int)
        if len(ids) == 1:
            return self._update_one(ids, times, quat, omega, bool(diverged[0]))
        live = ~(self.success[ids] | self.failed[ids])
        self.failed[ids[live & diverged]] = True
        after0 = times >= self.t0
        sel = np.flatnonzero(live & ~diverged & after0.any(axis=1))
        if sel.size:
            self._update_rows(ids[sel], times[sel], after0[sel], quat[sel], omega[sel])
        return {"success": self.success[ids].copy(), "failed": self.failed[ids].copy(),
                "reached": self.reached[ids].copy(), "t_reached": self.t_reached[ids].copy()}

    def _update_one(self, ids: np.ndarray, times: np.ndarray, quat: np.ndarray, omega: np.ndarray,
                    diverged: bool) -> dict:
        """:meth:`update` of one run ``ids`` (1,): its arrays used whole (the rows ``sel`` would gather)."""
        i = int(ids[0])
        if not (self.success[i] or self.failed[i]):
            if diverged:
                self.failed[i] = True
            else:
                after0 = times[0] >= self.t0
                if after0[-1] or after0.any():
                    self._update_single(i, times[0], after0, quat[0], omega[0])
        j = slice(i, i + 1)
        return {"success": self.success[j].copy(), "failed": self.failed[j].copy(),
                "reached": self.reached[j].copy(), "t_reached": self.t_reached[j].copy()}

    def relative_row2(self, ids: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row 2 of R0ᵀ·R for runs ``ids`` and their attitudes R (m, …, 3, 3)."""
        R0 = self.R0[ids].reshape((len(ids),) + (1,) * (R.ndim - 3) + (3, 3))
        return relative_row(R0, R, 2)

    def _update_rows(self, mem: np.ndarray, t: np.ndarray, after0: np.ndarray, quat: np.ndarray,
                     omega: np.ndarray) -> None:
        """The rules on runs ``mem`` (live, finite, with samples at ≥ t0): t (m, k) s.

        R_rel[2, 2] = Σ_j R0[j, 2]·R[j, 2] needs R's last column only (:func:`quat_to_z_axis`, the
        numbers of ``quat_to_mat``); the whole attitude is computed where it is needed: R0's sample,
        and the rows the reach rule evaluates (:meth:`_reach`).
        """
        new = ~self.has_R0[mem]
        if new.any():
            rows = np.flatnonzero(new)
            self.R0[mem[rows]] = quat_to_mat(quat[rows, np.argmax(after0[rows], axis=1)])
            self.has_R0[mem[rows]] = True
        c0, c1, c2 = quat_to_z_axis(quat)
        R0 = self.R0[mem]
        rel22 = R0[:, None, 0, 2] * c0 + R0[:, None, 1, 2] * c1 + R0[:, None, 2, 2] * c2  # relative_row's sum
        todo = ~self.reached[mem]
        if todo.any():
            self._reach(mem, np.flatnonzero(todo), t, after0, quat, rel22)
        reached = self.reached[mem]
        if reached.all():
            self._hold(mem, None, t, omega, tilt_from_inverted(rel22))
        elif reached.any():
            self._hold(mem, np.flatnonzero(reached), t, omega, tilt_from_inverted(rel22))

    def _update_single(self, i: int, t: np.ndarray, after0: np.ndarray, quat: np.ndarray,
                       omega: np.ndarray) -> None:
        """:meth:`_update_rows` of the one run i: t (k,) s, after0 (k,), quat (k, 4), omega (k, 3) rad/s.

        The same array operations on its samples in the same order (so the same numbers), with the
        decisions taken on scalars instead of gathered rows; tests/test_control.py holds it to the
        rows of a batch.
        """
        crit = self.criterion
        if not self.has_R0[i]:
            self.R0[i] = quat_to_mat(quat[np.argmax(after0)])
            self.has_R0[i] = True
        R0 = self.R0[i]
        rel22 = None
        if not self.reached[i]:
            bound = crit.band_rel22_bound()
            if _may_reach_bound(R0, quat, bound):                   # a coarser pre-filter, before rel22's numbers
                c0, c1, c2 = quat_to_z_axis(quat)
                rel22 = R0[0, 2] * c0 + R0[1, 2] * c1 + R0[2, 2] * c2
            if rel22 is not None and (rel22 <= bound).any():        # the pre-filter of _reach
                rel20, rel21, _ = relative_row(R0, quat_to_mat(quat), 2)
                roll, pitch = roll_pitch(rel20, rel21, rel22)
                ok = after0 & crit.in_reach_window(t, self.t0) & crit.in_band(roll, pitch)
                if ok.any():
                    self.reached[i] = True
                    self.t_reached[i] = t[np.argmax(ok)]
            if not self.reached[i] and crit.reach_expired(t[-1], self.t0):
                self.failed[i] = True
        if self.reached[i]:
            if rel22 is None:
                c0, c1, c2 = quat_to_z_axis(quat)
                rel22 = R0[0, 2] * c0 + R0[1, 2] * c1 + R0[2, 2] * c2
            t_r = self.t_reached[i]
            after = crit.in_hold(t, t_r)
            if after.any():
                rate = np.linalg.norm(omega, axis=-1)
                r_new = np.where(after, rate, -np.inf).max()
                g_new = np.where(after, tilt_from_inverted(rel22), -np.inf).max()
                if r_new > self.max_rate[i]:
                    self.max_rate[i] = r_new
                if g_new > self.max_tilt[i]:
                    self.max_tilt[i] = g_new
            if not crit.holds(self.max_rate[i], self.max_tilt[i]):
                self.failed[i] = True
            elif crit.hold_covered(t[-1], t_r):
                self.success[i] = True

    def _reach(self, mem, rows, t, after0, quat, rel22) -> None:
        """Rows not reached yet: the first sample in the window and the band, or failure once it has passed.

        Pre-filter: only rows with a sample at R_rel[2, 2] ≤ :meth:`FlipAndHold.band_rel22_bound` can
        be in the band; the others are not reached in these samples (the same verdict, without their
        roll and pitch).
        """
        crit = self.criterion
        tr = t[rows]
        cand = (rel22[rows] <= crit.band_rel22_bound()).any(axis=1)
        hit = np.zeros(len(rows), dtype=bool)
        if cand.any():
            c = rows[cand]
            rel20, rel21, _ = self.relative_row2(mem[c], quat_to_mat(quat[c]))
            roll, pitch = roll_pitch(rel20, rel21, rel22[c])
            ok = after0[c] & crit.in_reach_window(t[c], self.t0) & crit.in_band(roll, pitch)
            hit_c = ok.any(axis=1)
            if hit_c.any():
                h = c[hit_c]
                self.reached[mem[h]] = True
                self.t_reached[mem[h]] = t[h, np.argmax(ok[hit_c], axis=1)]
            hit[cand] = hit_c
        self.failed[mem[rows[~hit & crit.reach_expired(tr[:, -1], self.t0)]]] = True

    def _hold(self, mem, rows, t, omega, tilt) -> None:
        """Reached rows (None: all of ``mem``): the running maxima over their hold window, then broken or covered."""
        crit = self.criterion
        if rows is not None:
            mem, t, omega, tilt = mem[rows], t[rows], omega[rows], tilt[rows]
        t_r = self.t_reached[mem]
        after = crit.in_hold(t, t_r[:, None])
        if after.any():
            rate = np.linalg.norm(omega, axis=-1)
            # max over the samples in the window, then Python's max(old, new): new only if new > old
            r_new = np.where(after, rate, -np.inf).max(axis=1)
            g_new = np.where(after, tilt, -np.inf).max(axis=1)
            r_old, g_old = self.max_rate[mem], self.max_tilt[mem]
            self.max_rate[mem] = np.where(r_new > r_old, r_new, r_old)
            self.max_tilt[mem] = np.where(g_new > g_old, g_new, g_old)
        broke = ~crit.holds(self.max_rate[mem], self.max_tilt[mem])
        self.failed[mem[broke]] = True
        self.success[mem[~broke & crit.hold_covered(t[:, -1], t_r)]] = True

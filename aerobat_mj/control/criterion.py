"""The flip-and-hold criterion of the perching manoeuvre (docs/CONTROL.md).

:func:`perching_outcome` judges a trajectory, whichever controller (or none)
produced it: within 0.4 s of t0 a roll of 180° ± 10° relative to the attitude
at t0, then 1 s held inverted.  Pure numpy on a :class:`~aerobat_mj.trajectory.Trajectory`:
no simulator import.  Units: s, rad (angles in degrees where named ``_deg``/tilt).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..trajectory import Trajectory

__all__ = ["PerchingOutcome", "perching_outcome", "relative_attitude"]


@dataclass(frozen=True)
class PerchingOutcome:
    """The success criterion of the controller issue, evaluated on a trajectory.

    Attributes:
        reached: within 0.4 s of t0 the torso's attitude relative to t0 became a
            roll of 180° ± 10° (|roll| ≥ 170° with |pitch| ≤ 10°, see :func:`perching_outcome`).
        t_reached: the first such sample, s (nan if never).
        held: after reaching, |ω_B| < 2 rad/s and the attitude within 15° of
            inverted for the following 1 s.
        max_rate_after, max_tilt_after: the worst rate (rad/s) and tilt from
            inverted (deg) over that second.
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


def relative_attitude(traj: Trajectory, t0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Roll, pitch and tilt of the torso relative to its attitude at t0.

    The relative rotation R_rel(t) = R_B(t0)ᵀ·R_B(t) is split in the ZYX order
    of :func:`aerobat_mj.trajectory.euler_zyx` (yaw about the t0 body z, then
    pitch, then roll): roll = atan2(R_rel[2, 1], R_rel[2, 2]) ∈ (−π, π] is the
    rotation about the t0 body x axis and pitch = −asin(R_rel[2, 0]).  The tilt
    is the angle between the body z axis and −z_B(t0) ("inverted relative to
    t0"), deg.

    Returns:
        (roll (N,) rad, pitch (N,) rad, tilt (N,) deg, i0) with i0 the first sample at or after t0.
    """
    t = traj.time
    if not (np.isfinite(t0) and t[0] <= t0 <= t[-1]):
        raise ValueError(f"t0 = {t0!r} s is outside the trajectory's time span [{t[0]}, {t[-1]}] s")
    i0 = int(np.searchsorted(t, t0))
    R = traj.rotation
    rel = np.einsum("ji,njk->nik", R[i0], R)
    roll = np.arctan2(rel[:, 2, 1], rel[:, 2, 2])
    pitch = -np.arcsin(np.clip(rel[:, 2, 0], -1.0, 1.0))
    tilt = np.rad2deg(np.arccos(np.clip(-rel[:, 2, 2], -1.0, 1.0)))
    return roll, pitch, tilt, i0


def perching_outcome(traj: Trajectory, roll_target, *, hold: float = 1.0) -> PerchingOutcome:
    """Judge a perching run against the success criterion (see :class:`PerchingOutcome`).

    "Reached" is the first sample in [t0, t0 + 0.4 s] at which the torso's
    attitude relative to t0 (:func:`relative_attitude`) is a roll of 180° ± 10°:
    |roll| ≥ 170° with |pitch| ≤ 10° (so that the roll angle is meaningful;
    either direction of roll counts, extra full turns are not distinguished).
    The hold is then judged over the following ``hold`` s: |ω_B| < 2 rad/s and
    a tilt from inverted ≤ 15° at every sample, and the run must cover it
    without diverging.

    The roll is measured relative to the t0 attitude, not as a difference of
    world-frame Euler angles: in this model the torso pitches by ~100° within
    every wingbeat, through ±90° where the world ZYX roll jumps by 180°, which
    the earlier difference-of-Euler-angles test scored as a completed flip.
    """
    if not (np.isfinite(hold) and hold > 0):
        raise ValueError(f"hold must be a positive number of seconds, got {hold!r}")
    t = traj.time
    t0 = roll_target.t0
    roll, pitch, tilt, i0 = relative_attitude(traj, t0)
    win = (t >= t0) & (t <= t0 + 0.4)
    ok = (np.abs(roll) >= np.deg2rad(170.0)) & (np.abs(pitch) <= np.deg2rad(10.0))
    hit = np.flatnonzero(win & ok)
    reached = hit.size > 0
    t_reached = float(t[hit[0]]) if reached else float("nan")
    w = roll_target.window(t)
    rms = float(np.sqrt(np.mean((traj.omega_body[w, 0] - roll_target.rate(t[w])) ** 2))) if w.any() else float("nan")
    if not reached:
        return PerchingOutcome(False, t_reached, False, float("nan"), float("nan"), rms)
    after = (t > t_reached) & (t <= t_reached + hold)
    covered = t[-1] >= t_reached + hold - 1e-9 and (traj.meta.get("diverged_at") is None)
    rate = np.linalg.norm(traj.omega_body[after], axis=1)
    max_rate = float(rate.max()) if rate.size else float("inf")
    max_tilt = float(tilt[after].max()) if rate.size else float("inf")
    held = bool(covered and max_rate < 2.0 and max_tilt <= 15.0)
    return PerchingOutcome(True, t_reached, held, max_rate, max_tilt, rms)

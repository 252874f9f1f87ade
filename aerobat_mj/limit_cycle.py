"""Has a flapping run settled into a limit cycle, and what is that cycle's mean attitude?

:func:`limit_cycle` samples a :class:`~aerobat_mj.trajectory.Trajectory` once per wingbeat
(a Poincaré section at a fixed gait phase), judges whether the sampled state repeats, and
averages the motion over whole wingbeats.  Units: s and rad inside; the result reports angles
in degrees, Π in kg·m²/s and velocities in m/s.

**The sampled state** is everything that can be periodic in a free-flying run: the torso's
attitude as continuous ZYX Euler angles (``traj.euler``, rad), its body angular velocity ω_B^B
(rad/s) and world linear velocity ṗ_B (m/s), and the hinge angles (rad) and rates (rad/s)
(:data:`STATE_GROUPS`).  The position is left out: it drifts at the cycle's mean velocity (a
neutral direction).  Each group is measured against its own scale, its largest component range
over the window, so the numbers below are dimensionless: the spread of a group is the largest
peak-to-peak of one of its components over the window's wingbeat samples divided by that scale,
and the run's ``spread`` is the largest over the groups.

**The tolerance** is the spread that a cycle converged as far as the numerics resolve would still
show: twice (a spread compares two samples) the sum of three bounds on one sample's error.

* *Integrator truncation.*  A one-step method of order p (RK4: 4; Euler and the implicit
  integrators: 1, :data:`INTEGRATOR_ORDER`) commits a local error per step of about
  h^(p+1)·|x^(p+1)|/(p+1)!, exactly the leading term for the test equation ẋ = λx; the recorded
  samples' (p+1)-th forward difference is h^(p+1)·x^(p+1) to leading order, so the local error is
  estimated from the run itself as |Δ^(p+1)x|/(p+1)! (the aerodynamic force is only piecewise
  smooth; at its kinks the difference grows as the method's order drops, so those steps count
  fully).  Taken relative to each group's scale, the local error vector's largest component at
  each step adds up over a wingbeat (a bound on the accumulated error's largest relative
  component, since the components are coupled), and an error made in an earlier wingbeat persists,
  shrinking by the cycle's contraction ρ per wingbeat (its slowest Floquet multiplier), so a
  sample's error is the one-wingbeat sum × 1/(1 − ρ).  ρ is measured from the run: the decay rate
  of the wingbeat-to-wingbeat differences over the run's last stretch above the noise floor, a
  least-squares fit of their logarithm (the paper's k1 under quasi-steady air: 0.665); where the
  run shows no clear decay (it has reached its noise floor, or it is not contracting)
  ρ = :data:`DEFAULT_CONTRACTION`, and ρ is capped at
  :data:`MAX_CONTRACTION`.  The term is the largest such sum over the window's wingbeats, applied
  to every group.  When the period is a whole number of
  steps the one-period map is the same map every time and the numerical cycle repeats exactly
  (to round-off) although it is off the true one by this much; otherwise each wingbeat meets the
  step grid at another phase and the samples scatter by up to twice this much.  The tolerance
  keeps the term in both cases, so that the verdict does not hinge on whether 1/(f·h) is an
  integer: a spread below the integrator's own error is not a property of the physics.
* *The sampling grid.*  A wingbeat sample that falls between steps (0.1 s is 333.3 steps of
  0.3 ms) is the cubic through the four nearest samples, whose error is below
  h⁴·max|x''''|/24 ≈ max|Δ⁴x|/24 (the nodal polynomial of four unit-spaced nodes stays below 1 in
  magnitude between them).  On a whole-number grid the samples are recorded states and the term
  is zero.
* *Round-off.*  Each step rounds the state at ε = 2.2e-16 relative; a contracting cycle damps
  the accumulated rounding instead of growing it, so it stays below ε·(steps per
  wingbeat)·max|x|/(1 − ρ).  MuJoCo's time is a running sum of the step, off by at most ε·n·t
  after n steps, which shifts a sample's gait phase by that: a further max|ẋ|·ε·n·t.

``settled`` is ``spread <= tolerance``.  A slowly contracting cycle passes below the truncation
term after a second or two of simulated time; a run on a whole-number grid goes on contracting
towards round-off, which ``spread`` then shows.

**Planarity.**  The mirror-symmetric gaits keep the motion in the sagittal (x–z) plane exactly:
the torso's y axis stays along the world's.  In floating point, rounding seeds out-of-plane motion
of about ε·|ω|·h per step, and the neutral roll and yaw directions integrate it twice, so after n
steps the tilt stays below about n²·ε·|ω|·h/2 rad; ``planar`` compares the largest tilt of the
torso's y axis from the world's over the window with :data:`PLANARITY_ROUNDOFF_FACTOR`·n²·ε.

**Means** are time averages over the window's whole wingbeats (trapezoidal rule, which is exact
for the periodic part of a signal sampled on a whole-number grid): the continuous Euler angles, Π
about the centre of mass and the CoM velocity.  The continuous attitude (φ, θ, ψ) is also
(φ + π, π − θ, ψ + π), so the mean pitch on the other ZYX branch is π − θ̄, reported wrapped to
(−180°, 180°]; ``mean_principal_pitch_deg`` is the time average of the principal-branch pitch
(−arcsin R₂₀ ∈ [−90°, 90°]), which folds back at ±90° within a wingbeat.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from ._namesake import make_callable
from .so3 import euler_zyx, quat_to_mat
from .trajectory import Trajectory

__all__ = [
    "LimitCycle",
    "limit_cycle",
    "wingbeat_samples",
    "wingbeat_distances",
    "wrap_deg",
    "STATE_GROUPS",
    "INTEGRATOR_ORDER",
    "DEFAULT_WINDOW_S",
    "DEFAULT_CONTRACTION",
    "MAX_CONTRACTION",
    "PLANARITY_ROUNDOFF_FACTOR",
]

EPS = float(np.finfo(float).eps)
"""Double-precision unit round-off ε (relative)."""

STATE_GROUPS: tuple[tuple[str, str, int, str], ...] = (
    ("attitude", "euler", 3, "rad"),
    ("angular_velocity", "omega_body", 3, "rad/s"),
    ("velocity", "body_vel", 3, "m/s"),
    ("joints", "joints", 8, "rad"),
    ("joint_rates", "joint_rates", 8, "rad/s"),
)
"""The sampled state: (group, :class:`Trajectory` attribute, width, unit), in the column order of
:func:`wingbeat_samples` (25 columns).  Positions are left out: they drift with the mean velocity."""

INTEGRATOR_ORDER = {"RK4": 4, "euler": 1, "implicit": 1, "implicitfast": 1}
"""Order p of each MuJoCo integrator, for the truncation term (local error ~ h^(p+1)).  A
trajectory whose metadata names no integrator is taken as RK4 (the exact constraint's)."""

DEFAULT_WINDOW_S = 1.0
"""The default averaging window, s: the run's last whole second (its last ⌊1 s·f⌋ wingbeats, at
least 2; 10 at the paper's 10 Hz), where a run that settles at all is most settled."""

DEFAULT_CONTRACTION = 0.75
"""ρ of the truncation term when the run does not show it (dimensionless, per wingbeat): errors
remembered for 1/(1 − ρ) = 4 wingbeats, a little longer than the paper's k1 cycle (0.665)."""

MAX_CONTRACTION = 0.95
"""The largest ρ the truncation term uses (20 wingbeats of memory): a nearly neutral cycle is
judged by that, i.e. strictly, rather than by an error bound that grows without limit."""

PLANARITY_ROUNDOFF_FACTOR = 1.0
"""Out-of-plane tilt allowed per n²·ε, rad (n steps from the start of the run to the end of the
window).  The seed's scale |ω|·h/2 is 0.02 rad for the paper's gait at 0.2 ms (|ω| ≈ 240 rad/s),
so the factor 1 leaves a margin of about 40."""

_SNAP = 1e-6
"""A wingbeat sample within this many steps of a recorded sample is that sample (the running
time's round-off is about 1e-9 steps over a 4-s run)."""

_MIN_RATIOS = 3
"""Wingbeat-to-wingbeat ratios (one fewer than the differences) needed to measure ρ."""

_RHO_FIT = (20, 40)
"""The lengths, in wingbeats, of the run's last differences above the noise floor that ρ is fitted
to, the shorter first: 20 (2 s at 10 Hz) leaves out the early transient of a run that settles in
about 2 s, 40 averages a decay that oscillates (the optimised gait's, period about 5 wingbeats)."""

_RHO_T = 5.0
"""A measured decay must be this many standard errors of its fitted slope below zero."""


@dataclass(frozen=True)
class LimitCycle:
    """What :func:`limit_cycle` found; :meth:`to_dict` gives plain JSON types.

    Attributes:
        settled: ``spread <= tolerance``: the wingbeat samples over the window repeat to within
            what the numerics resolve (module docstring).
        spread: the largest peak-to-peak of a state component over the window's wingbeat samples,
            relative to its group's scale (dimensionless).
        tolerance: twice the sum of the three error terms below (dimensionless).
        truncation_term, grid_term, roundoff_term: bounds on one sample's error relative to its
            group's scale (dimensionless).
        contraction_per_wingbeat: ρ, the factor by which successive wingbeat differences shrink
            per wingbeat, measured from the run (dimensionless), or None when the run shows no
            clear decay.
        error_memory_wingbeats: 1/(1 − ρ) as used by the truncation term (ρ measured, else
            :data:`DEFAULT_CONTRACTION`; capped at :data:`MAX_CONTRACTION`).
        spread_by_group: each group's relative spread, keyed by :data:`STATE_GROUPS`' names.
        pitch_spread_deg: peak-to-peak of the continuous pitch over the window's samples, deg.
        settling_time_s: the earliest wingbeat sample, s, from which every later one up to the
            window's end is within ``tolerance`` of the last; None when not settled.
        period_s: the wingbeat period T, s.
        start_s, end_s: the window, s (end − start = n_wingbeats·T).
        n_wingbeats: wingbeats in the window.
        steps_per_wingbeat: T/h, h the run's step.
        grid_aligned: every wingbeat sample of the window is a recorded sample.
        mean_roll_deg, mean_pitch_deg, mean_yaw_deg: time averages of the continuous ZYX Euler
            angles over the window, deg.
        mean_pitch_other_branch_deg: the same mean attitude's pitch on the other ZYX branch,
            180° − mean_pitch_deg wrapped to (−180°, 180°], deg (its roll and yaw there are the
            continuous means + 180°).
        mean_principal_pitch_deg: time average of the principal-branch pitch (in [−90°, 90°]), deg.
        pitch_range_deg: max − min of the continuous pitch over the window, deg.
        mean_angular_momentum: mean Π about the system CoM (x, y, z), world frame, kg·m²/s.
        mean_com_velocity_m_s: mean velocity of the system CoM (x, y, z), world frame, m/s.
        out_of_plane_deg: the largest angle between the torso's y axis and the world's over the
            window, deg.
        planarity_tolerance_deg: the round-off bound it is compared with, deg.
        planar: ``out_of_plane_deg <= planarity_tolerance_deg``.
    """

    settled: bool
    spread: float
    tolerance: float
    truncation_term: float
    grid_term: float
    roundoff_term: float
    contraction_per_wingbeat: float | None
    error_memory_wingbeats: float
    spread_by_group: dict[str, float]
    pitch_spread_deg: float
    settling_time_s: float | None
    period_s: float
    start_s: float
    end_s: float
    n_wingbeats: int
    steps_per_wingbeat: float
    grid_aligned: bool
    mean_roll_deg: float
    mean_pitch_deg: float
    mean_yaw_deg: float
    mean_pitch_other_branch_deg: float
    mean_principal_pitch_deg: float
    pitch_range_deg: float
    mean_angular_momentum: tuple[float, float, float]
    mean_com_velocity_m_s: tuple[float, float, float]
    out_of_plane_deg: float
    planarity_tolerance_deg: float
    planar: bool

    def to_dict(self) -> dict:
        """The fields as plain JSON types (tuples as lists, the group spreads as a dict)."""
        d = asdict(self)
        return {f.name: (list(d[f.name]) if isinstance(d[f.name], tuple) else d[f.name]) for f in fields(self)}


def wrap_deg(angle_deg: float) -> float:
    """``angle_deg`` wrapped to (−180°, 180°], deg."""
    w = math.fmod(float(angle_deg), 360.0)
    if w <= -180.0:
        w += 360.0
    elif w > 180.0:
        w -= 360.0
    return w


# -- the period, the step, the window -------------------------------------------------------

def _frequency_of(desc) -> float | None:
    """The flapping frequency (Hz) in a gait description (``traj.meta["gait"]``), following a
    phase shift's ``base`` and a closed loop's ``reference``; None when the gait is not periodic
    (a perching offset) or is unknown (a plain callable)."""
    if not isinstance(desc, dict) or desc.get("type") == "PerchingGait":
        return None
    f = desc.get("frequency_hz")
    if isinstance(f, (int, float)) and not isinstance(f, bool):
        return float(f)
    for key in ("base", "reference"):
        if key in desc:
            return _frequency_of(desc[key])
    return None


def _period(traj: Trajectory, period: float | None) -> float:
    """The wingbeat period, s: ``period`` if given, else 1/f of ``traj.meta["gait"]``."""
    if period is not None:
        if isinstance(period, bool) or not isinstance(period, (int, float)) or not (
                math.isfinite(period) and period > 0):
            raise ValueError(f"period must be a positive number of seconds, got {period!r}")
        return float(period)
    desc = traj.meta.get("gait") if isinstance(traj.meta, dict) else None
    f = _frequency_of(desc)
    if f is None or not (math.isfinite(f) and f > 0):
        kind = desc.get("type", "unknown") if isinstance(desc, dict) else "unknown"
        raise ValueError(f"traj.meta['gait'] (type {kind}) gives no flapping frequency, so the wingbeat "
                         f"period is unknown; pass period= in seconds (0.1 for the paper's 10 Hz)")
    return 1.0 / f


def _step(traj: Trajectory) -> float:
    """The run's uniform step h, s; ValueError if there is none."""
    t = np.asarray(traj.time, dtype=float)
    if t.ndim != 1 or len(t) < 2:
        raise ValueError(f"the trajectory has {t.size} sample(s); limit_cycle needs a run of at least "
                         f"2 whole wingbeats")
    dt = np.diff(t)
    h = float(np.median(dt))
    if not (h > 0 and np.all(np.abs(dt - h) <= 1e-6 * h)):
        raise ValueError("traj.time is not uniformly spaced (a simulate() run is); limit_cycle samples the "
                         "run at fixed wingbeat phases and needs a uniform step")
    return h


def _time_arg(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a time in seconds, got {value!r}")
    return float(value)


def _window(traj: Trajectory, T: float, h: float, start: float | None, end: float | None) -> tuple[float, int]:
    """(start s, whole wingbeats) of the averaging window."""
    t0, t1 = float(traj.time[0]), float(traj.time[-1])
    slack = _SNAP * h
    if end is None:
        end = t1
    else:
        end = _time_arg("end", end)
        if not (t0 < end <= t1 + slack):
            raise ValueError(f"end={end:g} s is outside the run ({t0:g}, {t1:g}] s")
    total = int(math.floor((end - t0 + slack) / T))
    if total < 2:
        raise ValueError(f"the run up to {end:.4g} s holds {end - t0:.4g} s, under 2 whole wingbeats of "
                         f"{T:.4g} s; simulate at least {2 * T:.4g} s (2 s or more to see a cycle settle)")
    if start is None:
        n = max(2, min(total, int(math.floor(DEFAULT_WINDOW_S / T + 1e-9))))
        return t0 + (total - n) * T, n
    start = _time_arg("start", start)
    if start < t0 - slack or start > end:
        raise ValueError(f"start={start:g} s is outside the run [{t0:g}, {end:g}] s")
    n = int(math.floor((end - start + slack) / T))
    if n < 2:
        raise ValueError(f"start={start:g} s leaves {end - start:.4g} s up to {end:g} s, under 2 whole "
                         f"wingbeats of {T:.4g} s; use start <= {end - 2 * T:.6g} s")
    return start, n


# -- sampling ---------------------------------------------------------------------------------

def _state(traj: Trajectory) -> np.ndarray:
    """(N, 25) the sampled state, columns in :data:`STATE_GROUPS` order."""
    return np.concatenate([np.asarray(getattr(traj, attr), dtype=float).reshape(len(traj), width)
                           for _, attr, width, _ in STATE_GROUPS], axis=1)


def _groups() -> list[slice]:
    """Column slices of :data:`STATE_GROUPS` in :func:`_state`."""
    out, i = [], 0
    for *_, width, _ in STATE_GROUPS:
        out.append(slice(i, i + width))
        i += width
    return out


def _sample(x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x (N, m) at fractional sample indices u (K,) in [0, N − 1]: (values (K, m), the first node
    of each sample's cubic stencil (K,), −1 for a sample within :data:`_SNAP` of a node, which is
    that recorded sample)."""
    n = len(x)
    r = np.rint(u)
    snapped = np.abs(u - r) <= _SNAP
    out = np.empty((len(u), x.shape[1]))
    out[snapped] = x[r[snapped].astype(int)]
    first = np.full(len(u), -1)
    off = ~snapped
    if np.any(off):
        if n < 4:
            raise ValueError("the trajectory has fewer than 4 samples; limit_cycle needs whole wingbeats")
        i0 = np.clip(np.floor(u[off]).astype(int) - 1, 0, n - 4)  # nodes i0 .. i0 + 3 around u
        s = u[off] - i0
        w = np.ones((len(s), 4))
        for j in range(4):
            for k in range(4):
                if k != j:
                    w[:, j] *= (s - k) / (j - k)
        out[off] = np.einsum("kj,kjm->km", w, x[i0[:, None] + np.arange(4)])
        first[off] = i0
    return out, first


def _section_indices(traj: Trajectory, T: float, h: float, phase_time: float) -> tuple[np.ndarray, np.ndarray]:
    """Times (K,) s and fractional sample indices (K,) of phase_time + k·T for every whole k
    inside the run."""
    t0, t1 = float(traj.time[0]), float(traj.time[-1])
    k0 = math.ceil((t0 - phase_time - _SNAP * h) / T)
    k1 = math.floor((t1 - phase_time + _SNAP * h) / T)
    times = phase_time + T * np.arange(k0, k1 + 1)
    return times, np.clip((times - t0) / h, 0.0, len(traj) - 1.0)


def wingbeat_samples(traj: Trajectory, *, period: float | None = None,
                     phase_time: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The state once per wingbeat over the whole run: a Poincaré section at a fixed gait phase.

    Args:
        traj: a uniformly sampled run.
        period: the wingbeat period T, s (default: 1/f of ``traj.meta["gait"]``).
        phase_time: a time on the section, s (default: the run's start); the samples are at
            phase_time + k·T for every whole k inside the run (cubic-interpolated between steps).

    Returns:
        times (K,) s, and the state (K, 25): continuous Euler angles (rad), ω_B^B (rad/s),
        ṗ_B (m/s), hinge angles (rad) and rates (rad/s), paper order (:data:`STATE_GROUPS`).

    Raises:
        ValueError: no period known and none given, or a non-uniform time axis.
    """
    T = _period(traj, period)
    h = _step(traj)
    p = float(traj.time[0]) if phase_time is None else float(phase_time)
    times, u = _section_indices(traj, T, h, p)
    return times, _sample(_state(traj), u)[0]


# -- the analysis -----------------------------------------------------------------------------

def _window_mean(x: np.ndarray, ua: float, ub: float) -> np.ndarray:
    """Time average of x (N, m) over the fractional sample indices [ua, ub]: the trapezoidal rule,
    its end pieces from the cubic-interpolated end values."""
    (xa, xb), _ = _sample(x, np.array([ua, ub]))
    ia, ib = math.ceil(ua - _SNAP), math.floor(ub + _SNAP)
    inner = x[ia:ib + 1]
    integral = 0.5 * (inner[0] + inner[-1]) + inner[1:-1].sum(axis=0)
    integral = integral + 0.5 * (xa + inner[0]) * max(ia - ua, 0.0) + 0.5 * (inner[-1] + xb) * max(ub - ib, 0.0)
    return integral / (ub - ua)


def _tilt(quat: np.ndarray) -> np.ndarray:
    """Angle (rad) between the torso's y axis R·e_y and the world's, per sample (w, x, y, z)."""
    ey = quat_to_mat(quat)[:, :, 1]
    return np.arctan2(np.hypot(ey[:, 0], ey[:, 2]), ey[:, 1])


def _scale(window: np.ndarray) -> float:
    """A group's scale in its unit: its largest component range over the window, else (a constant
    group) its largest magnitude, else 1."""
    r = float(np.ptp(window, axis=0).max())
    if r > 0:
        return r
    m = float(np.abs(window).max())
    return m if m > 0 else 1.0


def _contraction(diffs: np.ndarray, floor: float) -> float | None:
    """ρ from the relative wingbeat differences D_k (K − 1,): the slope of log D_k against k, fitted
    by least squares over the run's last stretch of wingbeats whose differences all exceed
    ``floor`` (what round-off and interpolation alone would give), at most the last
    :data:`_RHO_FIT` wingbeats of it, the shorter first; exp of the slope of the first fit that is
    negative by at least :data:`_RHO_T` standard errors, else None (no stretch, too short, or no
    clear decay: a run at its noise floor, or not contracting).  A least-squares slope also
    measures a decay that oscillates (complex Floquet multipliers)."""
    above = np.flatnonzero(diffs > floor)
    if len(above) == 0:
        return None
    end = int(above[-1])
    k = end
    while k > 0 and end - k + 1 < max(_RHO_FIT) and diffs[k - 1] > floor:
        k -= 1
    for n_fit in _RHO_FIT:
        y = np.log(diffs[max(k, end + 1 - n_fit):end + 1])
        m = len(y)
        if m < _MIN_RATIOS + 1:
            return None
        j = np.arange(m) - (m - 1) / 2.0
        sxx = float(j @ j)
        slope = float(j @ (y - y.mean())) / sxx
        resid = y - y.mean() - slope * j
        se = math.sqrt(float(resid @ resid) / (m - 2) / sxx)
        if slope < 0 and -slope >= _RHO_T * se:
            return math.exp(slope)
        if m < n_fit:  # the stretch is shorter than this fit: a longer one would add nothing
            return None
    return None


@dataclass(frozen=True, eq=False)
class _Section:
    """The run sampled once per wingbeat up to the window's end, and the window's scales."""

    T: float                 # s
    h: float                 # s
    start_s: float
    n_beats: int
    x: np.ndarray            # (N, 25) the state at every step
    times: np.ndarray        # (K,) s, the wingbeat samples from the run's start to the window's end
    samples: np.ndarray      # (K, 25)
    first: np.ndarray        # (K,) cubic stencil start, −1 for a recorded sample
    win_k: slice             # the window's n_beats + 1 samples
    ua: float                # fractional step indices of the window's ends
    ub: float
    ia: int                  # steps covering the window
    ib: int
    win: np.ndarray          # x[ia:ib + 1]
    groups: list
    scale: list              # each group's scale, its unit

    @classmethod
    def of(cls, traj: Trajectory, start, end, period) -> _Section:
        T = _period(traj, period)
        h = _step(traj)
        start_s, n_beats = _window(traj, T, h, start, end)
        x = _state(traj)
        times, u = _section_indices(traj, T, h, start_s)
        k_win = int(np.argmin(np.abs(times - start_s)))
        times, u = times[:k_win + n_beats + 1], u[:k_win + n_beats + 1]
        samples, first = _sample(x, u)
        win_k = slice(k_win, k_win + n_beats + 1)
        ua, ub = float(u[win_k][0]), float(u[win_k][-1])
        ia, ib = max(0, math.floor(ua + _SNAP)), min(len(x) - 1, math.ceil(ub - _SNAP))
        win = x[ia:ib + 1]
        groups = _groups()
        return cls(T, h, start_s, n_beats, x, times, samples, first, win_k, ua, ub, ia, ib, win, groups,
                   [_scale(win[:, g]) for g in groups])

    def relative(self, a: np.ndarray) -> np.ndarray:
        """Per row of a (K, 25): the largest |component| / its group's scale (dimensionless)."""
        return np.max([np.abs(a[:, g]).max(axis=1) / s for g, s in zip(self.groups, self.scale, strict=True)],
                      axis=0)


def wingbeat_distances(traj: Trajectory, start: float | None = None, *, end: float | None = None,
                       period: float | None = None, relative_to: str = "last") -> tuple[np.ndarray, np.ndarray]:
    """How far apart the wingbeat samples are: the settling curve.

    Arguments as :func:`limit_cycle`, and ``relative_to``: ``"last"``, each sample's distance to
    the window's last one (``settling_time_s`` is where this curve last rises above the
    ``tolerance``), or ``"previous"``, each sample's change since the wingbeat before (a
    contracting cycle's changes shrink by its ``contraction_per_wingbeat``).

    Returns:
        times (K,) s of the wingbeat samples from the run's start to the window's end (from the
        second one for ``"previous"``), and the distances (K,): the largest component difference
        relative to its group's scale over the window (dimensionless, as ``spread``).

    Raises:
        ValueError: as :func:`limit_cycle`, or an unknown ``relative_to``.
    """
    if relative_to not in ("last", "previous"):
        raise ValueError(f"relative_to must be 'last' or 'previous', got {relative_to!r}")
    sec = _Section.of(traj, start, end, period)
    if relative_to == "last":
        return sec.times, sec.relative(sec.samples - sec.samples[-1])
    return sec.times[1:], sec.relative(np.diff(sec.samples, axis=0))


def _error_terms(traj: Trajectory, sec, x: np.ndarray, t: np.ndarray, samples: np.ndarray, steps: float):
    """The tolerance's terms (relative to each group's scale): (truncation, sampling grid, round-off,
    the measured contraction per wingbeat or None, the error memory in wingbeats); the module
    docstring gives the error model."""
    h, first, win_k, ia, ib, win, relative = sec.h, sec.first, sec.win_k, sec.ia, sec.ib, sec.win, sec.relative
    # the sampling grid: max|Δ⁴x|/24 around each interpolated sample of the window
    grid = 0.0
    off = first[win_k][first[win_k] >= 0]
    if len(off):
        d4 = np.abs(np.diff(x, 4, axis=0)) / 24.0
        for i0 in off:
            lo, hi = max(0, i0 - 2), min(len(d4), i0 + 3)
            grid = max(grid, float(relative(d4[lo:hi]).max()))

    # round-off, before the memory factor: ε·(steps per wingbeat)·max|x| and the running time's
    # ε·n·t phase shift (n steps up to the window's end) times max|ẋ|
    t_err = EPS * ib * abs(float(t[ib]))
    rate = np.abs(np.diff(win, axis=0)).max(axis=0, keepdims=True) / h
    amax = np.abs(win).max(axis=0, keepdims=True)
    round_step = float(relative(EPS * max(steps, 1.0) * amax)[0])
    round_time = float(relative(rate * t_err)[0])

    rho = _contraction(relative(np.diff(samples, axis=0)), floor=20.0 * (grid + round_step + round_time))
    memory = 1.0 / (1.0 - min(DEFAULT_CONTRACTION if rho is None else rho, MAX_CONTRACTION))

    # truncation: Σ over a wingbeat of |Δ^(p+1) x|/(p+1)!, the window's largest wingbeat, × memory
    p = INTEGRATOR_ORDER.get(str(traj.meta.get("integrator") or "RK4"), 4)
    lo_d = max(0, ia - (p + 1))
    local = relative(np.diff(x[lo_d:ib + 1], p + 1, axis=0) / math.factorial(p + 1))
    per_beat = max(1, int(round(steps)))
    csum = np.concatenate([[0.0], np.cumsum(local)])
    beat_sums = csum[per_beat:] - csum[:-per_beat] if len(local) >= per_beat else csum[-1:]
    trunc = memory * float(beat_sums.max())
    roundoff = memory * round_step + round_time

    return trunc, grid, roundoff, rho, memory


def _window_means(traj: Trajectory, sec):
    """The window's means and ranges: (continuous ZYX Euler means deg (3,), the principal-branch
    pitch mean rad, Π mean (3,), CoM velocity mean (3,) m/s, the window's pitch deg, the largest
    tilt out of the sagittal plane deg, its round-off bound deg)."""
    ua, ub, ia, ib, win = sec.ua, sec.ub, sec.ia, sec.ib, sec.win
    euler_mean = np.rad2deg(_window_mean(np.asarray(traj.euler, dtype=float), ua, ub))
    principal = _window_mean(euler_zyx(traj.rotation)[:, 1:2], ua, ub)[0]
    pi_mean = _window_mean(np.asarray(traj.angular_momentum, dtype=float), ua, ub)
    v_mean = _window_mean(np.asarray(traj.com_vel, dtype=float), ua, ub)
    pitch_win = np.rad2deg(win[:, 1])
    tilt = float(np.rad2deg(_tilt(np.asarray(traj.qpos, dtype=float)[ia:ib + 1, 3:7]).max()))
    tilt_tol = float(np.rad2deg(PLANARITY_ROUNDOFF_FACTOR * float(ib) ** 2 * EPS))

    return euler_mean, principal, pi_mean, v_mean, pitch_win, tilt, tilt_tol


def limit_cycle(traj: Trajectory, start: float | None = None, *, end: float | None = None,
                period: float | None = None) -> LimitCycle:
    """Whether ``traj`` has settled into a limit cycle, and the cycle's means over whole wingbeats.

    Args:
        traj: a run (``simulate()``'s, or loaded), uniformly sampled.
        start: the window's start, s; the window is the whole wingbeats from there to ``end``
            (default: the last whole second up to ``end``, :data:`DEFAULT_WINDOW_S`, in
            wingbeats counted from the run's start).
        end: the latest time the window may reach, s (default: the end of the run); the
            analysis ignores the run after it.
        period: the wingbeat period T, s (default: 1/f of the gait in ``traj.meta["gait"]``;
            required for a gait with no frequency: a perching manoeuvre, a plain callable).

    Returns:
        A :class:`LimitCycle`; the error model of its tolerance is in the module docstring.

    Raises:
        ValueError: no period known and none given; a non-uniform time axis; a run under 2 whole
            wingbeats; a ``start`` or ``end`` outside the run, or a window of fewer than 2 whole
            wingbeats.
    """
    sec = _Section.of(traj, start, end, period)
    T, h, start_s, n_beats = sec.T, sec.h, sec.start_s, sec.n_beats
    times, samples, first, win_k = sec.times, sec.samples, sec.first, sec.win_k
    groups, scale, relative = sec.groups, sec.scale, sec.relative
    x, t = sec.x, np.asarray(traj.time, dtype=float)
    steps = T / h

    spreads = np.ptp(samples[win_k], axis=0)
    by_group = {name: float(spreads[g].max() / s)
                for (name, *_), g, s in zip(STATE_GROUPS, groups, scale, strict=True)}
    spread = max(by_group.values())

    trunc, grid, roundoff, rho, memory = _error_terms(traj, sec, x, t, samples, steps)
    tol = 2.0 * (trunc + grid + roundoff)
    settled = spread <= tol
    settling = None
    if settled:
        ok = relative(samples - samples[-1]) <= tol
        k = len(ok)
        while k > 0 and ok[k - 1]:
            k -= 1
        settling = float(times[k])

    euler_mean, principal, pi_mean, v_mean, pitch_win, tilt, tilt_tol = _window_means(traj, sec)
    return LimitCycle(
        settled=bool(settled),
        spread=float(spread),
        tolerance=float(tol),
        truncation_term=trunc,
        grid_term=grid,
        roundoff_term=roundoff,
        contraction_per_wingbeat=rho,
        error_memory_wingbeats=memory,
        spread_by_group=by_group,
        pitch_spread_deg=float(np.rad2deg(spreads[1])),
        settling_time_s=settling,
        period_s=T,
        start_s=float(start_s),
        end_s=float(start_s + n_beats * T),
        n_wingbeats=int(n_beats),
        steps_per_wingbeat=float(steps),
        grid_aligned=bool(np.all(first[win_k] < 0)),
        mean_roll_deg=float(euler_mean[0]),
        mean_pitch_deg=float(euler_mean[1]),
        mean_yaw_deg=float(euler_mean[2]),
        mean_pitch_other_branch_deg=wrap_deg(180.0 - float(euler_mean[1])),
        mean_principal_pitch_deg=float(np.rad2deg(principal)),
        pitch_range_deg=float(pitch_win.max() - pitch_win.min()),
        mean_angular_momentum=tuple(float(v) for v in pi_mean),
        mean_com_velocity_m_s=tuple(float(v) for v in v_mean),
        out_of_plane_deg=tilt,
        planarity_tolerance_deg=tilt_tol,
        planar=bool(tilt <= tilt_tol),
    )


make_callable(__name__, limit_cycle)  # aerobat_mj.limit_cycle(traj) works whether it is the module or the function

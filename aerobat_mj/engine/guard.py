"""Failures and their detection: the physical divergence guard, non-finite states, MuJoCo warnings.

A failure is one :class:`Failure` (simulated time and one-line message): the first non-finite
state, a MuJoCo error or warning, or a violation of :class:`DivergenceGuard`'s physical bounds.
``simulate()`` raises it as :class:`SimulationDiverged`; a batch reports it per member.  Units:
s, m, m/s, rad/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from ..gait import FlappingGait, max_flap_rate
from ..params import PAPER

__all__ = [
    "SimulationDiverged",
    "Failure",
    "FLAP_RATE_PAPER",
    "WING_REACH",
    "SPEED_SAFETY",
    "GUARD_INTERVAL",
    "QVEL_LIMIT",
    "guard_every",
    "DivergenceGuard",
    "check_finite",
]


class SimulationDiverged(RuntimeError):
    """The simulation produced NaN/inf, a MuJoCo warning, or a physically impossible speed
    (:class:`DivergenceGuard`); ``time`` is when (s)."""

    def __init__(self, message: str, time: float) -> None:
        super().__init__(message)
        self.time = time



FLAP_RATE_PAPER = max_flap_rate(FlappingGait.paper())
"""Σ_j A_j·2πΩ of the paper's gait (eq. optimized_parameters), rad/s: ≈ 130 rad/s.

An upper bound on the angular rate of a wing relative to the torso, since the
four hinge rates of one wing are each at most A_j·2πΩ and angular velocities
of a chain add."""
WING_REACH = float(np.linalg.norm(PAPER.l1) + np.linalg.norm(PAPER.l2)
                   + math.hypot(PAPER.wing_chord, PAPER.wing_span))
"""|l1| + |l2| + √(w_c² + w_r²), m: ≈ 0.297 m, the farthest point of a wing
plate from the torso origin (shoulder offset + arm + the plate's diagonal)."""
SPEED_SAFETY = 3.0
"""Safety factor on the flapping speed bound (dimensionless).

The hinges move any point of the robot relative to the torso frame at most at
FLAP_RATE·WING_REACH (≈ 39 m/s for the paper's gait), and the centre of mass is
a mass average of those points.  The torso's own rotation (its reaction spin,
up to ≈ 380 rad/s with the light 5-g torso) adds to the bodies' speeds, so
this is a heuristic bound, not a proof: the paper's gait, 2 s, both aero
readings, exact or PD, reaches 6–8 % of 3× it (≈ 9 m/s, the torso origin
relative to the CoM; ``traj.meta["divergence_guard"]``).  The optimiser's
largest amplitudes (optimize.GAIT_BOUNDS_DEG) are 1.5× the paper's, and a
larger gait raises the bound with its own Σ max|θ̇_j|; a numerically exploding
run (10²–10⁷ m/s) exceeds it by far."""

GUARD_INTERVAL = 1e-3
"""Longest simulated time between two :class:`DivergenceGuard` checks, s (every step when the step
is longer; always at the last sample; the schedule is :func:`guard_every`).  A check costs ≈ 10–40
µs, 1–4 % of a 0.2-ms RK4 step with aero; a run that blows up does so over many steps, and the NaN
check runs every step."""

QVEL_LIMIT = 1e4
"""|qvel| beyond which a controlled run has diverged (rad/s, m/s): far beyond any flapping."""


def guard_every(timestep: float) -> int:
    """The one guard schedule: check every k-th sample, k = ⌊GUARD_INTERVAL / timestep⌋ ≥ 1, so that
    no two checks are more than :data:`GUARD_INTERVAL` apart (``timestep`` in s)."""
    return max(1, int(GUARD_INTERVAL / timestep + 1e-9))


class DivergenceGuard:
    """Physical bounds that no sound run of the Aerobat exceeds, checked every :data:`GUARD_INTERVAL`.

    With V = SPEED_SAFETY · WING_REACH · max(FLAP_RATE_PAPER, the gait's Σ max|θ̇_j|)
    (m/s; see the constants), g = |gravity| and the air velocity v_air:

    1. relative speed: the torso origin's and every subtree CoM's speed relative
       to the system CoM is ≤ V (the flapping moves the bodies about their
       common CoM at most at the wing-tip speed, times the safety factor);
    2. CoM speed: |v_c(t)| ≤ |v_c(0)| + |v_air| + V + g·t (gravity adds at most
       g·t; the air can at most drag the CoM towards v_air, and the flapping
       propel it at the speed of its wings);
    3. CoM displacement: |p_c(t) − p_c(0)| ≤ (|v_c(0)| + |v_air| + V)·t + ½·g·t²,
       the time integral of 2 (this catches a step that jumps far between two
       admissible velocities).

    A violated bound raises :class:`SimulationDiverged` naming the quantity,
    the value, the bound and the time.  The peak ratios value/bound of a run
    are kept in ``peaks`` (all < 1 on a run that passed).

    Args:
        gait: the run's gait (its amplitudes raise V above the paper's when larger).
        com_pos0, com_vel0: the system CoM at t0, world frame, m and m/s.
        wind: air velocity, world frame, m/s.
        gravity: |g|, m/s².
        t0: start time, s.
        hint: appended to the message (the fix).
    """

    def __init__(self, gait, com_pos0, com_vel0, wind, gravity: float, t0: float = 0.0, hint: str = "") -> None:
        self.speed_limit = SPEED_SAFETY * WING_REACH * max(FLAP_RATE_PAPER, max_flap_rate(gait))
        self.g = float(gravity)
        self.t0 = float(t0)
        self.p0 = np.array(com_pos0, dtype=float)
        v0 = float(np.linalg.norm(com_vel0))
        self.v_base = v0 + float(np.linalg.norm(wind)) + self.speed_limit
        self.hint = hint
        self.peaks = {"relative_speed": 0.0, "com_speed": 0.0, "com_displacement": 0.0}

    def check(self, t: float, torso_vel, subtree_linvel, com_pos, com_vel) -> None:
        """Raise :class:`SimulationDiverged` if a bound is exceeded at time ``t`` (s).

        Args: torso_vel (3,) the free joint's linear velocity, m/s;
        subtree_linvel (nbody, 3) MuJoCo's subtree CoM velocities (after
        ``mj_subtreeVel``), m/s; com_pos (3,), com_vel (3,) the system CoM, m, m/s.
        """
        tau = t - self.t0
        rel = subtree_linvel - com_vel
        tv = torso_vel - com_vel
        r2b, r2t = float((rel * rel).sum(axis=1).max()), float(np.dot(tv, tv))
        r2 = r2t if (r2t > r2b or r2t != r2t) else r2b  # NaN wins
        c2 = float(np.dot(com_vel, com_vel))
        dp = com_pos - self.p0
        p2 = float(np.dot(dp, dp))
        vlim = self.v_base + self.g * tau
        plim = self.v_base * tau + 0.5 * self.g * tau * tau
        pk = self.peaks
        ok = (r2 <= self.speed_limit ** 2) and (c2 <= vlim * vlim) and (p2 <= plim * plim)
        if ok:  # the cheap path of every sample: only the running peaks
            q = math.sqrt(r2) / self.speed_limit
            if q > pk["relative_speed"]:
                pk["relative_speed"] = q
            q = math.sqrt(c2) / vlim
            if q > pk["com_speed"]:
                pk["com_speed"] = q
            if plim > 0.0:
                q = math.sqrt(p2) / plim
                if q > pk["com_displacement"]:
                    pk["com_displacement"] = q
            return
        raise SimulationDiverged(self._message(t, r2, c2, p2, vlim, plim), float(t))

    def _message(self, t: float, r2: float, c2: float, p2: float, vlim: float, plim: float) -> str:
        """The one-line reason for the first bound (squared values) violated at time t (s)."""
        checks = (
            ("a body's speed relative to the centre of mass", r2, self.speed_limit, "m/s",
             "the flapping's wing-tip speed bound"),
            ("the centre-of-mass speed", c2, vlim, "m/s", "initial speed + wind + flapping + free fall g·t"),
            ("the centre-of-mass displacement", p2, plim, "m", "the distance the CoM speed bound allows"),
        )
        for what, value2, limit, unit, why in checks:
            if not value2 <= limit * limit:  # also catches NaN
                return (f"simulation diverged at t = {t:.6f} s: {what} is {math.sqrt(value2):.3g} {unit}, beyond "
                        f"the {limit:.3g} {unit} any gait can produce ({why}); {self.hint}")
        return f"simulation diverged at t = {t:.6f} s; {self.hint}"  # pragma: no cover - a bound was violated

    def scan(self, t: np.ndarray, torso_vel: np.ndarray, com_pos: np.ndarray,
             com_vel: np.ndarray) -> tuple[int, str] | None:
        """:meth:`check` over n samples in time order, vectorised, with the torso as the only body
        (the engine's sensors give the system CoM, not every subtree's): t (n,) s, torso_vel,
        com_pos, com_vel (n, 3) m/s, m, m/s.  Updates ``peaks`` over the samples before the first
        violation and returns (its index, its message), or None if every sample is within bounds.
        """
        if len(t) == 0:
            return None
        tau = t - self.t0
        tv = torso_vel - com_vel
        r2 = (tv * tv).sum(axis=1)
        c2 = (com_vel * com_vel).sum(axis=1)
        dp = com_pos - self.p0
        p2 = (dp * dp).sum(axis=1)
        vlim = self.v_base + self.g * tau
        plim = self.v_base * tau + 0.5 * self.g * tau * tau
        ok = (r2 <= self.speed_limit ** 2) & (c2 <= vlim * vlim) & (p2 <= plim * plim)
        n = len(t) if ok.all() else int(np.argmin(ok))
        pk = self.peaks
        if n:
            pk["relative_speed"] = max(pk["relative_speed"], float(np.max(np.sqrt(r2[:n]) / self.speed_limit)))
            pk["com_speed"] = max(pk["com_speed"], float(np.max(np.sqrt(c2[:n]) / vlim[:n])))
            pos = plim[:n] > 0.0
            if pos.any():
                pk["com_displacement"] = max(pk["com_displacement"],
                                             float(np.max(np.sqrt(p2[:n][pos]) / plim[:n][pos])))
        if n == len(t):
            return None
        return n, self._message(float(t[n]), float(r2[n]), float(c2[n]), float(p2[n]), float(vlim[n]),
                                float(plim[n]))


_WARNINGS = [mujoco.mjtWarning(i) for i in range(int(mujoco.mjtWarning.mjNWARNING))]


def check_finite(d: mujoco.MjData, warn0: np.ndarray, full: bool = True) -> None:
    """Raise :class:`SimulationDiverged` on a NaN/inf state or (``full``) a new MuJoCo warning
    (counts above ``warn0``)."""
    bad = not (math.isfinite(float(d.qvel.sum())) and math.isfinite(float(d.qpos.sum())))
    if not (bad or full):
        return
    nw = np.array([d.warning[w].number for w in _WARNINGS])
    if bad or np.any(nw > warn0):
        which = [_WARNINGS[i].name for i in np.flatnonzero(nw > warn0)]
        raise SimulationDiverged(
            f"simulation diverged at t = {d.time:.6f} s ({'NaN/inf state' if bad else ''}"
            f"{' ' if bad and which else ''}{', '.join(which)}); try a smaller timestep, "
            f"constraint='exact', or a gait closer to the paper's", float(d.time))



@dataclass(frozen=True)
class Failure:
    """The one failure record of a run or batch member: simulated ``time`` (s) of the first
    non-finite state, MuJoCo error or warning, or divergence-guard violation, and its one-line
    ``message`` (which names the time and the fix)."""

    time: float
    message: str

    def error(self) -> SimulationDiverged:
        """This failure as the exception ``simulate()`` raises."""
        return SimulationDiverged(self.message, self.time)



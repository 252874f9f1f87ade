"""The reward of ``aerobat_mj/Perch-v0``, term by term (dimensionless, per control step).

Designed so that its optimum is the flip-and-hold of :data:`aerobat_mj.control.FLIP_AND_HOLD` (roll
180° ± 10° relative to t0 within 0.4 s with |pitch| ≤ 10°, then 1 s with |ω_B| < 2 rad/s and a
tilt from inverted ≤ 15°).  With the weights w of :class:`~aerobat_mj.envs.RewardWeights`, u =
:func:`inversion` = (1 − R_rel[2, 2])/2 ∈ [0, 1] (0 upright relative to t0, 1 inverted) and the
body rate ω = |ω_B| (rad/s):

* :func:`shaping`: the potential Φ = w.progress·u − w.spin·u²·min((ω/w.spin_rate)², 1), paid as its
  change over the step, Φ_k − Φ_{k−1} (potential-based shaping: its sum over an episode is Φ at the
  end minus Φ at the start, 0 before t0, so it cannot change which behaviour is optimal).  The first
  part pays for turning over, the second for arriving there slowly: the hold starts at the very
  sample the roll band is entered, so the body must already spin at < 2 rad/s when it gets there.
  (Within 10° of inverted the roll band and |pitch| ≤ 10° hold whatever the axis of the turn:
  tilt ≤ θ from inverted gives |pitch| ≤ θ and |roll| ≥ 180° − θ.)
* :func:`stillness`: after t0, w.still·T·g·s per step with g = max(0, 1 − (tilt/w.still_tilt_deg)²)
  (1 inverted, 0 beyond 30° from it) and s = max(0, 1 − (ω/w.spin_rate)²) (1 at rest, 0 beyond
  10 rad/s): a rate of reward for being inverted and still, whatever the criterion's state.  Not a
  potential: it pays for time spent near the hold's state, which teaches stopping the rotation
  (measured: without it PPO learned to avoid the roll band, whose entry while spinning ends the
  episode, and never to stop);
* :func:`reach_bonus`: w.reach once, at the step in which the roll band is first entered (within
  the reach window) and the hold is not broken by its end (entering the band spinning, which fails
  at once, earns nothing);
* :func:`hold_reward`, after the band was reached, in each step that keeps the hold (no sample over
  the criterion's limits): ``T/hold·w.hold − T·(w.rate·(ω/2 rad/s)² + w.tilt·(tilt/15°)²)``, T the
  control period: w.hold over the whole 1-s hold for staying within the limits, minus a smooth
  cost of the distance from still and inverted (each part capped at the limits: at most w.rate +
  w.tilt over 1 s; the step that breaks the hold pays w.fail instead);
* :func:`success_bonus`: ``w.success`` when the criterion is met (terminated);
* :func:`fail_penalty`: ``w.fail`` when it can no longer be met (not reached within 0.4 s of t0,
  or the hold broken) and ``terminate_on_failure``;
* :func:`diverge_penalty`: ``w.diverge`` when the simulation diverges (NaN/inf, a MuJoCo warning, or
  |qvel| beyond :data:`aerobat_mj.engine.QVEL_LIMIT`) (terminated).

Why the optimum is the criterion's: apart from the shaping, which telescopes, the reward is positive
only for being still near inverted (w.still per second at most), for reaching the band (w.reach),
for each step of a kept hold (at most w.hold in all) and for success (w.success); failing forfeits
the hold's and the success's reward and costs w.fail, while keeping the hold costs at most w.rate +
w.tilt in penalties; a succeeding episode is still for its 1-s hold as well.  So with w.hold + w.fail
+ w.success + w.reach > w.rate + w.tilt + w.still·(horizon) (the defaults: 18 > 1.1 + 2.9) no
failing policy beats a succeeding one.

:func:`step_reward` sums the terms in that order, with a NaN (a diverged state) counted as
−w.diverge.  Every function is elementwise over members (arrays).
"""

from __future__ import annotations

import numpy as np

from ..control import FLIP_AND_HOLD, FlipAndHold
from .config import RewardWeights

__all__ = ["inversion", "potential", "shaping", "stillness", "reach_bonus", "hold_reward", "progress", "hold_penalty",
           "success_bonus", "fail_penalty", "diverge_penalty", "step_reward", "step_reward_one"]


def _any(a: np.ndarray) -> bool:
    """Whether any member of the bool array ``a`` is set (one member: read as a Python bool, ~20× faster)."""
    return bool(a.item()) if a.size == 1 else bool(a.any())


def inversion(rel22: np.ndarray) -> np.ndarray:
    """u = (1 − R_rel[2, 2])/2 ∈ [0, 1]: 0 upright relative to t0, 1 inverted."""
    return (1.0 - rel22) / 2.0


def potential(u: np.ndarray, rate: np.ndarray, w: RewardWeights) -> np.ndarray:
    """Φ = w.progress·u − w.spin·u²·min((rate/w.spin_rate)², 1), rate |ω_B| rad/s; arrays or Python floats.

    The square is written x·x: numpy's ``x ** 2`` of an array is its square, x·x, which Python's ``**``
    on a float is not (C's pow), so a float gets an array row's bits.
    """
    r = rate / w.spin_rate
    return w.progress * u - w.spin * (u * u) * np.minimum(r * r, 1.0)


def shaping(phi: np.ndarray, phi_prev: np.ndarray) -> np.ndarray:
    """Φ_k − Φ_{k−1}: the potential's change over the control step."""
    return phi - phi_prev


def progress(u: np.ndarray, u_prev: np.ndarray, w: RewardWeights) -> np.ndarray:
    """w.progress·(u − u_prev): the inversion part of the shaping alone."""
    return w.progress * (u - u_prev)


def stillness(active: np.ndarray, tilt_deg: np.ndarray, rate: np.ndarray, period: float,
              w: RewardWeights) -> np.ndarray:
    """w.still·T·max(0, 1 − (tilt/w.still_tilt_deg)²)·max(0, 1 − (rate/w.spin_rate)²) where ``active``
    (after t0, not diverged), else 0; tilt from inverted deg, rate |ω_B| rad/s, period T s."""
    g = 1.0 - (tilt_deg / w.still_tilt_deg) ** 2
    s = 1.0 - (rate / w.spin_rate) ** 2
    return np.where(active & (g > 0.0) & (s > 0.0), (w.still * period) * g * s, 0.0)


def reach_bonus(newly_reached: np.ndarray, w: RewardWeights) -> np.ndarray:
    """w.reach where the roll band was first entered in this step, else 0."""
    return np.where(newly_reached, w.reach, 0.0)


def hold_penalty(holding: np.ndarray, rate: np.ndarray, tilt_deg: np.ndarray, period: float, w: RewardWeights,
                 criterion: FlipAndHold = FLIP_AND_HOLD) -> np.ndarray:
    """T·(w.rate·min((|ω|/hold_rate)², 1) + w.tilt·min((tilt/hold_tilt)², 1)) where ``holding``, else 0.

    rate |ω_B| rad/s, tilt from inverted deg, period T s.  Each part is capped at the criterion's
    limit, which a kept hold never passes (its samples after t_reached are within them; the cap
    matters only at the step the band is entered, whose last sample may still spin)."""
    return np.where(holding, period * (w.rate * np.minimum((rate / criterion.hold_rate) ** 2, 1.0)
                                       + w.tilt * np.minimum((tilt_deg / criterion.hold_tilt_deg) ** 2, 1.0)), 0.0)


def hold_reward(keeping: np.ndarray, rate: np.ndarray, tilt_deg: np.ndarray, period: float,
                w: RewardWeights, criterion: FlipAndHold = FLIP_AND_HOLD) -> np.ndarray:
    """T/hold·w.hold − :func:`hold_penalty` where ``keeping`` (reached, the hold not broken, not
    diverged), else 0."""
    return np.where(keeping, period / criterion.hold * w.hold, 0.0) \
        - hold_penalty(keeping, rate, tilt_deg, period, w, criterion)


def success_bonus(success: np.ndarray, w: RewardWeights) -> np.ndarray:
    """w.success where the criterion is met, else 0."""
    return np.where(success, w.success, 0.0)


def fail_penalty(failed: np.ndarray, diverged: np.ndarray, terminate_on_failure: bool, w: RewardWeights) -> np.ndarray:
    """w.fail where the criterion can no longer be met (and the run did not diverge) with
    ``terminate_on_failure``, else 0."""
    return np.where(failed & ~diverged & terminate_on_failure, w.fail, 0.0)


def diverge_penalty(diverged: np.ndarray, w: RewardWeights) -> np.ndarray:
    """w.diverge where the simulation diverged, else 0."""
    return np.where(diverged, w.diverge, 0.0)


def step_reward(phi: np.ndarray, phi_prev: np.ndarray, active: np.ndarray, newly_reached: np.ndarray,
                keeping: np.ndarray, rate: np.ndarray, tilt_deg: np.ndarray, success: np.ndarray,
                failed: np.ndarray, diverged: np.ndarray, period: float, w: RewardWeights,
                terminate_on_failure: bool, criterion: FlipAndHold = FLIP_AND_HOLD) -> np.ndarray:
    """The reward of a control step: the terms above summed in order; NaN → −w.diverge.

    phi, phi_prev: :func:`potential` now and a step ago; active: after t0 and not diverged (the
    stillness term's members); newly_reached: the band entered in this
    step with the hold kept; keeping: reached and the hold not broken (nor diverged); tilt_deg the
    tilt from inverted, deg, or a function returning it (evaluated only when a member is keeping).
    One member (arrays of one number) takes :func:`step_reward_one`, the same operations on Python floats.
    """
    if phi.size == 1 and phi_prev.size == 1:
        r = step_reward_one(phi.item(), phi_prev.item(), bool(active.item()), bool(newly_reached.item()),
                            bool(keeping.item()), rate.item(), tilt_deg, bool(success.item()), bool(failed.item()),
                            bool(diverged.item()), period, w, terminate_on_failure, criterion)
        return np.full(phi.shape, r)
    reward = shaping(phi, phi_prev)
    if _any(active) and w.still:
        reward += stillness(active, tilt_deg() if callable(tilt_deg) else tilt_deg, rate, period, w)
    if _any(newly_reached):                 # (a term that is 0 for every member is skipped: the same sums)
        reward += reach_bonus(newly_reached, w)
    if _any(keeping):
        reward += hold_reward(keeping, rate, tilt_deg() if callable(tilt_deg) else tilt_deg, period, w, criterion)
    if _any(success):
        reward += success_bonus(success, w)
    if _any(failed):
        reward -= fail_penalty(failed, diverged, terminate_on_failure, w)
    if _any(diverged):
        reward -= diverge_penalty(diverged, w)
    if not _any(reward != reward):          # no NaN: the np.where below would copy reward as it is
        return reward
    return np.where(reward == reward, reward, -w.diverge)  # NaN → −w.diverge


def step_reward_one(phi: float, phi_prev: float, active: bool, newly_reached: bool, keeping: bool, rate: float,
                    tilt_deg, success: bool, failed: bool, diverged: bool, period: float, w: RewardWeights,
                    terminate_on_failure: bool, criterion: FlipAndHold = FLIP_AND_HOLD) -> float:
    """:func:`step_reward` of one member, on Python floats and bools (tilt_deg: deg, a number, a one-number
    array, or a function returning either; rate rad/s, period s).

    The operations of the term functions above in their order, each an IEEE double operation as numpy's
    elementwise one: ``x ** 2`` of an array is numpy's square, x·x, written so (Python's ``**`` is C's
    pow); ``np.minimum(x, 1.0)`` is ``min(x, 1.0)`` (which keeps a NaN x, as np.minimum does);
    ``np.where`` a conditional, and every term that step_reward adds (0 included) is added.  So the same
    bits as a batch's row (tests/test_envs.py checks it).
    """
    def tilt() -> float:
        return float(np.asarray(tilt_deg() if callable(tilt_deg) else tilt_deg).item())

    r = phi - phi_prev                                                  # shaping
    if active and w.still:                                              # stillness
        a, b = tilt() / w.still_tilt_deg, rate / w.spin_rate
        g, s = 1.0 - a * a, 1.0 - b * b
        r = r + ((w.still * period) * g * s if (g > 0.0 and s > 0.0) else 0.0)
    if newly_reached:                                                   # reach_bonus
        r = r + w.reach
    if keeping:                                                         # hold_reward
        x, y = rate / criterion.hold_rate, tilt() / criterion.hold_tilt_deg
        r = r + (period / criterion.hold * w.hold
                 - period * (w.rate * min(x * x, 1.0) + w.tilt * min(y * y, 1.0)))
    if success:                                                         # success_bonus
        r = r + w.success
    if failed:                                                          # fail_penalty
        r = r - (w.fail if (not diverged and terminate_on_failure) else 0.0)
    if diverged:                                                        # diverge_penalty
        r = r - w.diverge
    return r if r == r else float(-w.diverge)                           # NaN → −w.diverge

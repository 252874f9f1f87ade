"""The reward of ``aerobat_mj/Perch-v0``, term by term (dimensionless, per control step).

With the weights w of :class:`~aerobat_mj.envs.RewardWeights` and the flip-and-hold criterion's
thresholds (:data:`aerobat_mj.control.FLIP_AND_HOLD`: hold rate 2 rad/s, tilt 15°):

* :func:`progress`: ``w.progress·(u_k − u_{k−1})`` with u = :func:`inversion` = (1 − R_rel[2, 2])/2
  ∈ [0, 1] (0 upright relative to t0, 1 inverted), a potential difference: its sum over an episode
  is u at the end;
* :func:`hold_penalty`, after the criterion's roll band was reached:
  ``T·(w.rate·(|ω_B|/2 rad/s)² + w.tilt·(tilt/15°)²)``, T the control period (so 1 s at the
  criterion's limits costs w.rate + w.tilt);
* :func:`success_bonus`: ``w.success`` when the criterion is met (terminated);
* :func:`fail_penalty`: ``w.fail`` when it can no longer be met (not reached within 0.4 s of t0,
  or the hold broken) and ``terminate_on_failure`` (default 2 > w.rate + w.tilt = 1.1, so failing
  early never pays better than holding within the band);
* :func:`diverge_penalty`: ``w.diverge`` when the simulation diverges (NaN/inf, a MuJoCo error, or
  |qvel| beyond :data:`aerobat_mj.control.runs.QVEL_LIMIT`) (terminated).

:func:`step_reward` is progress − hold penalty + success − fail − diverge, in that order, with a
NaN (a diverged state) counted as −w.diverge.  Every function is elementwise over members (arrays).
"""

from __future__ import annotations

import numpy as np

from ..control import FLIP_AND_HOLD, FlipAndHold
from .config import RewardWeights

__all__ = ["inversion", "progress", "hold_penalty", "success_bonus", "fail_penalty", "diverge_penalty",
           "step_reward"]


def inversion(rel22: np.ndarray) -> np.ndarray:
    """u = (1 − R_rel[2, 2])/2 ∈ [0, 1]: 0 upright relative to t0, 1 inverted (the progress potential)."""
    return (1.0 - rel22) / 2.0


def progress(u: np.ndarray, u_prev: np.ndarray, w: RewardWeights) -> np.ndarray:
    """w.progress·(u − u_prev): the potential's change over the control step."""
    return w.progress * (u - u_prev)


def hold_penalty(holding: np.ndarray, rate: np.ndarray, tilt_deg: np.ndarray, period: float, w: RewardWeights,
                 criterion: FlipAndHold = FLIP_AND_HOLD) -> np.ndarray:
    """T·(w.rate·(|ω|/hold_rate)² + w.tilt·(tilt/hold_tilt)²) where ``holding`` (reached, not diverged), else 0.

    rate |ω_B| rad/s, tilt from inverted deg, period T s.
    """
    return np.where(holding, period * (w.rate * (rate / criterion.hold_rate) ** 2
                                       + w.tilt * (tilt_deg / criterion.hold_tilt_deg) ** 2), 0.0)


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


def step_reward(u: np.ndarray, u_prev: np.ndarray, holding: np.ndarray, rate: np.ndarray, tilt_deg: np.ndarray,
                success: np.ndarray, failed: np.ndarray, diverged: np.ndarray, period: float, w: RewardWeights,
                terminate_on_failure: bool, criterion: FlipAndHold = FLIP_AND_HOLD) -> np.ndarray:
    """The reward of a control step: the terms above summed in order; NaN → −w.diverge."""
    reward = progress(u, u_prev, w)
    reward -= hold_penalty(holding, rate, tilt_deg, period, w, criterion)
    reward += success_bonus(success, w)
    reward -= fail_penalty(failed, diverged, terminate_on_failure, w)
    reward -= diverge_penalty(diverged, w)
    return np.nan_to_num(reward, nan=-w.diverge)

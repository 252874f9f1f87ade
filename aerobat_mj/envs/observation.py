"""The observation of ``aerobat_mj/Perch-v0``: its layout (:data:`OBS_LAYOUT`) and the function that computes it.

The observation is the concatenation of the entries of :data:`ENTRIES`, in order, as float32:

====================  =====  =====================================================================  =====
name                  index  quantity                                                               unit
====================  =====  =====================================================================  =====
``attitude``          0–8    R_rel = R_B(t0)ᵀ·R_B(t), row-major: torso attitude relative to t0       —
                             (identity before t0)
``body_rate``         9–11   ω_B, the torso's angular velocity in its own frame                     rad/s
``joints``            12–19  hinge angles θ, paper order                                            rad
``joint_rates``       20–27  hinge rates θ̇, paper order                                             rad/s
``phase_sin_cos``     28–29  sin φ, cos φ, φ = 2π·f·(t + phase shift) the wingbeat phase            —
                             (plunge = A·cos φ + mean)
``time_since_t0``     30     t − t0, time since the start of the manoeuvre                          s
====================  =====  =====================================================================  =====

"t0" is the first physics sample at or after t0 (the rule of
:func:`aerobat_mj.control.relative_attitude`).  Sensor noise (as the control study's,
:func:`aerobat_mj.perturbation.sensor_noise`): R_rel·exp([n]×), n ~ N(0, σ_att²I), and
ω_B + N(0, σ_ω²I), fresh at every observation; joint readings are exact.

Code reads entries by name, ``obs[OBS_LAYOUT["body_rate"]]``, never by index.  A new entry is one
:class:`Entry` in :data:`ENTRIES` (a function of the :class:`Sensed` state): the layout, the size
and the observation space follow.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from ..gait import FlappingGait
from ..model import AerobatIndex
from ..so3 import quat_to_mat, relative, rotvec_to_mat

__all__ = ["Entry", "Sensed", "ENTRIES", "OBS_LAYOUT", "OBS_DIM", "observation", "observation_space",
           "finite", "safe_quat"]


@dataclass(frozen=True)
class Sensed:
    """What the observation of n rows is computed from (NaN/inf already replaced by 0).

    Attributes:
        qpos (n, nq), qvel (n, nv): the state; t (n,) s; shift (n,) the gait's phase shifts, s;
        t0: the manoeuvre's start, s; gait: the base gait; ix: the model's index;
        rel (n, 3, 3): the torso attitude relative to t0, with the sensor noise;
        omega (n, 3): the body rate ω_B with the sensor noise, rad/s.
    """

    qpos: np.ndarray
    qvel: np.ndarray
    t: np.ndarray
    shift: np.ndarray
    t0: float
    gait: FlappingGait
    ix: AerobatIndex
    rel: np.ndarray
    omega: np.ndarray


@dataclass(frozen=True)
class Entry:
    """One named entry of the observation: ``size`` numbers per row, ``value(sensed) -> (n, size)``,
    within ±``bound`` (None: unbounded)."""

    name: str
    size: int
    value: Callable[[Sensed], np.ndarray]
    bound: float | None = None


def _phase(s: Sensed) -> np.ndarray:
    phi = s.gait.omega * (s.t + s.shift)
    return np.stack([np.sin(phi), np.cos(phi)], axis=1)


ENTRIES = (
    Entry("attitude", 9, lambda s: s.rel.reshape(-1, 9), 1.0),
    Entry("body_rate", 3, lambda s: s.omega),
    Entry("joints", 8, lambda s: s.ix.joints(s.qpos)),
    Entry("joint_rates", 8, lambda s: s.ix.joint_rates(s.qvel)),
    Entry("phase_sin_cos", 2, _phase, 1.0),
    Entry("time_since_t0", 1, lambda s: (s.t - s.t0)[:, None]),
)
"""The observation's entries, in order (the table of the module docstring)."""


def _layout() -> dict[str, slice]:
    out, i = {}, 0
    for e in ENTRIES:
        out[e.name] = slice(i, i + e.size)
        i += e.size
    return out


OBS_LAYOUT = _layout()
"""Slices of the observation vector by entry name (see the module docstring for units)."""

OBS_DIM = sum(e.size for e in ENTRIES)
"""Length of the observation vector."""


def observation_space() -> spaces.Box:
    """The Box of one observation: each entry within its bound (float32)."""
    lo = np.full(OBS_DIM, -np.inf, dtype=np.float32)
    hi = np.full(OBS_DIM, np.inf, dtype=np.float32)
    for e in ENTRIES:
        if e.bound is not None:
            lo[OBS_LAYOUT[e.name]], hi[OBS_LAYOUT[e.name]] = -e.bound, e.bound
    return spaces.Box(lo, hi, dtype=np.float32)


def finite(x: np.ndarray) -> np.ndarray:
    """x, with NaN/inf replaced by 0 only when there are any (np.nan_to_num costs ~20 µs even when not)."""
    return x if np.isfinite(x).all() else np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


def safe_quat(q: np.ndarray) -> np.ndarray:
    """Quaternions (…, 4) with NaN/inf → 0 and zero quaternions → the identity (so a rotation always exists)."""
    q = finite(q)
    nrm = np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(nrm > 0, q, np.array([1.0, 0.0, 0.0, 0.0]))


def _standard_normals(rngs: list, da: np.ndarray, dr: np.ndarray) -> np.ndarray:
    """(n, 6) standard normals, attitude then rate, drawn row by row from each row's generator, only where
    its σ is on (da: attitude, dr: rate); 0 elsewhere."""
    if da.all() and dr.all():
        return np.array([g.standard_normal(6) for g in rngs]).reshape(len(rngs), 6)
    z = np.zeros((len(rngs), 6))
    for j, g in enumerate(rngs):
        if da[j] and dr[j]:
            z[j] = g.standard_normal(6)
        elif da[j]:
            z[j, :3] = g.standard_normal(3)
        elif dr[j]:
            z[j, 3:] = g.standard_normal(3)
    return z


def _add_noise(rel: np.ndarray, w: np.ndarray, rngs: list, sigma: np.ndarray) -> None:
    """The sensor noise, in place: rel (n, 3, 3) ← rel·exp([σ_att·z]×), w (n, 3) ← w + σ_ω·z.

    As ``g.normal(0, σ, 3)`` draws (σ·z of the generator's standard normals, one call per row);
    ``Generator.normal(loc, σ)`` is loc + σ·(standard normal): 0.0 + σ·z, the same numbers.
    """
    sa, sr = np.deg2rad(sigma[:, 0]), sigma[:, 1]
    da, dr = sa > 0, sr > 0
    z = _standard_normals(rngs, da, dr)
    if da.any():
        rows = np.flatnonzero(da)
        rel[rows] = rel[rows] @ rotvec_to_mat(0.0 + sa[rows, None] * z[rows, :3])
    if dr.any():
        rows = np.flatnonzero(dr)
        w[rows] += 0.0 + sr[rows, None] * z[rows, 3:]


def observation(qpos: np.ndarray, qvel: np.ndarray, R0: np.ndarray, has_R0: np.ndarray, t: np.ndarray,
                shift: np.ndarray, cfg, gait: FlappingGait, ix: AerobatIndex,
                rngs: list | None = None, sigma: np.ndarray | None = None, R: np.ndarray | None = None) -> np.ndarray:
    """Observations (n, :data:`OBS_DIM`), float32, of states qpos (n, nq), qvel (n, nv) at times t (n,) s.

    R0 (n, 3, 3) is the torso attitude at the t0 sample where ``has_R0`` (identity attitude
    otherwise); ``shift`` (n,) the gait phase shifts, s; ``cfg`` the env's
    :class:`~aerobat_mj.envs.PerchConfig`; ``rngs`` one generator per row for the sensor noise
    (None: no noise), whose σ per row are ``sigma`` (n, 2): attitude deg, body rate rad/s (None:
    those of ``cfg.randomization`` for every row).  ``R`` (n, 3, 3), optional, is the torso
    attitude of qpos when the caller has it (``quat_to_mat`` of its finite, non-zero quaternions).
    All rows at once, with row-wise numpy operations (the same numbers as row by row).
    """
    qp, qv = finite(qpos), finite(qvel)
    if R is None:
        R = quat_to_mat(safe_quat(qp[:, 3:7]))
    rel = np.where(has_R0[:, None, None], relative(R0, R), np.eye(3))
    w = qv[:, 3:6].copy()
    if sigma is None:
        rnd = cfg.randomization
        sigma = np.tile([rnd.noise_attitude_deg, rnd.noise_rate], (len(t), 1))
    if rngs is not None and np.any(sigma > 0):
        _add_noise(rel, w, rngs, sigma)
    s = Sensed(qp, qv, t, shift, cfg.t0, gait, ix, rel, w)
    obs = np.concatenate([e.value(s) for e in ENTRIES], axis=1)
    return np.clip(obs, -3.0e38, 3.0e38).astype(np.float32)

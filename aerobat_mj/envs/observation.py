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

Bounds (the observation space is finite, and observations are clipped to it): the attitude and
sin/cos ±1; body and hinge rates ±:data:`RATE_BOUND` (10⁴ rad/s, the divergence limit: a larger
|qvel| ends the episode); hinge angles ±:data:`JOINT_BOUND` (5 turns); t − t0 within the episode,
[−pre_t0 − T, horizon + T].  The rates' natural scales differ by orders of magnitude (±160 rad/s
for the flapping torso, < 2 rad/s in the hold), so learners should normalise observations
(Stable-Baselines3's ``VecNormalize``, as scripts/train_perch_ppo.py does).

"t0" is the first physics sample at or after t0 (the rule of
:func:`aerobat_mj.control.relative_attitude`).  Sensor noise (as the control study's,
:func:`aerobat_mj.perturbation.sensor_noise`): R_rel·exp([n]×), n ~ N(0, σ_att²I), and
ω_B + N(0, σ_ω²I), fresh at every observation; joint readings are exact.

Code reads entries by name, ``obs[OBS_LAYOUT["body_rate"]]``, never by index.  A new entry is one
:class:`Entry` in :data:`ENTRIES` (a function of the :class:`Sensed` state): the layout, the size
and the observation space follow.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np
from gymnasium import spaces

from ..engine import QVEL_LIMIT
from ..gait import FlappingGait
from ..model import AerobatIndex
from ..so3 import SMALL_ANGLE

__all__ = ["Entry", "Sensed", "ENTRIES", "OBS_LAYOUT", "OBS_DIM", "RATE_BOUND", "JOINT_BOUND", "observation",
           "observation_space", "observation_bounds", "attitude_matrices", "learner_features", "LEARNER_SCALES",
           "clock_features", "CLOCK_CENTRES", "CLOCK_WIDTH",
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
    out = np.empty((len(phi), 2))
    out[:, 0], out[:, 1] = np.sin(phi), np.cos(phi)
    return out


RATE_BOUND = float(QVEL_LIMIT)
"""Bound of the body and hinge rates, rad/s: the divergence limit |qvel| ≤ QVEL_LIMIT (10⁴), beyond
which the episode ends as diverged (the noisy body rate is clipped to it as well)."""

JOINT_BOUND = 10.0 * np.pi
"""Bound of the hinge angles, rad: five turns (the hinges are unlimited; the working ranges lie within
[−3.7, 2.1] rad, so the clip only hides how far a wild hinge went)."""

ENTRIES = (
    Entry("attitude", 9, lambda s: s.rel.reshape(-1, 9), 1.0),
    Entry("body_rate", 3, lambda s: s.omega, RATE_BOUND),
    Entry("joints", 8, lambda s: s.ix.joints(s.qpos), JOINT_BOUND),
    Entry("joint_rates", 8, lambda s: s.ix.joint_rates(s.qvel), RATE_BOUND),
    Entry("phase_sin_cos", 2, _phase, 1.0),
    Entry("time_since_t0", 1, lambda s: (s.t - s.t0)[:, None], None),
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


def observation_bounds(cfg) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) (OBS_DIM,) float64 of the env ``cfg``: each entry's ±bound, and for
    ``time_since_t0`` the episode's [−pre_t0 − T, horizon + T] (s, T the control period)."""
    lo, hi = np.empty(OBS_DIM), np.empty(OBS_DIM)
    for e in ENTRIES:
        sl = OBS_LAYOUT[e.name]
        if e.bound is not None:
            lo[sl], hi[sl] = -e.bound, e.bound
    T = cfg.control_period
    lo[OBS_LAYOUT["time_since_t0"]] = -(cfg.n_pre * T + T)
    hi[OBS_LAYOUT["time_since_t0"]] = cfg.horizon + T
    return lo, hi


def observation_space(cfg) -> spaces.Box:
    """The Box of one observation of the env ``cfg``: finite, each entry within its bound
    (:func:`observation_bounds`), float32; observations are clipped to it."""
    lo, hi = observation_bounds(cfg)
    return spaces.Box(lo.astype(np.float32), hi.astype(np.float32), dtype=np.float32)


def finite(x: np.ndarray) -> np.ndarray:
    """x, with NaN/inf replaced by 0 only when there are any (np.nan_to_num costs ~20 µs even when not)."""
    return x if np.isfinite(x).all() else np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


def safe_quat(q: np.ndarray) -> np.ndarray:
    """Quaternions (…, 4) with NaN/inf → 0 and zero quaternions → the identity (so a rotation always exists)."""
    q = finite(q)
    nrm = np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(nrm > 0, q, np.array([1.0, 0.0, 0.0, 0.0]))


def attitude_matrices(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) of quaternions (n, 4) (w, x, y, z), row by row with MuJoCo's
    ``mju_normalize4`` and ``mju_quat2Mat`` (C, the same numbers whatever n is); a non-finite or zero
    quaternion gives the identity."""
    q = np.array(quat, dtype=float).reshape(-1, 4)
    out = np.empty((len(q), 9))
    for j in range(len(q)):
        qj = q[j]
        if all(map(math.isfinite, qj.tolist())) and mujoco.mju_normalize4(qj) > 0:
            mujoco.mju_quat2Mat(out[j], qj)
        else:
            out[j] = _EYE9
    return out.reshape(-1, 3, 3)


_EYE9 = np.eye(3).ravel()


def _rotate_by(rel: np.ndarray, v: np.ndarray) -> None:
    """rel ← rel·exp([v]×) in place, rel (3, 3), v (3,) rad (MuJoCo's axis-angle quaternion and 3×3 product)."""
    v0, v1, v2 = v.tolist()                      # Python floats: the same IEEE products, sums and sqrt
    a = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if a < SMALL_ANGLE:
        return
    q, Rn, out = np.empty(4), np.empty(9), np.empty((3, 3))
    mujoco.mju_axisAngle2Quat(q, v / a, a)
    mujoco.mju_quat2Mat(Rn, q)
    mujoco.mju_mulMatMat(out, np.ascontiguousarray(rel), Rn.reshape(3, 3))
    rel[:] = out


def _add_noise(rel: np.ndarray, w: np.ndarray, rngs: list, sigma: np.ndarray) -> None:
    """The sensor noise, in place, row by row: rel (n, 3, 3) ← rel·exp([σ_att·z]×), w (n, 3) ← w + σ_ω·z.

    As ``g.normal(0, σ, 3)`` draws (σ·z of the generator's standard normals, one call per row:
    6 numbers, attitude then rate, or 3 where only one σ is on).  σ_att (deg) is taken in rad as
    σ·π/180; the rotation exp([v]×) is MuJoCo's (axis-angle quaternion: :func:`_rotate_by`).
    """
    for j, (g, (s_att, sr)) in enumerate(zip(rngs, np.asarray(sigma, dtype=float).tolist(), strict=True)):
        sa = s_att * _DEG
        if sa > 0.0 and sr > 0.0:
            z = g.standard_normal(6)
            _rotate_by(rel[j], sa * z[:3])
            w[j] += sr * z[3:]
        elif sa > 0.0:
            _rotate_by(rel[j], sa * g.standard_normal(3))
        elif sr > 0.0:
            w[j] += sr * g.standard_normal(3)


_DEG = float(np.pi / 180.0)


def _relative_or_identity(R0: np.ndarray, has_R0: np.ndarray, R: np.ndarray) -> np.ndarray:
    """R0ᵀ·R (n, 3, 3) where ``has_R0``, the identity elsewhere: a new array (the noise rotates it in place).

    The rows' selection of ``np.where(has_R0, R0ᵀ·R, I)``, skipped when every row (or none) has R0:
    the same numbers.
    """
    has = has_R0.tolist()
    if all(has):
        return (R0[:, :, :, None] * R[:, :, None, :]).sum(axis=1)
    if not any(has):
        return np.tile(np.eye(3), (len(has), 1, 1))
    return np.where(has_R0[:, None, None], (R0[:, :, :, None] * R[:, :, None, :]).sum(axis=1), np.eye(3))


def observation(qpos: np.ndarray, qvel: np.ndarray, R0: np.ndarray, has_R0: np.ndarray, t: np.ndarray,
                shift: np.ndarray, cfg, gait: FlappingGait, ix: AerobatIndex,
                rngs: list | None = None, sigma: np.ndarray | None = None, R: np.ndarray | None = None,
                finite_state: bool = False) -> np.ndarray:
    """Observations (n, :data:`OBS_DIM`), float32, of states qpos (n, nq), qvel (n, nv) at times t (n,) s.

    R0 (n, 3, 3) is the torso attitude at the t0 sample where ``has_R0`` (identity attitude
    otherwise); ``shift`` (n,) the gait phase shifts, s; ``cfg`` the env's
    :class:`~aerobat_mj.envs.PerchConfig`; ``rngs`` one generator per row for the sensor noise
    (None: no noise), whose σ per row are ``sigma`` (n, 2): attitude deg, body rate rad/s (None:
    those of ``cfg.randomization`` for every row).  ``R`` (n, 3, 3), optional, is the torso
    attitude of qpos when the caller has it (:func:`attitude_matrices`).  R_rel = R0ᵀ·R is summed over
    j = 0, 1, 2 in order (Σ_j R0[j, i]·R[j, k]).  ``finite_state``: the caller knows qpos and qvel are
    finite (the engine after a step that did not diverge), so :func:`finite`'s check is skipped (it
    would return them as they are).
    All rows at once, with row-wise numpy operations (the same numbers as row by row).
    """
    qp, qv = (qpos, qvel) if finite_state else (finite(qpos), finite(qvel))
    if R is None:
        R = attitude_matrices(qp[:, 3:7])
    rel = _relative_or_identity(R0, has_R0, R)
    w = qv[:, 3:6].copy()
    if sigma is None:
        rnd = cfg.randomization
        sigma = np.tile([rnd.noise_attitude_deg, rnd.noise_rate], (len(t), 1))
    if rngs is not None:
        _add_noise(rel, w, rngs, sigma)
    s = Sensed(qp, qv, t, shift, cfg.t0, gait, ix, rel, w)
    obs = np.empty((len(t), OBS_DIM))
    for e in ENTRIES:
        obs[:, OBS_LAYOUT[e.name]] = e.value(s)
    lo, hi = _bounds(cfg)
    return obs.clip(lo, hi, out=obs).astype(np.float32)   # (np.clip calls this method)


CLOCK_CENTRES = np.linspace(-0.05, 1.45, 16)
"""Centres of :func:`clock_features`, s after t0 (spanning the default episode, t0 − 0.05 s to t0 + 1.45 s)."""
CLOCK_WIDTH = 0.1
"""Their width (each Gaussian's σ), s."""


def clock_features(tau) -> np.ndarray:
    """Gaussian bumps exp(−½((τ − c)/w)²) of the time since t0 τ (s), (…,) → (…, 16), float64, c the
    :data:`CLOCK_CENTRES` and w :data:`CLOCK_WIDTH`: a basis of smooth functions of time, free of sensor
    noise.  The smooth exploration noise of scripts/train_perch_ppo.py (``--exploration clock-sde``) and
    scripts/perch_exploration_tolerance.py is a random combination of them (docs/LEARNING.md §4)."""
    return np.exp(-0.5 * ((np.asarray(tau, dtype=float)[..., None] - CLOCK_CENTRES) / CLOCK_WIDTH) ** 2)


LEARNER_SCALES = {"body_rate": 2.0, "joints": np.pi, "joint_rates": 20.0, "time_since_t0": 0.5}
"""The scales of :func:`learner_features`: rad/s (the hold's 2 rad/s), rad, rad/s, s."""


def learner_features(obs: np.ndarray) -> np.ndarray:
    """A fixed normalisation of observations (…, OBS_DIM) for learners, float32, the same layout:
    the attitude and sin/cos as they are, body rates asinh(ω_B/2 rad/s), hinge angles θ/π, hinge rates
    asinh(θ̇/20 rad/s), t − t0 in units of 0.5 s (:data:`LEARNER_SCALES`).

    asinh keeps the resolution of the small rates the hold is judged on (2 rad/s ↦ 0.88) while the
    flapping torso's ±160 rad/s stay O(5); a running mean/std (``VecNormalize``) would instead scale
    the rates by the flapping's spread and blur the hold's."""
    x = np.array(obs, dtype=float)
    sc = LEARNER_SCALES
    br, jr, jt, tt = (OBS_LAYOUT[k] for k in ("body_rate", "joint_rates", "joints", "time_since_t0"))
    x[..., br] = np.arcsinh(x[..., br] / sc["body_rate"])
    x[..., jr] = np.arcsinh(x[..., jr] / sc["joint_rates"])
    x[..., jt] = x[..., jt] / sc["joints"]
    x[..., tt] = x[..., tt] / sc["time_since_t0"]
    return x.astype(np.float32)


_BOUNDS: dict = {}


def _bounds(cfg) -> tuple[np.ndarray, np.ndarray]:
    """:func:`observation_bounds` of cfg, as float32-representable values (cached per config object)."""
    hit = _BOUNDS.get(id(cfg))
    if hit is None or hit[0] is not cfg:
        lo, hi = observation_bounds(cfg)
        hit = _BOUNDS[id(cfg)] = (cfg, lo.astype(np.float32).astype(float), hi.astype(np.float32).astype(float))
    return hit[1], hit[2]

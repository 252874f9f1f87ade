"""``aerobat_mj/Perch-v0``: the upside-down perching manoeuvre as a Gymnasium environment.

The physics is that of :func:`aerobat_mj.control.simulate_controlled` (the
package's controlled runs): the bundled robot with the native aerodynamics
plugin ``aerobat.strip_aero`` (quasi-steady, 16 strips), ``implicitfast`` at
:data:`aerobat_mj.sim.DEFAULT_PD_TIMESTEP` (0.1 ms), the eight position servos
with the package's PD gains (:func:`aerobat_mj.constraint.pd_gains` on the
nominal model, 320 Hz, set by :func:`~aerobat_mj.constraint.set_pd_gains`), a
servo command ``pd_command(θ_r, θ̇_r, θ̈_r) + a`` recomputed at the middle of
every physics step, and the initial state of
:func:`aerobat_mj.sim.initial_state` (``"momentum"``) at t = 0.  Every episode
is simulated from t = 0: the gait is flown open loop up to ``t0 − pre_t0``
(the warm-up, part of ``reset``), then the agent acts.

Time line (s): 0 … t_start = t0 − pre_t0 (warm-up) … t0 (the manoeuvre starts)
… t0 + ``horizon`` (time limit, ``truncated``).  Defaults: t0 = 1.0724 (the
paper's k2 start), pre_t0 = 0.05, horizon = 1.45 (the control study's), so an
episode is 300 steps of 5 ms.

Action (8,), rad, paper joint order [θp, θm, θe, θf] left then right: joint
target offsets added to the *base* target θ_b(t), one per control period
(default 200 Hz: 50 physics steps), tracked by the servos.  The applied offset
ramps linearly from the previous action to the new one over the period (a
first-order hold, with the ramp's rate as velocity feed-forward): a step of
the servo target makes the 320-Hz servos swing the light hinges at hundreds
of rad/s, which the simulation does not survive.  The base target
is the gait before t0; after t0 it is the gait (``after_t0="flap"``) or, by
default (``after_t0="stop"``), the gait with its flapping amplitude ramped to
zero over ``t_stop`` (C² smoothstep, 60 ms, as the package's attitude
controller does) so that the wings can be held still for the 1-s hold.  The
base target carries the servos' velocity and acceleration feed-forward.  The action space is
``Box(−action_bound, action_bound)``; a finite action outside it is clipped
(``info["action_clipped"]``), a NaN/inf or wrongly shaped one raises
ValueError.

Observation (31,), float32:

====== ====================================================================== =====
index  quantity                                                               unit
====== ====================================================================== =====
0–8    R_rel = R_B(t0)ᵀ·R_B(t), row-major: torso attitude relative to t0       —
       (identity before t0)
9–11   ω_B, the torso's angular velocity in its own frame                     rad/s
12–19  hinge angles θ, paper order                                            rad
20–27  hinge rates θ̇, paper order                                             rad/s
28–29  sin φ, cos φ, φ = 2π·f·(t + phase shift) the wingbeat phase            —
       (plunge = A·cos φ + mean)
30     t − t0, time since the start of the manoeuvre                          s
====== ====================================================================== =====

"t0" is the first physics sample at or after t0 (the rule of
:func:`aerobat_mj.control.relative_attitude`).  Sensor noise (as the control
study's): R_rel·exp([n]×), n ~ N(0, σ_att²I), and ω_B + N(0, σ_ω²I), fresh at
every observation; joint readings are exact.

Reward per control step (dimensionless):

* progress: ``w_progress·(u_k − u_{k−1})`` with u = (1 − R_rel[2, 2])/2 ∈ [0, 1]
  (0 upright relative to t0, 1 inverted), a potential difference: its sum over
  an episode is u at the end;
* hold penalty, after the criterion's roll band was reached:
  ``−T·(w_rate·(|ω_B|/2 rad/s)² + w_tilt·(tilt/15°)²)``, T the control period
  (so 1 s at the criterion's limits costs w_rate + w_tilt);
* ``+w_success`` when the flip-and-hold criterion is met (terminated);
* ``−w_fail`` when it can no longer be met (not reached within 0.4 s of t0, or
  the hold broken) and ``terminate_on_failure`` (default 2 > w_rate + w_tilt =
  1.1, so failing early never pays better than holding within the band);
* ``−w_diverge`` when the simulation diverges (NaN/inf, a MuJoCo error, or
  |qvel| > 1e4 as in simulate_controlled) (terminated).

Success is :func:`aerobat_mj.control.perching_outcome` with
``RollTarget(t0, sign=-1)`` (roll 180° ± 10° relative to t0 within 0.4 s, then
1 s with |ω_B| < 2 rad/s and tilt ≤ 15°), evaluated on every physics sample:
incrementally while stepping (for ``terminated``) and, in the single env, by
``perching_outcome`` itself on the recorded episode when it ends
(``info["outcome"]``).

Domain randomisation (on by default) is an :class:`aerobat_mj.studies.Distribution`,
the perturbation distribution of ``aerobat study control`` — one definition of the
ranges, their validation and the sampling rule for both.  Its defaults: each body's
mass and inertia × U(0.9, 1.1), wind [−2, 0, 0] + U(−1, 1)³ m/s, the gait shifted by
U(0, 1) wingbeats, noise σ = 1° and 0.1 rad/s; ``randomize=False`` is
:meth:`Distribution.nominal() <aerobat_mj.studies.Distribution.nominal>`.  Each
``reset`` draws ``Distribution.sample(env.np_random)``, so ``reset(seed=s)`` is
deterministic; ``reset(options={"case": distribution.draw(k)})`` runs case k of a study
(the same masses, wind and phase; the sensor-noise sequence is the env's own).  The
distribution's ``seed`` is the study's and not used here, and its t0 is the env's
(``t0_spread`` must be 0: an env has one t0).  :class:`Randomization` is the older
parametrisation, kept as a thin adapter that builds a Distribution.  The servo gains
are always the nominal model's (as the study's controller).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import os
from collections import OrderedDict
from dataclasses import dataclass, field, replace

import gymnasium as gym
import mujoco
import mujoco.batch
import numpy as np
from gymnasium import spaces

from ..constraint import pd_gains, set_pd_gains
from ..control import AttitudeParams, PerchingOutcome, perching_outcome
from ..gait import FlappingGait, RollTarget, smoothstep
from ..model import BODY_NAMES, AerobatIndex, aero_instance, load_aero_model, load_model
from ..params import PAPER_K2
from ..sim import DEFAULT_PD_TIMESTEP, initial_state
from ..studies import Distribution
from ..trajectory import Trajectory

__all__ = [
    "OBS_DIM",
    "OBS_LAYOUT",
    "Distribution",
    "Randomization",
    "RewardWeights",
    "PerchConfig",
    "PerchEnv",
    "base_target",
    "observation",
    "prepared_model",
    "PerchEngine",
    "episode_trajectory",
    "check_action",
    "nominal_gains",
    "time_grid",
    "ramp_command",
]

OBS_DIM = 31
OBS_LAYOUT = {"attitude": slice(0, 9), "body_rate": slice(9, 12), "joints": slice(12, 20),
              "joint_rates": slice(20, 28), "phase_sin_cos": slice(28, 30), "time_since_t0": slice(30, 31)}
"""Slices of the observation vector (see the module docstring for units)."""

_REACH_WINDOW = 0.4      # s after t0 (perching_outcome)
_ROLL_BAND = np.deg2rad(170.0)
_PITCH_BAND = np.deg2rad(10.0)
_HOLD = 1.0              # s
_HOLD_RATE = 2.0         # rad/s, strict
_HOLD_TILT = 15.0        # deg
_DIVERGED_QVEL = 1e4     # |qvel| bound of simulate_controlled


_RENAMED = {"wind_spread": "wind_halfwidth", "phase_spread": "phase"}


@dataclass(frozen=True)
class Randomization:
    """The env's former randomisation fields: a compatibility adapter onto :class:`~aerobat_mj.studies.Distribution`.

    New code passes a :class:`aerobat_mj.studies.Distribution` (``randomize=``); this class only
    translates its fields, and the Distribution validates and samples.  The defaults map to
    ``Distribution()``'s ranges.

    Attributes:
        mass_scale: (lo, hi), each of the five bodies' mass and inertia × U(lo, hi); None: nominal.
            The distribution is symmetric about 1: ``mass_spread = (hi − lo)/2`` (rounded to 12
            decimals, so (0.9, 1.1) is exactly 0.1).  A (lo, hi) whose centre is not 1 (to 1e-9),
            which the former class accepted, is refused with a ValueError: the study's
            distribution has no such case, and one distribution serves both.
        wind: nominal air velocity, world frame, m/s (``Distribution.wind``).
        wind_halfwidth: each wind component + U(−w, w), m/s (``Distribution.wind_spread``).
        phase: True: shift the gait by U(0, 1) wingbeats; False: no shift; a number p ≥ 0:
            U(0, p) wingbeats (``Distribution.phase_spread``).
        noise_attitude_deg: σ of the attitude noise per axis, deg.
        noise_rate: σ of the body-rate noise per axis, rad/s.
    """

    mass_scale: tuple | None = (0.9, 1.1)
    wind: tuple = (-2.0, 0.0, 0.0)
    wind_halfwidth: float = 1.0
    phase: bool | float = True
    noise_attitude_deg: float = 1.0
    noise_rate: float = 0.1

    @classmethod
    def nominal(cls) -> Randomization:
        """The paper's scenario: no perturbation, no noise (maps to ``Distribution.nominal()``)."""
        return cls(mass_scale=None, wind_halfwidth=0.0, phase=False, noise_attitude_deg=0.0, noise_rate=0.0)

    def __post_init__(self) -> None:
        self.distribution()  # validates (one-line ValueError)

    def _mass_spread(self) -> float:
        if self.mass_scale is None:
            return 0.0
        try:
            lo, hi = (float(x) for x in self.mass_scale)
        except (TypeError, ValueError):
            raise ValueError(f"Randomization.mass_scale must be (lo, hi) or None, got {self.mass_scale!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi and abs(0.5 * (lo + hi) - 1.0) <= 1e-9):
            raise ValueError(f"Randomization.mass_scale = {self.mass_scale!r} is not symmetric about 1, and the "
                             f"distribution is U(1 − s, 1 + s): pass (1 − s, 1 + s) or Distribution(mass_spread=s)")
        return round(0.5 * (hi - lo), 12)

    def _phase_spread(self) -> float:
        if isinstance(self.phase, (bool, np.bool_)):
            return 1.0 if self.phase else 0.0
        return self.phase  # a number of wingbeats; Distribution checks it

    def distribution(self, t0: float = float(PAPER_K2[0])) -> Distribution:
        """The :class:`~aerobat_mj.studies.Distribution` of these fields with manoeuvre start ``t0`` (s)."""
        mass_spread, phase_spread = self._mass_spread(), self._phase_spread()
        try:
            return Distribution(mass_spread=mass_spread, wind=self.wind, wind_spread=self.wind_halfwidth,
                                phase_spread=phase_spread, noise_attitude_deg=self.noise_attitude_deg,
                                noise_rate=self.noise_rate, t0=t0)
        except ValueError as err:
            msg = str(err)
            for new, old in _RENAMED.items():
                msg = msg.replace(new, old)
            if msg.startswith("mass_spread"):
                msg = f"mass_scale {self.mass_scale!r}: {msg}"
            raise ValueError(f"Randomization.{msg}") from None

    def sample(self, rng: np.random.Generator) -> dict:
        """One episode's perturbation: :meth:`Distribution.sample <aerobat_mj.studies.Distribution.sample>`."""
        return self.distribution().sample(rng)


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms (see the module docstring)."""

    progress: float = 1.0
    rate: float = 0.1
    tilt: float = 1.0
    success: float = 10.0
    fail: float = 2.0
    diverge: float = 10.0


@dataclass(frozen=True)
class PerchConfig:
    """Settings of the environment (validated; see :class:`PerchEnv` for meanings)."""

    control_hz: float = 200.0
    t0: float = float(PAPER_K2[0])
    pre_t0: float = 0.05
    horizon: float = 1.45
    after_t0: str = "stop"
    t_stop: float = AttitudeParams().t_stop
    action_bound: tuple = field(default=(np.pi,) * 8)
    randomization: Distribution = field(default_factory=Distribution)
    reward: RewardWeights = field(default_factory=RewardWeights)
    terminate_on_failure: bool = True
    timestep: float = DEFAULT_PD_TIMESTEP

    def __post_init__(self) -> None:
        if isinstance(self.randomization, Randomization):  # the compatibility form: its Distribution at t0
            object.__setattr__(self, "randomization", self.randomization.distribution(self.t0))

    @staticmethod
    def make(control_hz=200.0, t0=None, pre_t0=0.05, horizon=1.45, after_t0="stop", t_stop=None,
             action_bound=np.pi, randomize=True, reward=None, terminate_on_failure=True) -> PerchConfig:
        """Validate the keyword arguments of :class:`PerchEnv` into a config (one-line ValueErrors)."""
        if isinstance(randomize, Distribution) and t0 is None:
            t0 = randomize.t0

        def pos(name, v):
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
            return float(v)

        hz = pos("control_hz", control_hz)
        dt = DEFAULT_PD_TIMESTEP
        nsub = round(1.0 / (hz * dt))
        if nsub < 1 or abs(nsub * hz * dt - 1.0) > 1e-9:
            raise ValueError(f"control_hz = {control_hz!r} must divide the physics rate {1 / dt:g} Hz "
                             f"(e.g. 100, 200, 500, 1000)")
        t0 = float(PAPER_K2[0]) if t0 is None else pos("t0", t0)
        if abs(round(t0 / dt) * dt - t0) > 1e-9:
            raise ValueError(f"t0 = {t0!r} s must be a multiple of the physics step {dt:g} s")
        pre = float(pre_t0) if isinstance(pre_t0, (int, float)) and not isinstance(pre_t0, bool) else None
        if pre is None or not (math.isfinite(pre) and 0 <= pre <= t0):
            raise ValueError(f"pre_t0 must be a number of seconds in [0, t0 = {t0}], got {pre_t0!r}")
        horizon = pos("horizon", horizon)
        if after_t0 not in ("stop", "flap"):
            raise ValueError(f"after_t0 must be 'stop' or 'flap', got {after_t0!r}")
        t_stop = AttitudeParams().t_stop if t_stop is None else pos("t_stop", t_stop)
        try:
            b = np.broadcast_to(np.asarray(action_bound, dtype=float), (8,))
        except (TypeError, ValueError):
            raise ValueError(f"action_bound must be a number or 8 numbers (rad), got {action_bound!r}") from None
        if not (np.all(np.isfinite(b)) and np.all(b > 0)):
            raise ValueError(f"action_bound must be positive and finite (rad), got {np.asarray(action_bound).tolist()}")
        rnd = _distribution(randomize, t0)
        if reward is None:
            rw = RewardWeights()
        elif isinstance(reward, RewardWeights):
            rw = reward
        elif isinstance(reward, dict):
            try:
                rw = RewardWeights(**reward)
            except TypeError as err:
                raise ValueError(f"reward: {err}; fields are those of aerobat_mj.envs.RewardWeights") from None
        else:
            raise ValueError(f"reward must be a RewardWeights or a dict, got {reward!r}")
        return PerchConfig(hz, t0, pre, horizon, after_t0, t_stop, tuple(b.tolist()), rnd, rw,
                           bool(terminate_on_failure), dt)

    @property
    def nsub(self) -> int:
        """Physics steps per control step."""
        return round(1.0 / (self.control_hz * self.timestep))

    @property
    def control_period(self) -> float:
        """Control period T, s."""
        return self.nsub * self.timestep

    @property
    def n_t0(self) -> int:
        """Physics step index of t0 (nominal; the t0 sample is the first with time ≥ t0)."""
        return round(self.t0 / self.timestep)

    @property
    def n_pre(self) -> int:
        """Control steps before t0."""
        return round(self.pre_t0 / self.control_period)

    @property
    def n_start(self) -> int:
        """Physics step index at which an episode starts (after the warm-up)."""
        return max(self.n_t0 - self.n_pre * self.nsub, 0)

    @property
    def n_steps(self) -> int:
        """Control steps of a full episode."""
        return math.ceil((self.n_t0 + round(self.horizon / self.timestep) - self.n_start) / self.nsub)


_RANDOMIZATION_FIELDS = frozenset(f.name for f in dataclasses.fields(Randomization))
_DISTRIBUTION_FIELDS = frozenset(f.name for f in dataclasses.fields(Distribution))


def _distribution(randomize, t0: float) -> Distribution:
    """The env's :class:`~aerobat_mj.studies.Distribution` of ``randomize`` (see :class:`PerchEnv`), t0 in s."""
    if randomize is True:
        return Distribution(t0=t0)
    if randomize is False or randomize is None:
        return Distribution.nominal(t0=t0)
    if isinstance(randomize, Randomization):
        return randomize.distribution(t0)
    if isinstance(randomize, dict):
        keys = set(randomize)
        if keys <= _RANDOMIZATION_FIELDS:
            return Randomization(**randomize).distribution(t0)
        if not keys <= _DISTRIBUTION_FIELDS:
            raise ValueError(f"randomize: unknown field(s) {sorted(keys - _DISTRIBUTION_FIELDS)}; a dict holds the "
                             f"fields of aerobat_mj.studies.Distribution (or of aerobat_mj.envs.Randomization)")
        randomize = Distribution(**({"t0": t0} | randomize))
    if not isinstance(randomize, Distribution):
        raise ValueError(f"randomize must be True, False, an aerobat_mj.studies.Distribution, a Randomization "
                         f"or a dict, got {randomize!r}")
    if randomize.t0_spread != 0:
        raise ValueError(f"randomize.t0_spread = {randomize.t0_spread!r}: an env has one t0; use t0_spread=0 and "
                         f"t0= per env")
    if abs(randomize.t0 - t0) > 1e-12:
        raise ValueError(f"t0 = {t0!r} s differs from randomize.t0 = {randomize.t0!r} s; give the distribution "
                         f"t0={t0!r} or leave the env's t0 unset")
    return randomize


def base_target(gait: FlappingGait, t, shift, cfg: PerchConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The base joint target (θ_b, θ̇_b, θ̈_b) on which the actions are offsets, each t.shape + (8,).

    ``gait(t + shift)`` (rad, rad/s, rad/s²; t and the phase shift ``shift`` in
    s, broadcast together); after t0 with ``cfg.after_t0 == "stop"`` the
    oscillation about the gait's mean is faded out, θ_b = θ̄ + (1 − s)·(θ − θ̄)
    with s the C² smoothstep of (t − t0)/t_stop, differentiated exactly.
    """
    t = np.asarray(t, dtype=float)
    th, thd, thdd = gait(t + shift)
    if cfg.after_t0 == "flap":
        return th, thd, thdd
    s, sd, sdd = smoothstep((t - cfg.t0) / cfg.t_stop)
    sd, sdd = (sd / cfg.t_stop)[..., None], (sdd / cfg.t_stop ** 2)[..., None]
    s = s[..., None]
    mean = np.concatenate([gait.mean, gait.mean])
    osc = th - mean
    return (mean + (1.0 - s) * osc, (1.0 - s) * thd - sd * osc,
            (1.0 - s) * thdd - 2.0 * sd * thd - sdd * osc)


class _BaseCommand:
    """The servo command of the base target, ``pd_command(*base_target(gait, t, shift, cfg), kp, kv, I)``, fast.

    The same floating-point operations in the same order as :meth:`FlappingGait.left
    <aerobat_mj.gait.FlappingGait.left>`, :func:`base_target` and
    :func:`~aerobat_mj.constraint.pd_command` (so bit-identical to them; tests/test_envs.py checks it),
    with the gait's constants folded once ((−A)·ω and (−A)·ω·ω, as ``left`` forms them) and the gait
    and its fade-out evaluated on the four left-wing columns only (the right wing's are the same
    numbers; the gains, which differ per side, enter in the eight-column ``pd_command``).

    After t0 + t_stop with ``after_t0 == "stop"`` the smoothstep is exactly 1 and its derivatives
    exactly 0, so θ_b = θ̄ + 0·osc, θ̇_b = ±0, θ̈_b = ±0 and the command is θ̄ + (kv/kp)·(±0) + (I/kp)·(±0),
    which is θ̄ itself, bit for bit, when no θ̄ is zero: those rows are filled with θ̄ (``const``).
    """

    def __init__(self, gait: FlappingGait, cfg: PerchConfig, kp: np.ndarray, kv: np.ndarray,
                 inertia: np.ndarray) -> None:
        w = gait.omega
        self.cfg = cfg
        self.omega = w                                       # rad/s
        self.phase = np.concatenate([[0.0], gait.phase])     # rad, as FlappingGait.left
        self.amp = gait.amplitude                            # rad
        self.mean = gait.mean                                # rad (4,)
        self.amp_w = -gait.amplitude * w                     # rad/s, (−A)·ω
        self.amp_ww = -gait.amplitude * w * w                # rad/s², (−A)·ω·ω
        self.kv_kp = kv / kp                                 # s
        self.i_kp = inertia / kp                             # s²
        self.stop = cfg.after_t0 == "stop"
        mean8 = np.concatenate([gait.mean, gait.mean])
        self.const = mean8 if self.stop and bool(np.all(mean8 != 0.0)) else None

    def __call__(self, tm: np.ndarray, shift: np.ndarray) -> np.ndarray:
        """Commands (m, nsub, 8), rad, at mid-step times tm (m, nsub) s for phase shifts shift (m,) s."""
        cfg = self.cfg
        out = np.empty(tm.shape + (8,))
        rows = None
        if self.stop:
            u = (tm - cfg.t0) / cfg.t_stop
            if self.const is not None:
                flat = (u >= 1.0).all(axis=1)
                if flat.all():
                    out[:] = self.const
                    return out
                if flat.any():
                    out[flat] = self.const
                    rows = np.flatnonzero(~flat)
                    tm, shift, u = tm[rows], shift[rows], u[rows]
        arg = self.omega * (tm + shift[:, None])[..., None] + self.phase
        c = np.cos(arg)
        th = self.amp * c + self.mean
        thd = self.amp_w * np.sin(arg)
        thdd = self.amp_ww * c
        if self.stop:
            s, sd, sdd = smoothstep(u)
            sd, sdd = (sd / cfg.t_stop)[..., None], (sdd / cfg.t_stop ** 2)[..., None]
            one_s = (1.0 - s)[..., None]
            osc = th - self.mean
            th, thd, thdd = (self.mean + one_s * osc, one_s * thd - sd * osc,
                             one_s * thdd - (2.0 * sd) * thd - sdd * osc)
        dst = out if rows is None else np.empty(th.shape[:-1] + (8,))
        kv, ik = self.kv_kp, self.i_kp
        dst[..., :4] = th + kv[:4] * thd + ik[:4] * thdd
        dst[..., 4:] = th + kv[4:] * thd + ik[4:] * thdd
        if rows is not None:
            out[rows] = dst
        return out


def _quat_mat(q: np.ndarray) -> np.ndarray:
    """:func:`aerobat_mj.trajectory.quat_to_mat` with the same operations, fewer calls: (…, 4) → (…, 3, 3).

    q / ‖q‖ (``np.linalg.norm``'s ``sqrt(add.reduce(q·q))``), then each entry by the same
    expression (products are commutative in IEEE arithmetic, so x·y computed once serves both
    entries that use it); bit-identical to quat_to_mat (tests/test_envs.py checks it).
    """
    q = np.asarray(q, dtype=float)
    q = q / np.sqrt(np.add.reduce(q * q, axis=-1, keepdims=True))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (yy + zz)
    R[..., 0, 1] = 2 * (xy - wz)
    R[..., 0, 2] = 2 * (xz + wy)
    R[..., 1, 0] = 2 * (xy + wz)
    R[..., 1, 1] = 1 - 2 * (xx + zz)
    R[..., 1, 2] = 2 * (yz - wx)
    R[..., 2, 0] = 2 * (xz - wy)
    R[..., 2, 1] = 2 * (yz + wx)
    R[..., 2, 2] = 1 - 2 * (xx + yy)
    return R


def _rel_row2(R0: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row 2 of R0ᵀ·R, (rel[2, 0], rel[2, 1], rel[2, 2]), for R0 (m, 3, 3) and R (m, …, 3, 3).

    Each entry Σ_j R0[j, 2]·R[j, k] summed j = 0, 1, 2 in order, elementwise (as the einsum
    ``ji,njk->nik`` of one member computes it), so every member's numbers are those of a batch of one.
    """
    e = (slice(None),) + (None,) * (R.ndim - 3)
    a0, a1, a2 = R0[:, 0, 2][e], R0[:, 1, 2][e], R0[:, 2, 2][e]
    return tuple(a0 * R[..., 0, k] + a1 * R[..., 1, k] + a2 * R[..., 2, k] for k in range(3))  # type: ignore[return-value]


def _skew_exp(v: np.ndarray) -> np.ndarray:
    """Rotation matrices exp([v]×) for rotation vectors v (n, 3), rad → (n, 3, 3)."""
    a = np.linalg.norm(v, axis=1)
    k = v / np.where(a > 1e-12, a, 1.0)[:, None]
    K = np.zeros((v.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(a)[:, None, None], (1.0 - np.cos(a))[:, None, None]
    return np.eye(3) + s * K + c * (K @ K)


@functools.lru_cache(maxsize=4)
def nominal_gains() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(kp, kv, inertia) (8,) of the nominal model (:func:`aerobat_mj.constraint.pd_gains`), the envs' servos."""
    return pd_gains(load_model())


@functools.lru_cache(maxsize=4)
def time_grid(dt: float, n: int) -> np.ndarray:
    """MuJoCo's simulated time after k steps from t = 0, k = 0…n, s (the same float additions)."""
    out = np.empty(n + 1)
    t = 0.0
    for k in range(n + 1):
        out[k] = t
        t += dt
    out.flags.writeable = False
    return out


def prepared_model(timestep: float = DEFAULT_PD_TIMESTEP) -> mujoco.MjModel:
    """The aero model set up as :func:`aerobat_mj.control.simulate_controlled` sets up its model.

    ``implicitfast`` at ``timestep`` (s), auto-reset and control clamping off,
    the servos at the nominal model's PD gains (``pd_gains(load_model())``).
    """
    m = load_aero_model()
    m.opt.timestep = timestep
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET) | int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL)
    kp, kv, _ = nominal_gains()
    set_pd_gains(m, kp, kv)
    return m


def ramp_command(base_cmd: np.ndarray, prev: np.ndarray, new: np.ndarray, frac, kv_over_kp: np.ndarray,
                 period: float) -> np.ndarray:
    """Servo command of a physics step: base command + the offset ramp (first-order hold), rad.

    offset = prev + (new − prev)·frac (frac = (j + ½)/nsub at step j of the
    period), plus its rate (new − prev)/T as velocity feed-forward, ·kv/kp.
    The one formula of the env and :class:`~aerobat_mj.envs.policies.EnvLawController`.
    """
    return base_cmd + (prev + (new - prev) * frac) + kv_over_kp * (new - prev) / period


class PerchEngine:
    """n perching episodes on one :class:`mujoco.batch.Batch` (the physics of both envs).

    Per control step, the servo commands of all physics substeps of all members
    are computed in numpy ((n, nsub, 8): the base target's
    ``pd_command`` at every substep's mid-time plus the held offset) and run in
    one native ``Batch.rollout`` call, which sets ``ctrl`` before every
    substep and records qpos and qvel after each: no Python in the physics loop.
    """

    def __init__(self, n: int, cfg: PerchConfig, nthread: int = 1) -> None:
        self.n, self.cfg = int(n), cfg
        self.model = prepared_model(cfg.timestep)
        self.ix = AerobatIndex(self.model)
        self.gait = FlappingGait.paper()
        self.kp, self.kv, self.inertia = nominal_gains()
        self.batch = mujoco.batch.Batch(self.model, nsim=self.n, nthread=max(1, min(int(nthread), self.n)))
        self.body_ids = [self.ix.body[b] for b in BODY_NAMES]
        self._mass = self.batch.expand("body_mass")
        self._inertia = self.batch.expand("body_inertia")
        self._mass0 = self.model.body_mass.copy()
        self._inertia0 = self.model.body_inertia.copy()
        adr = int(self.model.plugin_stateadr[aero_instance(self.model)])
        self._wind_slice = slice(adr, adr + 3)
        n_end = cfg.n_start + cfg.n_steps * cfg.nsub
        self.tgrid = time_grid(cfg.timestep, n_end + 1)
        self.k = np.zeros(self.n, dtype=int)         # physics step index of each member
        self.shift = np.zeros(self.n)                # gait phase shift, s
        self.noise = [np.random.default_rng(0) for _ in range(self.n)]
        self.noise_sigma = np.zeros((self.n, 2))     # per member: attitude σ deg, body-rate σ rad/s
        self.case: list[dict] = [{} for _ in range(self.n)]
        self._warm_cache: OrderedDict = OrderedDict()
        self.qpos = np.zeros((self.n, self.model.nq))
        self.qvel = np.zeros((self.n, self.model.nv))
        self.tracker = _Tracker(self.n, cfg)
        self.u_prev = np.zeros(self.n)
        self.offset = np.zeros((self.n, 8))          # the action of the last control step, rad
        self.R = np.tile(np.eye(3), (self.n, 1, 1))  # torso attitude of qpos (quat_to_mat), kept with qpos
        self._base = _BaseCommand(self.gait, cfg, self.kp, self.kv, self.inertia)
        self._sub = np.arange(cfg.nsub)
        self._frac = ((self._sub + 0.5) / cfg.nsub)[None, :, None]
        self._kv_kp = self.kv / self.kp

    # -- reset -----------------------------------------------------------------
    def _perturbed(self, mass_scale: np.ndarray) -> mujoco.MjModel:
        m = copy.copy(self.model)
        for b, s in zip(self.body_ids, mass_scale, strict=True):
            m.body_mass[b] *= s
            m.body_inertia[b] *= s
        return m

    def reset(self, ids: np.ndarray, cases: list[dict]) -> None:
        """Start members ``ids`` on the given perturbations (warm-up from t = 0 to t_start).

        A case holds ``mass_scale`` (5,), ``wind`` (3,) m/s, ``phase_shift`` (wingbeats) and
        ``noise_seed``, and optionally ``noise_attitude_deg``/``noise_rate`` (default the config's
        distribution's): the keys of :meth:`aerobat_mj.studies.Distribution.sample`.
        """
        cfg = self.cfg
        ids = np.asarray(ids, dtype=int)
        todo, states, pending, twins = [], {}, {}, []
        for i, case in zip(ids, cases, strict=True):
            self.case[i] = case
            self.shift[i] = case["phase_shift"] * self.gait.period
            for b, s in zip(self.body_ids, case["mass_scale"], strict=True):
                self._mass[i, b] = self._mass0[b] * s
                self._inertia[i, b] = self._inertia0[b] * s
            key = (tuple(np.asarray(case["mass_scale"], float).tolist()), tuple(np.asarray(case["wind"], float).tolist()),
                   float(self.shift[i]))
            if key in self._warm_cache:
                self._warm_cache.move_to_end(key)
                states[i] = self._warm_cache[key]
            elif key in pending:            # the same case twice in one reset: warm it up once
                twins.append((i, pending[key]))
            else:
                pending[key] = i
                todo.append((i, key))
            self.noise[i] = np.random.default_rng(case["noise_seed"])
            rnd = cfg.randomization
            self.noise_sigma[i] = (case.get("noise_attitude_deg", rnd.noise_attitude_deg),
                                   case.get("noise_rate", rnd.noise_rate))
        st = self.batch.state
        full = int(mujoco.mjtState.mjSTATE_INTEGRATION)
        if todo:
            tid = np.array([i for i, _ in todo])
            for i, _ in todo:
                m = self._perturbed(self.case[i]["mass_scale"])
                d = mujoco.MjData(m)
                q, v = initial_state(m, _Shifted(self.gait, float(self.shift[i])), None, t0=0.0)
                d.qpos[:], d.qvel[:] = q, v
                d.plugin_state[self._wind_slice] = self.case[i]["wind"]
                mujoco.mj_getState(m, d, st[i], full)
            n = cfg.n_start
            if n > 0:
                tm = self.tgrid[:n] + 0.5 * cfg.timestep
                ctrl = self._base(np.broadcast_to(tm, (len(tid), n)), self.shift[tid])
                try:
                    self.batch.rollout(n, control=ctrl, record=(), ids=tid)
                except mujoco.batch.SimulationError as err:
                    raise RuntimeError(f"the warm-up diverged in members {err.ids.tolist()}: {err}") from None
            for i, key in todo:
                states[i] = st[i].copy()
                self._warm_cache[key] = states[i]
                while len(self._warm_cache) > 64:
                    self._warm_cache.popitem(last=False)
        for i, j in twins:
            states[i] = states[j]
        for i in ids:
            st[i] = states[i]
            self.k[i] = cfg.n_start
        self._read_state(ids)
        self.tracker.reset(ids)
        self.u_prev[ids] = 0.0
        self.offset[ids] = 0.0

    def _read_state(self, ids: np.ndarray) -> None:
        nq, nv = self.model.nq, self.model.nv
        self.qpos[ids] = self.batch.qpos[ids]
        self.qvel[ids] = self.batch.qvel[ids]
        assert nq == self.qpos.shape[1] and nv == self.qvel.shape[1]
        self.R[ids] = _quat_mat(_safe_quat(self.qpos[ids, 3:7]))

    # -- step ------------------------------------------------------------------
    def commands(self, ids: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Servo commands (len(ids), nsub, 8), rad, for the members' next control step.

        The offset ramps linearly from the previous action to ``offsets`` over the
        period (evaluated at each physics step's middle, with its rate as velocity
        feed-forward): :func:`ramp_command`.
        """
        cfg = self.cfg
        k, shift = self.k[ids], self.shift[ids]
        # members at the same step with the same phase shift share their base command: compute it once
        if (k == k[0]).all() and (shift == shift[0]).all():
            k, shift, inv = k[:1], shift[:1], None
        else:
            _, first, inv = np.unique(np.stack([k.astype(float), shift], axis=1), axis=0, return_index=True,
                                      return_inverse=True)
            k, shift, inv = k[first], shift[first], inv.reshape(-1)
        tm = self.tgrid[k[:, None] + self._sub[None, :]] + 0.5 * cfg.timestep
        base = self._base(tm, shift)
        return ramp_command(base if inv is None else base[inv], self.offset[ids][:, None, :], offsets[:, None, :],
                            self._frac, self._kv_kp, cfg.control_period)

    def step(self, ids: np.ndarray, offsets: np.ndarray) -> dict:
        """Advance members ``ids`` by one control step with joint offsets (len(ids), 8), rad.

        Returns per-member arrays: reward, success, failed, diverged (bool), and the
        tracker's reached/t_reached.
        """
        cfg = self.cfg
        ids = np.asarray(ids, dtype=int)
        ctrl = self.commands(ids, offsets)
        self.offset[ids] = offsets
        diverged = np.zeros(len(ids), dtype=bool)
        warn0 = self.batch.warning[ids, :, 1].sum(axis=1)
        try:
            rec = self.batch.rollout(cfg.nsub, control=ctrl, record=("qpos", "qvel"), ids=ids)
        except mujoco.batch.SimulationError as err:
            bad = np.isin(ids, err.ids)
            diverged |= bad
            rec = None
        if rec is None:  # some members raised: step the others again from their unchanged state
            ok = ids[~diverged]
            rec_ok = self.batch.rollout(cfg.nsub, control=ctrl[~diverged], record=("qpos", "qvel"), ids=ok) \
                if ok.size else {"qpos": np.zeros((0, cfg.nsub, self.model.nq)),
                                 "qvel": np.zeros((0, cfg.nsub, self.model.nv))}
            qp = np.repeat(self.qpos[ids][:, None, :], cfg.nsub, axis=1)
            qv = np.repeat(self.qvel[ids][:, None, :], cfg.nsub, axis=1)
            qp[~diverged], qv[~diverged] = rec_ok["qpos"], rec_ok["qvel"]
            rec = {"qpos": qp, "qvel": qv}
        qp, qv = rec["qpos"], rec["qvel"]
        # a member whose MuJoCo warnings rose (e.g. a huge qacc) stopped stepping inside the rollout
        diverged |= self.batch.warning[ids, :, 1].sum(axis=1) > warn0
        times = self.tgrid[self.k[ids][:, None] + 1 + self._sub[None, :]]
        # non-finite qpos or qvel, or |qvel| > 1e4: NaN propagates through max/min, ±inf shows in one of them
        with np.errstate(invalid="ignore"):
            axes = (1, 2)
            ok = np.isfinite(qp.max(axis=axes)) & np.isfinite(qp.min(axis=axes))
            ok &= (qv.max(axis=axes) <= _DIVERGED_QVEL) & (qv.min(axis=axes) >= -_DIVERGED_QVEL)
            diverged |= ~ok
        self.k[ids] += cfg.nsub
        self.qpos[ids], self.qvel[ids] = qp[:, -1], qv[:, -1]
        R = _quat_mat(_safe_quat(self.qpos[ids, 3:7]))
        self.R[ids] = R
        out = self.tracker.update(ids, times, qp, qv, diverged)
        # reward
        rw = cfg.reward
        rel22 = np.where(self.tracker.has_R0[ids], _rel_row2(self.tracker.R0[ids], R)[2], 1.0)
        u = (1.0 - rel22) / 2.0
        reward = rw.progress * (u - self.u_prev[ids])
        self.u_prev[ids] = u
        hold = out["reached"] & ~diverged
        w = np.linalg.norm(_finite(self.qvel[ids, 3:6]), axis=1)
        tilt = np.rad2deg(np.arccos(np.clip(-rel22, -1.0, 1.0)))
        reward -= np.where(hold, cfg.control_period * (rw.rate * (w / _HOLD_RATE) ** 2
                                                        + rw.tilt * (tilt / _HOLD_TILT) ** 2), 0.0)
        reward += np.where(out["success"], rw.success, 0.0)
        reward -= np.where(out["failed"] & ~diverged & cfg.terminate_on_failure, rw.fail, 0.0)
        reward -= np.where(diverged, rw.diverge, 0.0)
        out["reward"] = np.nan_to_num(reward, nan=-rw.diverge)
        out["diverged"] = diverged
        out["qpos"], out["qvel"], out["time"] = qp, qv, times
        return out

    # -- observation -----------------------------------------------------------
    def time(self, ids: np.ndarray) -> np.ndarray:
        """Simulated time of members ``ids``, s."""
        return self.tgrid[self.k[ids]]

    def observe(self, ids: np.ndarray) -> np.ndarray:
        """Observations (len(ids), 31), float32 (see the module docstring)."""
        ids = np.asarray(ids, dtype=int)
        rngs = [self.noise[i] for i in ids]
        return observation(self.qpos[ids], self.qvel[ids], self.tracker.R0[ids], self.tracker.has_R0[ids],
                           self.time(ids), self.shift[ids], self.cfg, self.gait, self.ix, rngs,
                           self.noise_sigma[ids], R=self.R[ids])

    def done_by_time(self, ids: np.ndarray) -> np.ndarray:
        """Members whose episode reached the time limit (``truncated``)."""
        return self.k[ids] >= self.cfg.n_start + self.cfg.n_steps * self.cfg.nsub


def observation(qpos: np.ndarray, qvel: np.ndarray, R0: np.ndarray, has_R0: np.ndarray, t: np.ndarray,
                shift: np.ndarray, cfg: PerchConfig, gait: FlappingGait, ix: AerobatIndex,
                rngs: list | None = None, sigma: np.ndarray | None = None, R: np.ndarray | None = None) -> np.ndarray:
    """Observations (n, 31), float32, of states qpos (n, nq), qvel (n, nv) at times t (n,) s.

    R0 (n, 3, 3) is the torso attitude at the t0 sample where ``has_R0``
    (identity attitude otherwise); ``shift`` (n,) the gait phase shifts, s;
    ``rngs`` one generator per row for the sensor noise (None: no noise), whose
    σ per row are ``sigma`` (n, 2): attitude deg, body rate rad/s (None: those of
    ``cfg.randomization`` for every row).  ``R`` (n, 3, 3), optional, is the torso attitude of qpos
    when the caller has it (``quat_to_mat`` of its finite, non-zero quaternions).

    The noise is drawn row by row from each row's generator (attitude then rate, as
    ``g.normal(0, σ, 3)`` draws: σ·z of the generator's standard normals, in one call per row) and
    applied to all rows at once (row-wise numpy operations, the same numbers as row by row).
    """
    qp, qv = _finite(qpos), _finite(qvel)
    if R is None:
        R = _quat_mat(_safe_quat(qp[:, 3:7]))
    rel = np.where(has_R0[:, None, None], np.einsum("nji,njk->nik", R0, R), np.eye(3))
    w = qv[:, 3:6].copy()
    if sigma is None:
        rnd = cfg.randomization
        sigma = np.tile([rnd.noise_attitude_deg, rnd.noise_rate], (len(t), 1))
    if rngs is not None and np.any(sigma > 0):
        sa, sr = np.deg2rad(sigma[:, 0]), sigma[:, 1]
        da, dr = sa > 0, sr > 0
        if da.all() and dr.all():
            z = np.array([g.standard_normal(6) for g in rngs]).reshape(len(rngs), 6)
        else:
            z = np.zeros((len(rngs), 6))
            for j, g in enumerate(rngs):
                if da[j] and dr[j]:
                    z[j] = g.standard_normal(6)
                elif da[j]:
                    z[j, :3] = g.standard_normal(3)
                elif dr[j]:
                    z[j, 3:] = g.standard_normal(3)
        # Generator.normal(loc, σ) is loc + σ·(standard normal): 0.0 + σ·z, the same numbers
        if da.any():
            rows = np.flatnonzero(da)
            rel[rows] = rel[rows] @ _skew_exp(0.0 + sa[rows, None] * z[rows, :3])
        if dr.any():
            rows = np.flatnonzero(dr)
            w[rows] += 0.0 + sr[rows, None] * z[rows, 3:]
    phi = gait.omega * (t + shift)
    obs = np.concatenate([rel.reshape(-1, 9), w, ix.joints(qp), ix.joint_rates(qv),
                          np.sin(phi)[:, None], np.cos(phi)[:, None], (t - cfg.t0)[:, None]], axis=1)
    return np.clip(obs, -3.0e38, 3.0e38).astype(np.float32)


def _finite(x: np.ndarray) -> np.ndarray:
    """x, with NaN/inf replaced by 0 only when there are any (np.nan_to_num costs ~20 µs even when not)."""
    return x if np.isfinite(x).all() else np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


def _safe_quat(q: np.ndarray) -> np.ndarray:
    q = _finite(q)
    nrm = np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(nrm > 0, q, np.array([1.0, 0.0, 0.0, 0.0]))


def _override(case: dict, changes: dict, t0: float) -> dict:
    """``case`` with the fields of ``changes`` (a partial case, or a row of ``Distribution.draw``), checked."""
    if not isinstance(changes, dict):
        raise ValueError(f"reset option 'case' must be a dict of perturbation fields, got {changes!r}")
    unknown = set(changes) - set(case) - {"case"}
    if unknown:
        raise ValueError(f"unknown case field(s) {sorted(unknown)}; the fields are {sorted(case)}")
    out = dict(case)
    for key, v in changes.items():
        if key == "case":
            continue
        if key in ("mass_scale", "wind"):
            n = len(case[key])
            try:
                v = np.array(v, dtype=float).reshape(n)
            except (TypeError, ValueError):
                raise ValueError(f"case {key} must be {n} numbers, got {v!r}") from None
            if not (np.all(np.isfinite(v)) and (key == "wind" or np.all(v > 0))):
                raise ValueError(f"case {key} must be finite{' and positive' if key == 'mass_scale' else ''}, "
                                 f"got {v.tolist()}")
        elif key == "noise_seed":
            if isinstance(v, bool) or not (isinstance(v, (int, np.integer)) and v >= 0):
                raise ValueError(f"case noise_seed must be a non-negative integer, got {v!r}")
            v = int(v)
        else:
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v)) or \
                    (key != "phase_shift" and v < 0):
                raise ValueError(f"case {key} must be a finite{'' if key == 'phase_shift' else ' non-negative'} "
                                 f"number, got {v!r}")
            v = float(v)
            if key == "t0" and abs(v - t0) > 1e-12:
                raise ValueError(f"case t0 = {v!r} s differs from the env's t0 = {t0!r} s; create the env with "
                                 f"t0={v!r}")
        out[key] = v
    return out


@dataclass(frozen=True)
class _Shifted:
    """gait(t + shift) for :func:`aerobat_mj.sim.initial_state` (s)."""

    gait: FlappingGait
    shift: float

    def __call__(self, t):
        return self.gait(t + self.shift)


class _Tracker:
    """The flip-and-hold criterion of :func:`aerobat_mj.control.perching_outcome`, sample by sample.

    Per member: R0 = R_B at the first sample with time ≥ t0; "reached" at the
    first sample in [t0, t0 + 0.4] with |roll| ≥ 170° and |pitch| ≤ 10° of
    R0ᵀ·R_B; then the running max of |ω_B| and the tilt from inverted over
    (t_reached, t_reached + 1]; held once a sample at ≥ t_reached + 1 − 1e-9 s
    exists with max rate < 2 rad/s and max tilt ≤ 15°.  Failure is decided as
    soon as success is impossible.
    """

    def __init__(self, n: int, cfg: PerchConfig) -> None:
        self.cfg = cfg
        self.R0 = np.tile(np.eye(3), (n, 1, 1))
        self.has_R0 = np.zeros(n, dtype=bool)
        self.reached = np.zeros(n, dtype=bool)
        self.t_reached = np.full(n, np.nan)
        self.max_rate = np.full(n, -np.inf)
        self.max_tilt = np.full(n, -np.inf)
        self.success = np.zeros(n, dtype=bool)
        self.failed = np.zeros(n, dtype=bool)

    def reset(self, ids: np.ndarray) -> None:
        self.R0[ids] = np.eye(3)
        self.has_R0[ids] = False
        self.reached[ids] = False
        self.t_reached[ids] = np.nan
        self.max_rate[ids] = -np.inf
        self.max_tilt[ids] = -np.inf
        self.success[ids] = False
        self.failed[ids] = False

    def update(self, ids: np.ndarray, times: np.ndarray, qpos: np.ndarray, qvel: np.ndarray,
               diverged: np.ndarray) -> dict:
        """Advance the criterion of members ``ids`` over their new samples.

        times (m, nsub) s, qpos (m, nsub, nq), qvel (m, nsub, nv), diverged (m,) bool.  All members
        at once: every quantity is computed row by row with elementwise operations (the same
        numbers as member by member), and the decisions follow the per-member rules of the class
        docstring in order (R0, reached, then the hold).
        """
        t0 = self.cfg.t0
        ids = np.asarray(ids, dtype=int)
        live = ~(self.success[ids] | self.failed[ids])
        self.failed[ids[live & diverged]] = True
        after0 = times >= t0
        sel = np.flatnonzero(live & ~diverged & after0.any(axis=1))
        if sel.size:
            self._update_rows(ids[sel], times[sel], after0[sel], qpos[sel], qvel[sel])
        return {"success": self.success[ids].copy(), "failed": self.failed[ids].copy(),
                "reached": self.reached[ids].copy(), "t_reached": self.t_reached[ids].copy()}

    def _update_rows(self, mem: np.ndarray, t: np.ndarray, after0: np.ndarray, qpos: np.ndarray,
                     qvel: np.ndarray) -> None:
        """The criterion on members ``mem`` (live, finite, with samples at ≥ t0): t (m, nsub) s."""
        t0 = self.cfg.t0
        R = _quat_mat(qpos[:, :, 3:7])
        new = ~self.has_R0[mem]
        if new.any():
            rows = np.flatnonzero(new)
            self.R0[mem[rows]] = R[rows, np.argmax(after0[rows], axis=1)]
            self.has_R0[mem[rows]] = True
        rel20, rel21, rel22 = _rel_row2(self.R0[mem], R)
        tilt = np.rad2deg(np.arccos(np.clip(-rel22, -1.0, 1.0)))
        todo = ~self.reached[mem]
        if todo.any():
            rows = np.flatnonzero(todo)
            roll = np.arctan2(rel21[rows], rel22[rows])
            pitch = -np.arcsin(np.clip(rel20[rows], -1.0, 1.0))
            tr = t[rows]
            ok = after0[rows] & (tr <= t0 + _REACH_WINDOW) & (np.abs(roll) >= _ROLL_BAND) & \
                (np.abs(pitch) <= _PITCH_BAND)
            hit = ok.any(axis=1)
            if hit.any():
                h = rows[hit]
                self.reached[mem[h]] = True
                self.t_reached[mem[h]] = tr[hit, np.argmax(ok[hit], axis=1)]
            self.failed[mem[rows[~hit & (tr[:, -1] > t0 + _REACH_WINDOW)]]] = True
        rows = np.flatnonzero(self.reached[mem])
        if not rows.size:
            return
        m = mem[rows]
        t_r = self.t_reached[m]
        th = t[rows]
        after = (th > t_r[:, None]) & (th <= t_r[:, None] + _HOLD)
        if after.any():
            rate = np.linalg.norm(qvel[rows][:, :, 3:6], axis=-1)
            # max over the samples in the window, then Python's max(old, new): new only if new > old
            r_new = np.where(after, rate, -np.inf).max(axis=1)
            g_new = np.where(after, tilt[rows], -np.inf).max(axis=1)
            r_old, g_old = self.max_rate[m], self.max_tilt[m]
            self.max_rate[m] = np.where(r_new > r_old, r_new, r_old)
            self.max_tilt[m] = np.where(g_new > g_old, g_new, g_old)
        broke = (self.max_rate[m] >= _HOLD_RATE) | (self.max_tilt[m] > _HOLD_TILT)
        self.failed[m[broke]] = True
        self.success[m[~broke & (th[:, -1] >= t_r + _HOLD - 1e-9)]] = True


def check_action(action, bound: np.ndarray, shape: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The action as float64 of ``shape``, clipped to ±bound; ValueError (one line) if it cannot be used.

    Returns (clipped action, per-row bool "was clipped").
    """
    try:
        a = np.asarray(action, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"action must be numbers of shape {shape} (rad), got {type(action).__name__}") from None
    if a.shape != shape:
        raise ValueError(f"action must have shape {shape} (joint offsets, rad, paper order), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0].tolist()
        raise ValueError(f"action contains NaN or inf at index {bad}; pass finite joint offsets (rad)")
    c = np.clip(a, -bound, bound)
    return c, (c != a).reshape(a.shape[0], -1).any(axis=1) if a.ndim == 2 else np.array([(c != a).any()])


def _obs_space() -> spaces.Box:
    lo = np.full(OBS_DIM, -np.inf, dtype=np.float32)
    hi = np.full(OBS_DIM, np.inf, dtype=np.float32)
    lo[0:9], hi[0:9] = -1.0, 1.0
    lo[28:30], hi[28:30] = -1.0, 1.0
    return spaces.Box(lo, hi, dtype=np.float32)


def episode_trajectory(time: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, diverged_at=None) -> Trajectory:
    """A :class:`~aerobat_mj.trajectory.Trajectory` of recorded samples, for :func:`perching_outcome`.

    Only time, qpos, qvel (and what follows from them) are filled; the rest is zero.
    """
    n = len(time)
    ix = AerobatIndex(_plain_model())
    z3, z8, z23 = np.zeros((n, 3)), np.zeros((n, 8)), np.zeros((n, 2, 3))
    return Trajectory(time=np.asarray(time), qpos=qpos, qvel=qvel, joints=ix.joints(qpos),
                      joint_rates=ix.joint_rates(qvel), target=z8, omega_body=qvel[:, 3:6].copy(), euler=z3,
                      angular_momentum=z3, com_pos=z3, com_vel=z3, torque=z8, aero_force=z23, aero_torque=z23,
                      meta={"diverged_at": diverged_at})


@functools.lru_cache(maxsize=1)
def _plain_model() -> mujoco.MjModel:
    return load_model()


@functools.lru_cache(maxsize=1)
def _scene_model() -> mujoco.MjModel:
    return load_model(scene=True)


class PerchEnv(gym.Env):
    """The perching manoeuvre as a Gymnasium environment (see the module docstring).

    Args:
        control_hz: control rate, Hz (must divide the 10 kHz physics rate).
        t0: start of the manoeuvre, s (a multiple of 0.1 ms; default the paper's 1.0724).
        pre_t0: the episode starts this long before t0, s (rounded to control periods).
        horizon: time limit after t0, s (``truncated``).
        after_t0: ``"stop"`` (the base target stops flapping over t_stop) or ``"flap"``.
        t_stop: s.
        action_bound: rad, scalar or (8,): the action space is ±action_bound.
        randomize: True (``aerobat_mj.studies.Distribution()``, the control study's
            distribution), False (``Distribution.nominal()``), an
            :class:`aerobat_mj.studies.Distribution` (its t0 is the env's t0 when ``t0`` is not
            given, and must equal it when it is; ``t0_spread`` must be 0; ``seed`` is unused), a
            :class:`Randomization` (the compatibility form), or a dict of the fields of either.
            ``env.config.randomization`` is the resulting Distribution.
        reward: :class:`RewardWeights` or a dict of its fields.
        terminate_on_failure: end the episode as soon as success is impossible.
        render_mode: None or ``"rgb_array"`` (the package's EGL renderer, :func:`aerobat_mj.render.render_frames`).
        render_width, render_height: px.
        record: keep every physics sample of the episode, for ``info["outcome"]``
            (perching_outcome on the episode) at its end and :meth:`trajectory`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, control_hz: float = 200.0, t0: float | None = None, pre_t0: float = 0.05,
                 horizon: float = 1.45, after_t0: str = "stop", t_stop: float | None = None,
                 action_bound=np.pi, randomize=True, reward=None, terminate_on_failure: bool = True,
                 render_mode: str | None = None, render_width: int = 480, render_height: int = 360,
                 record: bool = True) -> None:
        self.config = PerchConfig.make(control_hz, t0, pre_t0, horizon, after_t0, t_stop, action_bound,
                                       randomize, reward, terminate_on_failure)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.render_size = (int(render_width), int(render_height))
        self.record = bool(record)
        self.engine = PerchEngine(1, self.config, nthread=1)
        b = np.asarray(self.config.action_bound, dtype=np.float32)
        self.action_space = spaces.Box(-b, b, dtype=np.float32)
        self.observation_space = _obs_space()
        self._bound = np.asarray(self.config.action_bound, dtype=float)
        self._ids = np.array([0])
        self._done = True
        self._rec: dict[str, list] = {}

    @property
    def time(self) -> float:
        """Simulated time, s."""
        return float(self.engine.time(self._ids)[0])

    @property
    def case(self) -> dict:
        """This episode's perturbation: the fields of :meth:`aerobat_mj.studies.Distribution.sample`
        (mass_scale, wind m/s, phase_shift wingbeats, noise σ deg and rad/s, noise_seed, t0 s)."""
        return dict(self.engine.case[0])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        case = self.config.randomization.sample(self.np_random)
        if options:
            unknown = set(options) - {"case"}
            if unknown:
                raise ValueError(f"unknown reset option(s) {sorted(unknown)}; the only option is 'case' "
                                 f"(a dict with some of the fields of env.case, e.g. Distribution.draw(k))")
            case = _override(case, options["case"], self.config.t0)
        self.engine.reset(self._ids, [case])
        self._done = False
        self._rec = {"time": [self.engine.time(self._ids)], "qpos": [self.engine.qpos[:1].copy()],
                     "qvel": [self.engine.qvel[:1].copy()]} if self.record else {}
        self._diverged_at = None
        return self.engine.observe(self._ids)[0], self._info({})

    def _info(self, out: dict) -> dict:
        tr = self.engine.tracker
        info = {"success": bool(tr.success[0]), "reached": bool(tr.reached[0]), "time": self.time,
                "time_since_t0": self.time - self.config.t0, **out}
        if tr.reached[0]:
            info["t_reached"] = float(tr.t_reached[0])
        return info

    def step(self, action):
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        a, clipped = check_action(action, self._bound, (8,))
        out = self.engine.step(self._ids, a[None, :])
        if self.record:
            self._rec["time"].append(out["time"][0])
            self._rec["qpos"].append(out["qpos"][0])
            self._rec["qvel"].append(out["qvel"][0])
        diverged = bool(out["diverged"][0])
        if diverged and self._diverged_at is None:
            self._diverged_at = float(out["time"][0][-1])
        terminated = bool(out["success"][0] or diverged or (out["failed"][0] and self.config.terminate_on_failure))
        truncated = bool(self.engine.done_by_time(self._ids)[0]) and not terminated
        info = self._info({"action_clipped": bool(clipped[0]), "diverged": diverged})
        if (terminated or truncated) and self.record:
            o = self.outcome()
            info["outcome"] = {k: (None if isinstance(v, float) and math.isnan(v) else v)
                               for k, v in dataclasses.asdict(o).items()} | {"success": o.success}
        self._done = terminated or truncated
        return self.engine.observe(self._ids)[0], float(out["reward"][0]), terminated, truncated, info

    def trajectory(self) -> Trajectory:
        """The episode so far, every physics sample (needs ``record=True``)."""
        if not self.record or not self._rec:
            raise RuntimeError("the episode was not recorded: create the env with record=True and reset it")
        t = np.concatenate([np.atleast_1d(x) for x in self._rec["time"]])
        qp = np.concatenate(self._rec["qpos"])
        qv = np.concatenate(self._rec["qvel"])
        return episode_trajectory(t, qp, qv, self._diverged_at)

    def outcome(self):
        """:func:`aerobat_mj.control.perching_outcome` of the episode so far (``RollTarget(t0, sign=-1)``)."""
        traj = self.trajectory()
        if traj.time[-1] < self.config.t0:  # ended (diverged) before the manoeuvre started
            nan = float("nan")
            return PerchingOutcome(False, nan, False, nan, nan, nan)
        return perching_outcome(traj, RollTarget(t0=self.config.t0, sign=-1.0))

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from ..render import render_frames

        w, h = self.render_size
        return render_frames(self.engine.qpos[:1].copy(), model=_scene_model(), width=w, height=h,
                             progress=False)[0]

    def close(self) -> None:
        self._done = True


def _env_nthread(n: int, nthread: int | None) -> int:
    return max(1, min(n, os.cpu_count() or 1)) if nthread is None else int(nthread)


def with_config(cfg: PerchConfig, **changes) -> PerchConfig:
    """A copy of ``cfg`` with fields changed (no re-validation of unchanged fields)."""
    return replace(cfg, **changes)

"""The settings of ``aerobat_mj/Perch-v0``: :class:`PerchConfig`, :class:`RewardWeights` and the
domain randomisation (an :class:`aerobat_mj.perturbation.Distribution`; :class:`Randomization` is the
former parametrisation, an adapter onto it).

Domain randomisation is the perturbation distribution of ``aerobat study control`` — one definition of
the ranges, their validation and the sampling rule for both.  Its defaults: each body's mass and
inertia × U(0.9, 1.1), wind [−2, 0, 0] + U(−1, 1)³ m/s, the gait shifted by U(0, 1) wingbeats, noise
σ = 1° and 0.1 rad/s; ``randomize=False`` is :meth:`Distribution.nominal()
<aerobat_mj.perturbation.Distribution.nominal>`.  The distribution's ``seed`` is the study's and not
used by the env, and its t0 is the env's (``t0_spread`` must be 0: an env has one t0).  The servo
gains are always the nominal model's (as the study's controller).

Units: s, Hz, rad; the reward weights are dimensionless.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..control import AttitudeParams
from ..params import PAPER_K2
from ..perturbation import Distribution
from ..sim import DEFAULT_PD_TIMESTEP

__all__ = ["Randomization", "RewardWeights", "PerchConfig", "with_config", "DEFAULT_ACTION_SCALE", "count_setting"]

DEFAULT_ACTION_SCALE = (0.5, 2.5, 1.0, 4.0) * 2
"""The joint offset of an action of ±1 per joint, rad, paper order [plunge, mediolateral, elbow,
feathering] left then right: the attitude controller's largest offsets through the env (0.28, 2.2,
0.8 and 3.8 rad over randomised episodes, docs/LEARNING.md) with some margin."""

_RENAMED = {"wind_spread": "wind_halfwidth", "phase_spread": "phase"}


@dataclass(frozen=True)
class Randomization:
    """The env's former randomisation fields: a compatibility adapter onto :class:`~aerobat_mj.perturbation.Distribution`.

    New code passes a :class:`aerobat_mj.perturbation.Distribution` (``randomize=``); this class only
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
        """The :class:`~aerobat_mj.perturbation.Distribution` of these fields with manoeuvre start ``t0`` (s)."""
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
        """One episode's perturbation: :meth:`Distribution.sample <aerobat_mj.perturbation.Distribution.sample>`."""
        return self.distribution().sample(rng)


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms (:mod:`aerobat_mj.envs.reward`), dimensionless but ``spin_rate`` (rad/s).

    progress, spin, spin_rate: the shaping potential Φ = progress·u − spin·u²·min((|ω|/spin_rate)², 1);
    still, still_tilt_deg: the stillness rate, per second inverted and at rest (0 beyond still_tilt_deg
    from inverted or spin_rate);
    reach: the bonus for entering the roll band; hold: paid over a kept 1-s hold; rate, tilt: the hold's
    smooth cost (per second at the criterion's limits); success, fail, diverge: the episode's end.
    """

    progress: float = 1.0
    spin: float = 1.0
    spin_rate: float = 10.0
    still: float = 2.0
    still_tilt_deg: float = 30.0
    reach: float = 2.0
    hold: float = 4.0
    rate: float = 0.1
    tilt: float = 1.0
    success: float = 10.0
    fail: float = 2.0
    diverge: float = 10.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"RewardWeights.{f.name} must be a finite number >= 0, got {v!r}")
        for name in ("spin_rate", "still_tilt_deg"):
            if getattr(self, name) <= 0:
                raise ValueError(f"RewardWeights.{name} must be > 0, got {getattr(self, name)!r}")


def count_setting(name: str, v) -> int:
    """A non-negative integer setting ``name`` (``warm_starts``, ``nthread``) as an int, or a one-line ValueError."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
    return int(v)


def _positive(name: str, v) -> float:
    if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    return float(v)


@dataclass(frozen=True)
class PerchConfig:
    """Settings of the environment (validated by :meth:`make`; see :class:`~aerobat_mj.envs.PerchEnv` for meanings)."""

    control_hz: float = 200.0
    t0: float = float(PAPER_K2[0])
    pre_t0: float = 0.05
    horizon: float = 1.45
    after_t0: str = "stop"
    t_stop: float = AttitudeParams().t_stop
    action_scale: tuple = field(default=DEFAULT_ACTION_SCALE)
    randomization: Distribution = field(default_factory=Distribution)
    reward: RewardWeights = field(default_factory=RewardWeights)
    terminate_on_failure: bool = True
    timestep: float = DEFAULT_PD_TIMESTEP

    def __post_init__(self) -> None:
        if isinstance(self.randomization, Randomization):  # the compatibility form: its Distribution at t0
            object.__setattr__(self, "randomization", self.randomization.distribution(self.t0))

    @staticmethod
    def make(control_hz=200.0, t0=None, pre_t0=0.05, horizon=1.45, after_t0="stop", t_stop=None,
             action_scale=None, randomize=True, reward=None, terminate_on_failure=True) -> PerchConfig:
        """Validate the keyword arguments of :class:`~aerobat_mj.envs.PerchEnv` into a config (one-line ValueErrors)."""
        if isinstance(randomize, Distribution) and t0 is None:
            t0 = randomize.t0
        dt = DEFAULT_PD_TIMESTEP
        hz = _control_rate(control_hz, dt)
        t0 = float(PAPER_K2[0]) if t0 is None else _positive("t0", t0)
        if abs(round(t0 / dt) * dt - t0) > 1e-9:
            raise ValueError(f"t0 = {t0!r} s must be a multiple of the physics step {dt:g} s")
        pre = float(pre_t0) if isinstance(pre_t0, (int, float)) and not isinstance(pre_t0, bool) else None
        if pre is None or not (math.isfinite(pre) and 0 <= pre <= t0):
            raise ValueError(f"pre_t0 must be a number of seconds in [0, t0 = {t0}], got {pre_t0!r}")
        horizon = _positive("horizon", horizon)
        if after_t0 not in ("stop", "flap"):
            raise ValueError(f"after_t0 must be 'stop' or 'flap', got {after_t0!r}")
        t_stop = AttitudeParams().t_stop if t_stop is None else _positive("t_stop", t_stop)
        scale = DEFAULT_ACTION_SCALE if action_scale is None else _action_scale(action_scale)
        return PerchConfig(hz, t0, pre, horizon, after_t0, t_stop, scale,
                           _distribution(randomize, t0), _reward_weights(reward), bool(terminate_on_failure), dt)

    @functools.cached_property
    def action_bound(self) -> tuple:
        """The largest joint offset per joint, rad: :attr:`action_scale` (an action of ±1)."""
        return self.action_scale

    @functools.cached_property
    def nsub(self) -> int:
        """Physics steps per control step."""
        return round(1.0 / (self.control_hz * self.timestep))

    @functools.cached_property
    def control_period(self) -> float:
        """Control period T, s."""
        return self.nsub * self.timestep

    @functools.cached_property
    def n_t0(self) -> int:
        """Physics step index of t0 (nominal; the t0 sample is the first with time ≥ t0)."""
        return round(self.t0 / self.timestep)

    @functools.cached_property
    def n_pre(self) -> int:
        """Control steps before t0."""
        return round(self.pre_t0 / self.control_period)

    @functools.cached_property
    def n_start(self) -> int:
        """Physics step index at which an episode starts (after the warm-up)."""
        return max(self.n_t0 - self.n_pre * self.nsub, 0)

    @functools.cached_property
    def n_steps(self) -> int:
        """Control steps of a full episode."""
        return math.ceil((self.n_t0 + round(self.horizon / self.timestep) - self.n_start) / self.nsub)


def with_config(cfg: PerchConfig, **changes) -> PerchConfig:
    """A copy of ``cfg`` with fields changed (no re-validation of unchanged fields)."""
    return replace(cfg, **changes)


def _control_rate(control_hz, dt: float) -> float:
    """control_hz (Hz), checked to divide the physics rate 1/dt."""
    hz = _positive("control_hz", control_hz)
    nsub = round(1.0 / (hz * dt))
    if nsub < 1 or abs(nsub * hz * dt - 1.0) > 1e-9:
        raise ValueError(f"control_hz = {control_hz!r} must divide the physics rate {1 / dt:g} Hz "
                         f"(e.g. 100, 200, 500, 1000)")
    return hz


def _action_scale(action_scale) -> tuple:
    """The scale (8,) rad of a number, 4 numbers (one per joint kind, both wings) or 8, positive and finite."""
    try:
        a = np.asarray(action_scale, dtype=float)
        if a.shape == (4,):
            a = np.concatenate([a, a])
        b = np.broadcast_to(a, (8,))
    except (TypeError, ValueError):
        raise ValueError(f"action_scale must be a number, 4 numbers (plunge, mediolateral, elbow, feathering) or "
                         f"8 (paper order), rad, got {action_scale!r}") from None
    if not (np.all(np.isfinite(b)) and np.all(b > 0)):
        raise ValueError(f"action_scale must be positive and finite (rad), got {np.asarray(action_scale).tolist()}")
    return tuple(float(x) for x in b)


def _reward_weights(reward) -> RewardWeights:
    if reward is None:
        return RewardWeights()
    if isinstance(reward, RewardWeights):
        return reward
    if isinstance(reward, dict):
        try:
            return RewardWeights(**reward)
        except TypeError as err:
            raise ValueError(f"reward: {err}; fields are those of aerobat_mj.envs.RewardWeights") from None
    raise ValueError(f"reward must be a RewardWeights or a dict, got {reward!r}")


_RANDOMIZATION_FIELDS = frozenset(f.name for f in dataclasses.fields(Randomization))
_DISTRIBUTION_FIELDS = frozenset(f.name for f in dataclasses.fields(Distribution))


def _distribution(randomize, t0: float) -> Distribution:
    """The env's :class:`~aerobat_mj.perturbation.Distribution` of ``randomize`` (see :class:`~aerobat_mj.envs.PerchEnv`), t0 in s."""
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
                             f"fields of aerobat_mj.perturbation.Distribution (or of aerobat_mj.envs.Randomization)")
        randomize = Distribution(**({"t0": t0} | randomize))
    if not isinstance(randomize, Distribution):
        raise ValueError(f"randomize must be True, False, an aerobat_mj.perturbation.Distribution, a Randomization "
                         f"or a dict, got {randomize!r}")
    if randomize.t0_spread != 0:
        raise ValueError(f"randomize.t0_spread = {randomize.t0_spread!r}: an env has one t0; use t0_spread=0 and "
                         f"t0= per env")
    if abs(randomize.t0 - t0) > 1e-12:
        raise ValueError(f"t0 = {t0!r} s differs from randomize.t0 = {randomize.t0!r} s; give the distribution "
                         f"t0={t0!r} or leave the env's t0 unset")
    return randomize

"""Joint trajectories θ_c(t) of the paper: flapping gait, perching offset, roll target.

Pure numpy, no MuJoCo.  Angles in rad, time in s, rates in rad/s and rad/s².
Joint vectors are in the paper's order [θp, θm, θe, θf] (plunge,
mediolateral, elbow, feathering), left wing then right wing: shape (8,).

Sign convention: the model mirrors the right wing through the body's x–z plane,
so the *same* angle on both sides gives a mirror-symmetric pose.  The paper's
symmetric gait (eq. ``desired_trajectory``) is therefore the same θ on both
sides.  The paper's perching offset is "equal on both wings" in the paper's own,
un-mirrored right-wing coordinates, which in the mirrored convention means
opposite offsets: ``PerchingOffset(symmetry="paper")`` applies +d to the left
and −d to the right (see docs/REPRODUCTION.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .params import CLOSED_LOOP_KD, CLOSED_LOOP_KP, PAPER, PAPER_K1_DEG, PAPER_K2, PAPER_T0, PERCH_RAMP_T

__all__ = [
    "Gait",
    "FlappingGait",
    "PerchingOffset",
    "PerchingGait",
    "PhaseShiftedGait",
    "ClosedLoopTarget",
    "describe_gait",
    "max_flap_rate",
    "plugin_fields",
    "flapping_of",
    "smoothstep",
    "RollTarget",
    "RollTargets",
    "JOINT_ORDER",
]

JOINT_ORDER = (
    "plunge_left",
    "mediolateral_left",
    "elbow_left",
    "feathering_left",
    "plunge_right",
    "mediolateral_right",
    "elbow_right",
    "feathering_right",
)
"""Joint names in the paper's order: the order of every (8,) joint vector."""


class Gait(Protocol):
    """Anything that maps time (s) to joint targets (θ, θ̇, θ̈) in paper order.

    That call is all a gait must do: an arbitrary callable runs on the Python reference loop.
    The gait kinds of this module also implement the rest of the protocol, which is how the
    engine, the native plugin and the controllers learn about a gait without ``isinstance``
    switches (each of the module functions below falls back to "unknown" for a plain callable):

    * ``describe() -> dict``: a JSON-serialisable description (trajectory metadata);
    * ``max_flap_rate() -> float``: Σ_j max|θ̇_j| over one wing's four hinges, rad/s (the
      divergence guard's speed bound);
    * ``plugin_fields() -> dict | None``: the ``aerobat.gait_constraint`` plugin's state fields
      that reproduce the gait (SI, radians; see :func:`aerobat_mj.constraint.gait_state`), or None
      when the plugin cannot express it;
    * ``flapping``: the :class:`FlappingGait` underneath (its frequency, mean pose and phase),
      or None.
    """

    def __call__(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def describe_gait(gait) -> dict:
    """A JSON-serialisable description of ``gait`` (its ``describe()``, or its type's name)."""
    describe = getattr(gait, "describe", None)
    return describe() if callable(describe) else {"type": type(gait).__name__}


def max_flap_rate(gait) -> float:
    """Σ_j max|θ̇_j| of one wing of ``gait``, rad/s (its ``max_flap_rate()``), or 0 if unknown."""
    rate = getattr(gait, "max_flap_rate", None)
    return float(rate()) if callable(rate) else 0.0


def plugin_fields(gait) -> dict | None:
    """The gait plugin's state fields of ``gait`` (its ``plugin_fields()``), or None if the native
    plugin cannot express it."""
    fields = getattr(gait, "plugin_fields", None)
    return fields() if callable(fields) else None


def flapping_of(gait) -> FlappingGait | None:
    """The :class:`FlappingGait` underneath ``gait`` (its ``flapping``), or None."""
    return getattr(gait, "flapping", None)


def smoothstep(u):
    """C² smoothstep s(u) = 10u³ − 15u⁴ + 6u⁵ on [0, 1] (0 below, 1 above) and its first two
    derivatives in u (0 outside (0, 1)); u a float or an array (dimensionless)."""
    if isinstance(u, float):
        if u <= 0.0:
            return 0.0, 0.0, 0.0
        if u >= 1.0:
            return 1.0, 0.0, 0.0
        u2 = u * u
        return (u2 * u * (10.0 - 15.0 * u + 6.0 * u2), 30.0 * u2 * (1.0 - u) ** 2,
                60.0 * u * (1.0 - u) * (1.0 - 2.0 * u))
    u = np.asarray(u, dtype=float)
    inside = (u > 0.0) & (u < 1.0)
    v = np.clip(u, 0.0, 1.0)
    v2 = v * v
    s = v2 * v * (10.0 - 15.0 * v + 6.0 * v2)
    sd = np.where(inside, 30.0 * v2 * (1.0 - v) ** 2, 0.0)
    sdd = np.where(inside, 60.0 * v * (1.0 - v) * (1.0 - 2.0 * v), 0.0)
    return s, sd, sdd


def _finite_array(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _flapping(omega, phase8, amp8, mean8, amp8w, amp8ww, t):
    """θ = A·cos(ωt + φ) + θ̄, θ̇ = −Aω·sin(ωt + φ), θ̈ = −Aω²·cos(ωt + φ), all eight joints.

    The one evaluation of eq. ``desired_trajectory``: ω (rad/s) and t (s) broadcast against the
    (…, 8) parameters (rad; ``amp8w`` = A·ω, ``amp8ww`` = A·ω²), for one gait or a population."""
    arg = omega * t + phase8
    c = np.cos(arg)
    s = np.sin(arg)
    return amp8 * c + mean8, -amp8w * s, -amp8ww * c


def _triangle(t, t0, T):
    """Unit triangle s(t) ∈ [0, 1] of eq. ``offset_trajectory`` and its rate ṡ (1/s); t, t0, T in s,
    broadcast (one offset or a population)."""
    u = (t - t0) / T
    s = np.clip(np.where(u < 1.0, u, 2.0 - u), 0.0, 1.0)
    sd = np.where((u >= 0) & (u < 1), 1.0, np.where((u >= 1) & (u < 2), -1.0, 0.0)) / T
    return s, sd


def _roll_eta(t, t0, T):
    """η = (6/(2T))·(t − t0) − 3 of eq. ``target_angular_velocity`` (t, t0, T in s, broadcast)."""
    return (6.0 / (2.0 * T)) * (t - t0) - 3.0


def _roll_rate(t, t0, T, k, sign):
    """φ̇_r = sign·(π/2)·k·(1 − tanh²η), rad/s, with k = 3/T (or the paper's printed 3/(2T))."""
    return sign * (np.pi / 2.0) * k * (1.0 - np.tanh(_roll_eta(t, t0, T)) ** 2)


def _time(t) -> np.ndarray:
    tt = np.asarray(t, dtype=float)
    if not np.all(np.isfinite(tt)):
        raise ValueError(f"time must be finite, got {t!r}")
    return tt


@dataclass(frozen=True)
class FlappingGait:
    """The open-loop gait of eq. ``desired_trajectory`` (left wing; right mirrors it).

    θ_j(t) = A_j·cos(2π·f·t + φ_j) + θ̄_j for j ∈ (p, m, e, f), with φ_p = 0.

    Attributes:
        mean: θ̄ = [θ̄p, θ̄m, θ̄e, θ̄f], rad.
        amplitude: A = [Ap, Am, Ae, Af], rad.
        phase: [φm, φe, φf], rad, relative to the plunge.
        frequency_hz: flapping frequency f (Table I's Ω = 10 Hz), Hz.
    """

    mean: np.ndarray
    amplitude: np.ndarray
    phase: np.ndarray
    frequency_hz: float = PAPER.flap_frequency_hz

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean", _finite_array("mean", self.mean, (4,)))
        object.__setattr__(self, "amplitude", _finite_array("amplitude", self.amplitude, (4,)))
        object.__setattr__(self, "phase", _finite_array("phase", self.phase, (3,)))
        f = float(self.frequency_hz)
        if not np.isfinite(f) or f <= 0:
            raise ValueError(f"frequency_hz must be a positive number of Hz, got {self.frequency_hz!r}")
        object.__setattr__(self, "frequency_hz", f)
        ph = np.concatenate([[0.0], self.phase])
        w = 2.0 * np.pi * f
        object.__setattr__(self, "_phase8", np.concatenate([ph, ph]))
        object.__setattr__(self, "_amp8", np.concatenate([self.amplitude, self.amplitude]))
        object.__setattr__(self, "_mean8", np.concatenate([self.mean, self.mean]))
        object.__setattr__(self, "_amp8w", self._amp8 * w)
        object.__setattr__(self, "_amp8ww", self._amp8 * w * w)

    # -- construction -----------------------------------------------------
    @classmethod
    def from_k1(cls, k1_degrees, frequency_hz: float = PAPER.flap_frequency_hz) -> FlappingGait:
        """Gait from the 11-vector k1 of eq. ``optimizer_parameters``, in **degrees**:
        [θ̄p, θ̄m, θ̄e, θ̄f, Ap, Am, Ae, Af, φm, φe, φf]."""
        k = _finite_array("k1_degrees", k1_degrees, (11,))
        return cls.from_k1_radians(np.deg2rad(k), frequency_hz)

    @classmethod
    def from_k1_radians(cls, k1, frequency_hz: float = PAPER.flap_frequency_hz) -> FlappingGait:
        """Gait from k1 in radians (same order as :meth:`from_k1`)."""
        k = _finite_array("k1", k1, (11,))
        return cls(mean=k[0:4], amplitude=k[4:8], phase=k[8:11], frequency_hz=frequency_hz)

    @classmethod
    def paper(cls) -> FlappingGait:
        """The optimised gait of eq. ``optimized_parameters``."""
        return cls.from_k1(PAPER_K1_DEG)

    @property
    def k1(self) -> np.ndarray:
        """k1 in radians, shape (11,)."""
        return np.concatenate([self.mean, self.amplitude, self.phase])

    @property
    def k1_degrees(self) -> np.ndarray:
        """k1 in degrees, shape (11,)."""
        return np.rad2deg(self.k1)

    @property
    def omega(self) -> float:
        """Angular flapping frequency 2π·f, rad/s."""
        return 2.0 * np.pi * self.frequency_hz

    @property
    def period(self) -> float:
        """One wingbeat, s."""
        return 1.0 / self.frequency_hz

    # -- the gait protocol (see :class:`Gait`) --------------------------------
    @property
    def flapping(self) -> FlappingGait:
        """The flapping gait itself."""
        return self

    def describe(self) -> dict:
        """{"type", "k1_deg", "frequency_hz"}: JSON-serialisable."""
        return {"type": "FlappingGait", "k1_deg": self.k1_degrees.tolist(), "frequency_hz": self.frequency_hz}

    def max_flap_rate(self) -> float:
        """Σ_j |A_j|·2πf over one wing's four hinges, rad/s."""
        return float(np.sum(np.abs(self.amplitude))) * 2.0 * math.pi * self.frequency_hz

    def plugin_fields(self) -> dict | None:
        """The gait plugin's fields: k1 (rad) and the frequency (Hz); None for a subclass, whose
        behaviour the plugin cannot know."""
        if type(self) is not FlappingGait:
            return None
        return {"k1": self.k1, "frequency_hz": self.frequency_hz}

    # -- evaluation -------------------------------------------------------
    def _scalar(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fast path for one float time (the simulators call this every stage)."""
        return _flapping(self.omega, self._phase8, self._amp8, self._mean8, self._amp8w, self._amp8ww, t)

    def left(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Left-wing (θ, θ̇, θ̈), each of shape t.shape + (4,), rad, rad/s, rad/s²."""
        tt = _time(t)[..., None]
        w = self.omega
        ph = np.concatenate([[0.0], self.phase])
        arg = w * tt + ph
        c, s = np.cos(arg), np.sin(arg)
        return (self.amplitude * c + self.mean, -self.amplitude * w * s, -self.amplitude * w * w * c)

    def __call__(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(θ, θ̇, θ̈) of all eight joints in paper order, each t.shape + (8,)."""
        if isinstance(t, float) and math.isfinite(t):
            return self._scalar(t)
        th, thd, thdd = self.left(t)
        return tuple(np.concatenate([x, x], axis=-1) for x in (th, thd, thdd))  # type: ignore[return-value]


@dataclass(frozen=True)
class PerchingOffset:
    """The triangular offset of eq. ``offset_trajectory`` superimposed on θ̄.

    dθ̄/dt = d/T on [t0, t0+T), −d/T on [t0+T, t0+2T), 0 elsewhere, so θ̄ rises
    from 0 to d and returns to 0.  Its acceleration is zero almost everywhere
    (the kinks are smoothed by the closed-loop constraint of
    eq. ``optimization_2_constraints``).

    Attributes:
        d: amplitude [dp, dm, de, df], rad.
        t0: start of the manoeuvre, s.
        T: ramp time, s (paper: 0.2 s, two wingbeats).
        symmetry: "paper" (default) applies +d to the left wing and −d to the
            right, the paper's "equal" offsets in its un-mirrored right-wing
            coordinates, which breaks the symmetry and rolls the robot;
            "mirror" applies +d to both in the mirrored convention (a
            symmetric pose change: no roll moment).
    """

    d: np.ndarray
    t0: float = PAPER_T0
    T: float = PERCH_RAMP_T
    symmetry: str = "paper"

    def __post_init__(self) -> None:
        object.__setattr__(self, "d", _finite_array("d", self.d, (4,)))
        if not np.isfinite(self.t0):
            raise ValueError(f"t0 must be finite seconds, got {self.t0!r}")
        if not (np.isfinite(self.T) and self.T > 0):
            raise ValueError(f"T must be a positive number of seconds, got {self.T!r}")
        if self.symmetry not in ("paper", "mirror"):
            raise ValueError(f"symmetry must be 'paper' or 'mirror', got {self.symmetry!r}")

    @classmethod
    def from_k2(cls, k2, *, degrees: bool = True, T: float = PERCH_RAMP_T, symmetry: str = "paper") -> PerchingOffset:
        """From k2 = [t0 (s), dp, dm, de, df] (angles in degrees unless ``degrees=False``)."""
        k = _finite_array("k2", k2, (5,))
        d = np.deg2rad(k[1:]) if degrees else k[1:]
        return cls(d=d, t0=float(k[0]), T=T, symmetry=symmetry)

    @classmethod
    def paper(cls) -> PerchingOffset:
        """The optimum of eq. ``optimized_parameters_2``."""
        t0, d = PAPER_K2
        return cls(d=np.deg2rad(d), t0=t0)

    @property
    def sides(self) -> np.ndarray:
        """(8,) signs: +1 on the left joints, ±1 on the right per ``symmetry``."""
        right = -1.0 if self.symmetry == "paper" else 1.0
        return np.array([1.0] * 4 + [right] * 4)

    def shape(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit triangle s(t) ∈ [0, 1] and its rate ṡ (1/s), shape t.shape."""
        return _triangle(_time(t), self.t0, self.T)

    @property
    def d8(self) -> np.ndarray:
        """(8,) the offset's amplitude on each joint in paper order, rad: d on both wings, times :attr:`sides`."""
        return np.concatenate([self.d, self.d]) * self.sides

    def __call__(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Offset (θ, θ̇, θ̈) in paper order, each t.shape + (8,)."""
        s, sd = self.shape(t)
        dd = self.d8
        th = s[..., None] * dd
        thd = sd[..., None] * dd
        return th, thd, np.zeros_like(th)


@dataclass(frozen=True)
class PerchingGait:
    """θ_r(t): a flapping gait with a perching offset superimposed (paper Section IV-C).

    Attributes:
        base: the flapping gait (a :class:`FlappingGait`, or any gait, e.g. a
            :class:`PhaseShiftedGait` of one).
        offset: the :class:`PerchingOffset`.
    """

    base: FlappingGait
    offset: PerchingOffset

    def __call__(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = self.base(t)
        b = self.offset(t)
        return a[0] + b[0], a[1] + b[1], a[2] + b[2]

    @classmethod
    def paper(cls) -> PerchingGait:
        """The paper's gait k1 with its perching offset k2."""
        return cls(FlappingGait.paper(), PerchingOffset.paper())

    # -- the gait protocol ------------------------------------------------------
    @property
    def flapping(self) -> FlappingGait | None:
        """The base's flapping gait."""
        return flapping_of(self.base)

    def describe(self) -> dict:
        """The offset's t0, T, d (deg), symmetry, and the base's k1 (deg) or its description."""
        o = self.offset
        out = {"type": "PerchingGait", "t0": o.t0, "T": o.T, "d_deg": np.rad2deg(o.d).tolist(),
               "symmetry": o.symmetry}
        if isinstance(self.base, FlappingGait):
            out["k1_deg"] = self.base.k1_degrees.tolist()
        else:
            out["base"] = describe_gait(self.base)
        return out

    def max_flap_rate(self) -> float:
        """The base's rate plus the offset's Σ|d_j|/T, rad/s."""
        return max_flap_rate(self.base) + float(np.sum(np.abs(self.offset.d))) / self.offset.T

    def plugin_fields(self) -> dict | None:
        """The base's fields with the offset's (perching on, t0 s, T s, d rad, the right wing's sign)."""
        base = plugin_fields(self.base)
        if base is None or base.get("perching") or base.get("closed") or type(self.offset) is not PerchingOffset:
            return None
        o = self.offset
        return base | {"perching": True, "t0": o.t0, "T": o.T, "d": o.d, "right_sign": float(o.sides[4])}


@dataclass(frozen=True)
class PhaseShiftedGait:
    """A gait started at another wingbeat phase: θ(t) = base(t + shift).

    Attributes:
        base: the gait (typically a :class:`FlappingGait`).
        shift: time shift, s (a shift of k/f starts the beat k wingbeats ahead).
    """

    base: object
    shift: float = 0.0

    def __post_init__(self) -> None:
        if not callable(self.base):
            raise ValueError("base must be a gait: base(t) -> (θ, θ̇, θ̈)")
        if not (isinstance(self.shift, (int, float)) and np.isfinite(self.shift)):
            raise ValueError(f"shift must be finite seconds, got {self.shift!r}")

    @property
    def mean(self) -> np.ndarray:
        """Mean joint angles of the base gait, rad."""
        return self.base.mean

    @property
    def frequency_hz(self) -> float:
        """Flapping frequency of the base gait, Hz."""
        return self.base.frequency_hz

    def __call__(self, t):
        return self.base(t + self.shift)

    # -- the gait protocol ------------------------------------------------------
    @property
    def flapping(self) -> FlappingGait | None:
        """The base's flapping gait (unshifted)."""
        return flapping_of(self.base)

    def describe(self) -> dict:
        """{"type", "shift" (s), "base"}."""
        return {"type": type(self).__name__, "shift": float(self.shift), "base": describe_gait(self.base)}

    def max_flap_rate(self) -> float:
        """The base's rate (a time shift does not change it), rad/s."""
        return max_flap_rate(self.base)

    def plugin_fields(self) -> dict | None:
        """The base's fields with its time shift (s) added; None for a base with a perching offset or
        a closed loop, which the plugin's shift (of the flapping base only) would not shift."""
        base = plugin_fields(self.base)
        if base is None or base.get("perching") or base.get("closed"):
            return None
        return base | {"shift": base.get("shift", 0.0) + float(self.shift)}


@dataclass(frozen=True)
class ClosedLoopTarget:
    """The closed-loop constraint of eq. ``optimization_2_constraints``.

    θ̈_c = θ̈_ff − kp·(θ − θ_r) − kd·(θ̇ − θ̇_r), paper gains kp = kd = 120.

    Attributes:
        reference: a gait giving θ_r, θ̇_r, θ̈_r (paper order, rad).
        kp: 1/s².  kd: 1/s.
        feedforward: add θ̈_r (default).  The paper's equation has none; without
            it the 10 Hz flapping is tracked at ≈ 0.89 of its amplitude with a
            phase lag, which detunes the momentum-stable gait it is meant to
            superimpose on.  θ̈_r of the triangular offset is zero almost
            everywhere, so the offset's kinks are still smoothed either way.
    """

    reference: object
    kp: float = CLOSED_LOOP_KP
    kd: float = CLOSED_LOOP_KD
    feedforward: bool = True

    def __post_init__(self) -> None:
        for name in ("kp", "kd"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a non-negative gain, got {v!r}")

    def acceleration(self, t: float, theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
        """θ̈_c (8,), rad/s², at time t (s) for the current joint state."""
        th_r, thd_r, thdd_r = self.reference(t)
        out = -self.kp * (theta - th_r) - self.kd * (theta_dot - thd_r)
        return out + thdd_r if self.feedforward else out

    def __call__(self, t):
        """The reference itself, so a ClosedLoopTarget can stand where a gait is expected."""
        return self.reference(t)

    # -- the gait protocol ------------------------------------------------------
    @property
    def flapping(self) -> FlappingGait | None:
        """The reference's flapping gait."""
        return flapping_of(self.reference)

    def describe(self) -> dict:
        """{"type", "kp", "kd", "feedforward", "reference"}."""
        return {"type": "ClosedLoopTarget", "kp": self.kp, "kd": self.kd, "feedforward": self.feedforward,
                "reference": describe_gait(self.reference)}

    def max_flap_rate(self) -> float:
        """The reference's rate, rad/s."""
        return max_flap_rate(self.reference)

    def plugin_fields(self) -> dict | None:
        """The reference's fields with the closed loop on (kp 1/s², kd 1/s, feedforward)."""
        ref = plugin_fields(self.reference)
        if ref is None or ref.get("closed"):
            return None
        return ref | {"closed": True, "kp": float(self.kp), "kd": float(self.kd),
                      "feedforward": bool(self.feedforward)}


@dataclass(frozen=True)
class RollTarget:
    """The roll target of eq. ``target_angular_velocity``.

    φ_r(t) = (π/2)·tanh(η), η = (6/(2T))·(t − t0) − 3: a smooth 180° roll over
    [t0, t0 + 2T].  Its true derivative is φ̇_r = (π/2)·(3/T)·(1 − tanh²η).  The
    paper prints (π/2)·(3/(2T))·(1 − tanh²η), half of that; ``literal=True``
    selects the printed form.

    Attributes:
        t0: start, s.  T: ramp time, s.  literal: use the paper's printed φ̇_r.
        sign: +1 rolls towards +φ (right wing down), −1 the other way.
    """

    t0: float = PAPER_T0
    T: float = PERCH_RAMP_T
    literal: bool = False
    sign: float = 1.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.T) and self.T > 0):
            raise ValueError(f"T must be a positive number of seconds, got {self.T!r}")
        if not np.isfinite(self.t0):
            raise ValueError(f"t0 must be finite seconds, got {self.t0!r}")
        if self.sign not in (1.0, -1.0, 1, -1):
            raise ValueError(f"sign must be +1 or -1, got {self.sign!r}")

    def eta(self, t: float | np.ndarray) -> np.ndarray:
        """η(t), dimensionless."""
        return _roll_eta(_time(t), self.t0, self.T)

    def angle(self, t: float | np.ndarray) -> np.ndarray:
        """φ_r(t), rad."""
        return self.sign * (np.pi / 2.0) * np.tanh(self.eta(t))

    def rate(self, t: float | np.ndarray) -> np.ndarray:
        """φ̇_r(t), rad/s (the consistent derivative unless ``literal``)."""
        return _roll_rate(_time(t), self.t0, self.T, self.k, self.sign)

    @property
    def k(self) -> float:
        """The rate's factor: 3/T, or the paper's printed 3/(2T) if ``literal``, 1/s."""
        return 3.0 / (2.0 * self.T) if self.literal else 3.0 / self.T

    def window(self, t: np.ndarray) -> np.ndarray:
        """Mask of the samples inside [t0, t0 + 2T] (the cost window of eq. ``optimizer_2``)."""
        tt = _time(t)
        return (tt >= self.t0) & (tt <= self.t0 + 2.0 * self.T)


class RollTargets:
    """n :class:`RollTarget` evaluated together, one per member, with the same functions and
    operations as each target's own :meth:`RollTarget.rate` and :meth:`RollTarget.window`.

    Args:
        targets: a non-empty sequence of RollTarget.
    """

    def __init__(self, targets) -> None:
        tl = list(targets)
        if not tl or not all(isinstance(t, RollTarget) for t in tl):
            raise ValueError("target must be a RollTarget or a non-empty list of RollTargets (one per member)")
        self.n = len(tl)
        self.t0 = np.array([t.t0 for t in tl], dtype=float)
        self.T = np.array([t.T for t in tl], dtype=float)
        self.k = np.array([t.k for t in tl])
        self.sign = np.array([float(t.sign) for t in tl])

    def __len__(self) -> int:
        return self.n

    def rate(self, t: np.ndarray) -> np.ndarray:
        """(n,) φ̇_r of each member at its own time t (n,) s, rad/s."""
        return _roll_rate(t, self.t0, self.T, self.k, self.sign)

    def window(self, t: np.ndarray) -> np.ndarray:
        """(n,) whether each member's time t (s) is inside its [t0, t0 + 2T]."""
        return (t >= self.t0) & (t <= self.t0 + 2.0 * self.T)

"""The Monte-Carlo perturbations of the perching manoeuvre: the distribution, and how a case changes a run.

One definition for every user: the control study (:func:`aerobat_mj.studies.control_study`,
``scripts/control_study.py``) and the Gymnasium env's domain randomisation
(:class:`aerobat_mj.envs.PerchEnv`).

* :class:`Distribution`: the ranges, their validation and the sampling rule; a *case* is the dict
  :meth:`Distribution.sample` (or :meth:`Distribution.draw`) returns.
* How a case changes a run, each in one function used by all:

  - the robot: :func:`model_fields` (the model arrays of the perturbed robot, by name; every name in
    :data:`MODEL_FIELDS`), :func:`perturbed_model` (a copy of a model with them; the study, the
    script, the env's warm-up) — the env's batch writes the same arrays into its members;
  - the gait: :func:`shifted_gait`, the base gait shifted by the case's phase (``PhaseShiftedGait``);
  - the air: :func:`wind` (m/s, world frame): ``simulate_controlled(wind=...)`` or the aero plugin's state;
  - the sensors: :func:`sensor_noise` (σ of the attitude and rate noise and the seed);
  - :func:`physics_key`: the case's fields that change the physics (a cache key of the warm-up);
  - :func:`override_case`: a case with some fields replaced, each checked.

Adding a perturbation (docs/CONTRIBUTING.md, "where to change what"): a field of
:class:`Distribution` (validated in ``__post_init__``, zero in :meth:`Distribution.nominal` if it
is a spread), its draw at the *end* of :meth:`Distribution.sample` (so every earlier field, and
every committed case, keeps its numbers), its nominal value in :meth:`Distribution.draw`'s case 0,
its range in :meth:`Distribution.ranges` and :func:`features`, and its effect on the model in
:func:`model_fields` (a new model array: add its name to :data:`MODEL_FIELDS`); the command line's
option is ``aerobat_mj/cli/study.py``.  The study and the env use these functions and need no change.

Units: s, m/s, rad/s; deg where named ``_deg``; phase shifts in wingbeats; scales dimensionless.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from .gait import FlappingGait, PhaseShiftedGait
from .model import BODY_NAMES
from .params import PAPER_K2

__all__ = [
    "Distribution",
    "features",
    "MODEL_FIELDS",
    "SENSOR_FIELDS",
    "model_fields",
    "perturbed_model",
    "shifted_gait",
    "wind",
    "sensor_noise",
    "physics_key",
    "override_case",
]


@dataclass(frozen=True)
class Distribution:
    """The perturbation distribution of the control study and of the Gymnasium env's domain randomisation.

    This is the one definition of the ranges, their validation and the sampling rule:
    :meth:`sample` draws one perturbation from a given generator, :meth:`draw` is case ``k`` of
    a study, and :class:`aerobat_mj.envs.PerchEnv` (``randomize=``) draws its episodes with
    :meth:`sample` from its own seeded generator.  :meth:`sample` draws, in this order:

    * ``mass_scale`` (5,): each body's mass *and* inertia × U(1 − mass_spread, 1 + mass_spread),
      in :data:`aerobat_mj.model.BODY_NAMES` order;
    * ``wind`` (3,): ``wind`` + U(−wind_spread, wind_spread)³ m/s (air velocity, world frame);
    * ``phase_shift``: the gait is shifted by U(0, phase_spread) wingbeats, so the manoeuvre starts
      at t0 in an arbitrary phase of the beat;
    * ``noise_seed`` ∈ [0, 2³¹ − 1): the seed of the sensor noise (attitude σ = noise_attitude_deg
      deg per axis, body rate σ = noise_rate rad/s per axis, white, at every control update);
    * ``t0``: t0 + U(−t0_spread, t0_spread) s (the manoeuvre's start; 0 spread: always t0).

    Every draw is made even when its spread is 0 (U(a, a) = a exactly), so the generator's
    stream, and hence every later field, does not depend on which spreads are zero.

    Case 0 of a study is the nominal scenario (paper k1 gait, t0, wind, no noise); case k ≥ 1 is
    :meth:`sample` of ``numpy.random.default_rng([seed, k])``.  With the defaults these are the
    cases of ``scripts/control_study.py`` (results/control_study.json).  ``seed`` is only the
    study's: the env seeds its generator with ``reset(seed=...)``.
    """

    seed: int = 2024
    mass_spread: float = 0.1
    wind: tuple[float, float, float] = (-2.0, 0.0, 0.0)
    wind_spread: float = 1.0
    phase_spread: float = 1.0
    noise_attitude_deg: float = 1.0
    noise_rate: float = 0.1
    t0: float = float(PAPER_K2[0])
    t0_spread: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.seed, (int, np.integer)) and not isinstance(self.seed, bool) and self.seed >= 0):
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        for name in self._zero_when_nominal():
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite non-negative number, got {v!r}")
        if self.mass_spread >= 1:
            raise ValueError(f"mass_spread must be below 1 (masses stay positive), got {self.mass_spread!r}")
        try:
            w = tuple(float(v) for v in self.wind)
        except (TypeError, ValueError):
            w = ()
        if len(w) != 3 or not all(math.isfinite(v) for v in w):
            raise ValueError(f"wind must be 3 finite numbers (m/s), got {self.wind!r}")
        object.__setattr__(self, "wind", w)
        if not (math.isfinite(self.t0) and self.t0 - self.t0_spread > 0):
            raise ValueError(f"t0 − t0_spread must be positive (s), got t0 = {self.t0!r}, spread {self.t0_spread!r}")

    @staticmethod
    def _zero_when_nominal() -> tuple[str, ...]:
        """The spreads and noise σ: the fields that are 0 in the nominal distribution."""
        return ("mass_spread", "wind_spread", "phase_spread", "noise_attitude_deg", "noise_rate", "t0_spread")

    @classmethod
    def nominal(cls, **fields) -> Distribution:
        """The distribution without perturbation or noise (every draw is the nominal scenario).

        ``fields`` (e.g. ``wind``, ``t0``) are passed on; the spreads and noise σ are 0.
        """
        return cls(**({name: 0.0 for name in cls._zero_when_nominal()} | fields))

    def sample(self, rng: np.random.Generator) -> dict:
        """One perturbation drawn from ``rng`` (the rule of the class docstring).

        Returns:
            ``mass_scale`` (5,) and ``wind`` (3,, m/s) as float arrays; ``phase_shift`` (wingbeats),
            ``noise_attitude_deg`` (deg), ``noise_rate`` (rad/s) and ``t0`` (s) as floats;
            ``noise_seed`` as an int.
        """
        s = self.mass_spread
        return {"mass_scale": rng.uniform(1.0 - s, 1.0 + s, len(BODY_NAMES)),
                "wind": np.array(self.wind) + rng.uniform(-self.wind_spread, self.wind_spread, 3),
                "phase_shift": float(rng.uniform(0.0, self.phase_spread)),
                "noise_attitude_deg": float(self.noise_attitude_deg), "noise_rate": float(self.noise_rate),
                "noise_seed": int(rng.integers(0, 2**31 - 1)),
                "t0": float(self.t0 + rng.uniform(-self.t0_spread, self.t0_spread))}

    def draw(self, k: int) -> dict:
        """The perturbation of case ``k`` (JSON-serialisable; case 0 is nominal).

        Case k ≥ 1 is ``{"case": k, **sample(numpy.random.default_rng([seed, k]))}`` with the
        arrays as lists.
        """
        if k == 0:
            return {"case": 0, "mass_scale": [1.0] * len(BODY_NAMES), "wind": list(self.wind),
                    "phase_shift": 0.0, "noise_attitude_deg": 0.0, "noise_rate": 0.0, "noise_seed": 0,
                    "t0": self.t0}
        case = self.sample(np.random.default_rng([int(self.seed), int(k)]))
        return {"case": int(k), **case, "mass_scale": case["mass_scale"].tolist(), "wind": case["wind"].tolist()}

    def ranges(self) -> dict[str, tuple[float, float]]:
        """The support of each scalar perturbation feature (the keys of :func:`features`), feature → (lo, hi)."""
        out = {f"mass_scale_{b}": (1.0 - self.mass_spread, 1.0 + self.mass_spread) for b in BODY_NAMES}
        for i, ax in enumerate("xyz"):
            out[f"wind_{ax}"] = (self.wind[i] - self.wind_spread, self.wind[i] + self.wind_spread)
        out["phase_shift"] = (0.0, self.phase_spread)
        out["t0"] = (self.t0 - self.t0_spread, self.t0 + self.t0_spread)
        return out


def features(case: dict) -> dict[str, float]:
    """A case's scalar perturbation features (the keys of :meth:`Distribution.ranges`), for binning."""
    out = {f"mass_scale_{b}": float(v) for b, v in zip(BODY_NAMES, case["mass_scale"], strict=True)}
    out.update({f"wind_{ax}": float(v) for ax, v in zip("xyz", case["wind"], strict=True)})
    out["phase_shift"] = float(case["phase_shift"])
    out["t0"] = float(case["t0"])
    return out


# --------------------------------------------------------------------------
# how a case changes a run
# --------------------------------------------------------------------------

MODEL_FIELDS = ("body_mass", "body_inertia")
"""The MjModel arrays a case changes (the keys of :func:`model_fields`)."""

SENSOR_FIELDS = ("noise_attitude_deg", "noise_rate", "noise_seed")
"""The case fields that change only what the sensors report, not the physics."""


def model_fields(model: mujoco.MjModel, case: dict) -> dict[str, np.ndarray]:
    """The model arrays of the robot perturbed by ``case``: {name: array} for each name of :data:`MODEL_FIELDS`.

    Each of the five bodies' mass (kg) and principal inertia (kg·m²) of ``model`` times its
    ``case["mass_scale"]`` factor (one product each); other bodies as in ``model``.  The model's
    derived constants (``mj_setConst``: e.g. ``body_subtreemass``) are not recomputed, as the
    committed results were computed.
    """
    mass, inertia = model.body_mass.copy(), model.body_inertia.copy()
    for name, s in zip(BODY_NAMES, case["mass_scale"], strict=True):
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        mass[b] = mass[b] * s
        inertia[b] = inertia[b] * s
    return {"body_mass": mass, "body_inertia": inertia}


def perturbed_model(base: mujoco.MjModel, case: dict) -> mujoco.MjModel:
    """A copy of ``base`` with the arrays of :func:`model_fields` (``base`` itself is not changed)."""
    m = copy.copy(base)
    for name, value in model_fields(base, case).items():
        getattr(m, name)[:] = value
    return m


def shifted_gait(case: dict, base: FlappingGait | None = None) -> PhaseShiftedGait:
    """``base`` (default the paper's gait) shifted by the case's ``phase_shift`` wingbeats (× its period, s)."""
    base = FlappingGait.paper() if base is None else base
    return PhaseShiftedGait(base, case["phase_shift"] * base.period)


def wind(case: dict) -> np.ndarray:
    """The case's air velocity, world frame, m/s (3,)."""
    return np.asarray(case["wind"], dtype=float).reshape(3)


def sensor_noise(case: dict) -> dict:
    """The case's sensor noise as a controller takes it: ``noise_attitude`` (σ, rad per axis),
    ``noise_rate`` (σ, rad/s per axis), ``seed``."""
    return {"noise_attitude": float(np.deg2rad(case["noise_attitude_deg"])), "noise_rate": float(case["noise_rate"]),
            "seed": int(case["noise_seed"])}


def physics_key(case: dict) -> tuple:
    """A hashable key of the case's fields that change the physics (all but :data:`SENSOR_FIELDS` and ``case``)."""
    return tuple((k, tuple(np.asarray(v, dtype=float).ravel().tolist())) for k, v in sorted(case.items())
                 if k not in SENSOR_FIELDS and k != "case")


def override_case(case: dict, changes: dict) -> dict:
    """``case`` with the fields of ``changes`` (a partial case, or a row of :meth:`Distribution.draw`), checked.

    Array fields keep their length (``mass_scale`` positive, ``wind`` finite); ``noise_seed`` a
    non-negative integer; ``phase_shift`` a finite number; the other fields finite non-negative
    numbers.  A ``case`` key (a study row's index) is ignored.

    Raises:
        ValueError: an unknown field or a bad value (one line naming it).
    """
    if not isinstance(changes, dict):
        raise ValueError(f"reset option 'case' must be a dict of perturbation fields, got {changes!r}")
    unknown = set(changes) - set(case) - {"case"}
    if unknown:
        raise ValueError(f"unknown case field(s) {sorted(unknown)}; the fields are {sorted(case)}")
    out = dict(case)
    for key, v in changes.items():
        if key != "case":
            out[key] = _checked_field(key, v, case[key])
    return out


def _checked_field(key: str, v, like):
    """One field of :func:`override_case`: ``v`` converted like ``like`` (the field's current value), or ValueError."""
    if isinstance(like, (np.ndarray, list, tuple)):
        n = np.size(like)
        try:
            a = np.array(v, dtype=float).reshape(n)
        except (TypeError, ValueError):
            raise ValueError(f"case {key} must be {n} numbers, got {v!r}") from None
        positive = key == "mass_scale"
        if not (np.all(np.isfinite(a)) and (not positive or np.all(a > 0))):
            raise ValueError(f"case {key} must be finite{' and positive' if positive else ''}, got {a.tolist()}")
        return a
    if key == "noise_seed":
        if isinstance(v, bool) or not (isinstance(v, (int, np.integer)) and v >= 0):
            raise ValueError(f"case noise_seed must be a non-negative integer, got {v!r}")
        return int(v)
    signed = key == "phase_shift"
    if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v)) or (not signed and v < 0):
        raise ValueError(f"case {key} must be a finite{'' if signed else ' non-negative'} number, got {v!r}")
    return float(v)

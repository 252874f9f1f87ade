"""The one rollout engine: model variants, initial states, stepping, failures, Trajectory assembly.

Units: s, m, rad, N, N·m, kg·m²/s (see :mod:`aerobat_mj.params`).

Every simulation of the package runs through this module:

* :func:`aerobat_mj.sim.simulate` on the native backend is a batch of one of
  :func:`run_native`, the same function that
  ``aerobat_mj.batch.simulate_batch`` runs natively, so a member of the batch
  equals its single run bit for bit by construction.  Exact or PD is a choice
  of model variant (:func:`native_variant`): the gait plugin's exact λ, or its
  servo law (PD mode, :data:`NATIVE_PD_INTEGRATORS`);
* the Python reference loop (``simulate(backend="python")``, an arbitrary
  callable gait) and the controlled runs
  (:func:`aerobat_mj.control.simulate_controlled`, the controller called only
  at its control rate between engine steps) are one loop, :func:`run_python`;
* the Python PD batch (``simulate_batch(..., backend="python")``: per-member
  models, the numpy/numba air kernels, PD with Euler or RK4) steps
  ``mujoco.batch`` with the servo commands set from numpy, :func:`run_pd`;
* all of them take their model variants from here (:func:`native_variant`,
  :func:`prepare_model`, :func:`aero_base_model`), start from
  :func:`initial_state`, and assemble their records with the one
  :func:`make_trajectory` and the one :func:`meta_record`.

A failure is one :class:`Failure` (simulated time and one-line message): the
first non-finite state, a MuJoCo error or warning, or a violation of
:class:`DivergenceGuard`'s physical bounds.  ``simulate()`` raises it as
:class:`SimulationDiverged`; a batch reports it per member.
"""

from __future__ import annotations

import copy
import functools
import math
import time as _time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import mujoco
import mujoco.batch as _mjbatch
import mujoco.rollout
import numpy as np
from tqdm import tqdm

from . import aero as _aero
from . import native
from .constraint import (
    GAIT_STATE_SIZE,
    gait_state,
    inert_actuators,
    pd_command,
    pd_gains,
    set_pd_gains,
)
from .gait import (
    JOINT_ORDER,
    ClosedLoopTarget,
    FlappingGait,
    GaitPopulation,
    PerchingGait,
    describe_gait,
    max_flap_rate,
)
from .model import (
    SERVO_STATE_OFFSET,
    AerobatIndex,
    aero_instance,
    flight_model_xml,
    gait_instance,
    load_aero_model,
    load_model,
)
from .momentum import spatial_momentum, zero_momentum_free_velocity
from .params import PAPER
from .trajectory import Trajectory, euler_zyx_continuous, quat_to_mat

__all__ = [
    "DEFAULT_TIMESTEP",
    "DEFAULT_INTEGRATOR",
    "DEFAULT_PD_TIMESTEP",
    "DEFAULT_PD_INTEGRATOR",
    "INTEGRATORS",
    "SimulationDiverged",
    "MAX_VALIDATED_TIMESTEP",
    "max_validated_timestep",
    "FLAP_RATE_PAPER",
    "WING_REACH",
    "SPEED_SAFETY",
    "GUARD_INTERVAL",
    "DivergenceGuard",
    "SimConfig",
    "Failure",
    "ExactRun",
    "EXACT_CHUNK_STEPS",
    "native_exact_model",
    "aero_base_model",
    "exact_variant",
    "prepare_model",
    "initial_state",
    "exact_initial_states",
    "check_finite",
    "run_exact",
    "Records",
    "run_python",
    "run_pd",
    "BatchResult",
    "BatchDiverged",
    "GaitStack",
    "make_trajectory",
    "trajectory_from_records",
    "meta_record",
    "divergence_hint",
    "describe_gait",
]

DEFAULT_TIMESTEP = 2e-4
"""Default step, s: RK4 at 0.2 ms is converged to ~1e-5 of the gait cost (docs/REPRODUCTION.md)."""
DEFAULT_INTEGRATOR = "RK4"
"""Default integrator of the exact constraint."""
DEFAULT_PD_TIMESTEP = 1e-4
"""Default step of PD mode, s: implicitfast is first order, and 0.2 ms leaves the 2-s gait
cost 15 % from its converged value (docs/BATCH.md)."""
DEFAULT_PD_INTEGRATOR = "implicitfast"
"""Default integrator of PD mode: the servo damping must be implicit (RK4 is unstable with it)."""

INTEGRATORS = {
    "RK4": mujoco.mjtIntegrator.mjINT_RK4,
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
}


class SimulationDiverged(RuntimeError):
    """The simulation produced NaN/inf, a MuJoCo warning, or a physically impossible speed
    (:class:`DivergenceGuard`); ``time`` is when (s)."""

    def __init__(self, message: str, time: float) -> None:
        super().__init__(message)
        self.time = time


MAX_VALIDATED_TIMESTEP: dict[tuple[str, str], float] = {
    ("exact", "RK4"): 1e-3,
    ("pd", "implicitfast"): 2e-4,
    ("pd", "implicit"): 2e-4,
}
"""The largest step, s, that the convergence studies validate, per (constraint, integrator).

* exact + RK4: 1 ms (``scripts/convergence.py``, docs/convergence.json,
  docs/REPRODUCTION.md §2: 0.9 mm position and 9e-4 quaternion error after
  0.5 s against a 25-µs reference; the largest step studied).
* pd + implicitfast: 0.2 ms (docs/BATCH.md §3 and §6: first order, the 2-s cost
  15 % from its dt → 0 limit and gait ranking ρ ≈ 0.91, "will do for a coarse
  first search"; 0.5 and 1 ms are "not usable").
* pd + implicit: 0.2 ms (docs/BATCH.md §3 and §6: ranking ρ ≈ 0.84 with the
  same best gait; nothing larger was validated).

Every other pair was either never studied (exact + euler/implicit/implicitfast)
or diverges at every step studied (pd + RK4, pd + euler: docs/BATCH.md §1), so
no step of it is validated.  :func:`simulate` refuses a step beyond the entry
unless called with ``allow_unvalidated_timestep=True``, which warns instead.
"""


def max_validated_timestep(constraint: str, integrator: str) -> float | None:
    """The largest validated step (s) of :data:`MAX_VALIDATED_TIMESTEP`, or None if no step is validated."""
    return MAX_VALIDATED_TIMESTEP.get((constraint, integrator))


# ----------------------------------------------------------------------------
# Divergence by physical bounds
# ----------------------------------------------------------------------------

def _flap_rate(gait) -> float:
    """Σ_j max|θ̇_j| of one wing, rad/s (:func:`aerobat_mj.gait.max_flap_rate`); 0 if unknown."""
    return max_flap_rate(gait)


FLAP_RATE_PAPER = _flap_rate(FlappingGait.paper())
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
"""Simulated time between two :class:`DivergenceGuard` checks in :func:`simulate`, s (every step when
the step is longer; always at the last sample).  A check costs ≈ 10–40 µs, 1–4 % of a 0.2-ms RK4
step with aero; a run that blows up does so over many steps, and the NaN check runs every step."""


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
        self.speed_limit = SPEED_SAFETY * WING_REACH * max(FLAP_RATE_PAPER, _flap_rate(gait))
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


@dataclass(frozen=True)
class SimConfig:
    """The settings of a run, validated (see :func:`simulate` for meanings)."""

    duration: float
    constraint: str
    aero: str | None
    wind: tuple
    timestep: float
    integrator: str
    n_strips: int
    aero_update: str
    bandwidth_hz: float
    timestep_validated: bool = True

    @staticmethod
    def make(duration, constraint, aero, wind, timestep, integrator, n_strips, aero_update,
             bandwidth_hz, allow_unvalidated_timestep: bool = False) -> SimConfig:
        """Validate the settings; a step beyond :data:`MAX_VALIDATED_TIMESTEP` raises ValueError
        unless ``allow_unvalidated_timestep`` (then a UserWarning)."""
        if not (isinstance(duration, (int, float)) and np.isfinite(duration) and duration > 0):
            raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
        if constraint not in ("exact", "pd"):
            raise ValueError(f"constraint must be 'exact' or 'pd', got {constraint!r}")
        if aero not in (None, "none", *_aero.AERO_MODELS):
            raise ValueError(f"aero must be one of {(*_aero.AERO_MODELS, None)}, got {aero!r}")
        aero = None if aero == "none" else aero
        w = np.asarray(wind, dtype=float)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise ValueError(f"wind must be 3 finite numbers (m/s, world frame), got {wind!r}")
        ts = (DEFAULT_TIMESTEP if constraint == "exact" else DEFAULT_PD_TIMESTEP) if timestep is None else timestep
        if not (np.isfinite(ts) and 0 < ts <= 0.01):
            raise ValueError(f"timestep must be in (0, 0.01] s, got {timestep!r}")
        integ = (DEFAULT_INTEGRATOR if constraint == "exact" else DEFAULT_PD_INTEGRATOR) \
            if integrator is None else integrator
        if integ not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {tuple(INTEGRATORS)}, got {integrator!r}")
        if aero_update not in ("stage", "step"):
            raise ValueError(f"aero_update must be 'stage' or 'step', got {aero_update!r}")
        n = _aero._check_strips(n_strips)
        if not (np.isfinite(bandwidth_hz) and bandwidth_hz > 0):
            raise ValueError(f"bandwidth_hz must be positive, got {bandwidth_hz!r}")
        validated = _check_validated_step(constraint, integ, float(ts), allow_unvalidated_timestep)
        return SimConfig(float(duration), constraint, aero, tuple(w.tolist()), float(ts), integ, n,
                         aero_update, float(bandwidth_hz), validated)


def _check_validated_step(constraint: str, integrator: str, ts: float, allow: bool) -> bool:
    """True if ``ts`` (s) is validated for (constraint, integrator); else raise, or warn if ``allow``."""
    limit = max_validated_timestep(constraint, integrator)
    if limit is not None and ts <= limit * (1.0 + 1e-9):
        return True
    known = ", ".join(f"{i} ≤ {v:g} s" for (c, i), v in MAX_VALIDATED_TIMESTEP.items() if c == constraint)
    if limit is None:
        what = (f"integrator {integrator!r} has no validated timestep with constraint {constraint!r} "
                f"(validated: {known}; see sim.MAX_VALIDATED_TIMESTEP)")
        fix = f"use one of those, or pass allow_unvalidated_timestep=True to run {ts:g} s anyway"
    else:
        what = (f"timestep {ts:g} s is beyond the largest validated for integrator {integrator!r} with "
                f"constraint {constraint!r}: {limit:g} s (see sim.MAX_VALIDATED_TIMESTEP)")
        fix = f"use timestep <= {limit:g}, or pass allow_unvalidated_timestep=True to run it anyway"
    if not allow:
        raise ValueError(f"{what}; {fix}")
    warnings.warn(f"{what}: the result is not checked against a converged run", UserWarning, stacklevel=4)
    return False




# ----------------------------------------------------------------------------
# Model variants
# ----------------------------------------------------------------------------

@functools.lru_cache(maxsize=16)
def native_exact_model(aero_model: str | None, n_strips: int) -> mujoco.MjModel:
    """The robot whose hinges the native constraint drives (``aerobat_flight.xml``), with the
    aerodynamics configured so (``aero_model=None``: no air); compiled once, callers copy it."""
    native.require()
    xml = flight_model_xml(air=False) if aero_model is None else \
        flight_model_xml(aero_model=aero_model, n_strips=n_strips)
    return mujoco.MjModel.from_xml_string(xml)



def divergence_hint(cfg: SimConfig) -> str:
    """The fix a divergence message names: a smaller (validated) step or a validated integrator."""
    limit = max_validated_timestep(cfg.constraint, cfg.integrator)
    if limit is not None:
        return f"try a smaller timestep (largest validated for {cfg.integrator}: {limit:g} s)"
    ok = [f"{i!r} (≤ {v:g} s)" for (c, i), v in MAX_VALIDATED_TIMESTEP.items() if c == cfg.constraint]
    return f"try integrator {' or '.join(ok)}, or a smaller timestep"



@functools.lru_cache(maxsize=8)
def aero_base_model(aero_model: str, n_strips: int) -> mujoco.MjModel:
    """The bundled robot with the plugin configured so (compiled once; callers copy it)."""
    return load_aero_model(aero_model=aero_model, n_strips=n_strips)


def prepare_model(base: mujoco.MjModel | None, cfg: SimConfig):
    """A private copy of the model set up for ``cfg``; returns (model, kp, kv, inertia)."""
    base = base if base is not None else load_model()
    m = inert_actuators(base) if cfg.constraint == "exact" else copy.copy(base)
    m.opt.timestep = cfg.timestep
    m.opt.integrator = INTEGRATORS[cfg.integrator]
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL)
    kp = kv = inertia = None
    if cfg.constraint == "pd":
        kp, kv, inertia = pd_gains(m, bandwidth_hz=cfg.bandwidth_hz)
        set_pd_gains(m, kp, kv)
    return m, kp, kv, inertia


def initial_state(model: mujoco.MjModel, gait, initial=None, t0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Initial (qpos, qvel).

    Args:
        gait: gives θ_c(t0), θ̇_c(t0) for the hinges.
        initial: ``"momentum"`` (default): torso upright at [0, 0, 1] m, hinges
            on the gait, and torso velocities chosen so that the system CoM is
            at rest and Π(0) = 0; ``"rest"``: the same pose with the torso at
            rest (Π(0) ≠ 0); or a mapping with ``qpos`` (15,) and ``qvel``
            (14,) taken as given.
    """
    ix = AerobatIndex(model)
    if initial is None:
        initial = "momentum"
    if isinstance(initial, dict):
        try:
            qpos = np.array(initial["qpos"], dtype=float)
            qvel = np.array(initial["qvel"], dtype=float)
        except KeyError as err:
            raise ValueError(f"initial state mapping needs 'qpos' and 'qvel', missing {err}") from None
        if qpos.shape != (model.nq,) or qvel.shape != (model.nv,):
            raise ValueError(f"initial qpos/qvel must have shapes ({model.nq},)/({model.nv},), "
                             f"got {qpos.shape}/{qvel.shape}")
        if not (np.all(np.isfinite(qpos)) and np.all(np.isfinite(qvel))):
            raise ValueError("initial qpos/qvel contain NaN or inf")
        qpos[3:7] /= np.linalg.norm(qpos[3:7])
        return qpos, qvel
    if initial not in ("momentum", "rest"):
        raise ValueError(f"initial must be 'momentum', 'rest' or a dict with qpos/qvel, got {initial!r}")
    th, thd, _ = gait(t0)
    qpos = model.qpos0.copy()
    qpos[0:3] = [0.0, 0.0, 1.0]
    qpos[3:7] = [1.0, 0.0, 0.0, 0.0]
    ix.set_joints(qpos, th)
    qvel = np.zeros(model.nv)
    ix.set_joint_rates(qvel, thd)
    if initial == "momentum":
        d = mujoco.MjData(model)
        d.qpos[:] = qpos
        mujoco.mj_fwdPosition(model, d)
        qvel[ix.free_dof] = zero_momentum_free_velocity(model, d, thd, ix)
    return qpos, qvel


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



# ----------------------------------------------------------------------------
# Failures, model variants, initial states
# ----------------------------------------------------------------------------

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


@functools.lru_cache(maxsize=16)
def native_servo_model(aero_model: str | None, n_strips: int, bandwidth_hz: float) -> mujoco.MjModel:
    """The flight model whose gait plugin runs its servo law: PD mode natively.  The gains are
    :func:`aerobat_mj.constraint.pd_gains` at ``bandwidth_hz`` (Hz) of the same robot, the gains
    ``simulate(constraint="pd")`` sets on the bundled servos; compiled once, callers copy it."""
    native.require()
    kp, kv, inertia = pd_gains(native_exact_model(aero_model, n_strips), bandwidth_hz=bandwidth_hz)
    air = {} if aero_model is None else {"aero_model": aero_model, "n_strips": n_strips}
    xml = flight_model_xml(air=aero_model is not None, law="servo", servo_kp=kp, servo_kv=kv,
                           servo_inertia=inertia, **air)
    return mujoco.MjModel.from_xml_string(xml)


NATIVE_PD_INTEGRATORS = ("implicitfast", "implicit")
"""The integrators of native PD mode: one stage per step, so the servo law's command (the gait at
t + h/2) is exactly the Python loop's zero-order hold at mid-step, and the air evaluated at the
stage is the air held over the step (``aero_update`` "stage" and "step" coincide); the servos'
damping, as joint damping, is implicit in both as a position actuator's kv is.  PD mode is
validated only for these two (:data:`MAX_VALIDATED_TIMESTEP`)."""


def native_variant(cfg: SimConfig) -> mujoco.MjModel:
    """A private copy of the native flight model for ``cfg``: the exact constraint
    (``cfg.constraint == "exact"``) or the servo law (``"pd"``), with the aero plugin unless
    ``cfg.aero`` is None, and ``cfg``'s timestep (s) and integrator."""
    if cfg.constraint == "pd":
        m = copy.copy(native_servo_model(cfg.aero, cfg.n_strips, float(cfg.bandwidth_hz)))
    else:
        m = copy.copy(native_exact_model(cfg.aero, cfg.n_strips))
    m.opt.timestep = cfg.timestep
    m.opt.integrator = INTEGRATORS[cfg.integrator]
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    return m


exact_variant = native_variant  # its historical name


_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


def plugin_state_offset(m: mujoco.MjModel) -> int:
    """Where ``plugin_state`` starts in a full physics state of ``m`` (after time, qpos, qvel, act
    and history)."""
    S = mujoco.mjtState
    return int(mujoco.mj_stateSize(m, S.mjSTATE_TIME | S.mjSTATE_QPOS | S.mjSTATE_QVEL | S.mjSTATE_ACT
                                   | S.mjSTATE_HISTORY))


def exact_initial_states(m: mujoco.MjModel, gaits: Sequence, winds: np.ndarray, inits: Sequence,
                         aero: bool) -> np.ndarray:
    """(nsim, nstate) full physics states of the flight model ``m``: member k's initial qpos/qvel
    (:func:`initial_state`), its gait as the constraint plugin's state and (``aero``) its wind
    (m/s) as the aero plugin's."""
    d = mujoco.MjData(m)
    gadr = m.plugin_stateadr[gait_instance(m)]
    aadr = m.plugin_stateadr[aero_instance(m)] if aero else None
    x0 = np.empty((len(gaits), mujoco.mj_stateSize(m, _FULL)))
    cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}  # members sharing a gait and start
    for k, g in enumerate(gaits):
        st = gait_state(g)
        if st is None:
            raise ValueError(f"gait {k} ({type(g).__name__}) is not a FlappingGait, PerchingGait or "
                             "ClosedLoopTarget, which the native constraint cannot express; use "
                             "simulate(..., backend='python')")
        mujoco.mj_resetData(m, d)
        d.plugin_state[gadr:gadr + GAIT_STATE_SIZE] = st
        if aadr is not None:
            d.plugin_state[aadr:aadr + 3] = winds[k]
        key = (id(g), id(inits[k]))
        if key not in cache:
            cache[key] = initial_state(m, g, inits[k])
        d.qpos[:], d.qvel[:] = cache[key]
        mujoco.mj_getState(m, d, x0[k], _FULL)
    return x0


# ----------------------------------------------------------------------------
# Trajectory and metadata: one assembly
# ----------------------------------------------------------------------------

def make_trajectory(ix: AerobatIndex, time: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, target: np.ndarray,
                    angmom: np.ndarray, com: np.ndarray, comv: np.ndarray, torque: np.ndarray,
                    aero_force: np.ndarray, aero_torque: np.ndarray, meta: dict) -> Trajectory:
    """The one :class:`Trajectory` assembly from recorded samples (N rows each): time (s), qpos,
    qvel, joint targets (rad), Π (kg·m²/s), CoM position (m) and velocity (m/s), joint torques
    (N·m) and the wing forces (N) and moments (N·m), (N, 2, 3).  The joint angles, rates, body
    rates and continuous ZYX Euler angles are derived here."""
    return Trajectory(
        time=time, qpos=qpos, qvel=qvel, joints=ix.joints(qpos), joint_rates=ix.joint_rates(qvel),
        target=target, omega_body=qvel[:, ix.free_dof][:, 3:6].copy(),
        euler=euler_zyx_continuous(quat_to_mat(qpos[:, 3:7])), angular_momentum=angmom, com_pos=com,
        com_vel=comv, torque=torque, aero_force=aero_force, aero_torque=aero_torque, meta=meta)


def _sensor_slices(m: mujoco.MjModel) -> dict[str, slice]:
    return {m.sensor(i).name: slice(int(m.sensor_adr[i]), int(m.sensor_adr[i] + m.sensor_dim[i]))
            for i in range(m.nsensor)}


def trajectory_from_records(m: mujoco.MjModel, state: np.ndarray, sens: np.ndarray, gait, meta: dict,
                            ix: AerobatIndex | None = None) -> Trajectory:
    """A :class:`Trajectory` from the engine's outputs of the flight model: ``state`` (N, nstate)
    full physics states and ``sens`` (N, nsensordata) the sensors at each of them (Π, CoM, λ and,
    with air, the wing wrenches)."""
    ix = ix if ix is not None else AerobatIndex(m)
    n, nq, nv = state.shape[0], m.nq, m.nv
    sl = _sensor_slices(m)
    qp, qv = state[:, 1:1 + nq].copy(), state[:, 1 + nq:1 + nq + nv].copy()
    tt = state[:, 0].copy()
    if "wing_wrench" in sl:
        w = sens[:, sl["wing_wrench"]].reshape(n, 2, 6)
        af, at = w[:, :, 0:3].copy(), w[:, :, 3:6].copy()
    else:
        af = at = np.zeros((n, 2, 3))
    if f"lambda_{JOINT_ORDER[0]}" in sl:
        torque = np.column_stack([sens[:, sl[f"lambda_{j}"]][:, 0] for j in JOINT_ORDER])
    else:  # the servo law: its sensors hold kp·(u − θ); the damping −kv·θ̇ is the hinges' joint damping
        kv = m.dof_damping[ix.dof_adr]
        torque = np.column_stack([sens[:, sl[f"servo_{j}"]][:, 0] for j in JOINT_ORDER]) - kv * ix.joint_rates(qv)
    return make_trajectory(ix, tt, qp, qv, np.asarray(gait(tt)[0]), sens[:, sl["angular_momentum"]].copy(),
                           sens[:, sl["com_pos"]].copy(), sens[:, sl["com_vel"]].copy(), torque, af, at, meta)


def meta_record(gait, cfg: SimConfig, initial, wall0: float, *, duration: float | None = None,
                wind=None, **extra) -> dict:
    """The one metadata record of a run (``Trajectory.meta``): the gait, the settings of ``cfg``
    (``duration`` s and ``wind`` m/s override a batch member's own), the initial state's kind, the
    wall time since ``wall0`` (s, ``time.perf_counter``) and MuJoCo's version; ``extra`` is added."""
    meta = {
        "gait": describe_gait(gait),
        "duration": cfg.duration if duration is None else float(duration),
        "constraint": cfg.constraint,
        "aero": cfg.aero,
        "wind": list(cfg.wind) if wind is None else np.asarray(wind, dtype=float).tolist(),
        "timestep": cfg.timestep,
        "integrator": cfg.integrator,
        "n_strips": cfg.n_strips,
        "aero_update": cfg.aero_update,
        "initial": initial if isinstance(initial, str) or initial is None else "given",
        "wall_time_s": _time.perf_counter() - wall0,
        "mujoco": mujoco.__version__,
        "timestep_validated": cfg.timestep_validated,
    }
    meta.update(extra)
    return meta


# ----------------------------------------------------------------------------
# The native exact engine: one rollout for every member
# ----------------------------------------------------------------------------

EXACT_CHUNK_STEPS = 500
"""The fewest steps per rollout call of the native engine in a batch (its historical fixed chunk)."""

CHUNK_BYTES = 32 * 2**20
"""The per-sample output one rollout call of the native engine may hold (states and sensors of all
members), bytes: chunks are as long as this allows, at least :data:`EXACT_CHUNK_STEPS` steps; it
bounds the memory of a costs-mode batch and amortises the checks between chunks."""


@dataclass(eq=False)
class ExactRun:
    """What :func:`run_exact` recorded.

    Attributes:
        model: the flight model that ran.
        cfg: the settings (``cfg.duration`` is the longest member's).
        gaits, winds (nsim, 3) m/s, inits, durations (nsim,) s: the members.
        steps: (nsim,) each member's number of steps.
        state, sens: (nsim, n_steps + 1, ·) full physics states and their sensors (None in costs mode).
        good: (nsim,) samples per member that are valid (cut at a failure).
        failures: member → :class:`Failure`.
        costs: (nsim,) Σ_{i≥1} zᵀQz (zeros without ``cost_weights``); user: Σ cost_fn, or None.
        guards: each member's :class:`DivergenceGuard` (its peak ratios).
        wall0: ``time.perf_counter()`` at the start.
    """

    model: mujoco.MjModel
    cfg: SimConfig
    gaits: list
    winds: np.ndarray
    inits: list
    durations: np.ndarray
    steps: np.ndarray
    state: np.ndarray | None
    sens: np.ndarray | None
    good: np.ndarray
    failures: dict
    costs: np.ndarray
    user: np.ndarray | None
    guards: list
    wall0: float

    def trajectory(self, k: int, **extra) -> Trajectory:
        """Member k's :class:`Trajectory` (to its last valid sample), with ``extra`` in its meta."""
        n = int(min(self.good[k], self.steps[k] + 1))
        g = self.guards[k]
        pd = self.cfg.constraint == "pd"
        meta = meta_record(self.gaits[k], self.cfg, self.inits[k], self.wall0, duration=self.durations[k],
                           wind=self.winds[k], backend="native",
                           aero_backend="plugin" if self.cfg.aero else "none",
                           constraint_backend="servo plugin" if pd else "plugin")
        if pd:  # the servo gains: kp from the plugin state, kv the hinges' joint damping
            adr = int(self.model.plugin_stateadr[gait_instance(self.model)]) + SERVO_STATE_OFFSET
            kp = self.state[k, 0, plugin_state_offset(self.model) + adr:][:8]
            meta["pd"] = {"bandwidth_hz": self.cfg.bandwidth_hz, "kp": kp.tolist(),
                          "kv": self.model.dof_damping[AerobatIndex(self.model).dof_adr].tolist()}
        if g is not None:
            meta["divergence_guard"] = {"speed_limit_m_s": g.speed_limit, "peak_ratios": dict(g.peaks)}
        if k in self.failures:
            meta["failed"] = {"time": self.failures[k].time, "message": self.failures[k].message}
        meta.update(extra)
        return trajectory_from_records(self.model, self.state[k, :n], self.sens[k, :n], self.gaits[k], meta)


def run_native(cfg: SimConfig, gaits: Sequence, durations, winds, inits: Sequence, *, nthread: int = 0,
              keep: bool = True, cost_weights=None, cost_fn: Callable | None = None,
              progress: Callable[[int, float], None] | None = None, chunk_steps: int | None = None,
              hint: str = "") -> ExactRun:
    """Run every member natively: ``mujoco.rollout`` of the flight model (:func:`native_variant`:
    the exact constraint, or for ``cfg.constraint == "pd"`` the gait plugin's servo law), whose
    per-member gait and wind are plugin state; no Python inside a chunk of steps.

    Sample i of a member is its state before step i and the sensors of that state (the rollout's
    first forward of the step); the last sample's sensors take one ``mj_forward``.  Between chunks
    every member's new samples are checked (non-finite state every sample,
    :class:`DivergenceGuard` every :data:`GUARD_INTERVAL` and at its last sample) and costed:
    Σ zᵀQz, z = [Π; v_z] with Q = ``cost_weights`` (if given), and Σ ``cost_fn(time, qpos, qvel,
    angmom)`` over samples 1 .. steps of the live members.  A failed member is no longer costed
    or checked; the run ends early when every member has failed.

    Args:
        cfg: the validated settings; gaits: expressible gaits; durations (nsim,) s; winds (nsim, 3)
            m/s; inits: one initial-state choice per member.
        nthread: rollout threads (0: the calling thread).
        keep: record every state and its sensors (else costs only).
        progress: called with (steps done, steps in the chunk) after each chunk.
        chunk_steps: steps per rollout call (results do not depend on it); default: as many as
            :data:`CHUNK_BYTES` allows, at least :data:`EXACT_CHUNK_STEPS`.
        hint: the fix appended to failure messages.
    """
    wall0 = _time.perf_counter()
    if cfg.constraint == "pd" and cfg.integrator not in NATIVE_PD_INTEGRATORS:
        raise ValueError(f"native PD mode runs {NATIVE_PD_INTEGRATORS}, not {cfg.integrator!r}: "
                         "use the Python path (backend='python') for it")
    m = native_variant(cfg)
    gl = list(gaits)
    nsim = len(gl)
    winds = np.asarray(winds, dtype=float).reshape(nsim, 3)
    durations = np.asarray(durations, dtype=float).reshape(nsim)
    x0 = exact_initial_states(m, gl, winds, inits, cfg.aero is not None)
    ix = AerobatIndex(m)
    dt = cfg.timestep
    steps = np.rint(durations / dt).astype(int)
    n_steps = int(steps.max())
    N = n_steps + 1
    nq, nv = m.nq, m.nv
    nstate = x0.shape[1]
    sl = _sensor_slices(m)
    am, cp, cv = sl["angular_momentum"], sl["com_pos"], sl["com_vel"]
    lin = 1 + nq + ix.free_dof.start  # the free joint's linear velocity in the state
    every = max(1, int(round(GUARD_INTERVAL / dt)))
    gravity = float(np.linalg.norm(m.opt.gravity))
    Q = None if cost_weights is None else np.asarray(cost_weights, dtype=float)
    state = np.empty((nsim, N, nstate)) if keep else None
    sens = np.empty((nsim, N, m.nsensordata)) if keep else None
    costs = np.zeros(nsim)
    user = np.zeros(nsim) if cost_fn is not None else None
    failures: dict[int, Failure] = {}
    good = steps + 1
    guards: list[DivergenceGuard | None] = [None] * nsim
    last_t = np.zeros(nsim)

    def scan(block: np.ndarray, bsens: np.ndarray, first: int) -> None:
        k = block.shape[1]
        # per sample: a finite state whose time advanced (mujoco.rollout ends a member at an unstable
        # step, e.g. a huge qacc, and repeats its last state: the first sample whose time does not advance)
        fin_all = np.isfinite(block[:, :, :1 + nq + nv]).all(axis=2)  # time, qpos, qvel (the rest is constant)
        tt_all = block[:, :, 0]
        prev_all = np.concatenate([(last_t if first > 0 else np.full(nsim, -np.inf))[:, None], tt_all[:, :-1]],
                                  axis=1)
        adv_all = tt_all > prev_all
        for j in range(nsim):
            n_in = min(k, int(steps[j]) - first + 1)  # this block's samples within member j's run
            if j in failures or n_in <= 0:
                continue
            S, E = block[j, :n_in], bsens[j, :n_in]
            fin = fin_all[j, :n_in]
            n_fin = n_in if fin.all() else int(np.argmin(fin))
            adv = adv_all[j, :n_fin]
            n_run = n_fin if adv.all() else int(np.argmin(adv))
            stalled = n_run < n_fin
            n_fin = n_run
            if guards[j] is None:
                guards[j] = DivergenceGuard(gl[j], E[0, cp], E[0, cv], winds[j], gravity, t0=float(S[0, 0]),
                                            hint=hint)
            idx = first + np.arange(n_fin)
            ci = np.flatnonzero((idx % every == 0) | (idx == steps[j]))
            hit = guards[j].scan(S[ci, 0], S[ci, lin:lin + 3], E[ci, cp], E[ci, cv])
            if hit is not None:
                i = int(ci[hit[0]])
                failures[j] = Failure(float(S[i, 0]), hit[1])
                good[j] = first + i
            elif stalled:
                tb = float(S[n_fin - 1, 0] if n_fin > 0 else last_t[j]) + dt
                failures[j] = Failure(tb, f"simulation diverged at t = {tb:.6f} s (MuJoCo stopped the run: an "
                                          f"unstable step, NaN/inf or huge acceleration); {hint}")
                good[j] = first + n_fin
            elif n_fin < n_in:
                tb = float(S[n_fin, 0])
                if not math.isfinite(tb):
                    tb = float(S[n_fin - 1, 0] if n_fin > 0 else last_t[j]) + dt
                failures[j] = Failure(tb, f"simulation diverged at t = {tb:.6f} s (NaN/inf state); {hint}")
                good[j] = first + n_fin
            else:
                last_t[j] = S[n_in - 1, 0]
        if Q is None and cost_fn is None:
            return
        idx = first + np.arange(k)
        live = np.array([j not in failures for j in range(nsim)])
        use = (idx[None, :] >= 1) & (idx[None, :] <= steps[:, None]) & live[:, None]
        if Q is not None:
            z = np.concatenate([bsens[:, :, am], block[:, :, 1 + nq + 2:1 + nq + 3]], axis=2)
            costs[:] += np.where(use, (z * z * Q).sum(axis=2), 0.0).sum(axis=1)
        if cost_fn is not None:
            for i in range(k):
                if not use[:, i].any():
                    continue
                val = np.asarray(cost_fn(block[:, i, 0], block[:, i, 1:1 + nq], block[:, i, 1 + nq:1 + nq + nv],
                                         bsens[:, i, am]), dtype=float)
                user[:] += np.where(use[:, i], val, 0.0)

    if chunk_steps is None:
        per_step = nsim * (nstate + m.nsensordata) * 8
        chunk_steps = max(EXACT_CHUNK_STEPS, CHUNK_BYTES // max(1, per_step))
    datas = [mujoco.MjData(m) for _ in range(max(1, nthread))]
    roll = mujoco.rollout.Rollout(nthread=nthread)
    cur = x0.copy()
    done = 0
    try:
        with np.errstate(invalid="ignore", over="ignore"):
            bufs: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # outputs reused across chunks
            while done < n_steps and len(failures) < nsim:
                k = min(chunk_steps, n_steps - done)
                # samples done .. done+k-1 are the states before each step (block), whose sensors are sd;
                # kept, they are the records themselves, and with one member (contiguous slices) the
                # rollout writes straight into them
                direct = keep and state[:, done + 1:done + k + 1].flags.c_contiguous \
                    and sens[:, done:done + k].flags.c_contiguous
                if direct:
                    st, sd = state[:, done + 1:done + k + 1], sens[:, done:done + k]
                else:
                    if k not in bufs:  # the checks read time, qpos and qvel only
                        bufs[k] = (np.empty((nsim, k, nstate)), np.empty((nsim, k, m.nsensordata)),
                                   None if keep else np.empty((nsim, k, 1 + nq + nv)))
                    st, sd, _ = bufs[k]
                roll.rollout(m, datas, cur, nstep=k, state=st, sensordata=sd)
                block = state[:, done:done + k] if keep else bufs[k][2]
                ncol = block.shape[2]
                block[:, 0] = cur[:, :ncol]
                if not direct:
                    block[:, 1:] = st[:, :-1, :ncol]
                    if keep:
                        sens[:, done:done + k] = sd
                scan(block, sd, done)
                cur = st[:, -1].copy()
                done += k
                if progress is not None:
                    progress(done, k)
            if done == n_steps:  # the last sample: its sensors need one forward
                d = datas[0]
                last = np.full((nsim, m.nsensordata), np.nan)
                for j in range(nsim):
                    if j not in failures:
                        mujoco.mj_setState(m, d, cur[j], _FULL)
                        mujoco.mj_forward(m, d)
                        last[j] = d.sensordata
                scan(cur[:, None], last[:, None], n_steps)
                if keep:
                    state[:, n_steps] = cur
                    sens[:, n_steps] = last
    finally:
        roll.close()
    return ExactRun(model=m, cfg=cfg, gaits=gl, winds=winds, inits=list(inits), durations=durations, steps=steps,
                    state=state, sens=sens, good=good, failures=failures, costs=costs, user=user, guards=guards,
                    wall0=wall0)


run_exact = run_native  # its historical name


# ----------------------------------------------------------------------------
# Batches: results, vectorised gaits, compiled samples
# ----------------------------------------------------------------------------

_STAGE_VEL = int(mujoco.mjtStage.mjSTAGE_VEL)
_STAGE_ACC = int(mujoco.mjtStage.mjSTAGE_ACC)


class BatchDiverged(RuntimeError):
    """Some members of a batch diverged (raised by :meth:`BatchResult.raise_if_failed`).

    Attributes:
        failed: member → simulated time of the failure, s.
        messages: member → reason.
    """

    def __init__(self, failed: dict[int, float], messages: dict[int, str]) -> None:
        self.failed = dict(failed)
        self.messages = dict(messages)
        shown = "; ".join(f"member {k} at t = {t:.6f} s: {messages.get(k, '')}"
                          for k, t in list(self.failed.items())[:5])
        more = f" (and {len(self.failed) - 5} more)" if len(self.failed) > 5 else ""
        super().__init__(f"{len(self.failed)} batch member(s) diverged: {shown}{more}")


@dataclass(eq=False)
class BatchResult(Sequence):
    """The outcome of :func:`simulate_batch`.

    It is a sequence of its primary output: the trajectories
    (``returns="trajectories"``) or the gait costs (``returns="costs"``), so
    ``list(result)`` and ``result[k]`` work as on a list and, in costs mode,
    ``np.asarray(result)`` is the cost vector.

    Attributes:
        returns: "trajectories" or "costs".
        trajectories: one :class:`Trajectory` per member (trajectories mode,
            else None); a failed member's stops at its last finite sample.
        costs: (nsim,) gait cost Σ_{i≥1} z_iᵀQz_i (``Trajectory.gait_cost``);
            ``failed_cost`` (default NaN) for failed members.
        user_costs: (nsim,) the sums of ``cost_fn`` over the samples, or None;
            ``failed_cost`` for failed members.
        failed: member → simulated time of its failure, s (the time of the
            first non-finite state, or the start of the step MuJoCo raised in;
            with the exact constraint also a :class:`aerobat_mj.engine.DivergenceGuard`
            violation: the engine's one :class:`aerobat_mj.engine.Failure` record).
        messages: member → reason of its failure.
        n_steps: steps of the longest member (its samples: n_steps + 1).
        wall_time_s: wall time of the whole batch, s.
        meta: the settings of the run.
    """

    returns: str
    trajectories: list[Trajectory] | None
    costs: np.ndarray
    user_costs: np.ndarray | None
    failed: dict[int, float] = field(default_factory=dict)
    messages: dict[int, str] = field(default_factory=dict)
    n_steps: int = 0
    wall_time_s: float = 0.0
    meta: dict = field(default_factory=dict)

    @property
    def _values(self):
        return self.trajectories if self.returns == "trajectories" else self.costs

    def __len__(self) -> int:
        return len(self.costs)

    def __getitem__(self, k):
        return self._values[k]

    def __iter__(self) -> Iterator:
        return iter(self._values)

    def __array__(self, dtype=None, copy=None):
        if self.returns != "costs":
            raise TypeError("a trajectories BatchResult is not an array; use result.costs")
        return np.asarray(self.costs, dtype=dtype)

    @property
    def ok(self) -> np.ndarray:
        """(nsim,) bool: members that ran to the end."""
        mask = np.ones(len(self.costs), dtype=bool)
        mask[list(self.failed)] = False
        return mask

    def raise_if_failed(self) -> None:
        """Raise :class:`BatchDiverged` if any member failed."""
        if self.failed:
            raise BatchDiverged(self.failed, self.messages)


def _unwrap(gait):
    # In PD mode simulate() commands gait(t), which for a ClosedLoopTarget is its reference.
    return gait.reference if isinstance(gait, ClosedLoopTarget) else gait


class GaitStack:
    """n gaits evaluated together: ``stack(t) -> (θ, θ̇, θ̈)``, each (n, 8), paper order.

    When every gait is a :class:`~aerobat_mj.gait.FlappingGait` or
    :class:`~aerobat_mj.gait.PerchingGait` (possibly wrapped in a
    :class:`~aerobat_mj.constraint.ClosedLoopTarget`, which PD mode commands as
    its reference), their parameters are stacked and evaluated with the same
    floating-point operations as each gait's own ``gait(float(t))``, so the
    results are bit-identical to it; otherwise each gait is called in turn.

    Args:
        gaits: the gaits, ``gait(t) -> (θ, θ̇, θ̈)`` with t in s and (8,) outputs
            in rad, rad/s, rad/s².
    """

    def __init__(self, gaits: Sequence) -> None:
        self.gaits = list(gaits)
        self.n = len(self.gaits)
        plain = [_unwrap(g) for g in self.gaits]
        self.vectorised = self.n > 0 and all(isinstance(g, (FlappingGait, PerchingGait)) for g in plain)
        self._population = GaitPopulation(plain) if self.vectorised else None

    def __len__(self) -> int:
        return self.n

    def __call__(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Targets at per-gait times ``t`` ((n,) or scalar, s); each output (n, 8)."""
        tt = np.asarray(t, dtype=float)
        if tt.shape != (self.n,):
            tt = np.broadcast_to(tt, (self.n,))
        if self._population is None:
            return self._loop(tt)
        return self._population(tt)

    def _loop(self, tt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        out = np.empty((3, self.n, 8))
        for k, g in enumerate(self.gaits):
            res = g(float(tt[k]))
            try:
                out[:, k] = res
            except (ValueError, TypeError):
                raise ValueError(f"gait {k} must return (θ, θ̇, θ̈), each of shape (8,); got "
                                 f"{[np.shape(x) for x in res] if isinstance(res, tuple) else type(res)}") from None
        return out[0], out[1], out[2]


def _sample_numpy(cinert, cvel, qpos, qvel, tree, Q, add, live, costs, h, bad) -> None:
    """One sample, in place: h = [Π (3), p (3), mass] (nsim, 7); for the ``live`` members
    costs += zᵀQz if ``add``, and bad = non-finite state (False elsewhere)."""
    h[:, 0:6] = spatial_momentum(cinert, cvel, tree)
    h[:, 6] = cinert[:, tree, 9].sum(axis=1)
    bad[:] = ~np.isfinite(qpos.sum(axis=1) + qvel.sum(axis=1)) & live
    if add:
        pi, vz = h[:, 0:3], qvel[:, 2]
        costs += np.where(live & ~bad, (pi * pi) @ Q[0:3] + Q[3] * (vz * vz), 0.0)


_SAMPLE_KERNEL = None
_SAMPLE_TRIED = False


def _sample_kernel():
    """:func:`_sample_numpy` compiled with numba (one pass per member), or None without numba."""
    global _SAMPLE_KERNEL, _SAMPLE_TRIED
    if _SAMPLE_TRIED:
        return _SAMPLE_KERNEL
    _SAMPLE_TRIED = True
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is installed with the package's test deps
        return None

    @numba.njit(cache=True)
    def sample(cinert, cvel, qpos, qvel, tree, Q, add, live, costs, h, bad):  # pragma: no cover - compiled
        for s in range(qpos.shape[0]):
            bad[s] = False
            if not live[s]:
                continue
            acc = 0.0
            for j in range(qpos.shape[1]):
                acc += qpos[s, j]
            for j in range(qvel.shape[1]):
                acc += qvel[s, j]
            if not np.isfinite(acc):
                bad[s] = True
                continue
            h0 = h1 = h2 = h3 = h4 = h5 = mass = 0.0
            for b in tree:
                c = cinert[s, b]
                v = cvel[s, b]
                # mju_mulInertVec
                h0 += c[0] * v[0] + c[3] * v[1] + c[4] * v[2] - c[8] * v[4] + c[7] * v[5]
                h1 += c[3] * v[0] + c[1] * v[1] + c[5] * v[2] + c[8] * v[3] - c[6] * v[5]
                h2 += c[4] * v[0] + c[5] * v[1] + c[2] * v[2] - c[7] * v[3] + c[6] * v[4]
                h3 += c[8] * v[1] - c[7] * v[2] + c[9] * v[3]
                h4 += c[6] * v[2] - c[8] * v[0] + c[9] * v[4]
                h5 += c[7] * v[0] - c[6] * v[1] + c[9] * v[5]
                mass += c[9]
            h[s, 0] = h0
            h[s, 1] = h1
            h[s, 2] = h2
            h[s, 3] = h3
            h[s, 4] = h4
            h[s, 5] = h5
            h[s, 6] = mass
            if add:
                vz = qvel[s, 2]
                costs[s] += Q[0] * h0 * h0 + Q[1] * h1 * h1 + Q[2] * h2 * h2 + Q[3] * vz * vz

    _SAMPLE_KERNEL = sample
    return sample


# ----------------------------------------------------------------------------
# The numba aero path
# ----------------------------------------------------------------------------

_BATCH_KERNEL = None


def _numba_batch_kernel():
    """The compiled per-member loop over :mod:`aerobat_mj.aero`'s wing kernel (compiled on first use)."""
    global _BATCH_KERNEL
    if _BATCH_KERNEL is None:
        inner = _aero._fast_kernel()
        if inner is None:  # pragma: no cover - numba is a declared dependency
            raise ValueError("aero_kernel='numba' needs numba, which is not installed")
        import numba

        # not cached on disk: the cache would not notice a change to aero.py's kernel
        @numba.njit(cache=False)
        def run(sims, xmat, xpos, xipos, cvel, scom, ids, root, wind, r, c, q, paper, xfrc, fout, tout):
            for j in range(sims.shape[0]):
                s = sims[j]
                inner(xmat[s], xpos[s], xipos[s], cvel[s], scom[s], ids, root, wind[s], r, c, q, paper,
                      xfrc[s], fout[s], tout[s])

        _BATCH_KERNEL = run
    return _BATCH_KERNEL


class _Recorder:
    """Per-sample arrays of every member, laid out (nsim, N, …) so that each member's are contiguous."""

    def __init__(self, nsim: int, N: int, nq: int, nv: int) -> None:
        self.time = np.zeros((nsim, N))
        self.qpos = np.zeros((nsim, N, nq))
        self.qvel = np.zeros((nsim, N, nv))
        self.target = np.zeros((nsim, N, 8))
        self.angmom = np.zeros((nsim, N, 3))
        self.com = np.zeros((nsim, N, 3))
        self.comv = np.zeros((nsim, N, 3))
        self.torque = np.zeros((nsim, N, 8))
        self.af = np.zeros((nsim, N, 2, 3))
        self.at = np.zeros((nsim, N, 2, 3))

    def trajectory(self, k: int, n: int, ix: AerobatIndex, meta: dict) -> Trajectory:
        """Member k's first n samples as a :class:`Trajectory` (views of the arrays where possible)."""
        return make_trajectory(ix, self.time[k, :n], self.qpos[k, :n], self.qvel[k, :n], self.target[k, :n],
                               self.angmom[k, :n], self.com[k, :n], self.comv[k, :n], self.torque[k, :n],
                               self.af[k, :n], self.at[k, :n], meta)


# ----------------------------------------------------------------------------
# The PD engine: mujoco.batch, servo commands from Python every step
# ----------------------------------------------------------------------------

def run_pd(cfg: SimConfig, gl: list, durations: np.ndarray, winds: np.ndarray, mlist: list, inits: list, *,
           nthread: int, returns: str, cost_fn, cost_weights: np.ndarray, aero_kernel: str, failed_cost: float,
           persistent: bool, progress, plugin_air: bool) -> BatchResult:
    """PD mode for every member on :class:`mujoco.batch.Batch` (the arguments validated by
    :func:`aerobat_mj.batch.simulate_batch`, whose docstring gives the scheme): the gaits and the
    servo commands evaluated in numpy once per step for all members, the air either held over each
    step from the compiled kernel (``plugin_air`` False) or inside the aero plugin at every stage."""
    nsim = len(gl)
    nth = nthread
    Q = cost_weights
    # -- models, gains, initial states ------------------------------------
    prepared: dict[int, tuple] = {}
    for mk in mlist:
        if id(mk) not in prepared:
            base = aero_base_model(cfg.aero, cfg.n_strips) if (mk is None and plugin_air) else mk
            prepared[id(mk)] = prepare_model(base, cfg)
    members = [prepared[id(mk)] for mk in mlist]
    m0 = members[0][0]
    ix = AerobatIndex(m0)
    kp = np.array([p[1] for p in members])
    kv = np.array([p[2] for p in members])
    inertia = np.array([p[3] for p in members])
    q0 = np.empty((nsim, m0.nq))
    v0 = np.empty((nsim, m0.nv))
    cache: dict[tuple, tuple] = {}
    for k in range(nsim):
        key = (id(members[k][0]), id(gl[k]), id(inits[k]))
        if key not in cache:
            cache[key] = initial_state(members[k][0], gl[k], inits[k])
        q0[k], v0[k] = cache[key]

    batch = _mjbatch.Batch(m0, nsim, nth, persistent=persistent)
    if len(prepared) > 1:
        batch.set_models([p[0] for p in members])
    qpos, qvel, ctrl, tim = (batch.bind(n) for n in ("qpos", "qvel", "ctrl", "time"))
    xfrc = batch.bind("xfrc_applied")
    xmat, xpos, xipos, cvel, scom, cinert = (batch.bind(n) for n in
                                             ("xmat", "xpos", "xipos", "cvel", "subtree_com", "cinert"))
    act_force = batch.bind("actuator_force")
    qpos[:] = q0
    qvel[:] = v0
    tim[:] = 0.0
    ctrl[:] = 0.0
    xfrc[:] = 0.0
    if plugin_air:  # the plugin's per-simulation state is its wind
        adr = int(m0.plugin_stateadr[aero_instance(m0)])
        batch.bind("plugin_state")[:, adr:adr + 3] = winds
    batch.forward(stage=_STAGE_VEL)

    # -- per-step machinery -------------------------------------------------
    dt = cfg.timestep
    end_step = np.rint(durations / dt).astype(np.int64)  # each member's number of steps
    n_steps = int(end_step.max())
    stack = GaitStack(gl)
    act = ix.actuator_id
    act_all = bool(np.array_equal(act, np.arange(m0.nu)))
    torso = ix.body["torso"]
    tree_ids = np.flatnonzero(m0.body_rootid == torso).astype(np.int64)
    sample = _sample_kernel() or _sample_numpy
    h = np.zeros((nsim, 7))
    bad = np.zeros(nsim, dtype=bool)
    hook = (_aero.AeroForce(m0, wind=winds[0], aero_model=cfg.aero, n_strips=cfg.n_strips, fast=False)
            if cfg.aero else None)
    wind_arg = None if np.all(winds == winds[0]) else winds
    wing_ids = hook.body_ids if hook is not None else None
    nb_kernel = _numba_batch_kernel() if (hook is not None and aero_kernel == "numba") else None
    # stage mode: the plugin applies the air inside every stage; the kernel only records what it applies
    scratch = np.zeros_like(np.asarray(xfrc)) if plugin_air else xfrc
    need_aero = hook is not None and (not plugin_air or returns == "trajectories")
    paper = cfg.aero == "paper"
    f_now = np.zeros((nsim, 2, 3))
    t_now = np.zeros((nsim, 2, 3))
    ro = [a.view() for a in (tim, qpos, qvel)]
    for a in ro:
        a.flags.writeable = False
    rec = _Recorder(nsim, n_steps + 1, m0.nq, m0.nv) if returns == "trajectories" else None
    costs = np.zeros(nsim)
    user = np.zeros(nsim) if cost_fn is not None else None
    live = np.ones(nsim, dtype=bool)       # neither failed nor finished
    live_ids = np.arange(nsim, dtype=np.int64)
    n_good = end_step + 1                  # samples per member (cut short on failure)
    failed: dict[int, float] = {}
    messages: dict[int, str] = {}

    def fail(k: int, t: float, why: str, good: int) -> None:
        live[k] = False
        failed[k] = float(t)
        messages[k] = why
        n_good[k] = good

    def run(call, mask: np.ndarray, i: int, stage: int) -> None:
        """batch.step / batch.forward on the members in mask; MuJoCo errors fail only their members."""
        ids = None if mask.all() else np.flatnonzero(mask).astype(np.int32)
        try:
            call(ids, stage=stage)
        except _mjbatch.SimulationError as err:
            for k in np.asarray(err.ids).tolist():
                # these members kept the state they had before the call
                fail(int(k), tim[k], f"MuJoCo error: {batch.error(int(k)) or err}", i)

    bar = None
    if progress is True:
        bar = tqdm(total=n_steps, desc=f"simulate_batch ({nsim})", unit="step", mininterval=0.5)
    report = progress if callable(progress) and not isinstance(progress, bool) else None

    wall0 = _time.perf_counter()
    try:
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            for i in range(n_steps + 1):
                # (1) servo command at mid-step, (2) aero from the current position/velocity stages
                th, thd, thdd = stack(tim + 0.5 * dt)
                cmd = pd_command(th, thd, thdd, kp, kv, inertia)
                if act_all:
                    ctrl[:] = cmd
                else:
                    ctrl[:, act] = cmd
                if need_aero:
                    if nb_kernel is not None:
                        nb_kernel(live_ids, xmat, xpos, xipos, cvel, scom, hook._ids32, hook.root, winds,
                                  hook.r, hook.c, hook.q, paper, scratch, f_now, t_now)
                    else:
                        f_now, t_now, xf = hook.wrench_from_fields(xmat, xpos, xipos, cvel, scom, wind_arg)
                        if not plugin_air:
                            xfrc[:, wing_ids] = xf
                # the sample at t_i: Π, p, mass, the gait cost and the finiteness check (live members)
                sample(cinert, cvel, qpos, qvel, tree_ids, Q, i > 0, live, costs, h, bad)
                if bad.any():
                    for k in np.flatnonzero(bad).tolist():
                        fail(k, tim[k], "NaN/inf state (try a smaller timestep or a gait closer to the paper's)",
                             i)
                    if not live.any():
                        break
                pi = h[:, 0:3]
                if user is not None:
                    pi_ro = pi.view()
                    pi_ro.flags.writeable = False
                    val = np.asarray(cost_fn(ro[0], ro[1], ro[2], pi_ro), dtype=float)
                    if val.shape not in ((), (nsim,)):
                        raise ValueError(f"cost_fn must return a scalar or shape ({nsim},), got {val.shape}")
                    user += np.where(live, val, 0.0)
                if rec is not None:
                    rec.time[:, i] = tim
                    rec.qpos[:, i] = qpos
                    rec.qvel[:, i] = qvel
                    rec.target[:, i] = stack(tim)[0]
                    rec.angmom[:, i] = pi
                    rec.com[:, i] = scom[:, torso]
                    rec.comv[:, i] = h[:, 3:6] / h[:, 6:7]
                    rec.af[:, i] = f_now
                    rec.at[:, i] = t_now
                # (3) mj_forward + integrate; members at their last sample: mj_forward only (for the torque)
                ending = live & (end_step == i)
                stepping = live & (end_step > i)
                if rec is not None and ending.any():
                    run(batch.forward, ending, i, _STAGE_ACC)
                if stepping.any():
                    run(batch.step, stepping, i, _STAGE_VEL)
                if rec is not None:
                    rec.torque[:, i] = act_force[:, act]
                live &= ~ending
                n_live = int(np.count_nonzero(live))
                if n_live == 0:
                    break
                if n_live != live_ids.size:
                    live_ids = np.flatnonzero(live).astype(np.int64)
                if bar is not None:
                    bar.update(1)
                if report is not None:
                    report(float(tim[live_ids[0]]))
    finally:
        if bar is not None:
            bar.close()
    wall = _time.perf_counter() - wall0

    # -- results --------------------------------------------------------------
    if failed:
        fk = np.array(sorted(failed))
        costs[fk] = failed_cost
        if user is not None:
            user[fk] = failed_cost
    meta = {
        "duration": cfg.duration if np.all(durations == durations[0]) else durations.tolist(), "constraint": "pd", "aero": cfg.aero, "timestep": cfg.timestep,
        "integrator": cfg.integrator, "n_strips": cfg.n_strips, "aero_update": cfg.aero_update,
        "aero_backend": ("plugin" if plugin_air else "python") if cfg.aero else "none",
        "bandwidth_hz": cfg.bandwidth_hz, "nsim": nsim, "nthread": nth, "persistent": bool(persistent),
        "aero_kernel": aero_kernel, "wall_time_s": wall, "mujoco": mujoco.__version__,
        "timestep_validated": cfg.timestep_validated,
    }
    trajs = None
    if rec is not None:
        trajs = []
        for k in range(nsim):
            mk = {
                **meta, "duration": float(durations[k]), "gait": describe_gait(gl[k]), "wind": winds[k].tolist(),
                "initial": inits[k] if isinstance(inits[k], str) or inits[k] is None else "given",
                "member": k, "pd": {"bandwidth_hz": cfg.bandwidth_hz, "kp": kp[k].tolist(), "kv": kv[k].tolist()},
            }
            if k in failed:
                mk["failed"] = {"time": failed[k], "message": messages[k]}
            trajs.append(rec.trajectory(k, int(n_good[k]), ix, mk))
    return BatchResult(returns=returns, trajectories=trajs, costs=costs, user_costs=user,
                       failed=dict(sorted(failed.items())), messages=dict(sorted(messages.items())),
                       n_steps=n_steps, wall_time_s=wall, meta=meta)


# ----------------------------------------------------------------------------
# The Python reference loop: one loop for simulate(backend="python") and the controlled runs
# ----------------------------------------------------------------------------

_ADVANCE: dict[str, Callable[[mujoco.MjModel, mujoco.MjData], None]] = {
    "RK4": lambda m, d: mujoco.mj_RungeKutta(m, d, 4),
    "euler": mujoco.mj_Euler,
    "implicitfast": mujoco.mj_implicit,
    "implicit": mujoco.mj_implicit,
}


class Records:
    """Per-sample arrays of one Python-loop run (N samples): time (s), qpos, qvel, joint targets
    (rad), joint torques (N·m), Π (kg·m²/s), CoM position (m) and velocity (m/s), wing forces (N)
    and moments (N·m)."""

    def __init__(self, N: int, nq: int, nv: int) -> None:
        self.time = np.zeros(N)
        self.qpos = np.zeros((N, nq))
        self.qvel = np.zeros((N, nv))
        self.target = np.zeros((N, 8))
        self.torque = np.zeros((N, 8))
        self.angmom = np.zeros((N, 3))
        self.com = np.zeros((N, 3))
        self.comv = np.zeros((N, 3))
        self.af = np.zeros((N, 2, 3))
        self.at = np.zeros((N, 2, 3))

    def trajectory(self, ix: AerobatIndex, n: int, meta: dict) -> Trajectory:
        """The first n samples as a :class:`Trajectory` (:func:`make_trajectory`)."""
        return make_trajectory(ix, self.time[:n], self.qpos[:n], self.qvel[:n], self.target[:n], self.angmom[:n],
                               self.com[:n], self.comv[:n], self.torque[:n], self.af[:n], self.at[:n], meta)


def run_python(m: mujoco.MjModel, d: mujoco.MjData, n_steps: int, integrator: str, *,
               inputs: Callable[[int], None], target: Callable[[float], np.ndarray],
               torque: Callable[[], np.ndarray], wrench: Callable[[], tuple] | None = None,
               after_sample: Callable[[int, Records], None] | None = None,
               before_step: Callable[[int], None] | None = None, check: Callable[[int], None],
               progress: Callable[[float], None] | None = None,
               stop_on_failure: bool = True) -> tuple[Records, int, Failure | None]:
    """Step ``m``/``d`` in Python, n_steps steps of ``integrator``, recording n_steps + 1 samples.

    Per sample i: ``inputs(i)`` (servo commands, held forces), ``mj_forward`` and ``mj_subtreeVel``,
    the record (``target(t)``, ``torque()``, ``wrench()`` -> (force, moment) or zeros), then
    ``after_sample(i, records)`` (e.g. the divergence guard); then, unless it is the last sample,
    ``before_step(i)`` (a controller's state update), the integrator step, ``check(i)`` (raises
    :class:`SimulationDiverged`) and ``progress(t)``.  Any MuJoCo callback (the Python references)
    is the caller's to install around this call.

    Returns (records, samples recorded, failure): with ``stop_on_failure`` a failure raises; else
    the run is cut there and the failure returned.
    """
    rec = Records(n_steps + 1, m.nq, m.nv)
    torso = AerobatIndex(m).body["torso"]
    advance = _ADVANCE[integrator]
    n_rec = n_steps + 1
    failure = None
    for i in range(n_steps + 1):
        inputs(i)
        mujoco.mj_forward(m, d)
        mujoco.mj_subtreeVel(m, d)
        rec.time[i] = d.time
        rec.qpos[i] = d.qpos
        rec.qvel[i] = d.qvel
        rec.target[i] = target(d.time)
        rec.torque[i] = torque()
        rec.angmom[i] = d.subtree_angmom[torso]
        rec.com[i] = d.subtree_com[torso]
        rec.comv[i] = d.subtree_linvel[torso]
        if wrench is not None:
            rec.af[i], rec.at[i] = wrench()
        try:
            if after_sample is not None:
                after_sample(i, rec)
            if i == n_steps:
                break
            if before_step is not None:
                before_step(i)
            advance(m, d)
            check(i)
        except SimulationDiverged as err:
            if stop_on_failure:
                raise
            failure = Failure(err.time, str(err))
            n_rec = i + 1
            break
        if progress is not None:
            progress(d.time)
    return rec, n_rec, failure

"""``simulate()``: one MuJoCo run of the constrained, aerodynamically loaded Aerobat.

Units: s, m, rad, N, N·m (see :mod:`aerobat_mj.params`).

A run installs one MuJoCo control callback for its duration (always removed
afterwards) that, at every integrator stage, (1) writes the strip-integrated
wing wrenches into ``xfrc_applied`` and (2) in ``constraint="exact"`` mode
solves the paper's Lagrange multiplier and applies it as joint torque.  In
``constraint="pd"`` mode the model's own position servos track the gait, with
velocity and acceleration feed-forward in the command (held over each step,
evaluated at mid-step).  ``aero_update="step"`` holds the aero force over each
step instead of re-evaluating it per stage (the batched simulator's scheme).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import math
import sys
import time as _time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import mujoco.rollout
import numpy as np

from . import aero as _aero
from . import native
from .constraint import (
    DEFAULT_BANDWIDTH_HZ,
    GAIT_STATE_SIZE,
    ClosedLoopTarget,
    ExactConstraint,
    gait_state,
    inert_actuators,
    pd_command,
    pd_gains,
    set_pd_gains,
)
from .gait import JOINT_ORDER, FlappingGait, PerchingGait
from .model import (
    AerobatIndex,
    aero_instance,
    flight_model_xml,
    gait_instance,
    load_aero_model,
    load_model,
)
from .momentum import momentum_matrices
from .params import PAPER
from .trajectory import Trajectory, euler_zyx_continuous, quat_to_mat

__all__ = [
    "DEFAULT_TIMESTEP",
    "DEFAULT_INTEGRATOR",
    "DEFAULT_PD_INTEGRATOR",
    "DEFAULT_PD_TIMESTEP",
    "SimulationDiverged",
    "MAX_VALIDATED_TIMESTEP",
    "max_validated_timestep",
    "FLAP_RATE_PAPER",
    "WING_REACH",
    "SPEED_SAFETY",
    "DivergenceGuard",
    "GUARD_INTERVAL",
    "SimConfig",
    "AERO_BACKENDS",
    "BACKENDS",
    "resolve_aero_backend",
    "native_exact_model",
    "simulate",
    "initial_state",
    "prepare_model",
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

_INTEGRATORS = {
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
    """Σ_j max|θ̇_j| of one wing, rad/s: Σ|A_j|·2πf (+ Σ|d_j|/T of a perching offset); 0 if unknown."""
    if isinstance(gait, ClosedLoopTarget):
        return _flap_rate(gait.reference)
    if isinstance(gait, PerchingGait):
        return _flap_rate(gait.base) + float(np.sum(np.abs(gait.offset.d))) / gait.offset.T
    if isinstance(gait, FlappingGait):
        return float(np.sum(np.abs(gait.amplitude))) * 2.0 * math.pi * gait.frequency_hz
    return 0.0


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
        checks = (
            ("a body's speed relative to the centre of mass", r2, self.speed_limit, "m/s",
             "the flapping's wing-tip speed bound"),
            ("the centre-of-mass speed", c2, vlim, "m/s", "initial speed + wind + flapping + free fall g·t"),
            ("the centre-of-mass displacement", p2, plim, "m", "the distance the CoM speed bound allows"),
        )
        for what, value2, limit, unit, why in checks:
            if not value2 <= limit * limit:  # also catches NaN
                raise SimulationDiverged(
                    f"simulation diverged at t = {t:.6f} s: {what} is {math.sqrt(value2):.3g} {unit}, beyond "
                    f"the {limit:.3g} {unit} any gait can produce ({why}); {self.hint}", float(t))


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
        if integ not in _INTEGRATORS:
            raise ValueError(f"integrator must be one of {tuple(_INTEGRATORS)}, got {integrator!r}")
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


AERO_BACKENDS = ("plugin", "python")
"""Where the aerodynamics run: ``"plugin"``, the native MuJoCo engine plugin ``aerobat.strip_aero``
inside the model (the default wherever it is built), or ``"python"``, the readable reference
(:class:`aerobat_mj.aero.AeroForce` through MuJoCo's process-global control callback)."""


def resolve_aero_backend(requested: str | None, cfg: SimConfig, model: mujoco.MjModel | None) -> str:
    """The aerodynamics backend a run uses: ``"plugin"``, ``"python"`` or ``"none"`` (no air).

    ``requested=None`` picks the plugin when it is built and the run can use it (the bundled
    model, or a model that carries the plugin; ``aero_update="stage"``), else the Python path,
    after a one-line notice if the plugin is not built.

    Raises:
        ValueError: an unknown backend, or a combination that would count the air twice or not
            at all (a model that carries the plugin with ``aero=None`` or ``aero_backend="python"``).
        aerobat_mj.native.NativeUnavailableError: ``"plugin"`` asked for but not built.
    """
    if requested not in (None, *AERO_BACKENDS):
        raise ValueError(f"aero_backend must be one of {AERO_BACKENDS} or None, got {requested!r}")
    carries = model is not None and aero_instance(model) >= 0
    if cfg.aero is None:
        if carries:
            raise ValueError("the model carries the aerobat.strip_aero plugin but aero=None: pass the plain "
                             "model (models/aerobat.xml) for a run without air")
        return "none"
    if carries:
        if requested == "python":
            raise ValueError("the model carries the aerobat.strip_aero plugin, so aero_backend='python' would "
                             "apply the air twice: pass the plain model, or aero_backend='plugin'")
        if cfg.aero_update != "stage":
            raise ValueError("aero_update='step' exists only in the Python path; pass the plain model")
        return "plugin"
    if requested == "python":
        return "python"
    if cfg.aero_update != "stage" or model is not None:
        if requested == "plugin":
            raise ValueError("aero_backend='plugin' needs aero_update='stage' and the bundled model "
                             "(model=None) or a model carrying the plugin (models/aerobat_aero.xml)")
        return "python"
    if native.available():
        return "plugin"
    if requested == "plugin":
        native.require()
    native.notice_once()
    return "python"


BACKENDS = ("native", "python")
"""How a run is computed: ``"native"`` (the default wherever the plugins are built): the physics
inside MuJoCo (aerodynamics plugin; for the exact constraint with a gait the plugin can express,
the constraint plugin too, stepped by ``mujoco.rollout`` with no Python in the loop), or
``"python"``: the readable references through MuJoCo's control callback."""

_NOTED: set[str] = set()


def _note_once(key: str, message: str) -> None:
    if key not in _NOTED:
        _NOTED.add(key)
        print(f"aerobat_mj: {message}", file=sys.stderr)


@functools.lru_cache(maxsize=16)
def native_exact_model(aero_model: str | None, n_strips: int) -> mujoco.MjModel:
    """The robot whose hinges the native constraint drives (``aerobat_flight.xml``), with the
    aerodynamics configured so (``aero_model=None``: no air); compiled once, callers copy it."""
    native.require()
    xml = flight_model_xml(air=False) if aero_model is None else \
        flight_model_xml(aero_model=aero_model, n_strips=n_strips)
    return mujoco.MjModel.from_xml_string(xml)


def _simulate_native(gait, cfg: SimConfig, initial, progress, hint: str) -> Trajectory:
    """One exact-constraint run with the physics inside MuJoCo: a rollout of the flight model."""
    wall0 = _time.perf_counter()
    base = native_exact_model(cfg.aero, cfg.n_strips)
    m = copy.copy(base)
    m.opt.timestep = cfg.timestep
    m.opt.integrator = _INTEGRATORS[cfg.integrator]
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    ix = AerobatIndex(m)
    d = mujoco.MjData(m)
    gi = gait_instance(m)
    d.plugin_state[m.plugin_stateadr[gi]:m.plugin_stateadr[gi] + GAIT_STATE_SIZE] = gait_state(gait)
    if cfg.aero is not None:
        adr = m.plugin_stateadr[aero_instance(m)]
        d.plugin_state[adr:adr + 3] = cfg.wind
    qpos0, qvel0 = initial_state(m, gait, initial)
    d.qpos[:], d.qvel[:] = qpos0, qvel0
    n_steps = int(round(cfg.duration / cfg.timestep))
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(m, spec)
    state = np.empty((n_steps + 1, nstate))
    sens = np.empty((n_steps + 1, m.nsensordata))
    mujoco.mj_getState(m, d, state[0], spec)
    # rollout in chunks, so progress can be reported; sensordata row k describes the state before
    # step k (the first forward of each step), i.e. state row k of ours
    chunk = n_steps if progress is None else max(1, n_steps // 50)
    done = 0
    roll = mujoco.rollout.Rollout(nthread=0)
    try:
        while done < n_steps:
            k = min(chunk, n_steps - done)
            st, sd = roll.rollout(m, d, state[done][None], nstep=k)
            state[done + 1:done + 1 + k] = st[0]
            sens[done:done + k] = sd[0]
            done += k
            if not np.isfinite(st[0, -1]).all():
                break
            if progress is not None:
                progress(float(state[done, 0]))
    finally:
        roll.close()
    bad = ~np.isfinite(state[:done + 1]).all(axis=1)
    n_ok = int(np.argmax(bad)) if bad.any() else done + 1
    # sensors of the last state
    mujoco.mj_setState(m, d, state[n_ok - 1], spec)
    mujoco.mj_forward(m, d)
    sens[n_ok - 1] = d.sensordata
    time = state[:n_ok, 0].copy()
    qpos = state[:n_ok, 1:1 + m.nq].copy()
    qvel = state[:n_ok, 1 + m.nq:1 + m.nq + m.nv].copy()

    def sensor(name: str) -> np.ndarray:
        sid = m.sensor(name).id
        adr, dim = m.sensor_adr[sid], m.sensor_dim[sid]
        return sens[:n_ok, adr:adr + dim]

    angmom, com, comv = sensor("angular_momentum"), sensor("com_pos"), sensor("com_vel")
    guard = DivergenceGuard(gait, com[0], comv[0], cfg.wind, float(np.linalg.norm(m.opt.gravity)),
                            t0=float(time[0]), hint=hint)
    lin = ix.free_dof.start
    every = max(1, int(round(GUARD_INTERVAL / cfg.timestep)))
    for i in list(range(0, n_ok, every)) + [n_ok - 1]:
        guard.check(float(time[i]), qvel[i, lin:lin + 3], comv[i][None], com[i], comv[i])
    if n_ok < n_steps + 1:
        t_bad = float(state[n_ok, 0]) if np.isfinite(state[n_ok, 0]) else float(time[-1] + cfg.timestep)
        raise SimulationDiverged(f"simulation diverged at t = {t_bad:.6f} s (NaN/inf state); {hint}", t_bad)
    if cfg.aero is not None:
        wrench = sensor("wing_wrench").reshape(n_ok, 2, 6)
        af, at = wrench[:, :, 0:3].copy(), wrench[:, :, 3:6].copy()
    else:
        af = at = np.zeros((n_ok, 2, 3))
    torque = np.column_stack([sensor(f"lambda_{n}")[:, 0] for n in JOINT_ORDER])
    R = quat_to_mat(qpos[:, 3:7])
    meta = _meta(gait, cfg, initial, wall0)
    meta.update({"backend": "native", "aero_backend": "plugin" if cfg.aero else "none",
                 "constraint_backend": "plugin",
                 "divergence_guard": {"speed_limit_m_s": guard.speed_limit, "peak_ratios": dict(guard.peaks)}})
    return Trajectory(
        time=time, qpos=qpos, qvel=qvel, joints=ix.joints(qpos), joint_rates=ix.joint_rates(qvel),
        target=np.asarray(gait(time)[0]), omega_body=qvel[:, ix.free_dof][:, 3:6].copy(),
        euler=euler_zyx_continuous(R), angular_momentum=angmom.copy(), com_pos=com.copy(),
        com_vel=comv.copy(), torque=torque, aero_force=af, aero_torque=at, meta=meta)


def _meta(gait, cfg: SimConfig, initial, wall0: float) -> dict:
    return {
        "gait": describe_gait(gait),
        "duration": cfg.duration,
        "constraint": cfg.constraint,
        "aero": cfg.aero,
        "wind": list(cfg.wind),
        "timestep": cfg.timestep,
        "integrator": cfg.integrator,
        "n_strips": cfg.n_strips,
        "aero_update": cfg.aero_update,
        "initial": initial if isinstance(initial, str) or initial is None else "given",
        "wall_time_s": _time.perf_counter() - wall0,
        "mujoco": mujoco.__version__,
        "timestep_validated": cfg.timestep_validated,
    }


def _divergence_hint(cfg: SimConfig) -> str:
    limit = max_validated_timestep(cfg.constraint, cfg.integrator)
    if limit is not None:
        return f"try a smaller timestep (largest validated for {cfg.integrator}: {limit:g} s)"
    ok = [f"{i!r} (≤ {v:g} s)" for (c, i), v in MAX_VALIDATED_TIMESTEP.items() if c == cfg.constraint]
    return f"try integrator {' or '.join(ok)}, or a smaller timestep"


def _native_exact_possible(backend: str | None, aero_backend: str | None, cfg: SimConfig, gait,
                           model) -> bool:
    """Whether this run goes to the native constraint (else the Python λ), noting why not once."""
    if backend not in (None, *BACKENDS):
        raise ValueError(f"backend must be one of {BACKENDS} or None, got {backend!r}")
    if aero_backend not in (None, *AERO_BACKENDS):
        raise ValueError(f"aero_backend must be one of {AERO_BACKENDS} or None, got {aero_backend!r}")
    if backend == "python" or cfg.constraint != "exact":
        return False
    if aero_backend == "python" or model is not None or cfg.aero_update != "stage":
        if backend == "native":
            raise ValueError("backend='native' runs the bundled model with its aero plugin: drop model=, "
                             "aero_backend='python' and aero_update='step', or pass backend='python'")
        return False
    if not native.available():
        if backend == "native":
            native.require()
        return False
    if gait_state(gait) is None:
        if backend == "native":
            raise ValueError(f"backend='native': the constraint plugin cannot express a "
                             f"{type(gait).__name__} (only FlappingGait, PerchingGait and ClosedLoopTarget)")
        _note_once(f"gait:{type(gait).__name__}", f"a {type(gait).__name__} gait is not expressible by the "
                   "native constraint plugin; this run uses the Python constraint")
        return False
    return True


@functools.lru_cache(maxsize=8)
def _aero_base_model(aero_model: str, n_strips: int) -> mujoco.MjModel:
    """The bundled robot with the plugin configured so (compiled once; callers copy it)."""
    return load_aero_model(aero_model=aero_model, n_strips=n_strips)


def prepare_model(base: mujoco.MjModel | None, cfg: SimConfig):
    """A private copy of the model set up for ``cfg``; returns (model, kp, kv, inertia)."""
    base = base if base is not None else load_model()
    m = inert_actuators(base) if cfg.constraint == "exact" else copy.copy(base)
    m.opt.timestep = cfg.timestep
    m.opt.integrator = _INTEGRATORS[cfg.integrator]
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
        jc, am = momentum_matrices(model, d)
        A = np.vstack([jc, am])
        fs = ix.free_dof
        rhs = -A[:, ix.dof_adr] @ thd
        qvel[fs] = np.linalg.solve(A[:, fs], rhs)
    return qpos, qvel


_WARNINGS = [mujoco.mjtWarning(i) for i in range(int(mujoco.mjtWarning.mjNWARNING))]


def _check_finite(d: mujoco.MjData, warn0: np.ndarray, full: bool = True) -> None:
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


def simulate(gait=None, duration: float = 2.0, *, constraint: str = "exact", aero: str | None = "quasi-steady",
             wind=tuple(PAPER.wind), timestep: float | None = None, integrator: str | None = None,
             initial=None, n_strips: int | None = None, aero_update: str = "stage",
             bandwidth_hz: float = DEFAULT_BANDWIDTH_HZ, model: mujoco.MjModel | None = None,
             progress: Callable[[float], None] | None = None,
             allow_unvalidated_timestep: bool = False, aero_backend: str | None = None,
             backend: str | None = None) -> Trajectory:
    """Simulate Aerobat following ``gait`` and return its :class:`Trajectory`.

    Args:
        gait: a gait (``gait(t) -> (θ, θ̇, θ̈)``, paper order, rad), a
            :class:`~aerobat_mj.constraint.ClosedLoopTarget`, or None for the
            paper's gait (eq. optimized_parameters).
        duration: simulated time, s.
        constraint: ``"exact"`` (Lagrange multiplier, eq. lagrangian_multiplier)
            or ``"pd"`` (the model's position servos).
        aero: ``"quasi-steady"`` (default), ``"paper"`` or None (no air).
        wind: air velocity, world frame, m/s (paper: [−2, 0, 0]).
        timestep: s (default :data:`DEFAULT_TIMESTEP` for exact, :data:`DEFAULT_PD_TIMESTEP` for pd).
        integrator: ``"RK4"`` (default for exact), ``"implicitfast"`` (default for
            pd), ``"euler"`` or ``"implicit"``.
        initial: ``"momentum"`` (default), ``"rest"``, or {"qpos", "qvel"}; see
            :func:`initial_state`.
        n_strips: aero strips per wing (default :data:`aerobat_mj.aero.DEFAULT_N_STRIPS`).
        aero_update: ``"stage"`` (every integrator stage) or ``"step"`` (held
            over each step).
        bandwidth_hz: PD servo bandwidth (PD mode only), Hz.
        model: an Aerobat ``MjModel`` (default: the bundled one; it is copied,
            never modified).
        progress: called with the simulated time after each step.  It may run
            other MuJoCo models: the run's callback acts on its own model and
            data only.
        allow_unvalidated_timestep: run a step beyond
            :data:`MAX_VALIDATED_TIMESTEP` for the chosen constraint and
            integrator with a ``UserWarning`` instead of refusing it.
        aero_backend: ``"plugin"`` (the native engine plugin inside the model),
            ``"python"`` (the reference callback) or None: the plugin wherever
            it is built and usable (see :func:`resolve_aero_backend`).  Both
            compute the same strip integral; tests/test_plugin.py holds them to
            round-off.  The recorded wing wrenches are the same in both.
        backend: ``"native"``, ``"python"`` or None (native wherever built): see
            :data:`BACKENDS`.  An exact run of an expressible gait then has no
            Python in its loop (``traj.meta["constraint_backend"] == "plugin"``);
            an arbitrary callable gait falls back to the Python constraint with a
            one-line note.

    Returns:
        A :class:`Trajectory` sampled at t = 0 and after every step.

    Raises:
        ValueError: a bad argument (the message names it), including a
            timestep beyond the validated one.
        SimulationDiverged: NaN/inf, a MuJoCo warning, or a speed or CoM
            displacement beyond :class:`DivergenceGuard`'s physical bounds, with the time.
        aerobat_mj.aero.CallbackBusyError: another simulation holds MuJoCo's callback.
    """
    gait = FlappingGait.paper() if gait is None else gait
    if not callable(gait):
        raise ValueError(f"gait must be callable as gait(t) -> (θ, θ̇, θ̈), got {type(gait).__name__}")
    cfg = SimConfig.make(duration, constraint, aero, wind, timestep, integrator, n_strips, aero_update,
                         bandwidth_hz, allow_unvalidated_timestep)
    _aero.ensure_callback_free()  # before load_model: MuJoCo runs the callback while compiling
    if _native_exact_possible(backend, aero_backend, cfg, gait, model):
        return _simulate_native(gait, cfg, initial, progress, hint=_divergence_hint(cfg))
    if backend == "python" and aero_backend is None and cfg.aero is not None:
        aero_backend = "python"
    requested_backend = backend
    backend = resolve_aero_backend(aero_backend, cfg, model)
    base = model
    if backend == "plugin" and model is None:
        base = _aero_base_model(cfg.aero, cfg.n_strips)
    m, kp, kv, inertia = prepare_model(base, cfg)
    ix = AerobatIndex(m)
    d = mujoco.MjData(m)
    if backend == "plugin":
        adr = m.plugin_stateadr[aero_instance(m)]
        d.plugin_state[adr:adr + 3] = cfg.wind  # the plugin's wind is its per-simulation state
    qpos0, qvel0 = initial_state(m, gait, initial)
    d.qpos[:], d.qvel[:] = qpos0, qvel0
    n_steps = int(round(cfg.duration / cfg.timestep))
    dt = cfg.timestep

    aero_hook = (_aero.AeroForce(m, wind=np.array(cfg.wind), aero_model=cfg.aero, n_strips=cfg.n_strips)
                 if cfg.aero else None)
    exact = ExactConstraint(m, gait) if cfg.constraint == "exact" else None
    hooks = []
    if backend == "python" and cfg.aero_update == "stage":
        hooks.append(aero_hook)
    if exact is not None:
        hooks.append(exact)

    N = n_steps + 1
    rec_qpos = np.zeros((N, m.nq))
    rec_qvel = np.zeros((N, m.nv))
    rec_time = np.zeros(N)
    rec_torque = np.zeros((N, 8))
    rec_target = np.zeros((N, 8))
    rec_af = np.zeros((N, 2, 3))
    rec_at = np.zeros((N, 2, 3))
    rec_angmom = np.zeros((N, 3))
    rec_com = np.zeros((N, 3))
    rec_comv = np.zeros((N, 3))
    torso = ix.body["torso"]
    act = ix.actuator_id

    advance = {
        "RK4": lambda: mujoco.mj_RungeKutta(m, d, 4),
        "euler": lambda: mujoco.mj_Euler(m, d),
        "implicitfast": lambda: mujoco.mj_implicit(m, d),
        "implicit": lambda: mujoco.mj_implicit(m, d),
    }[cfg.integrator]
    warn0 = np.zeros(int(mujoco.mjtWarning.mjNWARNING))
    wall0 = _time.perf_counter()
    hint = _divergence_hint(cfg)
    guard: DivergenceGuard | None = None
    lin = slice(ix.free_dof.start, ix.free_dof.start + 3)  # the free joint's linear velocity
    guard_every = max(1, int(GUARD_INTERVAL / dt + 1e-9))

    def set_step_inputs(t: float) -> None:
        if cfg.constraint == "pd":
            th, thd, thdd = gait(t + 0.5 * dt)
            d.ctrl[act] = pd_command(th, thd, thdd, kp, kv, inertia)
        if aero_hook is not None and cfg.aero_update == "step":
            mujoco.mj_fwdPosition(m, d)
            mujoco.mj_fwdVelocity(m, d)
            aero_hook(m, d)

    def record(i: int) -> None:
        rec_time[i] = d.time
        rec_qpos[i] = d.qpos
        rec_qvel[i] = d.qvel
        rec_target[i] = gait(d.time)[0]
        mujoco.mj_subtreeVel(m, d)
        rec_angmom[i] = d.subtree_angmom[torso]
        rec_com[i] = d.subtree_com[torso]
        rec_comv[i] = d.subtree_linvel[torso]
        rec_torque[i] = exact.lam if exact is not None else d.actuator_force[act]
        if backend == "plugin":
            rec_af[i], rec_at[i] = aero_hook.measure(m, d)
        elif aero_hook is not None:
            rec_af[i], rec_at[i] = aero_hook.force, aero_hook.torque
        nonlocal guard
        if guard is None:
            guard = DivergenceGuard(gait, rec_com[0], rec_comv[0], cfg.wind, float(np.linalg.norm(m.opt.gravity)),
                                    t0=float(rec_time[0]), hint=hint)
        if i % guard_every == 0 or i == n_steps:
            guard.check(float(d.time), d.qvel[lin], d.subtree_linvel, rec_com[i], rec_comv[i])

    _check_finite(d, warn0)
    with _aero.control_callback(*hooks, model=m, data=d) if hooks else contextlib.nullcontext():
        for i in range(n_steps + 1):
            set_step_inputs(d.time)
            mujoco.mj_forward(m, d)
            record(i)
            if i == n_steps:
                break
            advance()
            _check_finite(d, warn0, full=(i % 50 == 0))
            if progress is not None:
                progress(d.time)

    _check_finite(d, warn0)
    R = quat_to_mat(rec_qpos[:, 3:7])
    meta = {
        "gait": describe_gait(gait),
        "duration": cfg.duration,
        "constraint": cfg.constraint,
        "aero": cfg.aero,
        "wind": list(cfg.wind),
        "timestep": cfg.timestep,
        "integrator": cfg.integrator,
        "n_strips": cfg.n_strips,
        "aero_update": cfg.aero_update,
        "aero_backend": backend,
        "backend": "python" if requested_backend == "python" or backend == "python" else "native",
        "constraint_backend": "python" if cfg.constraint == "exact" else "servos",
        "initial": initial if isinstance(initial, str) or initial is None else "given",
        "wall_time_s": _time.perf_counter() - wall0,
        "mujoco": mujoco.__version__,
        "timestep_validated": cfg.timestep_validated,
        "divergence_guard": {"speed_limit_m_s": guard.speed_limit, "peak_ratios": dict(guard.peaks)},
    }
    if cfg.constraint == "pd":
        meta["pd"] = {"bandwidth_hz": cfg.bandwidth_hz, "kp": kp.tolist(), "kv": kv.tolist()}
    return Trajectory(
        time=rec_time, qpos=rec_qpos, qvel=rec_qvel,
        joints=ix.joints(rec_qpos), joint_rates=ix.joint_rates(rec_qvel), target=rec_target,
        omega_body=rec_qvel[:, ix.free_dof][:, 3:6].copy(), euler=euler_zyx_continuous(R),
        angular_momentum=rec_angmom, com_pos=rec_com, com_vel=rec_comv, torque=rec_torque,
        aero_force=rec_af, aero_torque=rec_at, meta=meta,
    )


def describe_gait(gait) -> dict:
    """A JSON-serialisable description of a gait (for trajectory metadata)."""
    from .gait import PerchingGait

    if isinstance(gait, FlappingGait):
        return {"type": "FlappingGait", "k1_deg": gait.k1_degrees.tolist(), "frequency_hz": gait.frequency_hz}
    if isinstance(gait, PerchingGait):
        o = gait.offset
        return {"type": "PerchingGait", "k1_deg": gait.base.k1_degrees.tolist(), "t0": o.t0, "T": o.T,
                "d_deg": np.rad2deg(o.d).tolist(), "symmetry": o.symmetry}
    if isinstance(gait, ClosedLoopTarget):
        return {"type": "ClosedLoopTarget", "kp": gait.kp, "kd": gait.kd, "feedforward": gait.feedforward,
                "reference": describe_gait(gait.reference)}
    return {"type": type(gait).__name__}

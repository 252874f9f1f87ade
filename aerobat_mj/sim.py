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
import math
import time as _time
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from . import aero as _aero
from .constraint import (
    DEFAULT_BANDWIDTH_HZ,
    ClosedLoopTarget,
    ExactConstraint,
    inert_actuators,
    pd_command,
    pd_gains,
    set_pd_gains,
)
from .gait import FlappingGait
from .model import AerobatIndex, load_model
from .momentum import momentum_matrices
from .params import PAPER
from .trajectory import Trajectory, euler_zyx_continuous, quat_to_mat

__all__ = [
    "DEFAULT_TIMESTEP",
    "DEFAULT_INTEGRATOR",
    "DEFAULT_PD_INTEGRATOR",
    "DEFAULT_PD_TIMESTEP",
    "SimulationDiverged",
    "SimConfig",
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
    """The simulation produced NaN/inf or a MuJoCo warning; ``time`` is when (s)."""

    def __init__(self, message: str, time: float) -> None:
        super().__init__(message)
        self.time = time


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

    @staticmethod
    def make(duration, constraint, aero, wind, timestep, integrator, n_strips, aero_update,
             bandwidth_hz) -> SimConfig:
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
        return SimConfig(float(duration), constraint, aero, tuple(w.tolist()), float(ts), integ, n,
                         aero_update, float(bandwidth_hz))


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
             progress: Callable[[float], None] | None = None) -> Trajectory:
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
        progress: called with the simulated time after each step.

    Returns:
        A :class:`Trajectory` sampled at t = 0 and after every step.

    Raises:
        ValueError: a bad argument (the message names it).
        SimulationDiverged: NaN/inf or a MuJoCo warning, with the time.
        aerobat_mj.aero.CallbackBusyError: another simulation holds MuJoCo's callback.
    """
    gait = FlappingGait.paper() if gait is None else gait
    if not callable(gait):
        raise ValueError(f"gait must be callable as gait(t) -> (θ, θ̇, θ̈), got {type(gait).__name__}")
    cfg = SimConfig.make(duration, constraint, aero, wind, timestep, integrator, n_strips, aero_update,
                         bandwidth_hz)
    _aero.ensure_callback_free()  # before load_model: MuJoCo runs the callback while compiling
    m, kp, kv, inertia = prepare_model(model, cfg)
    ix = AerobatIndex(m)
    d = mujoco.MjData(m)
    qpos0, qvel0 = initial_state(m, gait, initial)
    d.qpos[:], d.qvel[:] = qpos0, qvel0
    n_steps = int(round(cfg.duration / cfg.timestep))
    dt = cfg.timestep

    aero_hook = (_aero.AeroForce(m, wind=np.array(cfg.wind), aero_model=cfg.aero, n_strips=cfg.n_strips)
                 if cfg.aero else None)
    exact = ExactConstraint(m, gait) if cfg.constraint == "exact" else None
    hooks = []
    if aero_hook is not None and cfg.aero_update == "stage":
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
        if aero_hook is not None:
            rec_af[i], rec_at[i] = aero_hook.force, aero_hook.torque

    _check_finite(d, warn0)
    with _aero.control_callback(*hooks) if hooks else contextlib.nullcontext():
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
        "initial": initial if isinstance(initial, str) or initial is None else "given",
        "wall_time_s": _time.perf_counter() - wall0,
        "mujoco": mujoco.__version__,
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

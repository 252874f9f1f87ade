"""Closed-loop runs: the model's hinges driven by a controller's servo law.

:func:`simulate_controlled` steps one MuJoCo model with ``implicitfast`` (the
servo damping implicit), the aero callback at every stage, and records a
:class:`~aerobat_mj.trajectory.Trajectory`.  Units: s, rad, N·m.
"""

from __future__ import annotations

import contextlib
import copy

import mujoco
import numpy as np

from .. import aero as _aero
from ..constraint import set_pd_gains
from ..model import AerobatIndex, load_model
from ..params import PAPER
from ..sim import SimConfig, SimulationDiverged, _check_finite, initial_state
from ..trajectory import Trajectory, euler_zyx_continuous, quat_to_mat

__all__ = ["simulate_controlled"]


def _gain_vector(value, name: str) -> np.ndarray:
    """A servo gain as an (8,) array: a scalar broadcasts; it must be finite and non-negative."""
    try:
        g = np.broadcast_to(np.asarray(value, dtype=float), (8,)).copy()
    except (TypeError, ValueError):
        raise ValueError(f"controller.{name} must be a number or 8 numbers (paper joint order), "
                         f"got {value!r}") from None
    if not np.all(np.isfinite(g)) or np.any(g < 0):
        raise ValueError(f"controller.{name} must be finite and non-negative, got {g.tolist()}")
    return g


def simulate_controlled(controller, duration: float, *, aero: str | None = "quasi-steady",
                        wind=tuple(PAPER.wind), timestep: float | None = None, initial=None,
                        n_strips: int | None = None, model: mujoco.MjModel | None = None,
                        stop_on_divergence: bool = True, t_start: float = 0.0) -> Trajectory:
    """Simulate Aerobat with its hinges driven by ``controller``'s servo law.

    The controller acts through the model's own position servos (gains
    ``controller.kp``, ``controller.kd``; command ``controller.command(t, θ)``
    held over each step), integrated with ``implicitfast`` so that the servo
    damping is implicit: with weak servos a hinge's inertia can drop to
    ~4e-9 kg·m², and an explicit kd/I ≈ 3e5 s⁻¹ diverges at any practical step.
    The aero callback runs at every stage.  With ``stop_on_divergence=False`` a
    diverging run is cut at the divergence and returned (``meta["diverged_at"]``
    holds the time), since "unstable after the manoeuvre" is itself a result.

    ``controller.kp`` and ``controller.kd`` may be scalars (one gain for all
    hinges, as the paper's PID) or (8,) per-joint arrays in paper order (e.g.
    :func:`aerobat_mj.constraint.pd_gains`).  A controller that also defines
    ``observe(t, qpos, qvel)`` is given the full MuJoCo state (time s, qpos
    (15,), qvel (14,); read-only copies) before each ``command`` — that is how a
    state-feedback controller measures the torso attitude and rate; a
    controller with a ``target(t)`` method has its own joint targets recorded
    as ``traj.target`` (otherwise ``reference(t)``).  ``t_start``
    (s) is the simulated time of the initial state (default 0), so a run can
    resume from a recorded state; the initial state is ``initial`` as in
    :func:`aerobat_mj.sim.initial_state` (evaluated at ``t_start``).
    """
    if not (isinstance(t_start, (int, float)) and np.isfinite(t_start)):
        raise ValueError(f"t_start must be a finite number of seconds, got {t_start!r}")
    kp = _gain_vector(controller.kp, "kp")
    kd = _gain_vector(controller.kd, "kd")
    cfg = SimConfig.make(duration, "pd", aero, wind, timestep, "implicitfast", n_strips, "stage", 1.0)
    m = copy.copy(model if model is not None else load_model())
    m.opt.timestep = cfg.timestep
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET) | int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL)
    set_pd_gains(m, kp, kd)
    ix = AerobatIndex(m)
    d = mujoco.MjData(m)
    ref = controller.reference
    d.qpos[:], d.qvel[:] = initial_state(m, ref, initial, t0=float(t_start))
    d.time = float(t_start)
    observe = getattr(controller, "observe", None)
    target_of = getattr(controller, "target", None)
    if not callable(target_of):
        target_of = ref
    n = int(round(cfg.duration / cfg.timestep))
    rows = {k: [] for k in ("time", "qpos", "qvel", "target", "torque", "angmom", "com", "comv", "af", "at")}
    hook = _aero.AeroForce(m, wind=np.array(cfg.wind), aero_model=cfg.aero, n_strips=cfg.n_strips) \
        if cfg.aero else None
    torso = ix.body["torso"]
    act = ix.actuator_id
    warn0 = np.zeros(int(mujoco.mjtWarning.mjNWARNING))
    diverged_at = None
    controller.reset()
    ctx = _aero.control_callback(hook, model=m, data=d) if hook is not None else contextlib.nullcontext()
    dt = cfg.timestep
    with ctx:
        for i in range(n + 1):
            if observe is not None:
                observe(d.time, d.qpos.copy(), d.qvel.copy())
            d.ctrl[act] = controller.command(d.time + 0.5 * dt, ix.joints(d.qpos))
            mujoco.mj_forward(m, d)
            mujoco.mj_subtreeVel(m, d)
            for k, v in (("time", d.time), ("qpos", d.qpos.copy()), ("qvel", d.qvel.copy()),
                         ("target", np.array(target_of(d.time)[0])), ("torque", d.actuator_force[act].copy()),
                         ("angmom", d.subtree_angmom[torso].copy()), ("com", d.subtree_com[torso].copy()),
                         ("comv", d.subtree_linvel[torso].copy()),
                         ("af", hook.force.copy() if hook else np.zeros((2, 3))),
                         ("at", hook.torque.copy() if hook else np.zeros((2, 3)))):
                rows[k].append(v)
            if i == n:
                break
            controller.advance(d.time, ix.joints(d.qpos), dt)
            mujoco.mj_implicit(m, d)
            try:
                _check_finite(d, warn0, full=(i % 50 == 0))
                if np.abs(d.qvel).max() > 1e4:
                    raise SimulationDiverged(f"simulation diverged at t = {d.time:.6f} s (|qvel| > 1e4)",
                                             float(d.time))
            except SimulationDiverged:
                if stop_on_divergence:
                    raise
                diverged_at = float(d.time)
                break
    A = {k: np.array(v) for k, v in rows.items()}
    R = quat_to_mat(A["qpos"][:, 3:7])
    meta = {"controller": type(controller).__name__, "duration": cfg.duration, "aero": cfg.aero,
            "wind": list(cfg.wind), "timestep": cfg.timestep, "integrator": "implicitfast",
            "constraint": "none (servo torques)", "diverged_at": diverged_at,
            "gains": {"kp": _jsonable(controller.kp), "kd": _jsonable(controller.kd),
                      "ki": _jsonable(getattr(controller, "ki", 0.0))}}
    return Trajectory(time=A["time"], qpos=A["qpos"], qvel=A["qvel"], joints=ix.joints(A["qpos"]),
                      joint_rates=ix.joint_rates(A["qvel"]), target=A["target"],
                      omega_body=A["qvel"][:, 3:6].copy(), euler=euler_zyx_continuous(R),
                      angular_momentum=A["angmom"], com_pos=A["com"], com_vel=A["comv"], torque=A["torque"],
                      aero_force=A["af"], aero_torque=A["at"], meta=meta)


def _jsonable(v):
    a = np.asarray(v, dtype=float)
    return float(a) if a.ndim == 0 else a.tolist()

"""Closed-loop control of the perching manoeuvre (paper Section V).

:class:`JointPID` is the paper's "simple PID controller to track these target
trajectories", with kp = kd = 0.0012 and ki = 0.006.  The paper does not say
what it measures or actuates; this reading is the one its equations leave:

* it **measures** the hinge angles θ and rates θ̇ (paper order);
* it **actuates** the motor torques u_m of eq. eom_summary (B_m u_m, one torque
  per hinge), replacing the joint-acceleration constraint that made u_m
  "irrelevant" during the optimisations;
* it **tracks** θ_r(t), the optimised gait k1 with the optimised perching
  offset k2 superimposed (eq. desired_trajectory + eq. offset_trajectory):
  u_m = kp·(θ_r − θ) + kd·(θ̇_r − θ̇) + ki·∫(θ_r − θ) dt, in N·m with θ in rad.

The PID is realised through the model's own position servos, with servo
gains (kp, kd) and the command θ_r + (kd/kp)·θ̇_r + (ki/kp)·∫e, which gives
exactly the PID torque; the servo damping is then integrated implicitly
(``implicitfast``).  An explicit PID is numerically unstable in this model: a
hinge's inertia can drop to ~4e-9 kg·m², so kd/I reaches ~3e5 s⁻¹.  The
integral advances once per step.  Units: s, rad, N·m.
"""

from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass

import mujoco
import numpy as np

from . import aero as _aero
from .model import AerobatIndex, load_model
from .params import PAPER
from .sim import SimConfig, SimulationDiverged, _check_finite, initial_state
from .trajectory import Trajectory, euler_zyx_continuous, quat_to_mat

__all__ = ["JointPID", "PID_PAPER_GAINS", "simulate_controlled", "perching_outcome", "PerchingOutcome"]

PID_PAPER_GAINS = {"kp": 0.0012, "kd": 0.0012, "ki": 0.006}
"""Section V: kp = kd = 0.0012 (N·m/rad, N·m·s/rad), ki = 0.006 (N·m/(rad·s))."""


@dataclass
class JointPID:
    """Per-hinge PID torques tracking a reference gait (see the module docstring)."""

    reference: object
    kp: float = PID_PAPER_GAINS["kp"]
    kd: float = PID_PAPER_GAINS["kd"]
    ki: float = PID_PAPER_GAINS["ki"]

    def __post_init__(self) -> None:
        for name in ("kp", "kd", "ki"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"PID gain {name} must be a finite non-negative number, got {v!r}")
        if not callable(self.reference):
            raise ValueError("reference must be a gait: reference(t) -> (θ, θ̇, θ̈)")
        self.integral = np.zeros(8)

    def reset(self) -> None:
        self.integral[:] = 0.0

    def torque(self, t: float, theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
        """u_m (8,), N·m, at time t for the given joint state (integral as accumulated so far)."""
        th_r, thd_r, _ = self.reference(t)
        return self.kp * (th_r - theta) + self.kd * (thd_r - theta_dot) + self.ki * self.integral

    def command(self, t: float, theta: np.ndarray) -> np.ndarray:
        """The position-servo command that realises :meth:`torque` with servo gains (kp, kd), rad.

        A servo with gains (kp, kd) exerts kp·(ctrl − θ) − kd·θ̇; with
        ctrl = θ_r + (kd/kp)·θ̇_r + (ki/kp)·∫e that is exactly the PID torque.
        """
        th_r, thd_r, _ = self.reference(t)
        if self.kp == 0:
            raise ValueError("command() needs kp > 0 (the servo realisation divides by kp)")
        return th_r + (self.kd / self.kp) * thd_r + (self.ki / self.kp) * self.integral

    def advance(self, t: float, theta: np.ndarray, dt: float) -> None:
        """Accumulate ∫(θ_r − θ) over a step of dt (s) that starts at t (rectangle rule)."""
        self.integral += (self.reference(t)[0] - theta) * dt


def simulate_controlled(controller, duration: float, *, aero: str | None = "quasi-steady",
                        wind=tuple(PAPER.wind), timestep: float | None = None, initial=None,
                        n_strips: int | None = None, model: mujoco.MjModel | None = None,
                        stop_on_divergence: bool = True) -> Trajectory:
    """Simulate Aerobat with its hinges driven by ``controller``'s servo law.

    The controller acts through the model's own position servos (gains
    ``controller.kp``, ``controller.kd``; command ``controller.command(t, θ, dt)``
    held over each step), integrated with ``implicitfast`` so that the servo
    damping is implicit: with weak servos a hinge's inertia can drop to
    ~4e-9 kg·m², and an explicit kd/I ≈ 3e5 s⁻¹ diverges at any practical step.
    The aero callback runs at every stage.  With ``stop_on_divergence=False`` a
    diverging run is cut at the divergence and returned (``meta["diverged_at"]``
    holds the time), since "unstable after the manoeuvre" is itself a result.
    """
    from .constraint import set_pd_gains

    cfg = SimConfig.make(duration, "pd", aero, wind, timestep, "implicitfast", n_strips, "stage", 1.0)
    m = copy.copy(model if model is not None else load_model())
    m.opt.timestep = cfg.timestep
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET) | int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL)
    set_pd_gains(m, np.full(8, controller.kp), np.full(8, controller.kd))
    ix = AerobatIndex(m)
    d = mujoco.MjData(m)
    ref = controller.reference
    d.qpos[:], d.qvel[:] = initial_state(m, ref, initial)
    n = int(round(cfg.duration / cfg.timestep))
    rows = {k: [] for k in ("time", "qpos", "qvel", "target", "torque", "angmom", "com", "comv", "af", "at")}
    hook = _aero.AeroForce(m, wind=np.array(cfg.wind), aero_model=cfg.aero, n_strips=cfg.n_strips) \
        if cfg.aero else None
    torso = ix.body["torso"]
    act = ix.actuator_id
    warn0 = np.zeros(int(mujoco.mjtWarning.mjNWARNING))
    diverged_at = None
    controller.reset()
    ctx = _aero.control_callback(hook) if hook is not None else contextlib.nullcontext()
    dt = cfg.timestep
    with ctx:
        for i in range(n + 1):
            d.ctrl[act] = controller.command(d.time + 0.5 * dt, ix.joints(d.qpos))
            mujoco.mj_forward(m, d)
            mujoco.mj_subtreeVel(m, d)
            for k, v in (("time", d.time), ("qpos", d.qpos.copy()), ("qvel", d.qvel.copy()),
                         ("target", ref(d.time)[0]), ("torque", d.actuator_force[act].copy()),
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
            "gains": {"kp": controller.kp, "kd": controller.kd, "ki": getattr(controller, "ki", 0.0)}}
    return Trajectory(time=A["time"], qpos=A["qpos"], qvel=A["qvel"], joints=ix.joints(A["qpos"]),
                      joint_rates=ix.joint_rates(A["qvel"]), target=A["target"],
                      omega_body=A["qvel"][:, 3:6].copy(), euler=euler_zyx_continuous(R),
                      angular_momentum=A["angmom"], com_pos=A["com"], com_vel=A["comv"], torque=A["torque"],
                      aero_force=A["af"], aero_torque=A["at"], meta=meta)


@dataclass(frozen=True)
class PerchingOutcome:
    """The success criterion of the controller issue, evaluated on a trajectory.

    Attributes:
        reached: the roll reached 180° ± 10° (from its value at t0) within 0.4 s of t0.
        t_reached: when, s (nan if never).
        held: after reaching, |ω_B| < 2 rad/s and the attitude within 15° of
            inverted for the following 1 s.
        max_rate_after, max_tilt_after: the worst rate (rad/s) and tilt from
            inverted (deg) over that second.
        tracking_rms: RMS of ω_B,x − φ̇_r over [t0, t0 + 2T], rad/s.
    """

    reached: bool
    t_reached: float
    held: bool
    max_rate_after: float
    max_tilt_after: float
    tracking_rms: float

    @property
    def success(self) -> bool:
        return self.reached and self.held


def perching_outcome(traj: Trajectory, roll_target, *, hold: float = 1.0) -> PerchingOutcome:
    """Judge a perching run against the success criterion (see :class:`PerchingOutcome`)."""
    t = traj.time
    t0 = roll_target.t0
    i0 = int(np.searchsorted(t, t0))
    R = traj.rotation
    # roll relative to the attitude at t0: the angle between the body z axes about body x
    z0 = R[i0][:, 2]
    inverted_z = -z0
    roll = np.unwrap(traj.euler[:, 0])
    rel = np.abs(roll - roll[i0])
    win = (t >= t0) & (t <= t0 + 0.4)
    hit = np.flatnonzero(win & (np.abs(rel - np.pi) <= np.deg2rad(10.0)))
    reached = hit.size > 0
    t_reached = float(t[hit[0]]) if reached else float("nan")
    w = roll_target.window(t)
    rms = float(np.sqrt(np.mean((traj.omega_body[w, 0] - roll_target.rate(t[w])) ** 2))) if w.any() else float("nan")
    if not reached:
        return PerchingOutcome(False, t_reached, False, float("nan"), float("nan"), rms)
    after = (t > t_reached) & (t <= t_reached + hold)
    covered = t[-1] >= t_reached + hold - 1e-9 and (traj.meta.get("diverged_at") is None)
    rate = np.linalg.norm(traj.omega_body[after], axis=1)
    cosang = np.clip(R[after][:, :, 2] @ inverted_z, -1.0, 1.0)
    tilt = np.rad2deg(np.arccos(cosang))
    max_rate = float(rate.max()) if rate.size else float("inf")
    max_tilt = float(tilt.max()) if tilt.size else float("inf")
    held = bool(covered and max_rate < 2.0 and max_tilt <= 15.0)
    return PerchingOutcome(True, t_reached, held, max_rate, max_tilt, rms)

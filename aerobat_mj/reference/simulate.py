"""The reference simulation: constrained Euler–Lagrange dynamics on SO(3), integrated by RKMK4.

Pure numpy; no MuJoCo.  Units: s, m, m/s, rad, rad/s, rad/s², kg·m²/s, N, N·m.

At every integrator stage the simulator evaluates M(q), h(q, q_d) and the
aerodynamic generalized force u = B_a·u_a, takes θ̈_c from the constraint, and
solves eq. ``accel_constraint`` for q̇_d and λ
(:func:`.dynamics.constrained_acceleration`).  Constraints:

``"exact"``        θ̈_c = θ̈_gait(t): the joints follow the gait's accelerations
                   (and, from a matching start, the gait itself).
``"closed-loop"``  θ̈_c = −k_p(θ − θ_r) − k_d(θ̇ − θ̇_r) [+ θ̈_r with
                   ``feedforward``] (eq. ``optimization_2_constraints``, k_p = k_d = 120).
``"locked"``       θ̈_c = 0: the hinges keep their initial rates (zero by
                   default), i.e. the robot is one rigid body.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..params import CLOSED_LOOP_KD, CLOSED_LOOP_KP, COST_WEIGHTS, PAPER, AerobatParams
from .aero import AERO_READINGS, DEFAULT_STRIPS, _generalized_from_wrench, _wing_wrenches
from .dynamics import _constrained_acceleration, _momenta, _terms, momentum_consistent_velocity
from .integrator import rkmk4_step
from .kinematics import _as_array, _check_rotation, _geometry, _kinematics, pack_q
from .so3 import orthogonality_error

__all__ = ["CONSTRAINTS", "ReferenceTrajectory", "simulate_reference", "initial_state"]

CONSTRAINTS = ("exact", "closed-loop", "locked")
_INITIAL_KEYS = ("R", "p", "theta", "omega_body", "pdot", "theta_dot")


@dataclass(frozen=True)
class ReferenceTrajectory:
    """A reference run sampled at every step, t = 0 included (N = steps + 1 samples).

    Attributes:
        time: (N,) s.
        R: (N, 3, 3) torso rotation R_B, world ← body.
        p: (N, 3) torso CoM p_B, world, m.
        theta: (N, 8) hinge angles, paper order, rad.
        omega_body: (N, 3) ω_B^B, rad/s.
        pdot: (N, 3) ṗ_B, world, m/s.
        theta_dot: (N, 8) hinge rates, rad/s.
        angular_momentum: (N, 3) Π about the system CoM, world, kg·m²/s.
        lam: (N, 8) constraint torques λ, N·m.
        theta_ddot_c: (N, 8) commanded hinge accelerations θ̈_c, rad/s².
        so3_error: (N,) ‖R_BᵀR_B − I‖ (Frobenius).
        com_pos, com_vel: (N, 3) system CoM position (m) and velocity (m/s), world.
        aero_force, aero_torque: (N, 2, 3) left/right wing force (N) and torque
            about the elbow (N·m), world (zero without aero).
        meta: the run's settings.
    """

    time: np.ndarray
    R: np.ndarray
    p: np.ndarray
    theta: np.ndarray
    omega_body: np.ndarray
    pdot: np.ndarray
    theta_dot: np.ndarray
    angular_momentum: np.ndarray
    lam: np.ndarray
    theta_ddot_c: np.ndarray
    so3_error: np.ndarray
    com_pos: np.ndarray
    com_vel: np.ndarray
    aero_force: np.ndarray
    aero_torque: np.ndarray
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.time.shape[0])

    def q(self, i: int) -> np.ndarray:
        """Configuration q (20,) of sample i."""
        return pack_q(self.R[i], self.p[i], self.theta[i])

    def qd(self, i: int) -> np.ndarray:
        """Velocity q_d (14,) of sample i."""
        return np.concatenate([self.omega_body[i], self.pdot[i], self.theta_dot[i]])

    def gait_cost(self, Q=COST_WEIGHTS) -> float:
        """Σ_{i≥1} z_iᵀ·diag(Q)·z_i with z = [Π; ṗ_B,z] (eq. ``optimizer``), over all samples after t = 0."""
        q = np.asarray(Q, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)):
            raise ValueError(f"Q must be 4 finite weights, got {Q!r}")
        z = np.concatenate([self.angular_momentum, self.pdot[:, 2:3]], axis=1)[1:]
        return float(np.sum(z * z * q))




def _positive(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    if not (np.isfinite(x) and x > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return x


def _gait_at(gait, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    out = gait(t)
    try:
        th, thd, thdd = (np.asarray(x, dtype=float) for x in out)
    except (TypeError, ValueError):
        raise ValueError("gait(t) must return (θ, θ̇, θ̈)") from None
    shape = np.shape(t) + (8,)
    for name, x in (("θ", th), ("θ̇", thd), ("θ̈", thdd)):
        if x.shape != shape:
            raise ValueError(f"gait(t) must return arrays of shape {shape}; its {name} has shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"gait(t) returned a non-finite {name}")
    return th, thd, thdd


def initial_state(gait, initial=None, *, constraint: str = "exact",
                  params: AerobatParams = PAPER) -> dict[str, np.ndarray]:
    """The initial state used by :func:`simulate_reference` (dict with the keys R, p, theta,
    omega_body, pdot, theta_dot).

    Defaults: R = I, p = [0, 0, 1] m, θ = θ_gait(0), θ̇ = θ̇_gait(0) (zero for
    ``constraint='locked'`` or without a gait), and (ω_B^B, ṗ_B) chosen so that
    Π(0) = 0 and the CoM is at rest ("momentum-consistent").  ``initial`` may
    be ``'rest'`` (ω_B^B = ṗ_B = 0) or a dict overriding any key; ``omega_body``
    and ``pdot`` must then be given both or neither.
    """
    if initial is not None and not isinstance(initial, (str, dict)):
        raise ValueError(f"initial must be None, 'rest' or a dict, got {type(initial).__name__}")
    if isinstance(initial, str) and initial != "rest":
        raise ValueError(f"initial must be None, 'rest' or a dict, got {initial!r}")
    given = dict(initial) if isinstance(initial, dict) else {}
    unknown = set(given) - set(_INITIAL_KEYS)
    if unknown:
        raise ValueError(f"initial has unknown keys {sorted(unknown)}; allowed: {_INITIAL_KEYS}")
    if ("omega_body" in given) != ("pdot" in given):
        raise ValueError("initial: give both 'omega_body' and 'pdot' or neither")
    if gait is not None:
        th0, thd0, _ = _gait_at(gait, 0.0)
    else:
        th0, thd0 = np.zeros(8), np.zeros(8)
    if constraint == "locked":
        thd0 = np.zeros(8)
    s = {
        "R": _check_rotation("initial['R']", _as_array("initial['R']", given.get("R", np.eye(3)), (3, 3))),
        "p": _as_array("initial['p']", given.get("p", [0.0, 0.0, 1.0]), (3,)),
        "theta": _as_array("initial['theta']", given.get("theta", th0), (8,)),
        "theta_dot": _as_array("initial['theta_dot']", given.get("theta_dot", thd0), (8,)),
    }
    if "omega_body" in given:
        s["omega_body"] = _as_array("initial['omega_body']", given["omega_body"], (3,))
        s["pdot"] = _as_array("initial['pdot']", given["pdot"], (3,))
    elif initial == "rest":
        s["omega_body"], s["pdot"] = np.zeros(3), np.zeros(3)
    else:
        q0 = pack_q(s["R"], s["p"], s["theta"])
        s["omega_body"], s["pdot"] = momentum_consistent_velocity(q0, s["theta_dot"], params)
    return s


class _GaitTable:
    """Gait samples at every half step (the RK4 stage times), with a per-call fallback."""

    def __init__(self, gait, h: float, n_steps: int) -> None:
        self.gait, self.dt = gait, 0.5 * h
        t = np.arange(2 * n_steps + 1) * self.dt
        try:
            self.table = _gait_at(gait, t)
        except (ValueError, TypeError, IndexError):
            self.table = None

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.table is not None:
            i = int(round(t / self.dt))
            if abs(i * self.dt - t) <= 1e-9 * max(1.0, abs(t)) and 0 <= i < self.table[0].shape[0]:
                return self.table[0][i], self.table[1][i], self.table[2][i]
        return _gait_at(self.gait, float(t))


def _checked(gait, duration, timestep, aero, wind, n_strips, constraint, kp, kd):
    """The arguments of :func:`simulate_reference`, validated: (T s, h s, kp, kd, wind (3,) m/s, n_strips)."""
    if constraint not in CONSTRAINTS:
        raise ValueError(f"constraint must be one of {CONSTRAINTS}, got {constraint!r}")
    if aero is not None and aero not in AERO_READINGS:
        raise ValueError(f"aero must be one of {AERO_READINGS} or None, got {aero!r}")
    if gait is None and constraint != "locked":
        raise ValueError("gait is required unless constraint='locked'")
    if gait is not None and not callable(gait):
        raise ValueError(f"gait must be callable t -> (θ, θ̇, θ̈), got {type(gait).__name__}")
    T = _positive("duration", duration)
    h = _positive("timestep", timestep)
    kp, kd = float(kp), float(kd)
    if not (np.isfinite(kp) and np.isfinite(kd)):
        raise ValueError(f"kp and kd must be finite, got {kp!r}, {kd!r}")
    wind = _as_array("wind", wind, (3,))
    if isinstance(n_strips, bool) or not isinstance(n_strips, (int, np.integer)) or n_strips < 1:
        raise ValueError(f"n_strips must be a positive integer, got {n_strips!r}")
    return T, h, kp, kd, wind, int(n_strips)


def _vector_field(table, geo, g: float, wind: np.ndarray, aero, n_strips: int, constraint: str, kp: float,
                  kd: float, feedforward: bool):
    """The reference's vector field ``field_(t, R, y) -> (ω_B, ẏ, aux)`` for RKMK4 (eq. lagrangian
    with the constraint θ̈ = θ̈_c), aux = (kinematics, motion, λ, θ̈_c, wing forces, wing torques)."""
    zeros8 = np.zeros(8)
    zero_wrench = np.zeros((2, 3))
    zero_u = np.zeros(14)

    def field_(t: float, R: np.ndarray, y: np.ndarray):
        th, nu = y[3:11], y[11:25]
        kin = _kinematics(R, y[0:3], th, geo)
        M, hq, mo = _terms(kin, nu, geo, g)
        if aero is not None:
            f, tq, tw = _wing_wrenches(kin, mo, geo, wind, aero, n_strips)
            u = _generalized_from_wrench(kin, f, tw)
        else:
            f, tq, u = zero_wrench, zero_wrench, zero_u
        if constraint == "locked":
            tc = zeros8
        else:
            ref = table(t)
            if constraint == "exact":
                tc = ref[2]
            else:
                tc = -kp * (th - ref[0]) - kd * (nu[6:14] - ref[1])
                if feedforward:
                    tc = tc + ref[2]
        qdd, lam_ = _constrained_acceleration(M, hq, u, tc)
        ydot = np.empty(25)
        ydot[0:11] = nu[3:14]
        ydot[11:25] = qdd
        return nu[0:3], ydot, (kin, mo, lam_, tc, f, tq)

    return field_


def simulate_reference(gait, duration: float, *, timestep: float = 2e-4, aero: str | None = "quasi-steady",
                       wind=(-2.0, 0.0, 0.0), n_strips: int = DEFAULT_STRIPS, gravity: bool = True,
                       initial=None, constraint: str = "exact", kp: float = CLOSED_LOOP_KP, kd: float = CLOSED_LOOP_KD,
                       feedforward: bool = False, params: AerobatParams = PAPER) -> ReferenceTrajectory:
    """Simulate the paper's model from t = 0 to ``duration`` (s) with the reference dynamics.

    Args:
        gait: callable t ↦ (θ, θ̇, θ̈), each (8,) in paper order (rad, rad/s,
            rad/s²), e.g. :class:`aerobat_mj.gait.FlappingGait`; may be ``None``
            only with ``constraint='locked'``.
        duration: simulated time, s; rounded up to a whole number of steps.
        timestep: RKMK4 step, s.
        aero: 'quasi-steady', 'paper' or None (no aerodynamics).
        wind: air velocity, world frame, m/s.
        n_strips: spanwise strips per wing.
        gravity: apply g = params.gravity along −z.
        initial: None, 'rest' or a dict; see :func:`initial_state`.
        constraint: 'exact', 'closed-loop' or 'locked' (module docstring).
        kp, kd: closed-loop gains, 1/s² and 1/s.
        feedforward: add θ̈_r to the closed-loop θ̈_c.
        params: model parameters.

    Returns:
        A :class:`ReferenceTrajectory` with every step recorded.

    Raises:
        ValueError: a bad argument (the message names it).
    """
    T, h, kp, kd, wind, n_strips = _checked(gait, duration, timestep, aero, wind, n_strips, constraint, kp, kd)
    n_steps = max(1, int(np.ceil(T / h - 1e-6)))
    g = params.gravity if gravity else 0.0
    s0 = initial_state(gait, initial, constraint=constraint, params=params)
    table = _GaitTable(gait, h, n_steps) if gait is not None else None
    geo = _geometry(params)
    field_ = _vector_field(table, geo, g, wind, aero, n_strips, constraint, kp, kd, feedforward)

    def record(i, aux):
        kin, mo, lam[i], tcs[i], af[i], at[i] = aux
        Pi[i], com[i], com_vel[i] = _momenta(kin, mo, geo)

    N = n_steps + 1
    Rs = np.empty((N, 3, 3))
    ys = np.empty((N, 25))
    lam = np.empty((N, 8))
    tcs = np.empty((N, 8))
    Pi = np.empty((N, 3))
    com = np.empty((N, 3))
    com_vel = np.empty((N, 3))
    af = np.empty((N, 2, 3))
    at = np.empty((N, 2, 3))
    R = s0["R"].copy()
    y = np.concatenate([s0["p"], s0["theta"], s0["omega_body"], s0["pdot"], s0["theta_dot"]])
    for i in range(n_steps):
        Rs[i], ys[i] = R, y
        R, y, aux = rkmk4_step(field_, i * h, R, y, h)
        record(i, aux)
    Rs[n_steps], ys[n_steps] = R, y
    _, _, aux = field_(n_steps * h, R, y)
    record(n_steps, aux)
    meta: dict[str, Any] = {
        "simulator": "aerobat_mj.reference", "integrator": "RKMK4", "timestep": h, "steps": n_steps,
        "aero": aero, "wind": wind.tolist(), "n_strips": n_strips, "gravity": bool(gravity),
        "constraint": constraint, "kp": kp, "kd": kd, "feedforward": bool(feedforward),
        "initial": initial if isinstance(initial, str) or initial is None else "custom",
        "gait": repr(gait),
    }
    return ReferenceTrajectory(
        time=np.arange(N) * h, R=Rs, p=ys[:, 0:3].copy(), theta=ys[:, 3:11].copy(),
        omega_body=ys[:, 11:14].copy(), pdot=ys[:, 14:17].copy(), theta_dot=ys[:, 17:25].copy(),
        angular_momentum=Pi, lam=lam, theta_ddot_c=tcs, so3_error=orthogonality_error(Rs),
        com_pos=com, com_vel=com_vel, aero_force=af, aero_torque=at, meta=meta)


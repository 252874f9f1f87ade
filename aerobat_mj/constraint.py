"""The joint-acceleration constraint of paper eq. ``accel_constraint``.

Two ways to make the hinges follow θ_c(t):

exact
    Solve eq. ``lagrangian_multiplier`` for λ at every integrator stage and
    apply it as joint torque, so that J_c·q̈ = θ̈_c holds to round-off.  With
    M·q̈ + h = u + J_cᵀ·λ and J_c = [0₈ₓ₆, I₈] (MuJoCo: h = qfrc_bias, u the
    passive, applied and aerodynamic generalized forces),

        λ = (J_c M⁻¹ J_cᵀ)⁻¹ · (θ̈_c − J_c M⁻¹ (u − h)).

    The paper prints (J_c M⁻¹ J_cᵀ)⁻¹·(J_c M⁻¹ (h − u) − θ̈_c), which is the
    negative of this: with its sign the joints would follow −θ̈_c (see
    docs/REPRODUCTION.md).  ``paper_sign=True`` is not offered since it does
    not track the gait at all.

pd
    The model's own position actuators, with gains from each joint's effective
    inertia of the floating system, I_j = 1/(M⁻¹)_jj, and a bandwidth:
    kp = I·ω², kv = 2ζ·I·ω.  Feed-forward enters through the command,
    ctrl = θ_r + (kv/kp)·θ̇_r + (I/kp)·θ̈_r, which makes the servo torque
    kp·(θ_r − θ) + kv·(θ̇_r − θ̇) + I·θ̈_r.

Units: rad, rad/s, rad/s², N·m; gains in N·m/rad and N·m·s/rad.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .model import AerobatIndex

__all__ = [
    "DEFAULT_BANDWIDTH_HZ",
    "DEFAULT_DAMPING_RATIO",
    "effective_inertia",
    "pd_gains",
    "set_pd_gains",
    "pd_command",
    "ExactConstraint",
    "ClosedLoopTarget",
    "lagrange_multiplier",
]

DEFAULT_BANDWIDTH_HZ = 50.0
"""PD servo bandwidth f (ω = 2π·f), Hz."""
DEFAULT_DAMPING_RATIO = 1.0
"""PD servo damping ratio ζ."""


def effective_inertia(model: mujoco.MjModel, data: mujoco.MjData, index: AerobatIndex | None = None) -> np.ndarray:
    """Each hinge's effective inertia in the floating system, 1/(M⁻¹)_jj, (8,) kg·m², paper order.

    ``data`` must hold a forwarded position (``mj_fwdPosition`` or ``mj_forward``).
    """
    ix = index or AerobatIndex(model)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)
    Minv = np.linalg.inv(M)
    return 1.0 / np.diag(Minv)[ix.dof_adr]


def pd_gains(model: mujoco.MjModel, theta: np.ndarray | None = None, *,
             bandwidth_hz: float = DEFAULT_BANDWIDTH_HZ,
             damping_ratio: float = DEFAULT_DAMPING_RATIO) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-joint PD gains from effective inertia and a bandwidth.

    Args:
        model: the Aerobat model.
        theta: (8,) pose (rad, paper order) at which to take the inertia;
            default the paper gait's mean pose.
        bandwidth_hz: servo natural frequency, Hz.
        damping_ratio: ζ.

    Returns:
        (kp (8,) N·m/rad, kv (8,) N·m·s/rad, inertia (8,) kg·m²), paper order.
    """
    if not (np.isfinite(bandwidth_hz) and bandwidth_hz > 0):
        raise ValueError(f"bandwidth_hz must be a positive number of Hz, got {bandwidth_hz!r}")
    if not (np.isfinite(damping_ratio) and damping_ratio > 0):
        raise ValueError(f"damping_ratio must be positive, got {damping_ratio!r}")
    from .gait import FlappingGait

    ix = AerobatIndex(model)
    th = FlappingGait.paper().mean.tolist() * 2 if theta is None else np.asarray(theta, float)
    d = mujoco.MjData(model)
    d.qpos[:] = model.qpos0
    ix.set_joints(d.qpos, th)
    mujoco.mj_fwdPosition(model, d)
    inertia = effective_inertia(model, d, ix)
    w = 2.0 * np.pi * bandwidth_hz
    return inertia * w * w, 2.0 * damping_ratio * inertia * w, inertia


def set_pd_gains(model: mujoco.MjModel, kp: np.ndarray, kv: np.ndarray) -> None:
    """Write position-servo gains (paper order) into the model's actuators in place."""
    ix = AerobatIndex(model)
    a = ix.actuator_id
    if np.any(a < 0):
        raise ValueError("model lacks one of the eight hinge actuators")
    model.actuator_gainprm[a, 0] = kp
    model.actuator_biasprm[a, 1] = -kp
    model.actuator_biasprm[a, 2] = -kv


def pd_command(theta, theta_dot, theta_ddot, kp, kv, inertia) -> np.ndarray:
    """Position-servo command with velocity and acceleration feed-forward, rad.

    ctrl = θ_r + (kv/kp)·θ̇_r + (I/kp)·θ̈_r (all (…, 8), paper order).
    """
    return theta + (kv / kp) * theta_dot + (inertia / kp) * theta_ddot


def lagrange_multiplier(M: np.ndarray, f: np.ndarray, theta_ddot_c: np.ndarray, dof: np.ndarray) -> np.ndarray:
    """λ of eq. ``lagrangian_multiplier`` (sign-corrected) from dense M and f = u − h.

    Args:
        M: (nv, nv) mass matrix.  f: (nv,) generalized force excluding λ.
        theta_ddot_c: (8,) constrained joint accelerations.  dof: (8,) dof
            addresses of the constrained joints (J_c selects them).
    Returns:
        λ (8,), N·m: the joint torques that make the joints accelerate at θ̈_c.
    """
    Minv = np.linalg.inv(M)
    A = Minv[np.ix_(dof, dof)]
    return np.linalg.solve(A, theta_ddot_c - (Minv @ f)[dof])

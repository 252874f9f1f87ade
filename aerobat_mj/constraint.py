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
    inertia I_j = Λ_jj, Λ = (J_c M⁻¹ J_cᵀ)⁻¹, and a bandwidth:
    kp = I·ω², kv = 2ζ·I·ω.  Feed-forward enters through the command,
    ctrl = θ_r + (kv/kp)·θ̇_r + (I/kp)·θ̈_r, which makes the servo torque
    kp·(θ_r − θ) + kv·(θ̇_r − θ̇) + I·θ̈_r.

Units: rad, rad/s, rad/s², N·m; gains in N·m/rad and N·m·s/rad.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np
from scipy.linalg import cho_factor, cho_solve

from .gait import ClosedLoopTarget, plugin_fields
from .model import AerobatIndex
from .native import layout
from .params import CLOSED_LOOP_KD, CLOSED_LOOP_KP, PAPER_T0, PERCH_RAMP_T

__all__ = [
    "DEFAULT_BANDWIDTH_HZ",
    "DEFAULT_DAMPING_RATIO",
    "effective_inertia",
    "pd_gains",
    "set_pd_gains",
    "pd_command",
    "ExactConstraint",
    "ClosedLoopTarget",
    "GAIT_STATE_SIZE",
    "gait_state",
    "lagrange_multiplier",
    "schur_multiplier",
    "inert_actuators",
]

DEFAULT_BANDWIDTH_HZ = 320.0
"""PD servo bandwidth f (ω = 2π·f), Hz."""
DEFAULT_DAMPING_RATIO = 1.0
"""PD servo damping ratio ζ."""


def effective_inertia(model: mujoco.MjModel, data: mujoco.MjData, index: AerobatIndex | None = None) -> np.ndarray:
    """Each hinge's effective inertia with the torso floating and the other hinges servo-held, (8,) kg·m².

    This is the diagonal of the joint-space inertia Λ = (J_c M⁻¹ J_cᵀ)⁻¹ of
    eq. ``lagrangian_multiplier``, paper order.  (The inertia with the other
    hinges limp, 1/(M⁻¹)_jj, is up to 100× smaller and leaves the coupled
    slow modes of a stiff servo set almost unservoed.)  ``data`` must hold a
    forwarded position (``mj_fwdPosition`` or ``mj_forward``).
    """
    ix = index or AerobatIndex(model)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)
    A = np.linalg.inv(M)[np.ix_(ix.dof_adr, ix.dof_adr)]
    return np.diag(np.linalg.inv(A)).copy()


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
    """Write position-servo gains (paper order) into the model's actuators in place.

    ``kv`` becomes the actuator's velocity gain and the hinges' joint damping is
    zeroed: the model file keeps its own (soft) servos' damping there
    (models/aerobat.xml), and the run-time servo must be the only damping.
    """
    ix = AerobatIndex(model)
    a = ix.actuator_id
    if np.any(a < 0):
        raise ValueError("model lacks one of the eight hinge actuators")
    model.actuator_gainprm[a, 0] = kp
    model.actuator_biasprm[a, 1] = -kp
    model.actuator_biasprm[a, 2] = -kv
    model.dof_damping[ix.dof_adr] = 0.0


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


def schur_multiplier(M: np.ndarray, f: np.ndarray, theta_ddot_c: np.ndarray, bdof: np.ndarray,
                     jdof: np.ndarray) -> np.ndarray:
    """λ = M_jb·q̈_b + M_jj·θ̈_c − f_j with M_bb·q̈_b = f_b − M_bj·θ̈_c (the Schur form of eq.
    ``lagrangian_multiplier``, equal to :func:`lagrange_multiplier` up to round-off): one 6×6
    Cholesky solve on the free joint's block of the dense M (nv × nv), f = u − h (nv,), θ̈_c (8,)
    rad/s², ``bdof`` the free joint's six dofs and ``jdof`` the eight hinge dofs (paper order).
    The native plugin ``aerobat.gait_constraint`` solves the same system."""
    Mbb = M[np.ix_(bdof, bdof)]
    y = f[bdof] - M[np.ix_(bdof, jdof)] @ theta_ddot_c
    qb = cho_solve(cho_factor(Mbb, lower=True), y)
    return M[np.ix_(jdof, bdof)] @ qb + M[np.ix_(jdof, jdof)] @ theta_ddot_c - f[jdof]


class ExactConstraint:
    """MuJoCo control-stage hook that enforces J_c·q̈ = θ̈_c exactly.

    At every call (every RK4 stage) it forms u − h from MuJoCo's passive,
    bias and external (``xfrc_applied``, so aero hooks must run first) forces,
    solves eq. ``lagrangian_multiplier`` for λ, and writes λ into
    ``qfrc_applied`` at the hinge dofs.  It evaluates λ in the equivalent
    Schur-complement form λ = S·θ̈_c − f_j + M_jb·M_bb⁻¹·f_b
    (S = M_jj − M_jb·M_bb⁻¹·M_bj = (J_c M⁻¹ J_cᵀ)⁻¹), with one 6×6
    Cholesky solve (:func:`schur_multiplier`); :func:`lagrange_multiplier` is
    the paper's form, and the tests check that the two agree.  The model's
    actuators must be inert and its hinges undamped (see :func:`inert_actuators`).

    Args:
        model: the Aerobat model.
        target: a gait (θ̈_c = gait θ̈) or a :class:`ClosedLoopTarget`.
    Attributes:
        lam: the last λ (8,), N·m, paper order.
        theta_ddot_c: the last θ̈_c (8,), rad/s².
    """

    def __init__(self, model: mujoco.MjModel, target) -> None:
        self.index = AerobatIndex(model)
        self.target = target
        self.dof = self.index.dof_adr
        self.qadr = self.index.qpos_adr
        nv = model.nv
        self._ext = np.zeros(nv)
        self._bodies = list(self.index.body.values())
        self.lam = np.zeros(8)
        self.theta_ddot_c = np.zeros(8)
        self._M = np.zeros((nv, nv))
        self._bdof = np.array([i for i in range(nv) if i not in set(self.dof.tolist())], dtype=np.int64)
        self._jdof = self.dof.astype(np.int64)
        if not (np.all((self.dof >= 0) & (self.dof < nv)) and np.all((self.qadr >= 0) & (self.qadr < model.nq))
                and self._bdof.size == nv - self.dof.size == 6):
            raise ValueError(f"model (nq = {model.nq}, nv = {nv}) does not have the Aerobat's free joint and "
                             "eight hinges; load it with aerobat_mj.model.load_model()")
        self._model_addr = int(getattr(model, "_address", id(model)))
        self._nv = nv

    def external_force(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """Generalized force of ``xfrc_applied`` (Jᵀ·F summed over bodies), (nv,)."""
        ext = self._ext
        ext[:] = 0.0
        xf = data.xfrc_applied
        for b in self._bodies:
            row = xf[b]
            if row.any():
                mujoco.mj_applyFT(model, data, row[0:3], row[3:6], data.xipos[b], b, ext)
        return ext

    def generalized_force(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """u − h without λ: passive − bias + external, (nv,), N or N·m."""
        return data.qfrc_passive - data.qfrc_bias + self.external_force(model, data)

    def owns(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """True if ``model`` is this hook's own (same ``mjModel`` address) and ``data`` has its nv.

        MuJoCo's control callback fires for every ``mj_forward`` in the process;
        any other model's data is left untouched.
        """
        return (int(getattr(model, "_address", id(model))) == self._model_addr
                and data.qfrc_applied.shape[0] == self._nv)

    def __call__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Solve λ and write it into ``data.qfrc_applied``; foreign (model, data) are left alone."""
        if not self.owns(model, data):
            return
        t = data.time
        if isinstance(self.target, ClosedLoopTarget):
            th = data.qpos[self.qadr]
            thd = data.qvel[self.dof]
            thdd = self.target.acceleration(t, th, thd)
        else:
            thdd = self.target(t)[2]
        f = self.generalized_force(model, data)
        mujoco.mj_fullM(model, data, self._M)
        lam = schur_multiplier(self._M, f, np.asarray(thdd, dtype=float), self._bdof, self._jdof)
        qa = data.qfrc_applied
        qa[:] = 0.0
        qa[self.dof] = lam
        self.lam = lam
        self.theta_ddot_c = thdd


GAIT_STATE_SIZE = layout.GAIT_SIZE
"""Numbers in the gait part of the ``aerobat.gait_constraint`` plugin's per-simulation state (see
:func:`gait_state`); the table of :mod:`aerobat_mj.native.layout` lays them out."""

_GAIT_DEFAULTS = {"perching": False, "t0": PAPER_T0, "T": PERCH_RAMP_T, "d": np.zeros(4), "right_sign": -1.0,
                  "closed": False, "kp": CLOSED_LOOP_KP, "kd": CLOSED_LOOP_KD, "feedforward": True, "shift": 0.0}
"""The fields a gait's ``plugin_fields()`` may leave out: no perching offset (its t0, T unused), open
loop (the paper's gains unused), no time shift."""


def gait_state(target) -> np.ndarray | None:
    """The ``aerobat.gait_constraint`` plugin state that reproduces ``target``, or None.

    ``target`` is any gait whose :func:`~aerobat_mj.gait.plugin_fields` the plugin can express (a
    :class:`~aerobat_mj.gait.FlappingGait`, a :class:`~aerobat_mj.gait.PhaseShiftedGait` of one, a
    :class:`~aerobat_mj.gait.PerchingGait` on either, or a :class:`~aerobat_mj.gait.ClosedLoopTarget`
    around any of these); anything else (an arbitrary callable) returns None: the plugin cannot
    express it and the Python path must run it.  The fields (SI, radians; a time shift of the
    flapping base in s) are packed by the layout table, :func:`aerobat_mj.native.layout.pack`, into
    :data:`GAIT_STATE_SIZE` numbers.
    """
    f = plugin_fields(target)
    if f is None:
        return None
    return layout.pack(_GAIT_DEFAULTS | f)


def inert_actuators(model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of ``model`` whose servos exert no force (for the exact constraint).

    The control callback still runs (MuJoCo skips it when actuation is
    disabled), but every actuator's gain and bias are zero, and so is the
    hinges' joint damping, which is where models/aerobat.xml keeps its servos'
    velocity gain: the exact runs see Table I's undamped hinges.
    """
    m = copy.copy(model)
    m.actuator_gainprm[:] = 0.0
    m.actuator_biasprm[:] = 0.0
    m.dof_damping[AerobatIndex(m).dof_adr] = 0.0
    return m

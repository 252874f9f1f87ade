"""Kinematics of the five-body Aerobat model (paper eq. ``rotation_matrices`` .. ``linear_position``).

Pure numpy; no MuJoCo.  Units: m, m/s, m/s², rad, rad/s, rad/s².

State.  The configuration is the paper's q = [r_B, p_B, θ_L, θ_R], stored as a
(20,) array: r_B is R_B (world ← body) flattened row by row (its rows are the
paper's r_B1, r_B2, r_B3), p_B (3,) is the torso centre of mass in the world
frame, and θ (8,) the hinge angles in paper order [θp, θm, θe, θf], left then
right.  The velocity is q_d = [ω_B^B, ṗ_B, θ̇_L, θ̇_R] (14,): the torso's angular
velocity in its own frame, the torso CoM velocity in the world frame, and the
hinge rates.  :func:`pack_q` / :func:`unpack_q` convert.

Frames.  Body B: x forward, y left, z up.  Left arm: R_A = R_z(θm)·R_x(θp),
shoulder at l1 in B, CoM at R_A·l2/2 from the shoulder, elbow at R_A·l2.  Left
wing: R_W = R_x(θe)·R_z(θf) relative to the arm, CoM at R_W·l3 from the elbow.
The right side is the mirror image through the body's x–z plane: with
S = diag(1, −1, 1), R_A,R(θ) = S·R_A,L(θ)·S = R_z(−θm)·R_x(−θp), likewise for
the wing, and every offset is S·l.  Equal angles give mirror-symmetric poses.

Jacobians.  For a point x the world velocity is
v = ṗ_B + (R_B ω_B^B) × (x − p_B) + Σ_j θ̇_j a_j × (x − o_j) over the hinges j
between the torso and x, with a_j the hinge's world axis and o_j its anchor
(shoulder for θp, θm; elbow for θe, θf).  Its Jacobian w.r.t. q_d is therefore
[−S(x − p_B)·R_B, I₃, a_j × (x − o_j) …]; column c of −S(x − p_B)·R_B is
(R_B e_c) × (x − p_B).  The world angular velocity of a body is
R_B ω_B^B + Σ_j θ̇_j a_j, and its own-frame angular velocity (the ω_F^F of
eq. ``energy``) is R_Fᵀ times that.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..params import MIRROR, PAPER, AerobatParams
from .so3 import cross, skew

__all__ = [
    "BODIES",
    "SIDES",
    "NQ",
    "NV",
    "pack_q",
    "unpack_q",
    "check_qd",
    "Kinematics",
    "kinematics",
    "body_poses",
    "body_jacobians",
    "body_velocities",
    "joint_positions",
    "point_jacobian",
]

BODIES = ("torso", "arm_left", "wing_left", "arm_right", "wing_right")
"""Body order of every (5, …) array."""
SIDES = ("left", "right")
NQ = 20
"""Length of q = [r_B (9), p_B (3), θ (8)]."""
NV = 14
"""Length of q_d = [ω_B^B (3), ṗ_B (3), θ̇ (8)]."""

SIDE_SIGN = np.array([1.0, -1.0])
"""+1 left, −1 right: the mirror sign s of S = diag(1, s, 1)."""


def _as_array(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric array of shape {shape}, got {value!r}") from None
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf: {arr.tolist()}")
    return arr


def _check_rotation(name: str, R: np.ndarray) -> np.ndarray:
    err = np.linalg.norm(R.T @ R - np.eye(3))
    det = np.linalg.det(R)
    if err > 1e-6 or det < 0:
        raise ValueError(f"{name} is not a rotation matrix (‖RᵀR − I‖ = {err:.3g}, det = {det:.3g})")
    return R


def pack_q(R, p, theta) -> np.ndarray:
    """q = [r_B, p_B, θ] (20,) from R_B (3, 3), p_B (3,) in m and θ (8,) in rad.

    Raises:
        ValueError: wrong shape, NaN/inf, or R_B not a rotation (‖RᵀR − I‖ > 1e-6 or det < 0).
    """
    R = _check_rotation("R", _as_array("R", R, (3, 3)))
    return np.concatenate([R.ravel(), _as_array("p", p, (3,)), _as_array("theta", theta, (8,))])


def unpack_q(q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R_B (3, 3), p_B (3,) m, θ (8,) rad) from q (20,).

    Raises:
        ValueError: wrong shape, NaN/inf, or a non-rotation R_B (the message names ``q``).
    """
    q = _as_array("q", q, (NQ,))
    R = _check_rotation("q[0:9] (R_B)", q[0:9].reshape(3, 3).copy())
    return R, q[9:12].copy(), q[12:20].copy()


def check_qd(qd, name: str = "qd") -> np.ndarray:
    """Validate q_d (14,): [ω_B^B rad/s, ṗ_B m/s, θ̇ rad/s]; raises ValueError naming ``name``."""
    return _as_array(name, qd, (NV,))


class _Geometry:
    """Constants of the model derived once from an :class:`AerobatParams`."""

    def __init__(self, params: AerobatParams) -> None:
        s = SIDE_SIGN
        mirror = np.stack([np.eye(3), MIRROR])                      # S per side
        self.params = params
        self.l1 = mirror @ np.asarray(params.l1, dtype=float)       # (2, 3) in B
        self.l2 = mirror @ np.asarray(params.l2, dtype=float)       # (2, 3) in A
        self.l3 = mirror @ np.asarray(params.l3, dtype=float)       # (2, 3) in W
        # R_x, R_z, R_x, R_z for [θp, θm, θe, θf] as P0 + cos·Pc + sin·Ps; the
        # mirrored side turns the other way: sin(−θ) = −sin θ.
        P0, Pc, Ps = np.zeros((4, 3, 3)), np.zeros((4, 3, 3)), np.zeros((4, 3, 3))
        for j, kind in enumerate("xzxz"):
            a, b, c = (0, 1, 2) if kind == "x" else (2, 0, 1)
            P0[j, a, a] = 1.0
            Pc[j, b, b] = Pc[j, c, c] = 1.0
            Ps[j, b, c], Ps[j, c, b] = -1.0, 1.0
        self.P0, self.Pc = P0, Pc
        self.Ps = s[:, None, None, None] * Ps                       # (2, 4, 3, 3)
        self.sign = s
        self.sign_axes = s[:, None, None]
        # points [arm CoM, wing CoM, elbow] × lever columns [ω×3, θp, θm, θe, θf]
        mask = np.ones((3, 7, 1))
        mask[[0, 2], 5:7] = 0.0
        self.point_mask = mask
        self.m = np.array([params.m_body, params.m_arm, params.m_wing, params.m_arm, params.m_wing])
        self.I = np.stack([params.I_body, params.I_arm, params.I_wing, params.I_arm, params.I_wing]).astype(float)
        self.weights = np.concatenate([np.repeat(self.m, 3), self.I.ravel()])   # (30,)
        torso_lin = np.zeros((1, 3, NV))
        torso_lin[0, :, 3:6] = np.eye(3)
        self.torso_lin = torso_lin
        torso_ang_body = np.zeros((1, 3, NV))
        torso_ang_body[0, :, 0:3] = np.eye(3)
        self.torso_ang_body = torso_ang_body
        # chain points per side [torso, shoulder, arm CoM, elbow, wing CoM]: which levers add up
        self.chain = np.array([[0.0, 0, 0, 0, 0], [0, 1, 0, 0, 0], [0, 1, 1, 0, 0], [0, 1, 0, 1, 0],
                               [0, 1, 0, 1, 1]])
        # frame spinning each lever, among [torso, after θm, arm, after θe, wing]
        self.spin_index = np.array([0, 0, 2, 2, 4])
        # BODIES among the flattened (side, slot) arrays of 2 × 5 chain entries
        self.body_slots = np.array([0, 2, 4, 7, 9])
        # q_d indices of the hinge rates in chain order [θm, θp, θe, θf] per side
        self.chain_rates = 6 + np.array([1, 0, 2, 3, 5, 4, 6, 7])
        self.eye3 = np.eye(3)
        self.paper_from_chain = np.array([1, 0, 2, 3])
        self.ez = np.array([0.0, 0.0, 1.0])


_GEOMETRY: dict[int, tuple[AerobatParams, _Geometry]] = {}


def _geometry(params: AerobatParams) -> _Geometry:
    hit = _GEOMETRY.get(id(params))
    if hit is not None and hit[0] is params:
        return hit[1]
    geo = _Geometry(params)
    _GEOMETRY[id(params)] = (params, geo)
    return geo


class Kinematics(NamedTuple):
    """Positions, rotations, hinge axes and velocity Jacobians of one configuration.

    All vectors are in the world frame, m; Jacobians map q_d (14,) to m/s or rad/s.

    Attributes:
        R_B: (3, 3) torso rotation, world ← body.
        p_B: (3,) torso CoM, m.
        rotation: (5, 3, 3) world ← body rotation of each body (order :data:`BODIES`).
        com: (5, 3) centre of mass of each body, m.
        shoulder, elbow: (2, 3) hinge anchors of the left and right side, m.
        axes: (2, 4, 3) world unit axes of the hinges [θp, θm, θe, θf] per side.
        jac_lin: (5, 3, 14) world CoM velocity Jacobians.
        jac_ang: (5, 3, 14) world angular-velocity Jacobians.
        jac_ang_body: (5, 3, 14) angular-velocity Jacobians in each body's own frame.
        jac_elbow: (2, 3, 14) world velocity Jacobians of the elbows.
        levers: (2, 5, 3) per side, each chain point from its parent:
            [0 (torso), shoulder − p_B, arm CoM − shoulder, elbow − shoulder,
            wing CoM − elbow], m.
        chain_axes: (2, 4, 3) the hinge axes in the order they sit along the
            arm, [a_m, a_p, a_e, a_f].
    """

    R_B: np.ndarray
    p_B: np.ndarray
    rotation: np.ndarray
    com: np.ndarray
    shoulder: np.ndarray
    elbow: np.ndarray
    axes: np.ndarray
    jac_lin: np.ndarray
    jac_ang: np.ndarray
    jac_ang_body: np.ndarray
    jac_elbow: np.ndarray
    levers: np.ndarray
    chain_axes: np.ndarray


def _kinematics(R: np.ndarray, p: np.ndarray, theta: np.ndarray, geo: _Geometry) -> Kinematics:
    """Unchecked :func:`kinematics` from R_B, p_B, θ (the simulator's hot path)."""
    th = theta.reshape(2, 4)
    c = np.cos(th)[..., None, None]
    s = np.sin(th)[..., None, None]
    E = geo.P0 + c * geo.Pc + s * geo.Ps                  # (2, 4, 3, 3): [Rx(θp), Rz(θm), Rx(θe), Rz(θf)]
    RM = R @ E[:, 1]                                      # after the mediolateral hinge
    RA = RM @ E[:, 0]                                     # arm
    RE = RA @ E[:, 2]                                     # after the elbow hinge
    RW = RE @ E[:, 3]                                     # wing
    chain_axes = np.empty((2, 4, 3))                      # [a_m, a_p, a_e, a_f]
    chain_axes[:, 0] = R[:, 2]
    chain_axes[:, 1] = RM[:, :, 0]
    chain_axes[:, 2] = RA[:, :, 0]
    chain_axes[:, 3] = RE[:, :, 2]
    chain_axes *= geo.sign_axes                           # mirrored hinges have negated axes
    axes = chain_axes[:, geo.paper_from_chain]
    rs = geo.l1 @ R.T                                     # shoulder − p_B
    dA = (RA @ geo.l2[:, :, None])[..., 0]                # shoulder → elbow
    dW = (RW @ geo.l3[:, :, None])[..., 0]                # elbow → wing CoM
    xE = rs + dA
    pts = np.empty((2, 3, 3))                             # [arm CoM, wing CoM, elbow] − p_B
    pts[:, 0] = rs + 0.5 * dA
    pts[:, 1] = xE + dW
    pts[:, 2] = xE
    # columns [R e_x, R e_y, R e_z, a_p, a_m, a_e, a_f] with anchors [p_B ×3, shoulder ×2, elbow ×2]
    dirs = np.empty((2, 7, 3))
    dirs[:, 0:3] = R.T
    dirs[:, 3:7] = axes
    anchors = np.zeros((2, 1, 7, 3))
    anchors[:, 0, 3:5] = rs[:, None]
    anchors[:, 0, 5:7] = xE[:, None]
    lever = (pts[:, :, None, :] - anchors) * geo.point_mask           # (2, 3, 7, 3)
    cols = np.swapaxes(cross(dirs[:, None], lever), -1, -2)          # (2, 3, 3, 7)
    Jp = np.zeros((2, 3, 3, NV))                                     # [arm CoM, wing CoM, elbow]
    Jp[..., 0:3] = cols[..., 0:3]
    Jp[..., 3:6] = geo.eye3
    Jp[0, ..., 6:10] = cols[0, ..., 3:7]
    Jp[1, ..., 10:14] = cols[1, ..., 3:7]
    axT = np.swapaxes(axes, -1, -2)
    jac_ang = np.zeros((5, 3, NV))
    jac_ang[:, :, 0:3] = R
    jac_ang[1, :, 6:8] = axT[0, :, 0:2]
    jac_ang[2, :, 6:10] = axT[0]
    jac_ang[3, :, 10:12] = axT[1, :, 0:2]
    jac_ang[4, :, 10:14] = axT[1]
    rot = np.empty((5, 3, 3))
    rot[0] = R
    rot[1::2] = RA
    rot[2::2] = RW
    com = np.empty((5, 3))
    com[0] = p
    com[1:] = (pts[:, 0:2] + p).reshape(4, 3)
    jac_ang_body = np.swapaxes(rot, -1, -2) @ jac_ang
    jac_ang_body[0] = geo.torso_ang_body[0]
    jac_lin = np.concatenate([geo.torso_lin, Jp[:, 0:2].reshape(4, 3, NV)])
    levers = np.zeros((2, 5, 3))
    levers[:, 1] = rs
    levers[:, 2] = 0.5 * dA
    levers[:, 3] = dA
    levers[:, 4] = dW
    return Kinematics(R_B=R, p_B=p, rotation=rot, com=com, shoulder=rs + p, elbow=xE + p, axes=axes,
                      jac_lin=jac_lin, jac_ang=jac_ang, jac_ang_body=jac_ang_body, jac_elbow=Jp[:, 2],
                      levers=levers, chain_axes=chain_axes)


def kinematics(q, params: AerobatParams = PAPER) -> Kinematics:
    """All positions, rotations and Jacobians of configuration q (20,); see :class:`Kinematics`."""
    R, p, theta = unpack_q(q)
    return _kinematics(R, p, theta, _geometry(params))


def body_poses(q, params: AerobatParams = PAPER) -> tuple[np.ndarray, np.ndarray]:
    """(rotation (5, 3, 3) world ← body, CoM (5, 3) in m) of the bodies :data:`BODIES`."""
    k = kinematics(q, params)
    return k.rotation, k.com


def joint_positions(q, params: AerobatParams = PAPER) -> tuple[np.ndarray, np.ndarray]:
    """(shoulders (2, 3), elbows (2, 3)), left then right, world frame, m."""
    k = kinematics(q, params)
    return k.shoulder, k.elbow


def body_jacobians(q, params: AerobatParams = PAPER, *, frame: str = "world") -> tuple[np.ndarray, np.ndarray]:
    """(J_lin (5, 3, 14), J_ang (5, 3, 14)) of the five bodies w.r.t. q_d.

    J_lin maps q_d to the world CoM velocity (m/s); J_ang to the angular velocity
    (rad/s), in the world frame or, with ``frame='body'``, in each body's own frame.
    """
    if frame not in ("world", "body"):
        raise ValueError(f"frame must be 'world' or 'body', got {frame!r}")
    k = kinematics(q, params)
    return k.jac_lin, (k.jac_ang if frame == "world" else k.jac_ang_body)


def body_velocities(q, qd, params: AerobatParams = PAPER, *, frame: str = "world") -> tuple[np.ndarray, np.ndarray]:
    """(angular velocity (5, 3) rad/s, CoM velocity (5, 3) m/s, world) of the bodies.

    ``frame='body'`` returns each body's angular velocity in its own frame (ω_F^F).
    """
    qd = check_qd(qd)
    Jl, Jw = body_jacobians(q, params, frame=frame)
    return Jw @ qd, Jl @ qd


def point_jacobian(q, body: str, point, params: AerobatParams = PAPER) -> np.ndarray:
    """(3, 14) world linear-velocity Jacobian of a point fixed on ``body``.

    Args:
        q: configuration (20,).
        body: one of :data:`BODIES`.
        point: (3,) the point in ``body``'s frame, m, relative to the body's
            joint origin (torso: its CoM p_B; arm: the shoulder; wing: the elbow).
    """
    if body not in BODIES:
        raise ValueError(f"body must be one of {BODIES}, got {body!r}")
    pt = _as_array("point", point, (3,))
    k = kinematics(q, params)
    i = BODIES.index(body)
    x = k.rotation[i] @ pt
    J = np.zeros((3, NV))
    J[:, 3:6] = np.eye(3)
    if body == "torso":
        J[:, 0:3] = -skew(x) @ k.R_B
        return J
    side = 0 if body.endswith("left") else 1
    on_wing = body.startswith("wing")
    x = x + (k.elbow[side] if on_wing else k.shoulder[side])
    J[:, 0:3] = -skew(x - k.p_B) @ k.R_B
    base = 6 + 4 * side
    ax = k.axes[side]
    J[:, base + 0] = cross(ax[0], x - k.shoulder[side])
    J[:, base + 1] = cross(ax[1], x - k.shoulder[side])
    if on_wing:
        J[:, base + 2] = cross(ax[2], x - k.elbow[side])
        J[:, base + 3] = cross(ax[3], x - k.elbow[side])
    return J

"""Centre of mass and the angular momentum Π about it (paper eq. center_of_mass, angular_momentum).

Units: m, m/s, kg·m²/s, world frame.  Two independent evaluations are
provided: :func:`angular_momentum` sums the paper's per-body terms
R_F·Î_F·ω_F^F + m_F·(p_F − p_CoM)×ṗ_F from MuJoCo's body poses and
velocities, and :func:`subtree_angular_momentum` asks MuJoCo
(``mj_subtreeVel``).  Tests check that they agree.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .model import BODY_NAMES, AerobatIndex

__all__ = [
    "center_of_mass",
    "body_velocities",
    "angular_momentum",
    "subtree_angular_momentum",
    "momentum_matrices",
    "zero_momentum_free_velocity",
    "momentum_connection",
    "INERT_MAP",
    "spatial_momentum",
]


def _ids(model: mujoco.MjModel, index: AerobatIndex | None) -> np.ndarray:
    ix = index or AerobatIndex(model)
    return np.array([ix.body[n] for n in BODY_NAMES])


def center_of_mass(model: mujoco.MjModel, data: mujoco.MjData, index: AerobatIndex | None = None) -> np.ndarray:
    """p_CoM = Σ m_F p_F / Σ m_F over the five bodies, m (needs forwarded positions)."""
    ids = _ids(model, index)
    m = model.body_mass[ids]
    return (m[:, None] * data.xipos[ids]).sum(0) / m.sum()


def body_velocities(model: mujoco.MjModel, data: mujoco.MjData,
                    index: AerobatIndex | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World-frame CoM velocities ṗ_F (5, 3) m/s and angular velocities ω_F (5, 3) rad/s.

    Order: torso, arm_left, wing_left, arm_right, wing_right.  Needs
    ``mj_fwdPosition`` and ``mj_fwdVelocity`` (``cvel``) to have run.
    """
    ids = _ids(model, index)
    root = model.body_rootid[ids[0]]
    w = data.cvel[ids, 0:3]
    v = data.cvel[ids, 3:6] + np.cross(w, data.xipos[ids] - data.subtree_com[root])
    return v, w


def angular_momentum(model: mujoco.MjModel, data: mujoco.MjData, index: AerobatIndex | None = None) -> np.ndarray:
    """Π about the system CoM, world frame, kg·m²/s, summed body by body (eq. angular_momentum).

    Each body contributes R_F·Î_F·R_Fᵀ·ω_F + m_F·(p_F − p_CoM)×ṗ_F, with ω_F
    its world-frame angular velocity (the paper writes the same term with
    frame-relative rotations).
    """
    ids = _ids(model, index)
    v, w = body_velocities(model, data, index)
    com = center_of_mass(model, data, index)
    m = model.body_mass[ids]
    out = np.zeros(3)
    for k, b in enumerate(ids):
        R = data.ximat[b].reshape(3, 3)
        out += R @ (model.body_inertia[b] * (R.T @ w[k]))
        out += m[k] * np.cross(data.xipos[b] - com, v[k])
    return out


def subtree_angular_momentum(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """MuJoCo's angular momentum of the torso subtree about its CoM, world frame, kg·m²/s."""
    mujoco.mj_subtreeVel(model, data)
    return data.subtree_angmom[AerobatIndex(model).body["torso"]].copy()


def momentum_matrices(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """(J_com (3, nv), A_Π (3, nv)): CoM velocity = J_com·qvel, Π = A_Π·qvel.

    Needs forwarded positions.  Used to build momentum-consistent initial states.
    """
    torso = AerobatIndex(model).body["torso"]
    jc = np.zeros((3, model.nv))
    mujoco.mj_jacSubtreeCom(model, data, jc, torso)
    am = np.zeros((3, model.nv))
    mujoco.mj_angmomMat(model, data, am, torso)
    return jc, am


def _zero_momentum_system(model: mujoco.MjModel, data: mujoco.MjData,
                          index: AerobatIndex) -> tuple[np.ndarray, np.ndarray]:
    """(A_free (6, 6), A_hinge (6, 8)): [CoM velocity; Π] = A_free·v_free + A_hinge·θ̇ (forwarded positions)."""
    jc, am = momentum_matrices(model, data)
    A = np.vstack([jc, am])
    return A[:, index.free_dof], A[:, index.dof_adr]


def zero_momentum_free_velocity(model: mujoco.MjModel, data: mujoco.MjData, theta_dot: np.ndarray,
                                index: AerobatIndex | None = None) -> np.ndarray:
    """The free joint's velocity (6,: linear m/s world, angular rad/s body) that makes the CoM velocity
    and Π zero while the hinges move at ``theta_dot`` (8,, rad/s, paper order); needs forwarded
    positions.  The momentum-consistent initial state of every simulator here."""
    ix = index or AerobatIndex(model)
    A_free, A_hinge = _zero_momentum_system(model, data, ix)
    return np.linalg.solve(A_free, -A_hinge @ theta_dot)


def momentum_connection(model: mujoco.MjModel, data: mujoco.MjData,
                        index: AerobatIndex | None = None) -> np.ndarray:
    """The "mechanical connection" (6, 8): the free joint's velocity per unit hinge rate at zero CoM
    velocity and zero Π (the linear part m/s per rad/s, then the body rates rad/s per rad/s), at the
    forwarded pose: :func:`zero_momentum_free_velocity` is this matrix applied to θ̇ (up to round-off)."""
    ix = index or AerobatIndex(model)
    A_free, A_hinge = _zero_momentum_system(model, data, ix)
    return np.linalg.solve(A_free, -A_hinge)


def _inert_map() -> np.ndarray:
    """(10·6, 6) map from cinert ⊗ cvel to the spatial momentum (mju_mulInertVec), per body."""
    T = np.zeros((10, 6, 6))
    # (cinert index, velocity index, output row, sign), from mju_mulInertVec
    terms = [
        (0, 0, 0, 1), (3, 1, 0, 1), (4, 2, 0, 1), (8, 4, 0, -1), (7, 5, 0, 1),
        (3, 0, 1, 1), (1, 1, 1, 1), (5, 2, 1, 1), (8, 3, 1, 1), (6, 5, 1, -1),
        (4, 0, 2, 1), (5, 1, 2, 1), (2, 2, 2, 1), (7, 3, 2, -1), (6, 4, 2, 1),
        (8, 1, 3, 1), (7, 2, 3, -1), (9, 3, 3, 1),
        (6, 2, 4, 1), (8, 0, 4, -1), (9, 4, 4, 1),
        (7, 0, 5, 1), (6, 1, 5, -1), (9, 5, 5, 1),
    ]
    for p, k, j, s in terms:
        T[p, k, j] = s
    return T.reshape(60, 6)


INERT_MAP = _inert_map()
"""(60, 6) map from the per-body products cinert_p·cvel_k to the spatial momentum [Π; p] (mju_mulInertVec)."""


def spatial_momentum(cinert: np.ndarray, cvel: np.ndarray, tree) -> np.ndarray:
    """Spatial momentum of the bodies ``tree`` about the subtree CoM, world frame: (nsim, 6) = [Π; p].

    Π in kg·m²/s, p in kg·m/s: Σ_b cinert_b·cvel_b (MuJoCo's com-based inertias and velocities).
    """
    C = cinert[:, tree]
    V = cvel[:, tree]
    M = np.matmul(C.transpose(0, 2, 1), V)  # (nsim, 10, 6): Σ_b cinert_b,p · cvel_b,k
    return M.reshape(M.shape[0], 60) @ INERT_MAP

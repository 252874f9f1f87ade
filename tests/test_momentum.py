"""Π about the centre of mass (eq. angular_momentum) against MuJoCo's subtree momentum."""

from __future__ import annotations

import numpy as np
from _states import random_data, roundoff

from aerobat_mj.model import BODY_NAMES
from aerobat_mj.momentum import (
    angular_momentum,
    body_velocities,
    center_of_mass,
    momentum_matrices,
    subtree_angular_momentum,
)

# Round-off model of the comparisons below.  Each side is a different sequence of float64 operations
# (ours: a five-body sum; MuJoCo's: a recursive subtree sum, or a Jacobian times qvel), each about 32
# roundings long: three body levels of a 6-vector velocity transform (~6 each), two 3×3 rotations (~6), a
# cross product (~2), the five-body sum (5) and the 14-dof sum of a Jacobian product.  Both sides: 64.
N_OPS = 64


def _scales(model, d, index) -> tuple[float, float, float]:
    """Magnitudes of the terms summed into Π (kg·m²/s), p_CoM (m) and ṗ_CoM (m/s).

    The gross terms, not the results: Π = Σ m_F (p_F − p_CoM) × ṗ_F + I_F ω_F cancels (the torso's
    translation drops out of it) and MuJoCo forms it from world-frame positions, so the scale uses both
    lever arms |p_F − p_CoM| and |p_F|, and every ṗ_F includes its ω × p part.
    """
    ids = np.array([index.body[n] for n in BODY_NAMES])
    v, w = body_velocities(model, d, index)
    com = center_of_mass(model, d, index)
    m = model.body_mass[ids]
    p = d.xipos[ids]
    lever = np.linalg.norm(p - com, axis=1) + np.linalg.norm(p, axis=1)
    speed = np.linalg.norm(v, axis=1) + np.linalg.norm(w, axis=1) * np.linalg.norm(p, axis=1)
    pi_scale = np.sum(m * lever * speed + model.body_inertia[ids].max(1) * np.linalg.norm(w, axis=1))
    return float(pi_scale), float(np.abs(p).max()), float(np.sum(m * speed) / m.sum())


def test_body_sum_equals_mujoco_subtree(model, index, rng):
    """The bound is ~1e-15 kg·m²/s against |Π| ~ 1e-3: a missing spin term I·ω (~1e-5), a CoM offset or a
    wrong frame in any of the five bodies fails it by orders of magnitude."""
    for _ in range(30):
        d = random_data(model, index, rng, speed=4.0)
        s_pi, s_p, s_v = _scales(model, d, index)
        pi = angular_momentum(model, d, index)
        np.testing.assert_allclose(pi, subtree_angular_momentum(model, d), rtol=0, atol=roundoff(N_OPS, s_pi))
        # p_CoM: a 5-term weighted mean on both sides (5 products, 4 sums, 1 division each)
        np.testing.assert_allclose(center_of_mass(model, d, index), d.subtree_com[index.body["torso"]],
                                   rtol=0, atol=roundoff(2 * 10, s_p))
        sensor = d.sensor("angular_momentum").data
        np.testing.assert_allclose(sensor, pi, rtol=0, atol=roundoff(N_OPS, s_pi))
        jc, am = momentum_matrices(model, d)
        np.testing.assert_allclose(am @ d.qvel, pi, rtol=0, atol=roundoff(N_OPS, s_pi))
        np.testing.assert_allclose(jc @ d.qvel, d.subtree_linvel[index.body["torso"]], rtol=0,
                                   atol=roundoff(N_OPS, s_v))

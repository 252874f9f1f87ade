"""Π about the centre of mass (eq. angular_momentum) against MuJoCo's subtree momentum."""

from __future__ import annotations

import numpy as np
from _states import random_data

from aerobat_mj.momentum import angular_momentum, center_of_mass, momentum_matrices, subtree_angular_momentum


def test_body_sum_equals_mujoco_subtree(model, index, rng):
    for _ in range(30):
        d = random_data(model, index, rng, speed=4.0)
        pi = angular_momentum(model, d, index)
        np.testing.assert_allclose(pi, subtree_angular_momentum(model, d), rtol=1e-10, atol=1e-16)
        np.testing.assert_allclose(center_of_mass(model, d, index), d.subtree_com[index.body["torso"]], atol=1e-14)
        sensor = d.sensor("angular_momentum").data
        np.testing.assert_allclose(sensor, pi, rtol=1e-10, atol=1e-16)
        jc, am = momentum_matrices(model, d)
        np.testing.assert_allclose(am @ d.qvel, pi, rtol=1e-10, atol=1e-16)
        np.testing.assert_allclose(jc @ d.qvel, d.subtree_linvel[index.body["torso"]], rtol=1e-10, atol=1e-14)

"""Gaits of eq. desired_trajectory, offset_trajectory and target_angular_velocity."""

from __future__ import annotations

import numpy as np
import pytest

from aerobat_mj.gait import FlappingGait, PerchingGait, PerchingOffset, RollTarget
from aerobat_mj.params import PAPER_K1_DEG


def test_paper_gait_parameters():
    g = FlappingGait.paper()
    np.testing.assert_allclose(g.k1_degrees, PAPER_K1_DEG, rtol=1e-12)
    assert g.frequency_hz == 10.0 and g.period == pytest.approx(0.1)
    th, thd, thdd = g(0.0)
    assert th.shape == thd.shape == thdd.shape == (8,)
    np.testing.assert_array_equal(th[:4], th[4:])  # mirror convention: same angles both sides
    # θ_p(0) = A_p + θ̄_p
    assert np.rad2deg(th[0]) == pytest.approx(-75.3 + 45.0)


def test_derivatives_are_consistent():
    g = FlappingGait.from_k1(np.array([-70, -10, -40, 5, 40, 15, 25, 30, -80, -100, -90.0]))
    t = np.linspace(0, 0.3, 31)
    h = 1e-6
    th, thd, thdd = g(t)
    np.testing.assert_allclose((g(t + h)[0] - g(t - h)[0]) / (2 * h), thd, atol=1e-6)
    np.testing.assert_allclose((g(t + h)[1] - g(t - h)[1]) / (2 * h), thdd, rtol=1e-6, atol=1e-4)
    # scalar fast path equals the vectorised path
    for k, tk in enumerate(t):
        for a, b in zip(g(float(tk)), (th[k], thd[k], thdd[k])):
            np.testing.assert_allclose(a, b, atol=1e-12)
    assert th.shape == (31, 8)


def test_periodic():
    g = FlappingGait.paper()
    for a, b in zip(g(0.0123), g(0.0123 + 3 * g.period)):
        np.testing.assert_allclose(a, b, atol=1e-9)


def test_offset_is_a_triangle_and_antisymmetric():
    o = PerchingOffset(d=np.deg2rad([-55.7, 0, 0, -16.6]), t0=1.0, T=0.2)
    t = np.array([0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5])
    th, thd, thdd = o(t)
    s = np.array([0, 0, 0.5, 1.0, 0.5, 0, 0])
    np.testing.assert_allclose(th[:, 0], s * np.deg2rad(-55.7), atol=1e-12)
    np.testing.assert_allclose(th[:, 4], -th[:, 0])  # the paper's equal offsets are opposite when mirrored
    np.testing.assert_allclose(thd[2, :4], o.d / o.T)
    np.testing.assert_allclose(thd[4, :4], -o.d / o.T)
    assert np.all(thdd == 0)
    m = PerchingOffset(d=o.d, t0=1.0, T=0.2, symmetry="mirror")
    np.testing.assert_allclose(m(1.1)[0][4:], m(1.1)[0][:4])


def test_perching_gait_superimposes():
    p = PerchingGait.paper()
    t = 1.2
    np.testing.assert_allclose(p(t)[0], p.base(t)[0] + p.offset(t)[0])


def test_roll_target_consistent_derivative():
    r = RollTarget(t0=1.0, T=0.2)
    t = np.linspace(0.9, 1.5, 61)
    h = 1e-7
    fd = (r.angle(t + h) - r.angle(t - h)) / (2 * h)
    np.testing.assert_allclose(r.rate(t), fd, rtol=1e-6, atol=1e-6)
    lit = RollTarget(t0=1.0, T=0.2, literal=True)
    np.testing.assert_allclose(lit.rate(t), 0.5 * r.rate(t))
    # a smooth 180° (× tanh 3) roll across [t0, t0 + 2T]
    assert r.angle(1.4) - r.angle(1.0) == pytest.approx(np.pi * np.tanh(3.0))
    assert r.window(np.array([0.99, 1.0, 1.4, 1.41])).tolist() == [False, True, True, False]


def test_bad_parameters_are_clear():
    with pytest.raises(ValueError, match="k1_degrees"):
        FlappingGait.from_k1([1, 2, 3])
    with pytest.raises(ValueError, match="finite"):
        FlappingGait.from_k1([np.nan] * 11)
    with pytest.raises(ValueError, match="frequency_hz"):
        FlappingGait.from_k1(PAPER_K1_DEG, frequency_hz=0)
    with pytest.raises(ValueError, match="T must"):
        PerchingOffset(d=np.zeros(4), T=-1)
    with pytest.raises(ValueError, match="symmetry"):
        PerchingOffset(d=np.zeros(4), symmetry="left")
    with pytest.raises(ValueError, match="time"):
        FlappingGait.paper()(np.array([np.nan]))

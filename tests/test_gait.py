"""Gaits of eq. desired_trajectory, offset_trajectory and target_angular_velocity."""

from __future__ import annotations

import numpy as np
import pytest
from _states import roundoff

from aerobat_mj.gait import FlappingGait, PerchingGait, PerchingOffset, RollTarget
from aerobat_mj.params import PAPER_K1_DEG


def test_paper_gait_parameters():
    g = FlappingGait.paper()
    # degrees → radians → degrees: two roundings, and (π/180)·(180/π) is 1 only to ~2 eps: 4 eps relative
    np.testing.assert_allclose(g.k1_degrees, PAPER_K1_DEG, rtol=roundoff(4, 1.0), atol=0)
    assert g.frequency_hz == 10.0 and g.period == pytest.approx(0.1)
    th, thd, thdd = g(0.0)
    assert th.shape == thd.shape == thdd.shape == (8,)
    # mirror convention: same angles both sides.  Bit-identical: both halves are the same operations on
    # the same (duplicated) parameters
    np.testing.assert_array_equal(th[:4], th[4:])
    # θ_p(0) = A_p + θ̄_p
    assert np.rad2deg(th[0]) == pytest.approx(-75.3 + 45.0)


def _harmonic_scales(g: FlappingGait) -> list[np.ndarray]:
    """|A|·ωᵏ (+ |θ̄| for k = 0) per joint, k = 0..4: the size of θ, θ̇, θ̈ and of the next two
    derivatives (rad/sᵏ), the scale of every error bound on the gait."""
    a, w = np.abs(np.concatenate([g.amplitude, g.amplitude])), g.omega
    return [a + np.abs(np.concatenate([g.mean, g.mean]))] + [a * w**k for k in range(1, 5)]


def _within(actual, expected, bound) -> None:
    """|actual − expected| ≤ bound element-wise (bound broadcasts: one per joint)."""
    err = np.abs(np.asarray(actual) - np.asarray(expected))
    assert np.all(err <= bound), f"max error/bound {np.max(err / bound):.3g}"


def test_derivatives_are_consistent():
    g = FlappingGait.from_k1(np.array([-70, -10, -40, 5, 40, 15, 25, 30, -80, -100, -90.0]))
    t = np.linspace(0, 0.3, 31)
    h = 1e-6
    th, thd, thdd = g(t)
    s = _harmonic_scales(g)
    # central difference: truncation h²/6·|f'''| plus round-off of f over 2h and of t ± h (a shift of
    # eps·|t| in time moves f by |f'|·eps·|t|).  A derivative off by a factor ω, a sign or a phase fails
    # it by orders of magnitude (|θ̇| up to ~45 rad/s, bound ~5e-8 rad/s).
    for k in (0, 1):
        fd = (g(t + h)[k] - g(t - h)[k]) / (2 * h)
        bound = h**2 / 6 * s[k + 3] + (roundoff(8, s[k]) + roundoff(4, s[k + 1] * t.max())) / h
        _within(fd, (thd, thdd)[k], bound)
    # scalar fast path equals the vectorised path: the same arithmetic, but np.sin/np.cos may run a
    # different (SIMD) implementation per array length, each within 4 ulp: 8 ulp of the result's scale,
    # plus 2 roundings for the final product and sum.  A stale phase or a missing ω fails it.
    for k, tk in enumerate(t):
        for a, b, sc in zip(g(float(tk)), (th[k], thd[k], thdd[k]), s):
            _within(a, b, roundoff(10, sc))
    assert th.shape == (31, 8)


def test_periodic():
    g = FlappingGait.paper()
    t, t3 = 0.0123, 0.0123 + 3 * g.period
    # the phase ω·t + φ is rounded differently at t and t + 3T: 3T, t + 3T, ω·t and + φ each round
    # (4 roundings of |ω·t3| + |φ|); θ⁽ᵏ⁾ moves by |A|ωᵏ times that, plus 2 roundings of its own.  A wrong
    # period (frequency in rad/s vs Hz, a stray factor 2) moves θ by O(|A|).
    darg = roundoff(4, g.omega * t3 + np.abs(g.phase).max())
    for a, b, sc in zip(g(t), g(t3), _harmonic_scales(g)):
        _within(a, b, sc * darg + roundoff(2, sc))


def test_offset_is_a_triangle_and_antisymmetric():
    o = PerchingOffset(d=np.deg2rad([-55.7, 0, 0, -16.6]), t0=1.0, T=0.2)
    t = np.array([0.9, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5])
    th, thd, thdd = o(t)
    s = np.array([0, 0, 0.5, 1.0, 0.5, 0, 0])
    # s = (t − t0)/T: t and t0 carry eps·|t| of representation error and the subtraction and division
    # round (3 roundings of (|t| + |t0|)/T); θ = s·d rounds once more.  A kink at the wrong time or a
    # wrong slope moves θ by ~|d|·0.5.
    d0 = abs(np.deg2rad(-55.7))
    _within(th[:, 0], s * np.deg2rad(-55.7), roundoff(3, (np.abs(t) + o.t0) / o.T) * d0 + roundoff(2, d0))
    # the paper's equal offsets are opposite when mirrored.  Bit-identical: the right side is the same
    # product with d negated, and negation commutes with rounding
    np.testing.assert_array_equal(th[:, 4], -th[:, 0])
    # θ̇ = (1/T)·d against d/T: one extra rounding each side (relative 3 eps)
    np.testing.assert_allclose(thd[2, :4], o.d / o.T, rtol=roundoff(3, 1.0), atol=0)
    np.testing.assert_allclose(thd[4, :4], -o.d / o.T, rtol=roundoff(3, 1.0), atol=0)
    assert np.all(thdd == 0)  # exact: the offset's acceleration is built as zeros
    m = PerchingOffset(d=o.d, t0=1.0, T=0.2, symmetry="mirror")
    # bit-identical: both sides are s·d with the same s and d (sign +1 is exact)
    np.testing.assert_array_equal(m(1.1)[0][4:], m(1.1)[0][:4])


def test_perching_gait_superimposes():
    p = PerchingGait.paper()
    t = 1.2
    # bit-identical: PerchingGait adds exactly these two arrays (same operands, one addition)
    np.testing.assert_array_equal(p(t)[0], p.base(t)[0] + p.offset(t)[0])


def test_roll_target_consistent_derivative():
    r = RollTarget(t0=1.0, T=0.2)
    t = np.linspace(0.9, 1.5, 61)
    h = 1e-7
    fd = (r.angle(t + h) - r.angle(t - h)) / (2 * h)
    # central difference: truncation h²/6·|φ'''| (|φ'''| ≤ (π/2)·(3/T)³·2) plus round-off over 2h of φ
    # (~8 roundings of π/2) and of η = (3/T)(t − t0) − 3 (a shift of eps·(|t| + |t0|), times |φ'| ≤
    # (π/2)·3/T).  The paper's printed rate, half the true one (~12 rad/s off at η = 0), fails it.
    k = 3.0 / r.T
    bound = h**2 / 6 * (np.pi / 2) * k**3 * 2 + (roundoff(8, np.pi / 2) + (np.pi / 2) * k * roundoff(8, t.max() + r.t0)) / h
    np.testing.assert_allclose(r.rate(t), fd, rtol=0, atol=bound)
    lit = RollTarget(t0=1.0, T=0.2, literal=True)
    # bit-identical: 3/(2T) is exactly half of 3/T (2T and the halving are exact in binary), and halving
    # one factor halves the rounded product exactly
    np.testing.assert_array_equal(lit.rate(t), 0.5 * r.rate(t))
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

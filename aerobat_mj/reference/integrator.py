"""Fourth-order Runge–Kutta–Munthe-Kaas step on SO(3) × Rⁿ.

Pure numpy.  Time in s.

The state is a rotation R (world ← body) and a vector y.  The vector field
``f(t, R, y) -> (ω, ẏ, aux)`` returns the body-frame angular velocity ω
(rad/s) that moves R as Ṙ = R·S(ω), the rate ẏ, and anything the caller wants
back from the first stage (``aux``).  Within a step R is written
R = Rₙ·exp(S(ξ)) and the classical RK4 tableau is applied to
(ξ, y) with ξ̇ = dexp⁻¹(ξ)·ω (the exact inverse right Jacobian); the step ends
with Rₙ₊₁ = Rₙ·exp(S(ξₙ₊₁)).  Every stage rotation is a product of exact
Rodrigues exponentials, so R leaves SO(3) only by round-off — no
re-orthonormalisation is applied.  The method is of order 4 in (R, y).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .so3 import dexp_inv, so3_exp

__all__ = ["VectorField", "rkmk4_step"]

VectorField = Callable[[float, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, Any]]
"""f(t, R, y) -> (ω_body (3,) rad/s, ẏ like y, aux)."""


def rkmk4_step(f: VectorField, t: float, R: np.ndarray, y: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, Any]:
    """One RKMK4 step of length h (s) from (t, R, y).

    Returns:
        (R at t + h, y at t + h, the ``aux`` of the first stage, i.e. at (t, R, y)).
    """
    w1, k1, aux = f(t, R, y)
    xi2 = 0.5 * h * w1
    w2, k2, _ = f(t + 0.5 * h, R @ so3_exp(xi2), y + 0.5 * h * k1)
    d2 = dexp_inv(xi2, w2)
    xi3 = 0.5 * h * d2
    w3, k3, _ = f(t + 0.5 * h, R @ so3_exp(xi3), y + 0.5 * h * k2)
    d3 = dexp_inv(xi3, w3)
    xi4 = h * d3
    w4, k4, _ = f(t + h, R @ so3_exp(xi4), y + h * k3)
    d4 = dexp_inv(xi4, w4)
    xi = (h / 6.0) * (w1 + 2.0 * d2 + 2.0 * d3 + d4)
    y_new = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return R @ so3_exp(xi), y_new, aux

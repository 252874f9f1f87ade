"""The lift and drag fits of eq. drag_lift_coefficients (pure numpy, no MuJoCo).

Shared by the MuJoCo path (:mod:`aerobat_mj.aero`) and the independent
reference model (:mod:`aerobat_mj.reference`): the only aerodynamic code the
two have in common.  α is the angle of attack in **degrees**; the fits
(Sane & Dickinson, via the paper) are valid for α ∈ [0°, 90°].
"""

from __future__ import annotations

import numpy as np

__all__ = ["lift_coefficient", "drag_coefficient"]


def lift_coefficient(alpha_deg):
    """C_L(α) = 0.225 + 1.58·sin(2.13·α − 7.2°), α in degrees (eq. drag_lift_coefficients)."""
    return 0.225 + 1.58 * np.sin(np.deg2rad(2.13 * np.asarray(alpha_deg, dtype=float) - 7.2))


def drag_coefficient(alpha_deg):
    """C_D(α) = 1.92 − 1.55·cos(2.04·α − 9.82°), α in degrees (eq. drag_lift_coefficients)."""
    return 1.92 - 1.55 * np.cos(np.deg2rad(2.04 * np.asarray(alpha_deg, dtype=float) - 9.82))

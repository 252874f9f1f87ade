"""An independent reference simulator of the paper's Euler–Lagrange model on SO(3).

It shares no dynamics code with the MuJoCo path: it imports only
:mod:`aerobat_mj.params`, :mod:`aerobat_mj.gait` (through the caller's gait
object) and the fitted coefficients ``lift_coefficient``/``drag_coefficient``
of :mod:`aerobat_mj.coefficients`, plus numpy.  Nothing here imports or calls
MuJoCo (``import aerobat_mj.reference`` does not load it; a test checks), so
the two simulators can be compared against each other
(``tests/test_reference.py``, ``docs/VALIDATION.md``).

Units: SI (m, kg, s, rad, N, N·m).  Configuration q = [r_B (9, R_B row by
row), p_B (3), θ (8)] (20,); velocity q_d = [ω_B^B (body frame), ṗ_B (world),
θ̇ (8)] (14,); joint vectors in paper order [θp, θm, θe, θf], left then right.

Modules:
    :mod:`.so3`          skew, rotations, exp and dexp⁻¹ on SO(3).
    :mod:`.kinematics`   body poses, hinge axes, velocity Jacobians.
    :mod:`.dynamics`     M(q), h(q, q_d), energies, momenta, the constrained solve.
    :mod:`.aero`         strip aerodynamics, B_a and the generalized aero force.
    :mod:`.integrator`   RKMK4 on SO(3) × Rⁿ.
    :mod:`.simulate`     :func:`simulate_reference` and :class:`ReferenceTrajectory`.
"""

from __future__ import annotations

from .aero import (
    AERO_READINGS,
    DEFAULT_STRIPS,
    aero_generalized_force,
    aero_input,
    aero_input_matrix,
    strip_forces,
    strip_geometry,
    strip_jacobians,
    strip_wrench,
    wing_wrenches,
)
from .dynamics import (
    angular_momentum,
    bias,
    center_of_mass,
    com_velocity,
    constrained_acceleration,
    kinetic_energy,
    linear_momentum,
    mass_matrix,
    momentum_consistent_velocity,
    potential_energy,
)
from .integrator import rkmk4_step
from .kinematics import (
    BODIES,
    NQ,
    NV,
    SIDES,
    Kinematics,
    body_jacobians,
    body_poses,
    body_velocities,
    check_qd,
    joint_positions,
    kinematics,
    pack_q,
    point_jacobian,
    unpack_q,
)
from .simulate import CONSTRAINTS, ReferenceTrajectory, initial_state, simulate_reference
from .so3 import dexp_inv, orthogonality_error, rot_x, rot_z, skew, so3_exp

__all__ = [
    # state
    "NQ",
    "NV",
    "BODIES",
    "SIDES",
    "pack_q",
    "unpack_q",
    "check_qd",
    # kinematics
    "Kinematics",
    "kinematics",
    "body_poses",
    "body_jacobians",
    "body_velocities",
    "joint_positions",
    "point_jacobian",
    # dynamics
    "mass_matrix",
    "bias",
    "kinetic_energy",
    "potential_energy",
    "center_of_mass",
    "com_velocity",
    "linear_momentum",
    "angular_momentum",
    "constrained_acceleration",
    "momentum_consistent_velocity",
    # aerodynamics
    "AERO_READINGS",
    "DEFAULT_STRIPS",
    "strip_geometry",
    "strip_forces",
    "strip_wrench",
    "strip_jacobians",
    "wing_wrenches",
    "aero_input_matrix",
    "aero_input",
    "aero_generalized_force",
    # integration and simulation
    "rkmk4_step",
    "CONSTRAINTS",
    "initial_state",
    "simulate_reference",
    "ReferenceTrajectory",
    # SO(3)
    "skew",
    "rot_x",
    "rot_z",
    "so3_exp",
    "dexp_inv",
    "orthogonality_error",
]

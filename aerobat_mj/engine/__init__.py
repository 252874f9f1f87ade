"""The engine: one run plan, two engines, one recorder.

Every simulation of the package runs through this package:

* :mod:`.plan`: :func:`plan_run` decides, for every entry point (``simulate``,
  ``simulate_batch``, the controlled runs), which engine runs, where the air is computed,
  which model variant, and why; the :class:`RunPlan` is kept in the run's metadata;
* :mod:`.native`: the native engine, ``mujoco.rollout`` of the flight model for 1..n
  members (the gait plugin's exact λ or servo law, the aero plugin, per-member models);
* :mod:`.reference`: the readable Python loop (the Python λ and air, controllers between
  steps, arbitrary callable gaits);
* :mod:`.config` (the settings and the validated steps), :mod:`.variants` (model variants and
  initial states), :mod:`.guard` (failures and the divergence guard), :mod:`.records` (the
  one recorder, the one Trajectory assembly, the one metadata record, batch results).

Units: s, m, rad, N, N·m, kg·m²/s (see :mod:`aerobat_mj.params`).
"""

from __future__ import annotations

from .config import (
    AERO_UPDATES,
    CONSTRAINTS,
    DEFAULT_INTEGRATOR,
    DEFAULT_PD_INTEGRATOR,
    DEFAULT_PD_TIMESTEP,
    DEFAULT_TIMESTEP,
    INTEGRATOR_STAGES,
    INTEGRATORS,
    MAX_VALIDATED_TIMESTEP,
    NATIVE_PD_INTEGRATORS,
    SimConfig,
    divergence_hint,
    max_validated_timestep,
)
from .guard import (
    FLAP_RATE_PAPER,
    GUARD_INTERVAL,
    QVEL_LIMIT,
    SPEED_SAFETY,
    WING_REACH,
    DivergenceGuard,
    Failure,
    SimulationDiverged,
    check_finite,
    guard_every,
)
from .native import CHUNK_BYTES, EXACT_CHUNK_STEPS, NativeRun, run_native
from .plan import AERO_BACKENDS, BACKENDS, RunPlan, plan_run
from .records import BatchDiverged, BatchResult, Records, meta_record
from .reference import ReferenceSetup, run_loop, run_reference
from .variants import (
    INERTIAL_FIELDS,
    aero_base_model,
    initial_state,
    member_variants,
    native_exact_model,
    native_initial_states,
    native_servo_model,
    native_variant,
    reference_variant,
    robot_difference,
)

__all__ = [
    "AERO_UPDATES",
    "CONSTRAINTS",
    "DEFAULT_INTEGRATOR",
    "DEFAULT_PD_INTEGRATOR",
    "DEFAULT_PD_TIMESTEP",
    "DEFAULT_TIMESTEP",
    "INTEGRATOR_STAGES",
    "INTEGRATORS",
    "MAX_VALIDATED_TIMESTEP",
    "NATIVE_PD_INTEGRATORS",
    "SimConfig",
    "divergence_hint",
    "max_validated_timestep",
    "FLAP_RATE_PAPER",
    "GUARD_INTERVAL",
    "QVEL_LIMIT",
    "SPEED_SAFETY",
    "WING_REACH",
    "DivergenceGuard",
    "Failure",
    "SimulationDiverged",
    "check_finite",
    "guard_every",
    "CHUNK_BYTES",
    "EXACT_CHUNK_STEPS",
    "NativeRun",
    "run_native",
    "AERO_BACKENDS",
    "BACKENDS",
    "RunPlan",
    "plan_run",
    "BatchDiverged",
    "BatchResult",
    "Records",
    "meta_record",
    "ReferenceSetup",
    "run_loop",
    "run_reference",
    "INERTIAL_FIELDS",
    "aero_base_model",
    "initial_state",
    "member_variants",
    "native_exact_model",
    "native_initial_states",
    "native_servo_model",
    "native_variant",
    "reference_variant",
    "robot_difference",
]

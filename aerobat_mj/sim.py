"""``simulate()``: one run of the constrained, aerodynamically loaded Aerobat.

Units: s, m, rad, N, N·m (see :mod:`aerobat_mj.params`).

This module checks the arguments and follows the run plan (:func:`aerobat_mj.engine.plan_run`):
on the native engine a run is a batch of one of :func:`aerobat_mj.engine.run_native`, the
function :func:`aerobat_mj.simulate_batch` runs, so a batch member equals its single run bit for
bit; on the reference engine it is :func:`aerobat_mj.engine.run_reference`, the readable Python
loop.  ``simulate`` and ``simulate_batch`` have the same defaults.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco

from . import aero as _aero
from .constraint import DEFAULT_BANDWIDTH_HZ
from .engine import (
    AERO_BACKENDS,
    BACKENDS,
    DEFAULT_INTEGRATOR,
    DEFAULT_PD_INTEGRATOR,
    DEFAULT_PD_TIMESTEP,
    DEFAULT_TIMESTEP,
    FLAP_RATE_PAPER,
    GUARD_INTERVAL,
    MAX_VALIDATED_TIMESTEP,
    SPEED_SAFETY,
    WING_REACH,
    DivergenceGuard,
    SimConfig,
    SimulationDiverged,
    divergence_hint,
    initial_state,
    max_validated_timestep,
    native_exact_model,
    plan_run,
    run_native,
    run_reference,
)
from .engine import reference_variant as prepare_model
from .gait import FlappingGait, describe_gait
from .params import PAPER
from .trajectory import Trajectory

__all__ = [
    "DEFAULT_TIMESTEP",
    "DEFAULT_INTEGRATOR",
    "DEFAULT_PD_INTEGRATOR",
    "DEFAULT_PD_TIMESTEP",
    "SimulationDiverged",
    "MAX_VALIDATED_TIMESTEP",
    "max_validated_timestep",
    "FLAP_RATE_PAPER",
    "WING_REACH",
    "SPEED_SAFETY",
    "DivergenceGuard",
    "GUARD_INTERVAL",
    "SimConfig",
    "AERO_BACKENDS",
    "BACKENDS",
    "native_exact_model",
    "simulate",
    "initial_state",
    "prepare_model",
    "describe_gait",
]


def simulate(gait=None, duration: float = 2.0, *, constraint: str = "exact", aero: str | None = "quasi-steady",
             wind=tuple(PAPER.wind), timestep: float | None = None, integrator: str | None = None,
             initial=None, n_strips: int | None = None, aero_update: str = "stage",
             bandwidth_hz: float = DEFAULT_BANDWIDTH_HZ, model: mujoco.MjModel | None = None,
             progress: Callable[[float], None] | None = None,
             allow_unvalidated_timestep: bool = False, aero_backend: str | None = None,
             backend: str | None = None) -> Trajectory:
    """Simulate Aerobat following ``gait`` and return its :class:`Trajectory`.

    Args:
        gait: a gait (``gait(t) -> (θ, θ̇, θ̈)``, paper order, rad), a
            :class:`~aerobat_mj.gait.ClosedLoopTarget`, or None for the
            paper's gait (eq. optimized_parameters).
        duration: simulated time, s.
        constraint: ``"exact"`` (Lagrange multiplier, eq. lagrangian_multiplier)
            or ``"pd"`` (position servos on the gait).
        aero: ``"quasi-steady"`` (default), ``"paper"`` or None (no air).
        wind: air velocity, world frame, m/s (paper: [−2, 0, 0]).
        timestep: s (default :data:`DEFAULT_TIMESTEP` for exact, :data:`DEFAULT_PD_TIMESTEP` for pd).
        integrator: ``"RK4"`` (default for exact), ``"implicitfast"`` (default for
            pd), ``"euler"`` or ``"implicit"``.
        initial: ``"momentum"`` (default), ``"rest"``, or {"qpos", "qvel"}; see
            :func:`initial_state`.
        n_strips: aero strips per wing, 1 … 4096 (default :data:`aerobat_mj.aero.DEFAULT_N_STRIPS`).
        aero_update: ``"stage"`` (every integrator stage) or ``"step"`` (held
            over each step; the same physics for the one-stage integrators).
        bandwidth_hz: PD servo bandwidth (PD mode only), Hz.
        model: an Aerobat ``MjModel`` (default: the bundled one; it is copied,
            never modified).  The bundled robot with other body masses and
            inertias runs on the native engine; any other model on the reference loop.
        progress: called with the simulated time after each step (reference loop) or each
            fiftieth of the run (native engine).  It may run other MuJoCo models.
        allow_unvalidated_timestep: run a step beyond
            :data:`MAX_VALIDATED_TIMESTEP` for the chosen constraint and
            integrator with a ``UserWarning`` instead of refusing it.
        aero_backend: where the reference loop computes the air: ``"plugin"``, ``"python"``
            or None (see :data:`aerobat_mj.engine.AERO_BACKENDS`).
        backend: ``"native"``, ``"python"`` or None (the plan chooses; see
            :data:`aerobat_mj.engine.BACKENDS`).  ``traj.meta["plan"]`` says which engine ran
            and why.

    Returns:
        A :class:`Trajectory` sampled at t = 0 and after every step.

    Raises:
        ValueError: a bad argument (the message names it), including a
            timestep beyond the validated one.
        SimulationDiverged: NaN/inf, a MuJoCo warning, or a speed or CoM
            displacement beyond :class:`DivergenceGuard`'s physical bounds, with the time.
        aerobat_mj.aero.CallbackBusyError: another simulation holds MuJoCo's callback.
    """
    gait = FlappingGait.paper() if gait is None else gait
    if not callable(gait):
        raise ValueError(f"gait must be callable as gait(t) -> (θ, θ̇, θ̈), got {type(gait).__name__}")
    if model is not None and not isinstance(model, mujoco.MjModel):
        raise ValueError(f"model must be a mujoco.MjModel, got {type(model).__name__}")
    if progress is not None and not callable(progress):
        raise ValueError(f"progress must be callable as progress(t), got {progress!r}")
    cfg = SimConfig.make(duration, constraint, aero, wind, timestep, integrator, n_strips, aero_update,
                         bandwidth_hz, allow_unvalidated_timestep)
    _aero.ensure_callback_free()  # before loading models: MuJoCo runs the callback while compiling
    plan = plan_run(cfg, [gait], backend=backend, aero_backend=aero_backend, models=[model])
    if not plan.native:
        return run_reference(cfg, plan, gait, initial=initial, model=model, progress=progress)[0]
    n_steps = cfg.n_steps
    report = None if progress is None else (lambda done, k: progress(done * cfg.timestep))
    run = run_native(cfg, [gait], [cfg.duration], [cfg.wind], [initial], plan=plan, models=[model], nthread=0,
                     keep=True, progress=report, chunk_steps=n_steps if progress is None else max(1, n_steps // 50),
                     hint=divergence_hint(cfg))
    if run.failures:
        raise run.failures[0].error()
    return run.trajectory(0)

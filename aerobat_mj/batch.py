"""``simulate_batch()``: many rollouts at once, natively where the plugins serve them.

Units: s, m, rad, N, N·m, kg·m²/s (see :mod:`aerobat_mj.params`).

The native engine (the default wherever the plugins are built) runs every member in one
``mujoco.rollout`` of the flight model (:func:`aerobat_mj.engine.run_native`): the gait
plugin's exact constraint (``constraint="exact"``), or its servo law (``constraint="pd"``
with implicitfast or implicit: position servos on the gait, the command taken at mid-step,
the servos' damping as joint damping), the air in the aero plugin, and no Python inside a
chunk of steps.  ``simulate()`` runs the same function as a batch of one, so a member
equals its single run bit for bit by construction.

The Python PD loop below (``backend="python"``, and whatever the native engine cannot
serve: per-member models, Euler or RK4, arbitrary callable gaits) is the readable
reference; it agrees with the native servo law to round-off (tests/test_engine.py).

In the Python PD loop every member follows exactly the scheme of
``aerobat_mj.sim.simulate(gait, constraint="pd", aero_update="step", ...)``:
same model preparation (:func:`aerobat_mj.sim.prepare_model`: timestep,
integrator, servo gains from :func:`aerobat_mj.constraint.pd_gains`), same
initial state (:func:`aerobat_mj.sim.initial_state`), and per step

1. ``ctrl = pd_command(gait(t + dt/2))`` (velocity and acceleration
   feed-forward, held over the step);
2. the wing wrenches from the position and velocity stages at the current
   state (``xmat``, ``xpos``, ``xipos``, ``cvel``, ``subtree_com``) written to
   ``xfrc_applied`` and held over the step;
3. ``mj_forward``, the sample, and the integrator step.

The batch is stepped with ``Batch.step(stage=mjSTAGE_VEL)``: each call runs
``mj_step`` (``mj_forward`` + the integrator) and then the position and
velocity stages at the new state, which are the fields that step 2 needs.  A
persistent batch (the default) continues its next step from those stages, so
they cost only ≈5 % of a step.  There is no Python callback inside the batch: the
gaits, the servo commands and the aerodynamics are evaluated in numpy, once per
step, vectorised over all members and both wings
(:meth:`aerobat_mj.aero.AeroForce.wrench_from_fields` on ``(nsim, nbody, …)``
arrays) with ``aero_kernel="numpy"``; the default ``aero_kernel="numba"``
loops the compiled per-wing kernel of :mod:`aerobat_mj.aero` over the members
(the one ``simulate()`` uses), which makes every member bit-identical to its
single simulation; the numpy kernel agrees with it to round-off (≤ 3e-14 in qpos, ≤ 3e-12 in qvel after 0.2 s; docs/BATCH.md).

The angular momentum Π about the system CoM and the CoM velocity are
MuJoCo's spatial momenta Σ_b cinert_b·cvel_b of the torso's tree (they agree
with ``mj_subtreeVel``, which ``simulate()`` records, to ≈1e-17 kg·m²/s).

A member whose state becomes NaN/inf, or for which MuJoCo raises
(:class:`mujoco.batch.SimulationError`), is frozen (no longer stepped) and
reported in :attr:`BatchResult.failed` with the simulated time; the other
members run on unaffected.

The loop is :func:`aerobat_mj.engine.run_pd` (this module validates the
arguments, defines the costs and assembles the result; :class:`BatchResult`,
:class:`BatchDiverged` and :class:`GaitStack` are the engine's, named here too).
``constraint="exact"`` runs :func:`aerobat_mj.engine.run_native` instead (one
``mujoco.rollout`` of the flight model for all members, the function
``simulate()`` runs as a batch of one), and ``aero_update="stage"`` puts PD
mode's air in the native aero plugin (evaluated at every stage) instead of the
kernel held over each step (see :func:`simulate_batch`).

:class:`aerobat_mj.optimize.BatchEvaluator` adapts :func:`simulate_batch` to the optimisers'
evaluator protocol (``aerobat_mj.batch.BatchEvaluator`` still names it).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence

import mujoco
import numpy as np
from tqdm import tqdm

from . import aero as _aero
from . import native
from .constraint import DEFAULT_BANDWIDTH_HZ, gait_state
from .engine import (  # noqa: F401 - the PD engine's pieces keep their historical names here
    EXACT_CHUNK_STEPS,
    NATIVE_PD_INTEGRATORS,
    BatchDiverged,
    BatchResult,
    GaitStack,
    SimConfig,
    _numba_batch_kernel,
    _Recorder,
    _sample_kernel,
    _sample_numpy,
    _unwrap,
    aero_base_model,
    describe_gait,
    divergence_hint,
    initial_state,
    make_trajectory,
    prepare_model,
    run_native,
    run_pd,
)
from .gait import FlappingGait, RollTarget, RollTargets
from .model import aero_instance
from .momentum import INERT_MAP, spatial_momentum
from .params import COST_WEIGHTS, PAPER

__all__ = [
    "DEFAULT_COST_WEIGHTS",
    "AERO_KERNELS",
    "OPTIM_TIMESTEP",
    "BatchDiverged",
    "BatchResult",
    "BatchEvaluator",  # noqa: F822 - re-exported from aerobat_mj.optimize by __getattr__
    "GaitStack",
    "CostFn",
    "roll_rate_cost",
    "simulate_batch",
]

DEFAULT_COST_WEIGHTS = COST_WEIGHTS
"""The gait cost's Q (:data:`aerobat_mj.params.COST_WEIGHTS`)."""

OPTIM_TIMESTEP = 1e-4
"""PD step for optimisation, s: ranks gaits like the exact path (docs/BATCH.md); 2e-4 does not."""

AERO_KERNELS = ("numpy", "numba")
"""Aerodynamics kernels: vectorised numpy (default) or the compiled per-wing kernel of ``simulate()``."""

CostFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``cost_fn(time (nsim,) s, qpos (nsim, nq), qvel (nsim, nv), angmom (nsim, 3) kg·m²/s) -> (nsim,)``."""



# ----------------------------------------------------------------------------
# Costs
# ----------------------------------------------------------------------------

def roll_rate_cost(target: RollTarget | Sequence[RollTarget] | None = None) -> CostFn:
    """The perching cost of eq. ``optimizer_2`` as a ``cost_fn``: Σ over the window (ω_B,x − φ̇_r)².

    ω_B,x = qvel[3] is the torso's roll rate in its own frame (rad/s) and φ̇_r
    the target's rate (:meth:`RollTarget.rate`); samples outside
    :meth:`RollTarget.window` contribute nothing.  Units: rad²/s² per sample.

    Args:
        target: one roll target for every member (default ``RollTarget()``: the
            paper's t0, T), or a list with one per member (e.g. each member's own
            t0), evaluated vectorised with the operations of :class:`RollTarget`.
    """
    if target is None or isinstance(target, RollTarget):
        tgt = RollTarget() if target is None else target

        def cost(time: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, angmom: np.ndarray) -> np.ndarray:
            e = qvel[:, 3] - tgt.rate(time)
            return np.where(tgt.window(time), e * e, 0.0)

        return cost
    tgts = RollTargets(target)

    def cost_many(time: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, angmom: np.ndarray) -> np.ndarray:
        if time.shape != tgts.t0.shape:
            raise ValueError(f"roll_rate_cost has {tgts.n} targets for {time.size} members")
        e = qvel[:, 3] - tgts.rate(time)
        return np.where(tgts.window(time), e * e, 0.0)

    return cost_many


_INERT_MAP = INERT_MAP        # historical names: Π is computed in aerobat_mj.momentum
_momentum = spatial_momentum


# ----------------------------------------------------------------------------
# simulate_batch
# ----------------------------------------------------------------------------

def _check_gaits(gaits) -> list:
    if callable(gaits) or not isinstance(gaits, Sequence) or isinstance(gaits, (str, bytes)):
        raise ValueError("gaits must be a non-empty list of gaits (gait(t) -> (θ, θ̇, θ̈)); "
                         f"got {type(gaits).__name__}; wrap a single gait as [gait]")
    gl = list(gaits)
    if not gl:
        raise ValueError("gaits is empty: give at least one gait")
    for k, g in enumerate(gl):
        if g is None:
            gl[k] = g = FlappingGait.paper()
        if not callable(g):
            raise ValueError(f"gaits[{k}] must be callable as gait(t) -> (θ, θ̇, θ̈), got {type(g).__name__}")
    return gl


def _check_wind(wind, nsim: int) -> np.ndarray:
    try:
        w = np.asarray(wind, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"wind must be numbers (m/s), shape (3,) or ({nsim}, 3); got {wind!r}") from None
    if w.shape == (3,):
        w = np.broadcast_to(w, (nsim, 3))
    elif w.shape != (nsim, 3):
        raise ValueError(f"wind must have shape (3,) or (nsim, 3) = ({nsim}, 3) (m/s, world frame), "
                         f"got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ValueError("wind contains NaN or inf")
    return np.ascontiguousarray(w)


def _check_models(model, models, nsim: int) -> list:
    if model is not None and models is not None:
        raise ValueError("give either model= (one for all members) or models= (one per member), not both")
    if models is None:
        if model is not None and not isinstance(model, mujoco.MjModel):
            raise ValueError(f"model must be a mujoco.MjModel, got {type(model).__name__}")
        return [model] * nsim
    if isinstance(models, mujoco.MjModel) or not isinstance(models, Sequence):
        raise ValueError("models must be a list of one mujoco.MjModel per member")
    ml = list(models)
    if len(ml) != nsim:
        raise ValueError(f"models has {len(ml)} entries for {nsim} gaits; give one model per member")
    for k, m in enumerate(ml):
        if not isinstance(m, mujoco.MjModel):
            raise ValueError(f"models[{k}] must be a mujoco.MjModel, got {type(m).__name__}")
    ref = ml[0]
    for k, m in enumerate(ml):
        for attr in ("nq", "nv", "nu", "nbody", "na", "nmocap", "nuserdata"):
            if getattr(m, attr) != getattr(ref, attr):
                raise ValueError(f"models[{k}] has {attr} = {getattr(m, attr)}, models[0] has "
                                 f"{getattr(ref, attr)}: all members' models must share one structure")
    return ml


def _check_initial(initial, nsim: int) -> list:
    if initial is None or isinstance(initial, (str, dict)):
        return [initial] * nsim
    if isinstance(initial, Sequence):
        il = list(initial)
        if len(il) != nsim:
            raise ValueError(f"initial has {len(il)} entries for {nsim} gaits; give one per member, "
                             "or one 'momentum'/'rest'/{qpos, qvel} for all")
        return il
    raise ValueError(f"initial must be 'momentum', 'rest', a dict with qpos/qvel, or a list of those "
                     f"(one per member); got {type(initial).__name__}")


def _check_durations(duration, nsim: int) -> np.ndarray:
    if isinstance(duration, (int, float, np.integer, np.floating)) and not isinstance(duration, bool):
        d = np.full(nsim, float(duration))
    else:
        try:
            d = np.asarray(duration, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"duration must be seconds, one number or one per member; got {duration!r}") from None
        if d.shape != (nsim,):
            raise ValueError(f"duration must be one number or one per member, shape ({nsim},); got {d.shape}")
    if not np.all(np.isfinite(d) & (d > 0)):
        raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
    return d


def _check_outputs(returns, cost_fn, cost_weights, progress) -> np.ndarray:
    """The arguments about what a batch returns, checked once for every engine; returns Q (4,)."""
    if returns not in ("trajectories", "costs"):
        raise ValueError(f"returns must be 'trajectories' or 'costs', got {returns!r}")
    if cost_fn is not None and not callable(cost_fn):
        raise ValueError(f"cost_fn must be callable as cost_fn(time, qpos, qvel, angmom), got {cost_fn!r}")
    Q = np.asarray(cost_weights, dtype=float)
    if Q.shape != (4,) or not np.all(np.isfinite(Q)):
        raise ValueError(f"cost_weights must be 4 finite numbers (Q diagonal), got {cost_weights!r}")
    if progress is not None and not isinstance(progress, bool) and not callable(progress):
        raise ValueError(f"progress must be a bool or a callable, got {progress!r}")
    return Q


def _nthread(nthread, nsim: int) -> int:
    if nthread is None:
        return max(1, min(nsim, os.cpu_count() or 1))
    if isinstance(nthread, bool) or not isinstance(nthread, (int, np.integer)) or nthread < 0:
        raise ValueError(f"nthread must be a non-negative integer (0: all CPUs), got {nthread!r}")
    return int(nthread)


def _check_air(mlist: list, cfg: SimConfig) -> bool:
    """Whether PD mode's air is the aero plugin (``aero_update="stage"``) rather than the kernel held
    over each step ("step"); refuses models that would apply the air twice or not at all."""
    for k, mk in enumerate(mlist):
        if mk is None:
            continue
        carries = aero_instance(mk) >= 0
        if carries and (cfg.aero is None or cfg.aero_update == "step"):
            raise ValueError(f"model {k} carries the aerobat.strip_aero plugin, which applies the air at every "
                             f"stage: pass aero_update='stage' (and an aero model), or the plain model "
                             f"(models/aerobat.xml) for aero_update={cfg.aero_update!r}")
        if not carries and cfg.aero is not None and cfg.aero_update == "stage":
            raise ValueError(f"aero_update='stage' runs the air in the aerobat.strip_aero plugin, but model {k} "
                             "does not carry it: pass models/aerobat_aero.xml, no model, or aero_update='step'")
    if cfg.aero is not None and cfg.aero_update == "stage":
        native.require()
        return True
    return False


def simulate_batch(gaits, duration: float = 2.0, *, aero: str | None = "quasi-steady",
                   wind=tuple(PAPER.wind), timestep: float | None = None, integrator: str | None = None,
                   initial=None, n_strips: int | None = None, bandwidth_hz: float = DEFAULT_BANDWIDTH_HZ,
                   model: mujoco.MjModel | None = None, models: Sequence[mujoco.MjModel] | None = None,
                   nthread: int | None = None, returns: str = "trajectories", cost_fn: CostFn | None = None,
                   cost_weights=DEFAULT_COST_WEIGHTS, aero_kernel: str = "numba",
                   failed_cost: float = math.nan, persistent: bool = True,
                   progress: bool | Callable[[float], None] = False,
                   allow_unvalidated_timestep: bool = False, constraint: str = "pd",
                   aero_update: str = "step", backend: str | None = None) -> BatchResult:
    """Simulate one Aerobat per gait in PD mode, all at once, and return a :class:`BatchResult`.

    Each member equals ``simulate(gait, duration, constraint="pd",
    aero_update="step", aero=…, wind=…, timestep=…, integrator=…, initial=…,
    n_strips=…, bandwidth_hz=…, model=…)`` (see the module docstring).

    Args:
        gaits: a non-empty list of gaits, ``gait(t) -> (θ, θ̇, θ̈)`` (paper
            order, rad); None entries mean the paper's gait.  All
            FlappingGait/PerchingGait members are evaluated vectorised.
        duration: simulated time, s: one for all members, or (nsim,), one each
            (a member stops after its own duration).
        aero: ``"quasi-steady"`` (default), ``"paper"`` or None (no air).
        wind: air velocity, world frame, m/s: (3,) for all members or (nsim, 3).
        timestep: s (default :data:`aerobat_mj.sim.DEFAULT_PD_TIMESTEP`, 0.1 ms).
        integrator: default ``"implicitfast"`` (``"RK4"`` is unstable with the
            stiff servos; ``"euler"``, ``"implicit"``).
        initial: ``"momentum"`` (default), ``"rest"``, ``{"qpos", "qvel"}``, or
            a list of those, one per member (see :func:`aerobat_mj.sim.initial_state`).
        n_strips: aero strips per wing (default :data:`aerobat_mj.aero.DEFAULT_N_STRIPS`).
        bandwidth_hz: PD servo bandwidth, Hz.
        model: one Aerobat ``MjModel`` for all members (default: the bundled
            one; copied, never modified).
        models: one ``MjModel`` per member instead (e.g. perturbed masses); all
            must share one structure.  Each gets its own servo gains.
        nthread: batch threads (default min(nsim, CPUs); 0: all CPUs).
        returns: ``"trajectories"`` (a :class:`Trajectory` per member, ≈0.7 kB
            per sample and member) or ``"costs"`` (the gait costs only; nothing
            per sample is stored).
        cost_fn: optional ``cost_fn(time, qpos, qvel, angmom) -> (nsim,)``,
            called at every sample (t = 0 included) with the members' time (s),
            qpos, qvel and Π (kg·m²/s, world frame), read-only; its values are
            summed per member into ``BatchResult.user_costs`` (e.g.
            :func:`roll_rate_cost`).
        cost_weights: the diagonal Q of the gait cost.
        aero_kernel: ``"numba"`` (default: the compiled kernel of ``simulate()``,
            looped over the members; bit-identical to it, and ~2× faster) or
            ``"numpy"`` (the vectorised reference kernel).
        failed_cost: the cost reported for failed members.
        persistent: keep one MjData per member (≈0.2 MB each), which lets each
            step continue from the previous call's position/velocity stages.
        progress: True for a tqdm bar, or a callable given the simulated time (s)
            after each chunk of steps (:data:`aerobat_mj.engine.CHUNK_BYTES`) on the
            native engine, after each step on the Python loop.
        allow_unvalidated_timestep: run a step beyond
            :data:`aerobat_mj.sim.MAX_VALIDATED_TIMESTEP` (PD mode) with a
            ``UserWarning`` instead of refusing it.
        constraint: ``"pd"`` (default: the servos) or ``"exact"`` (the native
            constraint for every member; see :func:`aerobat_mj.engine.run_native`).
        aero_update: PD mode's air.  ``"step"`` (default, the results every
            existing study used): the kernel's wrench from the state at the start
            of each step, written to ``xfrc_applied`` and held over the step (a
            zero-order hold; each member equals ``simulate(constraint="pd",
            aero_update="step")``).  ``"stage"``: the native aero plugin inside the
            model evaluates the air at every integrator stage, with each member's
            wind as plugin state (each member equals ``simulate(constraint="pd")``
            on the plugin); ``model``/``models`` must then carry the plugin
            (models/aerobat_aero.xml) or be omitted.  The two differ by the hold's
            first-order error, so they are never silently swapped.  With one
            stage per step (implicitfast, implicit) the two are the same physics.
        backend: ``"native"``, ``"python"`` or None (native wherever it can
            serve the batch).  Native PD mode is the gait plugin's servo law
            (:func:`aerobat_mj.engine.native_servo_model`) stepped by the same
            ``mujoco.rollout`` engine as the exact constraint: the gait, the
            servo command (the gait at mid-step, as in the Python loop) and the
            air all inside MuJoCo, and the divergence guard on every member.  It
            serves the bundled model (no ``model``/``models``), expressible gaits
            (FlappingGait, PerchingGait, ClosedLoopTarget) and the integrators of
            :data:`aerobat_mj.engine.NATIVE_PD_INTEGRATORS`; ``aero_kernel`` and
            ``persistent`` do not apply to it.  Everything else, or
            ``backend="python"``, runs the Python PD loop
            (:func:`aerobat_mj.engine.run_pd`, servo commands from numpy every
            step), which agrees with the native one to round-off
            (tests/test_engine.py).

    Returns:
        A :class:`BatchResult`; failed members are listed in ``result.failed``
        (member → time, s) and ``result.messages``, never raised.

    Raises:
        ValueError: a bad argument (the message names it), including a
            timestep beyond the validated one.
        aerobat_mj.aero.CallbackBusyError: a Python MuJoCo control callback is
            installed (``mujoco.batch`` refuses them); raised before any set-up.
    """
    _aero.ensure_callback_free(batch=True)
    gl = _check_gaits(gaits)
    nsim = len(gl)
    winds = _check_wind(wind, nsim)
    durations = _check_durations(duration, nsim)
    Q = _check_outputs(returns, cost_fn, cost_weights, progress)
    if constraint == "exact":
        return _simulate_batch_exact(gl, durations, winds, aero=aero, timestep=timestep, integrator=integrator,
                                     initial=initial, n_strips=n_strips, model=model, models=models,
                                     nthread=nthread, returns=returns, cost_fn=cost_fn, Q=Q,
                                     failed_cost=failed_cost, progress=progress,
                                     allow_unvalidated_timestep=allow_unvalidated_timestep)
    if constraint != "pd":
        raise ValueError(f"constraint must be 'pd' or 'exact', got {constraint!r}")
    if backend not in (None, "native", "python"):
        raise ValueError(f"backend must be 'native', 'python' or None, got {backend!r}")
    cfg = SimConfig.make(float(durations.max()), "pd", aero, winds[0], timestep, integrator, n_strips,
                         aero_update, bandwidth_hz, allow_unvalidated_timestep)
    if _native_pd_possible(backend, gl, cfg, model, models):
        return _simulate_batch_native(gl, durations, winds, cfg, initial=initial, nthread=nthread,
                                      returns=returns, cost_fn=cost_fn, Q=Q, failed_cost=failed_cost,
                                      progress=progress)
    if aero_kernel not in AERO_KERNELS:
        raise ValueError(f"aero_kernel must be one of {AERO_KERNELS}, got {aero_kernel!r}")
    mlist = _check_models(model, models, nsim)
    plugin_air = _check_air(mlist, cfg)
    inits = _check_initial(initial, nsim)
    nth = _nthread(nthread, nsim)

    return run_pd(cfg, gl, durations, winds, mlist, inits, nthread=nth, returns=returns, cost_fn=cost_fn,
                  cost_weights=Q, aero_kernel=aero_kernel, failed_cost=failed_cost, persistent=persistent,
                  progress=progress, plugin_air=plugin_air)


# ----------------------------------------------------------------------------
# The native engine's batches
# ----------------------------------------------------------------------------

def _native_pd_possible(backend: str | None, gl: list, cfg: SimConfig, model, models) -> bool:
    """Whether a PD batch runs natively (the servo law); ``backend="native"`` refuses what it cannot serve."""
    if backend == "python":
        return False
    why = None
    if model is not None or models is not None:
        why = "per-member or given models (model=, models=) run on the Python PD loop"
    elif cfg.integrator not in NATIVE_PD_INTEGRATORS:
        why = f"integrator {cfg.integrator!r} runs on the Python PD loop (native: {NATIVE_PD_INTEGRATORS})"
    elif any(gait_state(g) is None for g in gl):
        why = "a gait that is not a FlappingGait, PerchingGait or ClosedLoopTarget runs on the Python PD loop"
    elif not native.available():
        if backend == "native":
            native.require()
        return False
    if why is not None:
        if backend == "native":
            raise ValueError(f"backend='native': {why}; pass backend='python' or None")
        return False
    return True


def _simulate_batch_exact(gl, durations, winds, *, aero, timestep, integrator, initial, n_strips, model, models,
                          nthread, returns, cost_fn, Q, failed_cost, progress,
                          allow_unvalidated_timestep) -> BatchResult:
    """The exact constraint for every member, natively: :func:`aerobat_mj.engine.run_native`, the
    function ``simulate(gait, constraint="exact")`` runs as a batch of one, so each member equals
    its single run bit for bit by construction."""
    if model is not None or models is not None:
        raise ValueError("constraint='exact' in the batch runs the bundled model (its plugins carry the "
                         "physics); per-member models are for constraint='pd'")
    bad = [k for k, g in enumerate(gl) if gait_state(g) is None]
    if bad:
        raise ValueError(f"constraint='exact': members {bad[:5]} are not FlappingGait, PerchingGait or "
                         "ClosedLoopTarget gaits, which the native constraint cannot express; use simulate() "
                         "with backend='python' for them")
    cfg = SimConfig.make(float(durations.max()), "exact", aero, winds[0], timestep, integrator, n_strips,
                         "stage", DEFAULT_BANDWIDTH_HZ, allow_unvalidated_timestep)
    return _simulate_batch_native(gl, durations, winds, cfg, initial=initial, nthread=nthread, returns=returns,
                                  cost_fn=cost_fn, Q=Q, failed_cost=failed_cost, progress=progress)


def _simulate_batch_native(gl, durations, winds, cfg: SimConfig, *, initial, nthread, returns, cost_fn,
                           Q: np.ndarray, failed_cost, progress) -> BatchResult:
    """Every member on the native engine (:func:`aerobat_mj.engine.run_native`, exact or PD by
    ``cfg.constraint``), the function ``simulate()`` runs as a batch of one."""
    nsim = len(gl)
    inits = _check_initial(initial, nsim)
    nth = _nthread(nthread, nsim)
    n_steps = int(np.rint(durations / cfg.timestep).astype(int).max())
    bar = tqdm(total=n_steps, unit="step", desc=f"{cfg.constraint} batch of {nsim}") if progress is True else None
    if bar is not None:
        report = lambda done, k: bar.update(k)  # noqa: E731
    elif callable(progress):
        report = lambda done, k: progress(done * cfg.timestep)  # noqa: E731
    else:
        report = None
    try:
        run = run_native(cfg, gl, durations, winds, inits, nthread=nth, keep=returns == "trajectories",
                         cost_weights=Q, cost_fn=cost_fn, progress=report, hint=divergence_hint(cfg))
    finally:
        if bar is not None:
            bar.close()
    costs, user = run.costs, run.user
    failed = {j: f.time for j, f in sorted(run.failures.items())}
    messages = {j: f.message for j, f in sorted(run.failures.items())}
    for j in failed:
        costs[j] = failed_cost
        if user is not None:
            user[j] = failed_cost
    meta = {"constraint": cfg.constraint, "backend": "native", "aero": cfg.aero, "timestep": cfg.timestep,
            "integrator": cfg.integrator, "n_strips": cfg.n_strips, "nthread": nth, "nsim": nsim,
            "timestep_validated": cfg.timestep_validated, "mujoco": mujoco.__version__}
    if cfg.constraint == "pd":
        meta.update(aero_update=cfg.aero_update, bandwidth_hz=cfg.bandwidth_hz,
                    aero_backend="plugin" if cfg.aero else "none")
    trajs = None
    if returns == "trajectories":
        trajs = [run.trajectory(j, nthread=nth, nsim=nsim, member=j) for j in range(nsim)]
    return BatchResult(returns=returns, trajectories=trajs, costs=costs, user_costs=user, failed=failed,
                       messages=messages, n_steps=n_steps, wall_time_s=time.perf_counter() - run.wall0, meta=meta)


def __getattr__(name: str):
    """``BatchEvaluator`` moved to :mod:`aerobat_mj.optimize` (a study uses the engine, not the other
    way round); ``from aerobat_mj.batch import BatchEvaluator`` keeps working through this re-export."""
    if name == "BatchEvaluator":
        from . import optimize  # the one upward reference: resolved on use, after both modules exist

        return optimize.BatchEvaluator
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

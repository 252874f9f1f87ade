"""``simulate_batch()``: many rollouts at once, natively wherever the plan allows.

Units: s, m, rad, N, N·m, kg·m²/s (see :mod:`aerobat_mj.params`).

This module checks the arguments, defines the costs, and follows the run plan
(:func:`aerobat_mj.engine.plan_run`), the same one :func:`aerobat_mj.simulate` follows, with the
same defaults, so a batch of one equals ``simulate()`` bit for bit with no extra arguments:

* the native engine (:func:`aerobat_mj.engine.run_native`) runs every member in one
  ``mujoco.rollout`` of the flight model: the gait plugin's exact constraint (``constraint="exact"``,
  the default) or its servo law (``constraint="pd"``, implicitfast or implicit: position servos on
  the gait, the command taken at mid-step, the servos' damping as joint damping), the air in the
  aero plugin, each member's gait, wind and servo gains as plugin state, and per-member models
  (``models=``: the bundled robot with other body masses and inertias) as one model per member;
* the reference engine (:func:`aerobat_mj.engine.run_reference`) runs each member in the readable
  Python loop, for what the native engine cannot express (the plan's ``reasons`` say what).

A member whose state becomes NaN/inf, which MuJoCo stops, or which leaves the divergence guard's
physical bounds is reported in :attr:`BatchResult.failed` with the simulated time; the other
members run on unaffected.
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
from .constraint import DEFAULT_BANDWIDTH_HZ
from .engine import (
    BatchDiverged,
    BatchResult,
    SimConfig,
    divergence_hint,
    meta_record,
    plan_run,
    run_native,
    run_reference,
)
from .gait import FlappingGait, RollTarget, RollTargets
from .params import COST_WEIGHTS, PAPER

__all__ = [
    "DEFAULT_COST_WEIGHTS",
    "OPTIM_TIMESTEP",
    "BatchDiverged",
    "BatchResult",
    "CostFn",
    "roll_rate_cost",
    "simulate_batch",
]

DEFAULT_COST_WEIGHTS = COST_WEIGHTS
"""The gait cost's Q (:data:`aerobat_mj.params.COST_WEIGHTS`)."""

OPTIM_TIMESTEP = 1e-4
"""PD step for optimisation, s: ranks gaits like the exact path (docs/BATCH.md); 2e-4 does not."""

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
    """The arguments about what a batch returns, checked once for both engines; returns Q (4,)."""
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
        raise ValueError(f"nthread must be a non-negative integer (0: the calling thread only), got {nthread!r}")
    return int(nthread)


def simulate_batch(gaits, duration: float = 2.0, *, constraint: str = "exact", aero: str | None = "quasi-steady",
                   wind=tuple(PAPER.wind), timestep: float | None = None, integrator: str | None = None,
                   initial=None, n_strips: int | None = None, aero_update: str = "stage",
                   bandwidth_hz: float = DEFAULT_BANDWIDTH_HZ, model: mujoco.MjModel | None = None,
                   models: Sequence[mujoco.MjModel] | None = None, nthread: int | None = None,
                   returns: str = "trajectories", cost_fn: CostFn | None = None,
                   cost_weights=DEFAULT_COST_WEIGHTS, failed_cost: float = math.nan,
                   progress: bool | Callable[[float], None] = False, allow_unvalidated_timestep: bool = False,
                   aero_backend: str | None = None, backend: str | None = None) -> BatchResult:
    """Simulate one Aerobat per gait, all at once, and return a :class:`BatchResult`.

    Each member equals ``simulate(gait, duration, ...)`` with the same settings; the arguments
    shared with :func:`aerobat_mj.simulate` have its defaults and meanings.

    Args:
        gaits: a non-empty list of gaits, ``gait(t) -> (θ, θ̇, θ̈)`` (paper
            order, rad); None entries mean the paper's gait.
        duration: simulated time, s: one for all members, or (nsim,), one each
            (a member stops after its own duration).
        constraint: ``"exact"`` (default, the Lagrange multiplier) or ``"pd"`` (servos).
        aero: ``"quasi-steady"`` (default), ``"paper"`` or None (no air).
        wind: air velocity, world frame, m/s: (3,) for all members or (nsim, 3).
        timestep, integrator, n_strips, aero_update, bandwidth_hz, allow_unvalidated_timestep,
            aero_backend, backend: as in :func:`aerobat_mj.simulate`.
        initial: ``"momentum"`` (default), ``"rest"``, ``{"qpos", "qvel"}``, or
            a list of those, one per member (see :func:`aerobat_mj.engine.initial_state`).
        model: one Aerobat ``MjModel`` for all members (default: the bundled
            one; copied, never modified).
        models: one ``MjModel`` per member instead (e.g. perturbed masses); all
            must share one structure.  The bundled robot with other body masses and
            inertias (:data:`aerobat_mj.engine.INERTIAL_FIELDS`) runs natively, each
            member with its own model (and, in PD mode, its own servo gains).
        nthread: threads (default min(nsim, CPUs); 0: the calling thread only).
        returns: ``"trajectories"`` (a :class:`Trajectory` per member) or
            ``"costs"`` (the gait costs only; nothing per sample is kept natively).
        cost_fn: optional ``cost_fn(time, qpos, qvel, angmom) -> (nsim,)``,
            called with all members' time (s), qpos, qvel and Π (kg·m²/s, world
            frame) and summed over samples 1 … steps into ``BatchResult.user_costs``
            (e.g. :func:`roll_rate_cost`).
        cost_weights: the diagonal Q of the gait cost.
        failed_cost: the cost reported for failed members.
        progress: True for a tqdm bar, or a callable given the simulated time (s)
            after each chunk of steps (native) or each member (reference loop).

    Returns:
        A :class:`BatchResult`; failed members are listed in ``result.failed``
        (member → time, s) and ``result.messages``, never raised.

    Raises:
        ValueError: a bad argument (the message names it), including a
            timestep beyond the validated one.
        aerobat_mj.aero.CallbackBusyError: a Python MuJoCo control callback is installed;
            raised before any set-up.
    """
    _aero.ensure_callback_free(batch=True)
    gl = _check_gaits(gaits)
    nsim = len(gl)
    winds = _check_wind(wind, nsim)
    durations = _check_durations(duration, nsim)
    Q = _check_outputs(returns, cost_fn, cost_weights, progress)
    mlist = _check_models(model, models, nsim)
    inits = _check_initial(initial, nsim)
    nth = _nthread(nthread, nsim)
    cfg = SimConfig.make(float(durations.max()), constraint, aero, winds[0], timestep, integrator, n_strips,
                         aero_update, bandwidth_hz, allow_unvalidated_timestep)
    plan = plan_run(cfg, gl, backend=backend, aero_backend=aero_backend, models=mlist)
    run = _run_native if plan.native else _run_reference
    wall0 = time.perf_counter()
    res = run(cfg, plan, gl, durations, winds, inits, mlist, nth, returns=returns, cost_fn=cost_fn, Q=Q,
              progress=progress)
    costs, user, failed, messages, trajs = res
    for j in failed:
        costs[j] = failed_cost
        if user is not None:
            user[j] = failed_cost
    meta = meta_record(cfg, plan, wall0, nthread=nth, nsim=nsim)
    if not np.all(durations == durations[0]):
        meta["duration"] = durations.tolist()
    meta.pop("wall_time_s")
    wall = time.perf_counter() - wall0
    return BatchResult(returns=returns, trajectories=trajs, costs=costs, user_costs=user, failed=failed,
                       messages=messages, n_steps=int(np.rint(durations / cfg.timestep).astype(int).max()),
                       wall_time_s=wall, meta=meta | {"wall_time_s": wall})


def _bar(progress, total: int, desc: str, unit: str):
    """(tqdm bar or None, report(done, k) or None) of a ``progress`` argument."""
    if progress is True:
        bar = tqdm(total=total, unit=unit, desc=desc)
        return bar, (lambda done, k: bar.update(k))
    return None, None


def _run_native(cfg, plan, gl, durations, winds, inits, mlist, nth, *, returns, cost_fn, Q, progress):
    """Every member on the native engine, the function ``simulate()`` runs as a batch of one."""
    nsim = len(gl)
    n_steps = int(np.rint(durations / cfg.timestep).astype(int).max())
    bar, report = _bar(progress, n_steps, f"{cfg.constraint} batch of {nsim}", "step")
    if bar is None and callable(progress):
        report = lambda done, k: progress(done * cfg.timestep)  # noqa: E731
    try:
        run = run_native(cfg, gl, durations, winds, inits, plan=plan, models=mlist, nthread=nth,
                         keep=returns == "trajectories", cost_weights=Q, cost_fn=cost_fn, progress=report,
                         hint=divergence_hint(cfg))
    finally:
        if bar is not None:
            bar.close()
    failed = {j: f.time for j, f in sorted(run.failures.items())}
    messages = {j: f.message for j, f in sorted(run.failures.items())}
    trajs = None
    if returns == "trajectories":
        trajs = [run.trajectory(j, nthread=nth, nsim=nsim, member=j) for j in range(nsim)]
    return run.costs, run.user, failed, messages, trajs


def _run_reference(cfg, plan, gl, durations, winds, inits, mlist, nth, *, returns, cost_fn, Q, progress):
    """Every member on the reference loop, one after the other, then the costs over its samples."""
    nsim = len(gl)
    bar, _ = _bar(progress, nsim, f"{cfg.constraint} batch of {nsim} (reference loop)", "member")
    trajs, failed, messages = [], {}, {}
    try:
        for k, g in enumerate(gl):
            tr, failure = run_reference(cfg, plan, g, initial=inits[k], model=mlist[k], wind=winds[k],
                                        duration=float(durations[k]), stop_on_failure=False, nthread=nth,
                                        nsim=nsim, member=k)
            trajs.append(tr)
            if failure is not None:
                failed[k], messages[k] = failure.time, failure.message
            if bar is not None:
                bar.update(1)
            elif callable(progress):
                progress(float(tr.time[-1]))
    finally:
        if bar is not None:
            bar.close()
    steps = np.rint(durations / cfg.timestep).astype(int)
    costs = np.array([float(np.sum(_z2(tr, Q)[1:steps[k] + 1])) for k, tr in enumerate(trajs)])
    user = None if cost_fn is None else _user_costs(cost_fn, trajs, steps, failed)
    return costs, user, failed, messages, trajs if returns == "trajectories" else None


def _z2(tr, Q: np.ndarray) -> np.ndarray:
    """Per sample zᵀQz, z = [Π (kg·m²/s); the torso's vertical velocity v_z (m/s)]."""
    z = np.concatenate([tr.angular_momentum, tr.qvel[:, 2:3]], axis=1)
    return (z * z * Q).sum(axis=1)


def _user_costs(cost_fn, trajs: list, steps: np.ndarray, failed: dict) -> np.ndarray:
    """Σ over samples 1 … steps of ``cost_fn`` called with every member's sample i at once (members
    that ended or failed hold their last sample, masked out)."""
    nsim = len(trajs)
    user = np.zeros(nsim)
    live = np.array([k not in failed for k in range(nsim)])
    for i in range(1, int(steps.max()) + 1):
        idx = [min(i, len(tr) - 1) for tr in trajs]
        use = live & (i <= steps)
        if not use.any():
            continue
        val = np.asarray(cost_fn(np.array([tr.time[j] for tr, j in zip(trajs, idx, strict=True)]),
                                 np.array([tr.qpos[j] for tr, j in zip(trajs, idx, strict=True)]),
                                 np.array([tr.qvel[j] for tr, j in zip(trajs, idx, strict=True)]),
                                 np.array([tr.angular_momentum[j] for tr, j in zip(trajs, idx, strict=True)])),
                         dtype=float)
        user += np.where(use, val, 0.0)
    return user

"""``simulate_batch()``: many PD-mode rollouts at once, on :class:`mujoco.batch.Batch`.

Units: s, m, rad, N, N·m, kg·m²/s (see :mod:`aerobat_mj.params`).

Every member of a batch follows exactly the scheme of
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

:class:`BatchEvaluator` adapts :func:`simulate_batch` to the evaluator protocol
of :mod:`aerobat_mj.optimize`.
"""

from __future__ import annotations

import copy
import math
import os
import time
import time as _time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import mujoco
import mujoco.batch as _mjbatch
import mujoco.rollout
import numpy as np

from . import aero as _aero
from . import native
from .constraint import DEFAULT_BANDWIDTH_HZ, GAIT_STATE_SIZE, ClosedLoopTarget, gait_state, pd_command
from .gait import JOINT_ORDER, FlappingGait, PerchingGait, RollTarget
from .model import AerobatIndex, aero_instance, gait_instance
from .params import PAPER
from .sim import (
    _INTEGRATORS,
    DEFAULT_TIMESTEP,
    SimConfig,
    describe_gait,
    initial_state,
    native_exact_model,
    prepare_model,
)
from .trajectory import Trajectory, euler_zyx_continuous, quat_to_mat

__all__ = [
    "DEFAULT_COST_WEIGHTS",
    "AERO_KERNELS",
    "OPTIM_TIMESTEP",
    "BatchDiverged",
    "BatchResult",
    "BatchEvaluator",
    "GaitStack",
    "CostFn",
    "roll_rate_cost",
    "simulate_batch",
]

DEFAULT_COST_WEIGHTS = (5.0, 5.0, 5.0, 1e-5)
"""Q = diag(5, 5, 5, 1e-5) of the gait cost Σ zᵀQz, z = [Π (kg·m²/s); ṗ_B,z (m/s)] (eq. optimizer)."""

OPTIM_TIMESTEP = 1e-4
"""PD step for optimisation, s: ranks gaits like the exact path (docs/BATCH.md); 2e-4 does not."""

AERO_KERNELS = ("numpy", "numba")
"""Aerodynamics kernels: vectorised numpy (default) or the compiled per-wing kernel of ``simulate()``."""

CostFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``cost_fn(time (nsim,) s, qpos (nsim, nq), qvel (nsim, nv), angmom (nsim, 3) kg·m²/s) -> (nsim,)``."""

_STAGE_VEL = int(mujoco.mjtStage.mjSTAGE_VEL)
_STAGE_ACC = int(mujoco.mjtStage.mjSTAGE_ACC)


# ----------------------------------------------------------------------------
# Results and failures
# ----------------------------------------------------------------------------

class BatchDiverged(RuntimeError):
    """Some members of a batch diverged (raised by :meth:`BatchResult.raise_if_failed`).

    Attributes:
        failed: member → simulated time of the failure, s.
        messages: member → reason.
    """

    def __init__(self, failed: dict[int, float], messages: dict[int, str]) -> None:
        self.failed = dict(failed)
        self.messages = dict(messages)
        shown = "; ".join(f"member {k} at t = {t:.6f} s: {messages.get(k, '')}"
                          for k, t in list(self.failed.items())[:5])
        more = f" (and {len(self.failed) - 5} more)" if len(self.failed) > 5 else ""
        super().__init__(f"{len(self.failed)} batch member(s) diverged: {shown}{more}")


@dataclass(eq=False)
class BatchResult(Sequence):
    """The outcome of :func:`simulate_batch`.

    It is a sequence of its primary output: the trajectories
    (``returns="trajectories"``) or the gait costs (``returns="costs"``), so
    ``list(result)`` and ``result[k]`` work as on a list and, in costs mode,
    ``np.asarray(result)`` is the cost vector.

    Attributes:
        returns: "trajectories" or "costs".
        trajectories: one :class:`Trajectory` per member (trajectories mode,
            else None); a failed member's stops at its last finite sample.
        costs: (nsim,) gait cost Σ_{i≥1} z_iᵀQz_i (``Trajectory.gait_cost``);
            ``failed_cost`` (default NaN) for failed members.
        user_costs: (nsim,) the sums of ``cost_fn`` over the samples, or None;
            ``failed_cost`` for failed members.
        failed: member → simulated time of its failure, s (the time of the
            first non-finite state, or the start of the step MuJoCo raised in).
        messages: member → reason of its failure.
        n_steps: steps of the longest member (its samples: n_steps + 1).
        wall_time_s: wall time of the whole batch, s.
        meta: the settings of the run.
    """

    returns: str
    trajectories: list[Trajectory] | None
    costs: np.ndarray
    user_costs: np.ndarray | None
    failed: dict[int, float] = field(default_factory=dict)
    messages: dict[int, str] = field(default_factory=dict)
    n_steps: int = 0
    wall_time_s: float = 0.0
    meta: dict = field(default_factory=dict)

    @property
    def _values(self):
        return self.trajectories if self.returns == "trajectories" else self.costs

    def __len__(self) -> int:
        return len(self.costs)

    def __getitem__(self, k):
        return self._values[k]

    def __iter__(self) -> Iterator:
        return iter(self._values)

    def __array__(self, dtype=None, copy=None):
        if self.returns != "costs":
            raise TypeError("a trajectories BatchResult is not an array; use result.costs")
        return np.asarray(self.costs, dtype=dtype)

    @property
    def ok(self) -> np.ndarray:
        """(nsim,) bool: members that ran to the end."""
        mask = np.ones(len(self.costs), dtype=bool)
        mask[list(self.failed)] = False
        return mask

    def raise_if_failed(self) -> None:
        """Raise :class:`BatchDiverged` if any member failed."""
        if self.failed:
            raise BatchDiverged(self.failed, self.messages)


# ----------------------------------------------------------------------------
# Vectorised gaits
# ----------------------------------------------------------------------------

def _unwrap(gait):
    # In PD mode simulate() commands gait(t), which for a ClosedLoopTarget is its reference.
    return gait.reference if isinstance(gait, ClosedLoopTarget) else gait


class GaitStack:
    """n gaits evaluated together: ``stack(t) -> (θ, θ̇, θ̈)``, each (n, 8), paper order.

    When every gait is a :class:`~aerobat_mj.gait.FlappingGait` or
    :class:`~aerobat_mj.gait.PerchingGait` (possibly wrapped in a
    :class:`~aerobat_mj.constraint.ClosedLoopTarget`, which PD mode commands as
    its reference), their parameters are stacked and evaluated with the same
    floating-point operations as each gait's own ``gait(float(t))``, so the
    results are bit-identical to it; otherwise each gait is called in turn.

    Args:
        gaits: the gaits, ``gait(t) -> (θ, θ̇, θ̈)`` with t in s and (8,) outputs
            in rad, rad/s, rad/s².
    """

    def __init__(self, gaits: Sequence) -> None:
        self.gaits = list(gaits)
        self.n = len(self.gaits)
        plain = [_unwrap(g) for g in self.gaits]
        self.vectorised = self.n > 0 and all(isinstance(g, (FlappingGait, PerchingGait)) for g in plain)
        if not self.vectorised:
            return
        base = [g.base if isinstance(g, PerchingGait) else g for g in plain]
        # the operations of FlappingGait.__post_init__ and FlappingGait._scalar, stacked
        self._w = np.array([[2.0 * np.pi * b.frequency_hz] for b in base])
        ph = np.array([np.concatenate([[0.0], b.phase]) for b in base])
        self._phase8 = np.concatenate([ph, ph], axis=1)
        self._amp8 = np.array([np.concatenate([b.amplitude, b.amplitude]) for b in base])
        self._mean8 = np.array([np.concatenate([b.mean, b.mean]) for b in base])
        self._amp8w = self._amp8 * self._w
        self._amp8ww = self._amp8 * self._w * self._w
        perch = [g.offset if isinstance(g, PerchingGait) else None for g in plain]
        self._perch = any(p is not None for p in perch)
        if self._perch:
            # PerchingOffset.shape / __call__, stacked; plain flapping members get a zero offset
            self._t0 = np.array([[p.t0 if p is not None else 0.0] for p in perch])
            self._T = np.array([[p.T if p is not None else 1.0] for p in perch])
            self._dd = np.array([np.concatenate([p.d, p.d]) * p.sides if p is not None else np.zeros(8)
                                 for p in perch])

    def __len__(self) -> int:
        return self.n

    def __call__(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Targets at per-gait times ``t`` ((n,) or scalar, s); each output (n, 8)."""
        tt = np.asarray(t, dtype=float)
        if tt.shape != (self.n,):
            tt = np.broadcast_to(tt, (self.n,))
        if not self.vectorised:
            return self._loop(tt)
        tc = tt[:, None]
        arg = self._w * tc + self._phase8
        c = np.cos(arg)
        s = np.sin(arg)
        th, thd, thdd = self._amp8 * c + self._mean8, -self._amp8w * s, -self._amp8ww * c
        if self._perch:
            u = (tc - self._t0) / self._T
            sh = np.clip(np.where(u < 1.0, u, 2.0 - u), 0.0, 1.0)
            sd = np.where((u >= 0) & (u < 1), 1.0, np.where((u >= 1) & (u < 2), -1.0, 0.0)) / self._T
            th = th + sh * self._dd
            thd = thd + sd * self._dd
            thdd = thdd + np.zeros_like(thdd)
        return th, thd, thdd

    def _loop(self, tt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        out = np.empty((3, self.n, 8))
        for k, g in enumerate(self.gaits):
            res = g(float(tt[k]))
            try:
                out[:, k] = res
            except (ValueError, TypeError):
                raise ValueError(f"gait {k} must return (θ, θ̇, θ̈), each of shape (8,); got "
                                 f"{[np.shape(x) for x in res] if isinstance(res, tuple) else type(res)}") from None
        return out[0], out[1], out[2]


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
    tl = list(target)
    if not tl or not all(isinstance(t, RollTarget) for t in tl):
        raise ValueError("target must be a RollTarget or a non-empty list of RollTargets (one per member)")
    t0 = np.array([t.t0 for t in tl], dtype=float)
    T = np.array([t.T for t in tl], dtype=float)
    k = np.array([3.0 / (2.0 * t.T) if t.literal else 3.0 / t.T for t in tl])
    sign = np.array([float(t.sign) for t in tl])
    scale = 6.0 / (2.0 * T)
    t_end = t0 + 2.0 * T

    def cost_many(time: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, angmom: np.ndarray) -> np.ndarray:
        if time.shape != t0.shape:
            raise ValueError(f"roll_rate_cost has {t0.size} targets for {time.size} members")
        # RollTarget.eta, .rate and .window, one target per member
        eta = scale * (time - t0) - 3.0
        rate = sign * (np.pi / 2.0) * k * (1.0 - np.tanh(eta) ** 2)
        e = qvel[:, 3] - rate
        return np.where((time >= t0) & (time <= t_end), e * e, 0.0)

    return cost_many


def _inert_signs() -> np.ndarray:
    """(10·6, 6) map from cinert ⊗ cvel to the spatial momentum (mju_mulInertVec), per body."""
    T = np.zeros((10, 6, 6))
    # (cinert index, velocity index, output row, sign), from mju_mulInertVec
    terms = [
        (0, 0, 0, 1), (3, 1, 0, 1), (4, 2, 0, 1), (8, 4, 0, -1), (7, 5, 0, 1),
        (3, 0, 1, 1), (1, 1, 1, 1), (5, 2, 1, 1), (8, 3, 1, 1), (6, 5, 1, -1),
        (4, 0, 2, 1), (5, 1, 2, 1), (2, 2, 2, 1), (7, 3, 2, -1), (6, 4, 2, 1),
        (8, 1, 3, 1), (7, 2, 3, -1), (9, 3, 3, 1),
        (6, 2, 4, 1), (8, 0, 4, -1), (9, 4, 4, 1),
        (7, 0, 5, 1), (6, 1, 5, -1), (9, 5, 5, 1),
    ]
    for p, k, j, s in terms:
        T[p, k, j] = s
    return T.reshape(60, 6)


_INERT_MAP = _inert_signs()


def _momentum(cinert: np.ndarray, cvel: np.ndarray, tree) -> np.ndarray:
    """Spatial momentum of the bodies ``tree`` about the subtree CoM, world frame: (nsim, 6) = [Π; p].

    Π in kg·m²/s, p in kg·m/s: Σ_b cinert_b·cvel_b (MuJoCo's com-based inertias and velocities).
    """
    C = cinert[:, tree]
    V = cvel[:, tree]
    M = np.matmul(C.transpose(0, 2, 1), V)  # (nsim, 10, 6): Σ_b cinert_b,p · cvel_b,k
    return M.reshape(M.shape[0], 60) @ _INERT_MAP


def _sample_numpy(cinert, cvel, qpos, qvel, tree, Q, add, live, costs, h, bad) -> None:
    """One sample, in place: h = [Π (3), p (3), mass] (nsim, 7); for the ``live`` members
    costs += zᵀQz if ``add``, and bad = non-finite state (False elsewhere)."""
    h[:, 0:6] = _momentum(cinert, cvel, tree)
    h[:, 6] = cinert[:, tree, 9].sum(axis=1)
    bad[:] = ~np.isfinite(qpos.sum(axis=1) + qvel.sum(axis=1)) & live
    if add:
        pi, vz = h[:, 0:3], qvel[:, 2]
        costs += np.where(live & ~bad, (pi * pi) @ Q[0:3] + Q[3] * (vz * vz), 0.0)


_SAMPLE_KERNEL = None
_SAMPLE_TRIED = False


def _sample_kernel():
    """:func:`_sample_numpy` compiled with numba (one pass per member), or None without numba."""
    global _SAMPLE_KERNEL, _SAMPLE_TRIED
    if _SAMPLE_TRIED:
        return _SAMPLE_KERNEL
    _SAMPLE_TRIED = True
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is installed with the package's test deps
        return None

    @numba.njit(cache=True)
    def sample(cinert, cvel, qpos, qvel, tree, Q, add, live, costs, h, bad):  # pragma: no cover - compiled
        for s in range(qpos.shape[0]):
            bad[s] = False
            if not live[s]:
                continue
            acc = 0.0
            for j in range(qpos.shape[1]):
                acc += qpos[s, j]
            for j in range(qvel.shape[1]):
                acc += qvel[s, j]
            if not np.isfinite(acc):
                bad[s] = True
                continue
            h0 = h1 = h2 = h3 = h4 = h5 = mass = 0.0
            for b in tree:
                c = cinert[s, b]
                v = cvel[s, b]
                # mju_mulInertVec
                h0 += c[0] * v[0] + c[3] * v[1] + c[4] * v[2] - c[8] * v[4] + c[7] * v[5]
                h1 += c[3] * v[0] + c[1] * v[1] + c[5] * v[2] + c[8] * v[3] - c[6] * v[5]
                h2 += c[4] * v[0] + c[5] * v[1] + c[2] * v[2] - c[7] * v[3] + c[6] * v[4]
                h3 += c[8] * v[1] - c[7] * v[2] + c[9] * v[3]
                h4 += c[6] * v[2] - c[8] * v[0] + c[9] * v[4]
                h5 += c[7] * v[0] - c[6] * v[1] + c[9] * v[5]
                mass += c[9]
            h[s, 0] = h0
            h[s, 1] = h1
            h[s, 2] = h2
            h[s, 3] = h3
            h[s, 4] = h4
            h[s, 5] = h5
            h[s, 6] = mass
            if add:
                vz = qvel[s, 2]
                costs[s] += Q[0] * h0 * h0 + Q[1] * h1 * h1 + Q[2] * h2 * h2 + Q[3] * vz * vz

    _SAMPLE_KERNEL = sample
    return sample


# ----------------------------------------------------------------------------
# The numba aero path
# ----------------------------------------------------------------------------

_BATCH_KERNEL = None


def _numba_batch_kernel():
    """The compiled per-member loop over :mod:`aerobat_mj.aero`'s wing kernel (compiled on first use)."""
    global _BATCH_KERNEL
    if _BATCH_KERNEL is None:
        inner = _aero._fast_kernel()
        if inner is None:  # pragma: no cover - numba is a declared dependency
            raise ValueError("aero_kernel='numba' needs numba, which is not installed")
        import numba

        # not cached on disk: the cache would not notice a change to aero.py's kernel
        @numba.njit(cache=False)
        def run(sims, xmat, xpos, xipos, cvel, scom, ids, root, wind, r, c, q, paper, xfrc, fout, tout):
            for j in range(sims.shape[0]):
                s = sims[j]
                inner(xmat[s], xpos[s], xipos[s], cvel[s], scom[s], ids, root, wind[s], r, c, q, paper,
                      xfrc[s], fout[s], tout[s])

        _BATCH_KERNEL = run
    return _BATCH_KERNEL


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


def _nthread(nthread, nsim: int) -> int:
    if nthread is None:
        return max(1, min(nsim, os.cpu_count() or 1))
    if isinstance(nthread, bool) or not isinstance(nthread, (int, np.integer)) or nthread < 0:
        raise ValueError(f"nthread must be a non-negative integer (0: all CPUs), got {nthread!r}")
    return int(nthread)


class _Recorder:
    """Per-sample arrays of every member, laid out (nsim, N, …) so that each member's are contiguous."""

    def __init__(self, nsim: int, N: int, nq: int, nv: int) -> None:
        self.time = np.zeros((nsim, N))
        self.qpos = np.zeros((nsim, N, nq))
        self.qvel = np.zeros((nsim, N, nv))
        self.target = np.zeros((nsim, N, 8))
        self.angmom = np.zeros((nsim, N, 3))
        self.com = np.zeros((nsim, N, 3))
        self.comv = np.zeros((nsim, N, 3))
        self.torque = np.zeros((nsim, N, 8))
        self.af = np.zeros((nsim, N, 2, 3))
        self.at = np.zeros((nsim, N, 2, 3))

    def trajectory(self, k: int, n: int, ix: AerobatIndex, meta: dict) -> Trajectory:
        """Member k's first n samples as a :class:`Trajectory` (views of the arrays where possible)."""
        qp, qv = self.qpos[k, :n], self.qvel[k, :n]
        return Trajectory(
            time=self.time[k, :n], qpos=qp, qvel=qv, joints=ix.joints(qp), joint_rates=ix.joint_rates(qv),
            target=self.target[k, :n], omega_body=qv[:, ix.free_dof][:, 3:6].copy(),
            euler=euler_zyx_continuous(quat_to_mat(qp[:, 3:7])), angular_momentum=self.angmom[k, :n],
            com_pos=self.com[k, :n], com_vel=self.comv[k, :n], torque=self.torque[k, :n],
            aero_force=self.af[k, :n], aero_torque=self.at[k, :n], meta=meta,
        )


def simulate_batch(gaits, duration: float = 2.0, *, aero: str | None = "quasi-steady",
                   wind=tuple(PAPER.wind), timestep: float | None = None, integrator: str | None = None,
                   initial=None, n_strips: int | None = None, bandwidth_hz: float = DEFAULT_BANDWIDTH_HZ,
                   model: mujoco.MjModel | None = None, models: Sequence[mujoco.MjModel] | None = None,
                   nthread: int | None = None, returns: str = "trajectories", cost_fn: CostFn | None = None,
                   cost_weights=DEFAULT_COST_WEIGHTS, aero_kernel: str = "numba",
                   failed_cost: float = math.nan, persistent: bool = True,
                   progress: bool | Callable[[float], None] = False,
                   allow_unvalidated_timestep: bool = False, constraint: str = "pd") -> BatchResult:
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
            after each step.
        allow_unvalidated_timestep: run a step beyond
            :data:`aerobat_mj.sim.MAX_VALIDATED_TIMESTEP` (PD mode) with a
            ``UserWarning`` instead of refusing it.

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
    if constraint == "exact":
        return _simulate_batch_exact(gl, durations, winds, aero=aero, timestep=timestep, integrator=integrator,
                                     initial=initial, n_strips=n_strips, model=model, models=models,
                                     nthread=nthread, returns=returns, cost_fn=cost_fn, cost_weights=cost_weights,
                                     failed_cost=failed_cost, progress=progress,
                                     allow_unvalidated_timestep=allow_unvalidated_timestep)
    if constraint != "pd":
        raise ValueError(f"constraint must be 'pd' or 'exact', got {constraint!r}")
    cfg = SimConfig.make(float(durations.max()), "pd", aero, winds[0], timestep, integrator, n_strips, "step",
                         bandwidth_hz, allow_unvalidated_timestep)
    if returns not in ("trajectories", "costs"):
        raise ValueError(f"returns must be 'trajectories' or 'costs', got {returns!r}")
    if cost_fn is not None and not callable(cost_fn):
        raise ValueError(f"cost_fn must be callable as cost_fn(time, qpos, qvel, angmom), got {cost_fn!r}")
    if aero_kernel not in AERO_KERNELS:
        raise ValueError(f"aero_kernel must be one of {AERO_KERNELS}, got {aero_kernel!r}")
    Q = np.asarray(cost_weights, dtype=float)
    if Q.shape != (4,) or not np.all(np.isfinite(Q)):
        raise ValueError(f"cost_weights must be 4 finite numbers (Q diagonal), got {cost_weights!r}")
    mlist = _check_models(model, models, nsim)
    inits = _check_initial(initial, nsim)
    nth = _nthread(nthread, nsim)
    if progress is not None and not isinstance(progress, bool) and not callable(progress):
        raise ValueError(f"progress must be a bool or a callable, got {progress!r}")

    # -- models, gains, initial states ------------------------------------
    prepared: dict[int, tuple] = {}
    for mk in mlist:
        if id(mk) not in prepared:
            prepared[id(mk)] = prepare_model(mk, cfg)
    members = [prepared[id(mk)] for mk in mlist]
    m0 = members[0][0]
    ix = AerobatIndex(m0)
    kp = np.array([p[1] for p in members])
    kv = np.array([p[2] for p in members])
    inertia = np.array([p[3] for p in members])
    q0 = np.empty((nsim, m0.nq))
    v0 = np.empty((nsim, m0.nv))
    cache: dict[tuple, tuple] = {}
    for k in range(nsim):
        key = (id(members[k][0]), id(gl[k]), id(inits[k]))
        if key not in cache:
            cache[key] = initial_state(members[k][0], gl[k], inits[k])
        q0[k], v0[k] = cache[key]

    batch = _mjbatch.Batch(m0, nsim, nth, persistent=persistent)
    if len(prepared) > 1:
        batch.set_models([p[0] for p in members])
    qpos, qvel, ctrl, tim = (batch.bind(n) for n in ("qpos", "qvel", "ctrl", "time"))
    xfrc = batch.bind("xfrc_applied")
    xmat, xpos, xipos, cvel, scom, cinert = (batch.bind(n) for n in
                                             ("xmat", "xpos", "xipos", "cvel", "subtree_com", "cinert"))
    act_force = batch.bind("actuator_force")
    qpos[:] = q0
    qvel[:] = v0
    tim[:] = 0.0
    ctrl[:] = 0.0
    xfrc[:] = 0.0
    batch.forward(stage=_STAGE_VEL)

    # -- per-step machinery -------------------------------------------------
    dt = cfg.timestep
    end_step = np.rint(durations / dt).astype(np.int64)  # each member's number of steps
    n_steps = int(end_step.max())
    stack = GaitStack(gl)
    act = ix.actuator_id
    act_all = bool(np.array_equal(act, np.arange(m0.nu)))
    torso = ix.body["torso"]
    tree_ids = np.flatnonzero(m0.body_rootid == torso).astype(np.int64)
    sample = _sample_kernel() or _sample_numpy
    h = np.zeros((nsim, 7))
    bad = np.zeros(nsim, dtype=bool)
    hook = (_aero.AeroForce(m0, wind=winds[0], aero_model=cfg.aero, n_strips=cfg.n_strips, fast=False)
            if cfg.aero else None)
    wind_arg = None if np.all(winds == winds[0]) else winds
    wing_ids = hook.body_ids if hook is not None else None
    nb_kernel = _numba_batch_kernel() if (hook is not None and aero_kernel == "numba") else None
    paper = cfg.aero == "paper"
    f_now = np.zeros((nsim, 2, 3))
    t_now = np.zeros((nsim, 2, 3))
    ro = [a.view() for a in (tim, qpos, qvel)]
    for a in ro:
        a.flags.writeable = False
    rec = _Recorder(nsim, n_steps + 1, m0.nq, m0.nv) if returns == "trajectories" else None
    costs = np.zeros(nsim)
    user = np.zeros(nsim) if cost_fn is not None else None
    live = np.ones(nsim, dtype=bool)       # neither failed nor finished
    live_ids = np.arange(nsim, dtype=np.int64)
    n_good = end_step + 1                  # samples per member (cut short on failure)
    failed: dict[int, float] = {}
    messages: dict[int, str] = {}

    def fail(k: int, t: float, why: str, good: int) -> None:
        live[k] = False
        failed[k] = float(t)
        messages[k] = why
        n_good[k] = good

    def run(call, mask: np.ndarray, i: int, stage: int) -> None:
        """batch.step / batch.forward on the members in mask; MuJoCo errors fail only their members."""
        ids = None if mask.all() else np.flatnonzero(mask).astype(np.int32)
        try:
            call(ids, stage=stage)
        except _mjbatch.SimulationError as err:
            for k in np.asarray(err.ids).tolist():
                # these members kept the state they had before the call
                fail(int(k), tim[k], f"MuJoCo error: {batch.error(int(k)) or err}", i)

    bar = None
    if progress is True:
        from tqdm import tqdm

        bar = tqdm(total=n_steps, desc=f"simulate_batch ({nsim})", unit="step", mininterval=0.5)
    report = progress if callable(progress) and not isinstance(progress, bool) else None

    wall0 = _time.perf_counter()
    try:
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            for i in range(n_steps + 1):
                # (1) servo command at mid-step, (2) aero from the current position/velocity stages
                th, thd, thdd = stack(tim + 0.5 * dt)
                cmd = pd_command(th, thd, thdd, kp, kv, inertia)
                if act_all:
                    ctrl[:] = cmd
                else:
                    ctrl[:, act] = cmd
                if hook is not None:
                    if nb_kernel is not None:
                        nb_kernel(live_ids, xmat, xpos, xipos, cvel, scom, hook._ids32, hook.root, winds,
                                  hook.r, hook.c, hook.q, paper, xfrc, f_now, t_now)
                    else:
                        f_now, t_now, xf = hook.wrench_from_fields(xmat, xpos, xipos, cvel, scom, wind_arg)
                        xfrc[:, wing_ids] = xf
                # the sample at t_i: Π, p, mass, the gait cost and the finiteness check (live members)
                sample(cinert, cvel, qpos, qvel, tree_ids, Q, i > 0, live, costs, h, bad)
                if bad.any():
                    for k in np.flatnonzero(bad).tolist():
                        fail(k, tim[k], "NaN/inf state (try a smaller timestep or a gait closer to the paper's)",
                             i)
                    if not live.any():
                        break
                pi = h[:, 0:3]
                if user is not None:
                    pi_ro = pi.view()
                    pi_ro.flags.writeable = False
                    val = np.asarray(cost_fn(ro[0], ro[1], ro[2], pi_ro), dtype=float)
                    if val.shape not in ((), (nsim,)):
                        raise ValueError(f"cost_fn must return a scalar or shape ({nsim},), got {val.shape}")
                    user += np.where(live, val, 0.0)
                if rec is not None:
                    rec.time[:, i] = tim
                    rec.qpos[:, i] = qpos
                    rec.qvel[:, i] = qvel
                    rec.target[:, i] = stack(tim)[0]
                    rec.angmom[:, i] = pi
                    rec.com[:, i] = scom[:, torso]
                    rec.comv[:, i] = h[:, 3:6] / h[:, 6:7]
                    rec.af[:, i] = f_now
                    rec.at[:, i] = t_now
                # (3) mj_forward + integrate; members at their last sample: mj_forward only (for the torque)
                ending = live & (end_step == i)
                stepping = live & (end_step > i)
                if rec is not None and ending.any():
                    run(batch.forward, ending, i, _STAGE_ACC)
                if stepping.any():
                    run(batch.step, stepping, i, _STAGE_VEL)
                if rec is not None:
                    rec.torque[:, i] = act_force[:, act]
                live &= ~ending
                n_live = int(np.count_nonzero(live))
                if n_live == 0:
                    break
                if n_live != live_ids.size:
                    live_ids = np.flatnonzero(live).astype(np.int64)
                if bar is not None:
                    bar.update(1)
                if report is not None:
                    report(float(tim[live_ids[0]]))
    finally:
        if bar is not None:
            bar.close()
    wall = _time.perf_counter() - wall0

    # -- results --------------------------------------------------------------
    if failed:
        fk = np.array(sorted(failed))
        costs[fk] = failed_cost
        if user is not None:
            user[fk] = failed_cost
    meta = {
        "duration": cfg.duration if np.all(durations == durations[0]) else durations.tolist(), "constraint": "pd", "aero": cfg.aero, "timestep": cfg.timestep,
        "integrator": cfg.integrator, "n_strips": cfg.n_strips, "aero_update": "step",
        "bandwidth_hz": cfg.bandwidth_hz, "nsim": nsim, "nthread": nth, "persistent": bool(persistent),
        "aero_kernel": aero_kernel, "wall_time_s": wall, "mujoco": mujoco.__version__,
        "timestep_validated": cfg.timestep_validated,
    }
    trajs = None
    if rec is not None:
        from .sim import describe_gait as _describe

        trajs = []
        for k in range(nsim):
            mk = {
                **meta, "duration": float(durations[k]), "gait": _describe(gl[k]), "wind": winds[k].tolist(),
                "initial": inits[k] if isinstance(inits[k], str) or inits[k] is None else "given",
                "member": k, "pd": {"bandwidth_hz": cfg.bandwidth_hz, "kp": kp[k].tolist(), "kv": kv[k].tolist()},
            }
            if k in failed:
                mk["failed"] = {"time": failed[k], "message": messages[k]}
            trajs.append(rec.trajectory(k, int(n_good[k]), ix, mk))
    return BatchResult(returns=returns, trajectories=trajs, costs=costs, user_costs=user,
                       failed=dict(sorted(failed.items())), messages=dict(sorted(messages.items())),
                       n_steps=n_steps, wall_time_s=wall, meta=meta)


# ----------------------------------------------------------------------------
# The optimisers' evaluator
# ----------------------------------------------------------------------------

EXACT_CHUNK_STEPS = 500
"""Steps per rollout call of the exact batch (bounds its per-sample memory in costs mode)."""


def _simulate_batch_exact(gl, durations, winds, *, aero, timestep, integrator, initial, n_strips, model, models,
                          nthread, returns, cost_fn, cost_weights, failed_cost, progress,
                          allow_unvalidated_timestep) -> BatchResult:
    """The exact constraint for every member, natively: one ``mujoco.rollout`` of the flight model
    (air and constraint plugins) whose per-member gait and wind are plugin state.  Each member equals
    ``simulate(gait, constraint="exact", ...)`` on the native backend bit for bit."""
    wall0 = time.perf_counter()
    nsim = len(gl)
    if model is not None or models is not None:
        raise ValueError("constraint='exact' in the batch runs the bundled model (its plugins carry the "
                         "physics); per-member models are for constraint='pd'")
    states = [gait_state(g) for g in gl]
    bad = [k for k, s in enumerate(states) if s is None]
    if bad:
        raise ValueError(f"constraint='exact': members {bad[:5]} are not FlappingGait, PerchingGait or "
                         "ClosedLoopTarget gaits, which the native constraint cannot express; use simulate() "
                         "with backend='python' for them")
    if returns not in ("trajectories", "costs"):
        raise ValueError(f"returns must be 'trajectories' or 'costs', got {returns!r}")
    if cost_fn is not None and not callable(cost_fn):
        raise ValueError(f"cost_fn must be callable as cost_fn(time, qpos, qvel, angmom), got {cost_fn!r}")
    Q = np.asarray(cost_weights, dtype=float)
    if Q.shape != (4,) or not np.all(np.isfinite(Q)):
        raise ValueError(f"cost_weights must be 4 finite numbers (Q diagonal), got {cost_weights!r}")
    cfg = SimConfig.make(float(durations.max()), "exact", aero, winds[0], timestep, integrator, n_strips,
                         "stage", DEFAULT_BANDWIDTH_HZ, allow_unvalidated_timestep)
    m = copy.copy(native_exact_model(cfg.aero, cfg.n_strips))
    m.opt.timestep = cfg.timestep
    m.opt.integrator = _INTEGRATORS[cfg.integrator]
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    ix = AerobatIndex(m)
    inits = _check_initial(initial, nsim)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(m, spec)
    d = mujoco.MjData(m)
    gadr = m.plugin_stateadr[gait_instance(m)]
    aadr = m.plugin_stateadr[aero_instance(m)] if cfg.aero is not None else None
    x0 = np.empty((nsim, nstate))
    for k in range(nsim):
        mujoco.mj_resetData(m, d)
        d.plugin_state[gadr:gadr + GAIT_STATE_SIZE] = states[k]
        if aadr is not None:
            d.plugin_state[aadr:aadr + 3] = winds[k]
        d.qpos[:], d.qvel[:] = initial_state(m, gl[k], inits[k])
        mujoco.mj_getState(m, d, x0[k], spec)
    steps = np.rint(durations / cfg.timestep).astype(int)
    n_steps = int(steps.max())
    nth = _nthread(nthread, nsim)
    sid = {m.sensor(i).name: (m.sensor_adr[i], m.sensor_dim[i]) for i in range(m.nsensor)}
    am, cp, cv = (slice(sid[n][0], sid[n][0] + sid[n][1]) for n in ("angular_momentum", "com_pos", "com_vel"))
    nq, nv = m.nq, m.nv
    N = n_steps + 1
    keep = returns == "trajectories"
    all_state = np.empty((nsim, N, nstate)) if keep else None
    all_sens = np.empty((nsim, N, m.nsensordata)) if keep else None
    costs = np.zeros(nsim)
    user = np.zeros(nsim) if cost_fn is not None else None
    failed: dict[int, float] = {}
    messages: dict[int, str] = {}
    good = np.full(nsim, N)   # samples per member
    cur = x0.copy()
    bar = None
    if progress is True:
        from tqdm import tqdm

        bar = tqdm(total=n_steps, unit="step", desc=f"exact batch of {nsim}")
    datas = [mujoco.MjData(m) for _ in range(nth)]
    roll = mujoco.rollout.Rollout(nthread=nth)
    sens_prev = None
    try:
        done = 0
        while done < n_steps:
            k = min(EXACT_CHUNK_STEPS, n_steps - done)
            st, sd = roll.rollout(m, datas, cur, nstep=k)
            # samples done .. done+k-1 are the states before each step, whose sensors are sd
            block_state = np.concatenate([cur[:, None], st[:, :-1]], axis=1)
            _accumulate(block_state, sd, done, steps, Q, cost_fn, costs, user, good, failed, messages, nq, nv,
                        am, cfg.timestep)
            if keep:
                all_state[:, done:done + k] = block_state
                all_sens[:, done:done + k] = sd
            cur = st[:, -1].copy()
            done += k
            if bar is not None:
                bar.update(k)
            elif callable(progress):
                progress(done * cfg.timestep)
        # the last sample: its sensors need one forward
        sens_prev = np.empty((nsim, m.nsensordata))
        for j in range(nsim):
            mujoco.mj_setState(m, d, cur[j], spec)
            mujoco.mj_forward(m, d)
            sens_prev[j] = d.sensordata
        _accumulate(cur[:, None], sens_prev[:, None], n_steps, steps, Q, cost_fn, costs, user, good, failed,
                    messages, nq, nv, am, cfg.timestep)
        if keep:
            all_state[:, n_steps] = cur
            all_sens[:, n_steps] = sens_prev
    finally:
        roll.close()
        if bar is not None:
            bar.close()
    for j in failed:
        costs[j] = failed_cost
        if user is not None:
            user[j] = failed_cost
    meta = {"constraint": "exact", "backend": "native", "aero": cfg.aero, "timestep": cfg.timestep,
            "integrator": cfg.integrator, "n_strips": cfg.n_strips, "nthread": nth, "nsim": nsim,
            "timestep_validated": cfg.timestep_validated, "mujoco": mujoco.__version__}
    trajs = None
    if keep:
        trajs = []
        lam_cols = [sid[f"lambda_{n}"][0] for n in JOINT_ORDER]
        for j in range(nsim):
            n = int(min(good[j], steps[j] + 1))
            stt, sen = all_state[j, :n], all_sens[j, :n]
            qp, qv = stt[:, 1:1 + nq].copy(), stt[:, 1 + nq:1 + nq + nv].copy()
            tt = stt[:, 0].copy()
            if cfg.aero is not None:
                a0 = sid["wing_wrench"][0]
                w = sen[:, a0:a0 + 12].reshape(n, 2, 6)
                af, at = w[:, :, 0:3].copy(), w[:, :, 3:6].copy()
            else:
                af = at = np.zeros((n, 2, 3))
            mm = {**meta, "gait": describe_gait(gl[j]), "duration": float(durations[j]), "wind": list(winds[j]),
                  "initial": inits[j] if isinstance(inits[j], str) or inits[j] is None else "given"}
            trajs.append(Trajectory(
                time=tt, qpos=qp, qvel=qv, joints=ix.joints(qp), joint_rates=ix.joint_rates(qv),
                target=np.asarray(gl[j](tt)[0]), omega_body=qv[:, ix.free_dof][:, 3:6].copy(),
                euler=euler_zyx_continuous(quat_to_mat(qp[:, 3:7])), angular_momentum=sen[:, am].copy(),
                com_pos=sen[:, cp].copy(), com_vel=sen[:, cv].copy(), torque=sen[:, lam_cols].copy(),
                aero_force=af, aero_torque=at, meta=mm))
    return BatchResult(returns=returns, trajectories=trajs, costs=costs, user_costs=user, failed=failed,
                       messages=messages, n_steps=n_steps, wall_time_s=time.perf_counter() - wall0, meta=meta)


def _accumulate(block_state, block_sens, first, steps, Q, cost_fn, costs, user, good, failed, messages, nq, nv,
                am, dt) -> None:
    """Add the samples first .. first+k-1 of every live member to its costs; record failures."""
    nsim, k = block_state.shape[:2]
    idx = first + np.arange(k)
    for j in range(nsim):
        if j in failed:
            continue
        fin = np.isfinite(block_state[j]).all(axis=1)
        if not fin.all():
            i = int(np.argmin(fin))
            good[j] = first + i
            failed[j] = float((first + i) * dt)
            messages[j] = f"NaN/inf state at t = {failed[j]:.6f} s"
    live = np.array([j not in failed for j in range(nsim)])
    use = (idx[None, :] >= 1) & (idx[None, :] <= steps[:, None]) & live[:, None]
    z = np.concatenate([block_sens[:, :, am], block_state[:, :, 1 + nq + 2:1 + nq + 3]], axis=2)
    contrib = np.where(use, (z * z * Q).sum(axis=2), 0.0)
    costs += contrib.sum(axis=1)
    if cost_fn is not None:
        for i in range(k):
            if not use[:, i].any():
                continue
            val = np.asarray(cost_fn(block_state[:, i, 0], block_state[:, i, 1:1 + nq],
                                     block_state[:, i, 1 + nq:1 + nq + nv], block_sens[:, i, am]), dtype=float)
            user += np.where(use[:, i], val, 0.0)


class BatchEvaluator:
    """Costs of many parameter vectors of an :mod:`aerobat_mj.optimize` problem, one batch per call.

    ``evaluator(xs) -> (len(xs),)`` costs, as :class:`aerobat_mj.optimize.SerialEvaluator`,
    but every simulation is a PD-mode member of one :func:`simulate_batch`:

    * ``GaitProblem``: the gait cost of ``problem.gait(x)`` over
      ``problem.duration`` with weights ``problem.Q``;
    * ``PerchProblem``: Σ (ω_B,x − φ̇_r)² over each member's own window
      [t0, t0 + 2T] (:func:`roll_rate_cost`), each member simulated for its own
      ``problem.duration_for(x)``.  PD mode commands the closed-loop target's
      reference θ_r (as ``simulate(constraint="pd")`` does); the servos, not the
      kp = kd = 120 constraint, then smooth the offset's kinks.

    With ``constraint="exact"`` (the default when the problem's constraint is
    exact and the native plugins are built) every member is instead the exact
    constraint with RK4 at the problem's step, natively (no approximation
    between the optimiser and the model), and equals the serial exact
    evaluator's simulation bit for bit.  In PD mode both costs are sums over
    samples, so they are rescaled by dt / dt_problem (dt_problem =
    ``problem.timestep`` or 0.2 ms, the step the exact evaluator samples at) to
    keep the exact evaluator's scale.  Failed members cost
    :data:`aerobat_mj.optimize.DIVERGED_COST`.

    Args:
        problem: a ``GaitProblem`` or ``PerchProblem`` (``kind`` "gait" or "perch").
        nthread: batch threads (default: CPUs).
        timestep: s; default ``problem.timestep`` if set, else :data:`OPTIM_TIMESTEP` (PD) or
            :data:`aerobat_mj.sim.DEFAULT_TIMESTEP` (exact).
        aero_kernel: "numba" (default: faster, and bit-identical to ``simulate``) or "numpy" (PD only).
        constraint: "exact", "pd", or None (exact if the problem's is and the plugins are built).
    """

    def __init__(self, problem, *, nthread: int | None = None, timestep: float | None = None,
                 aero_kernel: str = "numba", constraint: str | None = None) -> None:
        kind = getattr(problem, "kind", None)
        if kind not in ("gait", "perch"):
            raise ValueError(f"BatchEvaluator needs a GaitProblem or PerchProblem (kind 'gait'/'perch'), "
                             f"got {type(problem).__name__}")
        if aero_kernel not in AERO_KERNELS:
            raise ValueError(f"aero_kernel must be one of {AERO_KERNELS}, got {aero_kernel!r}")
        self.problem = problem
        self.nthread = nthread
        if constraint is None:
            constraint = "exact" if getattr(problem, "constraint", "exact") == "exact" and native.available() else "pd"
        if constraint not in ("exact", "pd"):
            raise ValueError(f"constraint must be 'exact' or 'pd', got {constraint!r}")
        self.constraint = constraint
        ts = timestep if timestep is not None else getattr(problem, "timestep", None)
        dflt = DEFAULT_TIMESTEP if constraint == "exact" else OPTIM_TIMESTEP
        self.timestep = float(ts) if ts is not None else dflt
        self.aero_kernel = aero_kernel
        self.last_result: BatchResult | None = None

    def __call__(self, xs: Sequence) -> np.ndarray:
        from .optimize import DIVERGED_COST

        pts = [np.asarray(x, dtype=float) for x in xs]
        if not pts:
            return np.zeros(0)
        p = self.problem
        gaits = [p.gait(x) for x in pts]
        common = {"aero": p.aero, "wind": p.wind, "timestep": self.timestep, "initial": p.initial,
                  "n_strips": p.n_strips, "nthread": self.nthread, "returns": "costs",
                  "aero_kernel": self.aero_kernel, "constraint": self.constraint}
        if p.kind == "gait":
            res = simulate_batch(gaits, p.duration, cost_weights=p.Q, **common)
            costs = res.costs.copy()
        else:
            targets = [p.roll_target(x[0]) for x in pts]
            res = simulate_batch(gaits, [p.duration_for(x) for x in pts], cost_fn=roll_rate_cost(targets),
                                 **common)
            costs = res.user_costs.copy()
        costs *= self.timestep / (p.timestep if p.timestep is not None else DEFAULT_TIMESTEP)
        costs[~res.ok] = DIVERGED_COST
        self.last_result = res
        return costs

    def describe(self) -> dict:
        """What this evaluator computes (part of an optimisation's settings, so a resumed log matches)."""
        return {"type": "batch", "constraint": self.constraint, "timestep": self.timestep}

    def close(self) -> None:
        """Nothing to release (the batch lives for one call)."""

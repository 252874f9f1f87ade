"""The native engine: ``mujoco.rollout`` of the flight model for 1..n members, no Python in the loop.

The gait plugin applies the exact constraint or (PD mode) its servo law, the aero plugin the air;
each member's gait, wind and servo gains are plugin state, and each member may have its own model
(the rollout takes one model per member).  :func:`aerobat_mj.simulate` is a batch of one of
:func:`run_native`, the function :func:`aerobat_mj.simulate_batch` runs, so a member equals its
single run bit for bit by construction.

Sample i of a member is its state before step i and the sensors of that state (the rollout's first
forward of the step); the last sample's sensors take one ``mj_forward``.  Between chunks of steps
every member's new samples are checked (non-finite state every sample, a stalled time — MuJoCo
stopped the member at an unstable step —, and :class:`~aerobat_mj.engine.guard.DivergenceGuard`
on the schedule of :func:`~aerobat_mj.engine.guard.guard_every`) and costed.  Units: s, m, rad,
N·m, kg·m²/s.
"""

from __future__ import annotations

import math
import time as _time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import mujoco.rollout
import numpy as np

from ..constraint import pd_gains
from ..model import SERVO_STATE_OFFSET, AerobatIndex, gait_instance
from .config import SimConfig
from .guard import DivergenceGuard, Failure, guard_every
from .records import Records, meta_record, sensor_slices
from .variants import FULL_STATE, member_variants, native_initial_states, native_variant, plugin_state_offset

__all__ = ["EXACT_CHUNK_STEPS", "CHUNK_BYTES", "NativeRun", "run_native"]

EXACT_CHUNK_STEPS = 500
"""The fewest steps per rollout call of the native engine in a batch (its historical fixed chunk)."""

CHUNK_BYTES = 32 * 2**20
"""The per-sample output one rollout call may hold (states and sensors of all members), bytes:
chunks are as long as this allows, at least :data:`EXACT_CHUNK_STEPS` steps; it bounds the memory
of a costs-mode batch and amortises the checks between chunks."""


@dataclass(eq=False)
class NativeRun:
    """What :func:`run_native` recorded.

    Attributes:
        models: each member's flight model (members may share one).
        cfg: the settings (``cfg.duration`` is the longest member's).
        plan: the run plan (:class:`~aerobat_mj.engine.plan.RunPlan`), kept in the metadata.
        gaits, winds (nsim, 3) m/s, inits, durations (nsim,) s: the members.
        steps: (nsim,) each member's number of steps.
        state, sens: (nsim, n_steps + 1, ·) full physics states and their sensors (None in costs mode).
        good: (nsim,) samples per member that are valid (cut at a failure).
        failures: member → :class:`~aerobat_mj.engine.guard.Failure`.
        costs: (nsim,) Σ_{i≥1} zᵀQz (zeros without ``cost_weights``); user: Σ cost_fn, or None.
        guards: each member's :class:`DivergenceGuard` (its peak ratios).
        wall0: ``time.perf_counter()`` at the start.
    """

    models: list
    cfg: SimConfig
    plan: object
    gaits: list
    winds: np.ndarray
    inits: list
    durations: np.ndarray
    steps: np.ndarray
    state: np.ndarray | None
    sens: np.ndarray | None
    good: np.ndarray
    failures: dict
    costs: np.ndarray
    user: np.ndarray | None
    guards: list
    wall0: float

    def trajectory(self, k: int, **extra):
        """Member k's :class:`~aerobat_mj.trajectory.Trajectory` (to its last valid sample), with
        ``extra`` in its meta."""
        m = self.models[k]
        ix = AerobatIndex(m)
        n = int(min(self.good[k], self.steps[k] + 1))
        meta = meta_record(self.cfg, self.plan, self.wall0, gait=self.gaits[k], initial=self.inits[k],
                           duration=self.durations[k], wind=self.winds[k])
        if self.cfg.constraint == "pd":  # the servo gains: kp from the plugin state, kv the hinges' joint damping
            adr = int(m.plugin_stateadr[gait_instance(m)]) + SERVO_STATE_OFFSET
            kp = self.state[k, 0, plugin_state_offset(m) + adr:][:8]
            meta["pd"] = {"bandwidth_hz": self.cfg.bandwidth_hz, "kp": kp.tolist(),
                          "kv": m.dof_damping[ix.dof_adr].tolist()}
        g = self.guards[k]
        if g is not None:
            meta["divergence_guard"] = {"speed_limit_m_s": g.speed_limit, "peak_ratios": dict(g.peaks)}
        if k in self.failures:
            meta["failed"] = {"time": self.failures[k].time, "message": self.failures[k].message}
        meta.update(extra)
        rec = Records.from_states(m, self.state[k, :n], self.sens[k, :n], self.gaits[k], ix)
        return rec.trajectory(ix, n, meta)


def _member_models(cfg: SimConfig, given: Sequence | None, nsim: int) -> tuple[list, list | None]:
    """Each member's flight model and (PD mode, given models) its servo gains (kp, inertia) for the
    plugin state; the servos' kv becomes the member model's hinge damping."""
    variant = native_variant(cfg)
    if given is None or all(g is None for g in given):
        return [variant] * nsim, None
    models = member_variants(variant, list(given))
    servo = None
    if cfg.constraint == "pd":
        gains: dict[int, tuple] = {}
        servo = []
        for m, g in zip(models, given, strict=True):
            if g is None:
                servo.append(None)
                continue
            if id(m) not in gains:
                kp, kv, inertia = pd_gains(m, bandwidth_hz=cfg.bandwidth_hz)
                m.dof_damping[AerobatIndex(m).dof_adr] = kv
                gains[id(m)] = (kp, inertia)
            servo.append(gains[id(m)])
    return models, servo


class _Scanner:
    """The checks and costs of the native engine's samples, chunk by chunk (see the module docstring)."""

    def __init__(self, m: mujoco.MjModel, cfg: SimConfig, gaits: list, winds: np.ndarray, steps: np.ndarray,
                 cost_weights, cost_fn, hint: str) -> None:
        nsim = len(gaits)
        ix = AerobatIndex(m)
        sl = sensor_slices(m)
        self.gaits, self.winds, self.steps, self.hint = gaits, winds, steps, hint
        self.nq, self.nv, self.dt = m.nq, m.nv, cfg.timestep
        self.am, self.cp, self.cv = sl["angular_momentum"], sl["com_pos"], sl["com_vel"]
        self.lin = 1 + m.nq + ix.free_dof.start  # the free joint's linear velocity in the state
        self.every = guard_every(cfg.timestep)
        self.gravity = float(np.linalg.norm(m.opt.gravity))
        self.Q = None if cost_weights is None else np.asarray(cost_weights, dtype=float)
        self.cost_fn = cost_fn
        self.costs = np.zeros(nsim)
        self.user = np.zeros(nsim) if cost_fn is not None else None
        self.failures: dict[int, Failure] = {}
        self.good = steps + 1
        self.guards: list[DivergenceGuard | None] = [None] * nsim
        self.last_t = np.zeros(nsim)

    def scan(self, block: np.ndarray, bsens: np.ndarray, first: int) -> None:
        """Check and cost samples first .. first + k − 1 of every member: block (nsim, k, ≥1+nq+nv)
        states, bsens (nsim, k, nsensordata) their sensors."""
        k = block.shape[1]
        nq, nv = self.nq, self.nv
        # per sample: a finite state whose time advanced (mujoco.rollout ends a member at an unstable
        # step, e.g. a huge qacc, and repeats its last state: the first sample whose time does not advance)
        fin_all = np.isfinite(block[:, :, :1 + nq + nv]).all(axis=2)  # time, qpos, qvel (the rest is constant)
        tt_all = block[:, :, 0]
        start = self.last_t if first > 0 else np.full(len(self.gaits), -np.inf)
        prev_all = np.concatenate([start[:, None], tt_all[:, :-1]], axis=1)
        adv_all = tt_all > prev_all
        for j in range(len(self.gaits)):
            n_in = min(k, int(self.steps[j]) - first + 1)  # this block's samples within member j's run
            if j in self.failures or n_in <= 0:
                continue
            self._check_member(j, block[j, :n_in], bsens[j, :n_in], fin_all[j, :n_in], adv_all[j, :n_in], first)
        if self.Q is not None or self.cost_fn is not None:
            self._cost(block, bsens, first)

    def _check_member(self, j: int, S: np.ndarray, E: np.ndarray, fin: np.ndarray, adv: np.ndarray,
                      first: int) -> None:
        n_in = len(S)
        n_fin = n_in if fin.all() else int(np.argmin(fin))
        adv = adv[:n_fin]
        n_run = n_fin if adv.all() else int(np.argmin(adv))
        stalled = n_run < n_fin
        n_fin = n_run
        if self.guards[j] is None:
            self.guards[j] = DivergenceGuard(self.gaits[j], E[0, self.cp], E[0, self.cv], self.winds[j],
                                             self.gravity, t0=float(S[0, 0]), hint=self.hint)
        idx = first + np.arange(n_fin)
        ci = np.flatnonzero((idx % self.every == 0) | (idx == self.steps[j]))
        lin = self.lin
        hit = self.guards[j].scan(S[ci, 0], S[ci, lin:lin + 3], E[ci, self.cp], E[ci, self.cv])
        dt, hint = self.dt, self.hint
        if hit is not None:
            i = int(ci[hit[0]])
            self.failures[j] = Failure(float(S[i, 0]), hit[1])
            self.good[j] = first + i
        elif stalled:
            tb = float(S[n_fin - 1, 0] if n_fin > 0 else self.last_t[j]) + dt
            self.failures[j] = Failure(tb, f"simulation diverged at t = {tb:.6f} s (MuJoCo stopped the run: an "
                                           f"unstable step, NaN/inf or huge acceleration); {hint}")
            self.good[j] = first + n_fin
        elif n_fin < n_in:
            tb = float(S[n_fin, 0])
            if not math.isfinite(tb):
                tb = float(S[n_fin - 1, 0] if n_fin > 0 else self.last_t[j]) + dt
            self.failures[j] = Failure(tb, f"simulation diverged at t = {tb:.6f} s (NaN/inf state); {hint}")
            self.good[j] = first + n_fin
        else:
            self.last_t[j] = S[n_in - 1, 0]

    def _cost(self, block: np.ndarray, bsens: np.ndarray, first: int) -> None:
        """Σ zᵀQz, z = [Π; v_z], and Σ cost_fn over samples 1 .. steps of the live members."""
        nq, nv = self.nq, self.nv
        k = block.shape[1]
        idx = first + np.arange(k)
        live = np.array([j not in self.failures for j in range(len(self.gaits))])
        use = (idx[None, :] >= 1) & (idx[None, :] <= self.steps[:, None]) & live[:, None]
        if self.Q is not None:
            z = np.concatenate([bsens[:, :, self.am], block[:, :, 1 + nq + 2:1 + nq + 3]], axis=2)
            self.costs[:] += np.where(use, (z * z * self.Q).sum(axis=2), 0.0).sum(axis=1)
        if self.cost_fn is not None:
            for i in range(k):
                if not use[:, i].any():
                    continue
                val = np.asarray(self.cost_fn(block[:, i, 0], block[:, i, 1:1 + nq], block[:, i, 1 + nq:1 + nq + nv],
                                              bsens[:, i, self.am]), dtype=float)
                self.user[:] += np.where(use[:, i], val, 0.0)


def run_native(cfg: SimConfig, gaits: Sequence, durations, winds, inits: Sequence, *, plan=None,
               models: Sequence | None = None, nthread: int = 0, keep: bool = True, cost_weights=None,
               cost_fn: Callable | None = None, progress: Callable[[int, int], None] | None = None,
               chunk_steps: int | None = None, hint: str = "") -> NativeRun:
    """Run every member natively (see the module docstring).

    Args:
        cfg: the validated settings; gaits: expressible gaits (one per member); durations (nsim,) s;
            winds (nsim, 3) m/s; inits: one initial-state choice per member.
        plan: the run plan, kept in the metadata.
        models: None, or one given model (or None) per member, the bundled robot up to its body
            inertias (:func:`aerobat_mj.engine.variants.member_variants`).
        nthread: rollout threads (0: the calling thread).
        keep: record every state and its sensors (else costs only).
        cost_weights: Q (4,) of Σ zᵀQz, z = [Π; v_z] (None: no gait cost).
        cost_fn: ``cost_fn(time, qpos, qvel, angmom) -> (nsim,)`` summed over samples 1 .. steps.
        progress: called with (steps done, steps in the chunk) after each chunk.
        chunk_steps: steps per rollout call (results do not depend on it); default: as many as
            :data:`CHUNK_BYTES` allows, at least :data:`EXACT_CHUNK_STEPS`.
        hint: the fix appended to failure messages.
    """
    wall0 = _time.perf_counter()
    gl = list(gaits)
    nsim = len(gl)
    mlist, servo = _member_models(cfg, models, nsim)
    m = mlist[0]
    winds = np.asarray(winds, dtype=float).reshape(nsim, 3)
    durations = np.asarray(durations, dtype=float).reshape(nsim)
    x0 = native_initial_states(mlist, gl, winds, inits, aero=cfg.aero is not None, servo=servo)
    steps = np.rint(durations / cfg.timestep).astype(int)
    n_steps = int(steps.max())
    nstate = x0.shape[1]
    scanner = _Scanner(m, cfg, gl, winds, steps, cost_weights, cost_fn, hint)
    state = np.empty((nsim, n_steps + 1, nstate)) if keep else None
    sens = np.empty((nsim, n_steps + 1, m.nsensordata)) if keep else None
    if chunk_steps is None:
        per_step = nsim * (nstate + m.nsensordata) * 8
        chunk_steps = max(EXACT_CHUNK_STEPS, CHUNK_BYTES // max(1, per_step))
    shared = all(mk is m for mk in mlist)
    roll_model = m if shared else mlist
    datas = [mujoco.MjData(m) for _ in range(max(1, nthread))]
    roll = mujoco.rollout.Rollout(nthread=nthread)
    cur = x0.copy()
    done = 0
    try:
        with np.errstate(invalid="ignore", over="ignore"):
            bufs: dict[int, tuple] = {}  # outputs reused across chunks
            while done < n_steps and len(scanner.failures) < nsim:
                k = min(chunk_steps, n_steps - done)
                cur = _chunk(roll, roll_model, datas, cur, k, done, state, sens, bufs, scanner, m, nstate)
                done += k
                if progress is not None:
                    progress(done, k)
            if done == n_steps:  # the last sample: its sensors need one forward
                d = datas[0]
                last = np.full((nsim, m.nsensordata), np.nan)
                for j in range(nsim):
                    if j not in scanner.failures:
                        mujoco.mj_setState(mlist[j], d, cur[j], FULL_STATE)
                        mujoco.mj_forward(mlist[j], d)
                        last[j] = d.sensordata
                scanner.scan(cur[:, None], last[:, None], n_steps)
                if keep:
                    state[:, n_steps] = cur
                    sens[:, n_steps] = last
    finally:
        roll.close()
    return NativeRun(models=mlist, cfg=cfg, plan=plan, gaits=gl, winds=winds, inits=list(inits),
                     durations=durations, steps=steps, state=state, sens=sens, good=scanner.good,
                     failures=scanner.failures, costs=scanner.costs, user=scanner.user, guards=scanner.guards,
                     wall0=wall0)


def _chunk(roll, roll_model, datas, cur: np.ndarray, k: int, done: int, state, sens, bufs: dict,
           scanner: _Scanner, m: mujoco.MjModel, nstate: int) -> np.ndarray:
    """Roll every member k steps from ``cur``; record (``state``/``sens`` not None) and scan samples
    done .. done + k − 1 (the states before each step and their sensors); return the new states."""
    nsim = cur.shape[0]
    keep = state is not None
    # kept, the samples are the records themselves, and with one member (contiguous slices) the
    # rollout writes straight into them
    direct = keep and state[:, done + 1:done + k + 1].flags.c_contiguous and sens[:, done:done + k].flags.c_contiguous
    if direct:
        st, sd = state[:, done + 1:done + k + 1], sens[:, done:done + k]
    else:
        if k not in bufs:  # the checks read time, qpos and qvel only
            bufs[k] = (np.empty((nsim, k, nstate)), np.empty((nsim, k, m.nsensordata)),
                       None if keep else np.empty((nsim, k, 1 + m.nq + m.nv)))
        st, sd, _ = bufs[k]
    roll.rollout(roll_model, datas, cur, nstep=k, state=st, sensordata=sd)
    block = state[:, done:done + k] if keep else bufs[k][2]
    ncol = block.shape[2]
    block[:, 0] = cur[:, :ncol]
    if not direct:
        block[:, 1:] = st[:, :-1, :ncol]
        if keep:
            sens[:, done:done + k] = sd
    scanner.scan(block, sd, done)
    return st[:, -1].copy()

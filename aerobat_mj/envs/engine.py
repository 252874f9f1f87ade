"""The physics of ``aerobat_mj/Perch-v0``: :class:`PerchEngine`, n episodes on one :class:`mujoco.batch.Batch`.

The physics is that of :func:`aerobat_mj.control.simulate_controlled` (the package's controlled
runs): the bundled robot with the native aerodynamics plugin ``aerobat.strip_aero`` (quasi-steady,
16 strips), ``implicitfast`` at :data:`aerobat_mj.sim.DEFAULT_PD_TIMESTEP` (0.1 ms), the eight
position servos with the package's PD gains (:func:`aerobat_mj.constraint.pd_gains` on the nominal
model, 320 Hz, set by :func:`~aerobat_mj.constraint.set_pd_gains`), a servo command
``pd_command(θ_r, θ̇_r, θ̈_r) + a`` recomputed at the middle of every physics step, and the initial
state of :func:`aerobat_mj.sim.initial_state` (``"momentum"``) at t = 0.  Every episode is simulated
from t = 0: the gait is flown open loop up to ``t0 − pre_t0`` (the warm-up, part of ``reset``).

The control law (:func:`base_target`, :func:`ramp_command`): the action, joint offsets (rad), is
added to the *base* target θ_b(t), and the applied offset ramps linearly from the previous action to
the new one over the control period (a first-order hold, with the ramp's rate as velocity
feed-forward).  The base target is the gait before t0; after t0 it is the gait
(``after_t0="flap"``) or the gait with its flapping amplitude ramped to zero over ``t_stop``
(``after_t0="stop"``, C² smoothstep), with the servos' velocity and acceleration feed-forward.

A case (:meth:`aerobat_mj.perturbation.Distribution.sample`) changes each member's run through
:mod:`aerobat_mj.perturbation`: its model arrays (:func:`~aerobat_mj.perturbation.model_fields`,
written into the batch member), its gait's phase, its wind (the aero plugin's state) and its
sensor noise.  The success criterion is tracked sample by sample by
:class:`aerobat_mj.control.FlipAndHoldTracker`; the reward is :mod:`aerobat_mj.envs.reward`.
"""

from __future__ import annotations

import functools
from collections import OrderedDict

import mujoco
import mujoco.batch
import numpy as np

from .. import perturbation
from ..constraint import pd_gains, set_pd_gains
from ..control import FLIP_AND_HOLD, tilt_from_inverted
from ..control.runs import QVEL_LIMIT
from ..gait import FlappingGait, smoothstep
from ..model import AerobatIndex, aero_instance, load_aero_model, load_model
from ..sim import DEFAULT_PD_TIMESTEP, initial_state
from ..so3 import quat_to_mat
from . import reward
from .config import PerchConfig
from .observation import finite, observation, safe_quat

__all__ = ["PerchEngine", "base_target", "nominal_gains", "time_grid", "prepared_model", "ramp_command"]


def base_target(gait: FlappingGait, t, shift, cfg: PerchConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The base joint target (θ_b, θ̇_b, θ̈_b) on which the actions are offsets, each t.shape + (8,).

    ``gait(t + shift)`` (rad, rad/s, rad/s²; t and the phase shift ``shift`` in
    s, broadcast together); after t0 with ``cfg.after_t0 == "stop"`` the
    oscillation about the gait's mean is faded out, θ_b = θ̄ + (1 − s)·(θ − θ̄)
    with s the C² smoothstep of (t − t0)/t_stop, differentiated exactly.
    """
    t = np.asarray(t, dtype=float)
    th, thd, thdd = gait(t + shift)
    if cfg.after_t0 == "flap":
        return th, thd, thdd
    s, sd, sdd = smoothstep((t - cfg.t0) / cfg.t_stop)
    sd, sdd = (sd / cfg.t_stop)[..., None], (sdd / cfg.t_stop ** 2)[..., None]
    s = s[..., None]
    mean = np.concatenate([gait.mean, gait.mean])
    osc = th - mean
    return (mean + (1.0 - s) * osc, (1.0 - s) * thd - sd * osc,
            (1.0 - s) * thdd - 2.0 * sd * thd - sdd * osc)


class _BaseCommand:
    """The servo command of the base target, ``pd_command(*base_target(gait, t, shift, cfg), kp, kv, I)``, fast.

    The same floating-point operations in the same order as :meth:`FlappingGait.left
    <aerobat_mj.gait.FlappingGait.left>`, :func:`base_target` and
    :func:`~aerobat_mj.constraint.pd_command` (so bit-identical to them; tests/test_envs.py checks it),
    with the gait's constants folded once ((−A)·ω and (−A)·ω·ω, as ``left`` forms them) and the gait
    and its fade-out evaluated on the four left-wing columns only (the right wing's are the same
    numbers; the gains, which differ per side, enter in the eight-column ``pd_command``).

    After t0 + t_stop with ``after_t0 == "stop"`` the smoothstep is exactly 1 and its derivatives
    exactly 0, so θ_b = θ̄ + 0·osc, θ̇_b = ±0, θ̈_b = ±0 and the command is θ̄ + (kv/kp)·(±0) + (I/kp)·(±0),
    which is θ̄ itself, bit for bit, when no θ̄ is zero: those rows are filled with θ̄ (``const``).
    """

    def __init__(self, gait: FlappingGait, cfg: PerchConfig, kp: np.ndarray, kv: np.ndarray,
                 inertia: np.ndarray) -> None:
        w = gait.omega
        self.cfg = cfg
        self.omega = w                                       # rad/s
        self.phase = np.concatenate([[0.0], gait.phase])     # rad, as FlappingGait.left
        self.amp = gait.amplitude                            # rad
        self.mean = gait.mean                                # rad (4,)
        self.amp_w = -gait.amplitude * w                     # rad/s, (−A)·ω
        self.amp_ww = -gait.amplitude * w * w                # rad/s², (−A)·ω·ω
        self.kv_kp = kv / kp                                 # s
        self.i_kp = inertia / kp                             # s²
        self.stop = cfg.after_t0 == "stop"
        mean8 = np.concatenate([gait.mean, gait.mean])
        self.const = mean8 if self.stop and bool(np.all(mean8 != 0.0)) else None

    def __call__(self, tm: np.ndarray, shift: np.ndarray) -> np.ndarray:
        """Commands (m, nsub, 8), rad, at mid-step times tm (m, nsub) s for phase shifts shift (m,) s."""
        cfg = self.cfg
        out = np.empty(tm.shape + (8,))
        rows = None
        if self.stop:
            u = (tm - cfg.t0) / cfg.t_stop
            if self.const is not None:
                flat = (u >= 1.0).all(axis=1)
                if flat.all():
                    out[:] = self.const
                    return out
                if flat.any():
                    out[flat] = self.const
                    rows = np.flatnonzero(~flat)
                    tm, shift, u = tm[rows], shift[rows], u[rows]
        arg = self.omega * (tm + shift[:, None])[..., None] + self.phase
        c = np.cos(arg)
        th = self.amp * c + self.mean
        thd = self.amp_w * np.sin(arg)
        thdd = self.amp_ww * c
        if self.stop:
            s, sd, sdd = smoothstep(u)
            sd, sdd = (sd / cfg.t_stop)[..., None], (sdd / cfg.t_stop ** 2)[..., None]
            one_s = (1.0 - s)[..., None]
            osc = th - self.mean
            th, thd, thdd = (self.mean + one_s * osc, one_s * thd - sd * osc,
                             one_s * thdd - (2.0 * sd) * thd - sdd * osc)
        dst = out if rows is None else np.empty(th.shape[:-1] + (8,))
        kv, ik = self.kv_kp, self.i_kp
        dst[..., :4] = th + kv[:4] * thd + ik[:4] * thdd
        dst[..., 4:] = th + kv[4:] * thd + ik[4:] * thdd
        if rows is not None:
            out[rows] = dst
        return out


@functools.lru_cache(maxsize=4)
def nominal_gains() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(kp, kv, inertia) (8,) of the nominal model (:func:`aerobat_mj.constraint.pd_gains`), the envs' servos."""
    return pd_gains(load_model())


@functools.lru_cache(maxsize=4)
def time_grid(dt: float, n: int) -> np.ndarray:
    """MuJoCo's simulated time after k steps from t = 0, k = 0…n, s (the same float additions)."""
    out = np.empty(n + 1)
    t = 0.0
    for k in range(n + 1):
        out[k] = t
        t += dt
    out.flags.writeable = False
    return out


def prepared_model(timestep: float = DEFAULT_PD_TIMESTEP) -> mujoco.MjModel:
    """The aero model set up as :func:`aerobat_mj.control.simulate_controlled` sets up its model.

    ``implicitfast`` at ``timestep`` (s), auto-reset and control clamping off,
    the servos at the nominal model's PD gains (``pd_gains(load_model())``).
    """
    m = load_aero_model()
    m.opt.timestep = timestep
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET) | int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL)
    kp, kv, _ = nominal_gains()
    set_pd_gains(m, kp, kv)
    return m


def ramp_command(base_cmd: np.ndarray, prev: np.ndarray, new: np.ndarray, frac, kv_over_kp: np.ndarray,
                 period: float) -> np.ndarray:
    """Servo command of a physics step: base command + the offset ramp (first-order hold), rad.

    offset = prev + (new − prev)·frac (frac = (j + ½)/nsub at step j of the
    period), plus its rate (new − prev)/T as velocity feed-forward, ·kv/kp.
    The one formula of the env and :class:`~aerobat_mj.envs.policies.EnvLawController`.
    """
    return base_cmd + (prev + (new - prev) * frac) + kv_over_kp * (new - prev) / period


class PerchEngine:
    """n perching episodes on one :class:`mujoco.batch.Batch` (the physics of both envs).

    Per control step, the servo commands of all physics substeps of all members
    are computed in numpy ((n, nsub, 8): the base target's
    ``pd_command`` at every substep's mid-time plus the held offset) and run in
    one native ``Batch.rollout`` call, which sets ``ctrl`` before every
    substep and records qpos and qvel after each: no Python in the physics loop.
    """

    def __init__(self, n: int, cfg: PerchConfig, nthread: int = 1) -> None:
        self.n, self.cfg = int(n), cfg
        self.model = prepared_model(cfg.timestep)
        self.ix = AerobatIndex(self.model)
        self.gait = FlappingGait.paper()
        self.kp, self.kv, self.inertia = nominal_gains()
        self.batch = mujoco.batch.Batch(self.model, nsim=self.n, nthread=max(1, min(int(nthread), self.n)))
        self.member_fields = {name: self.batch.expand(name) for name in perturbation.MODEL_FIELDS}
        """The batch's per-member model arrays a case changes, name → (n, …) (:data:`aerobat_mj.perturbation.MODEL_FIELDS`)."""
        adr = int(self.model.plugin_stateadr[aero_instance(self.model)])
        self._wind_slice = slice(adr, adr + 3)
        n_end = cfg.n_start + cfg.n_steps * cfg.nsub
        self.tgrid = time_grid(cfg.timestep, n_end + 1)
        self.k = np.zeros(self.n, dtype=int)         # physics step index of each member
        self.shift = np.zeros(self.n)                # gait phase shift, s
        self.noise = [np.random.default_rng(0) for _ in range(self.n)]
        self.noise_sigma = np.zeros((self.n, 2))     # per member: attitude σ deg, body-rate σ rad/s
        self.case: list[dict] = [{} for _ in range(self.n)]
        self._warm_cache: OrderedDict = OrderedDict()
        self.qpos = np.zeros((self.n, self.model.nq))
        self.qvel = np.zeros((self.n, self.model.nv))
        self.tracker = FLIP_AND_HOLD.tracker(self.n, cfg.t0)
        self.u_prev = np.zeros(self.n)
        self.offset = np.zeros((self.n, 8))          # the action of the last control step, rad
        self.R = np.tile(np.eye(3), (self.n, 1, 1))  # torso attitude of qpos (quat_to_mat), kept with qpos
        self._base = _BaseCommand(self.gait, cfg, self.kp, self.kv, self.inertia)
        self._sub = np.arange(cfg.nsub)
        self._frac = ((self._sub + 0.5) / cfg.nsub)[None, :, None]
        self._kv_kp = self.kv / self.kp

    # -- reset -----------------------------------------------------------------
    def reset(self, ids: np.ndarray, cases: list[dict]) -> None:
        """Start members ``ids`` on the given perturbations (warm-up from t = 0 to t_start).

        A case holds the keys of :meth:`aerobat_mj.perturbation.Distribution.sample` (``mass_scale``
        (5,), ``wind`` (3,) m/s, ``phase_shift`` wingbeats, ``noise_seed``; ``noise_attitude_deg`` /
        ``noise_rate`` default to the config's distribution's).  Warm states are cached by the case's
        :func:`~aerobat_mj.perturbation.physics_key` (the same case twice is warmed up once).
        """
        ids = np.asarray(ids, dtype=int)
        todo, states, pending, twins = [], {}, {}, []
        for i, case in zip(ids, cases, strict=True):
            self._set_case(i, case)
            key = perturbation.physics_key(case)
            if key in self._warm_cache:
                self._warm_cache.move_to_end(key)
                states[i] = self._warm_cache[key]
            elif key in pending:            # the same case twice in one reset: warm it up once
                twins.append((i, pending[key]))
            else:
                pending[key] = i
                todo.append((i, key))
        st = self.batch.state
        if todo:
            self._warm_up([i for i, _ in todo])
            for i, key in todo:
                states[i] = st[i].copy()
                self._warm_cache[key] = states[i]
                while len(self._warm_cache) > 64:
                    self._warm_cache.popitem(last=False)
        for i, j in twins:
            states[i] = states[j]
        for i in ids:
            st[i] = states[i]
            self.k[i] = self.cfg.n_start
        self._read_state(ids)
        self.tracker.reset(ids)
        self.u_prev[ids] = 0.0
        self.offset[ids] = 0.0

    def _set_case(self, i: int, case: dict) -> None:
        """Member i's perturbation: its model arrays, gait phase shift and sensor noise."""
        self.case[i] = case
        self.shift[i] = case["phase_shift"] * self.gait.period
        for name, value in perturbation.model_fields(self.model, case).items():
            self.member_fields[name][i] = value
        self.noise[i] = np.random.default_rng(case["noise_seed"])
        rnd = self.cfg.randomization
        self.noise_sigma[i] = (case.get("noise_attitude_deg", rnd.noise_attitude_deg),
                               case.get("noise_rate", rnd.noise_rate))

    def _warm_up(self, members: list[int]) -> None:
        """The initial states of ``members`` (on their perturbed models, with their wind) flown to t_start."""
        cfg, st = self.cfg, self.batch.state
        full = int(mujoco.mjtState.mjSTATE_INTEGRATION)
        for i in members:
            case = self.case[i]
            m = perturbation.perturbed_model(self.model, case)
            d = mujoco.MjData(m)
            d.qpos[:], d.qvel[:] = initial_state(m, perturbation.shifted_gait(case, self.gait), None, t0=0.0)
            d.plugin_state[self._wind_slice] = perturbation.wind(case)
            mujoco.mj_getState(m, d, st[i], full)
        n = cfg.n_start
        if n > 0:
            tid = np.array(members)
            tm = self.tgrid[:n] + 0.5 * cfg.timestep
            ctrl = self._base(np.broadcast_to(tm, (len(tid), n)), self.shift[tid])
            try:
                self.batch.rollout(n, control=ctrl, record=(), ids=tid)
            except mujoco.batch.SimulationError as err:
                raise RuntimeError(f"the warm-up diverged in members {err.ids.tolist()}: {err}") from None

    def _read_state(self, ids: np.ndarray) -> None:
        self.qpos[ids] = self.batch.qpos[ids]
        self.qvel[ids] = self.batch.qvel[ids]
        self.R[ids] = quat_to_mat(safe_quat(self.qpos[ids, 3:7]))

    # -- step ------------------------------------------------------------------
    def commands(self, ids: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Servo commands (len(ids), nsub, 8), rad, for the members' next control step.

        The offset ramps linearly from the previous action to ``offsets`` over the
        period (evaluated at each physics step's middle, with its rate as velocity
        feed-forward): :func:`ramp_command`.
        """
        cfg = self.cfg
        k, shift = self.k[ids], self.shift[ids]
        # members at the same step with the same phase shift share their base command: compute it once
        if (k == k[0]).all() and (shift == shift[0]).all():
            k, shift, inv = k[:1], shift[:1], None
        else:
            _, first, inv = np.unique(np.stack([k.astype(float), shift], axis=1), axis=0, return_index=True,
                                      return_inverse=True)
            k, shift, inv = k[first], shift[first], inv.reshape(-1)
        tm = self.tgrid[k[:, None] + self._sub[None, :]] + 0.5 * cfg.timestep
        base = self._base(tm, shift)
        return ramp_command(base if inv is None else base[inv], self.offset[ids][:, None, :], offsets[:, None, :],
                            self._frac, self._kv_kp, cfg.control_period)

    def _rollout(self, ids: np.ndarray, ctrl: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One control period of members ``ids``: (qpos (m, nsub, nq), qvel (m, nsub, nv), diverged (m,)).

        A member that raises in the rollout (or whose MuJoCo warnings rose: it stopped stepping inside
        the rollout) has diverged; the others are stepped again from their unchanged state, and a
        diverged member's samples hold its last state.
        """
        nsub = self.cfg.nsub
        diverged = np.zeros(len(ids), dtype=bool)
        warn0 = self.batch.warning[ids, :, 1].sum(axis=1)
        try:
            rec = self.batch.rollout(nsub, control=ctrl, record=("qpos", "qvel"), ids=ids)
        except mujoco.batch.SimulationError as err:
            diverged |= np.isin(ids, err.ids)
            rec = None
        if rec is None:  # some members raised: step the others again from their unchanged state
            ok = ids[~diverged]
            rec_ok = self.batch.rollout(nsub, control=ctrl[~diverged], record=("qpos", "qvel"), ids=ok) \
                if ok.size else {"qpos": np.zeros((0, nsub, self.model.nq)), "qvel": np.zeros((0, nsub, self.model.nv))}
            qp = np.repeat(self.qpos[ids][:, None, :], nsub, axis=1)
            qv = np.repeat(self.qvel[ids][:, None, :], nsub, axis=1)
            qp[~diverged], qv[~diverged] = rec_ok["qpos"], rec_ok["qvel"]
            rec = {"qpos": qp, "qvel": qv}
        diverged |= self.batch.warning[ids, :, 1].sum(axis=1) > warn0
        return rec["qpos"], rec["qvel"], diverged | _out_of_bounds(rec["qpos"], rec["qvel"])

    def step(self, ids: np.ndarray, offsets: np.ndarray) -> dict:
        """Advance members ``ids`` by one control step with joint offsets (len(ids), 8), rad.

        Returns per-member arrays: reward, success, failed, diverged (bool), the tracker's
        reached/t_reached, and the period's samples qpos, qvel, time.
        """
        cfg = self.cfg
        ids = np.asarray(ids, dtype=int)
        ctrl = self.commands(ids, offsets)
        self.offset[ids] = offsets
        qp, qv, diverged = self._rollout(ids, ctrl)
        times = self.tgrid[self.k[ids][:, None] + 1 + self._sub[None, :]]
        self.k[ids] += cfg.nsub
        self.qpos[ids], self.qvel[ids] = qp[:, -1], qv[:, -1]
        R = quat_to_mat(safe_quat(self.qpos[ids, 3:7]))
        self.R[ids] = R
        out = self.tracker.update(ids, times, qp[:, :, 3:7], qv[:, :, 3:6], diverged)
        out["reward"] = self._reward(ids, R, out, diverged)
        out["diverged"] = diverged
        out["qpos"], out["qvel"], out["time"] = qp, qv, times
        return out

    def _reward(self, ids: np.ndarray, R: np.ndarray, out: dict, diverged: np.ndarray) -> np.ndarray:
        """The step's reward (:func:`aerobat_mj.envs.reward.step_reward`) of members ``ids`` at attitudes R."""
        cfg, tr = self.cfg, self.tracker
        rel22 = np.where(tr.has_R0[ids], tr.relative_row2(ids, R)[2], 1.0)
        u = reward.inversion(rel22)
        rate = np.linalg.norm(finite(self.qvel[ids, 3:6]), axis=1)
        r = reward.step_reward(u, self.u_prev[ids], out["reached"] & ~diverged, rate,
                               tilt_from_inverted(rel22), out["success"], out["failed"], diverged,
                               cfg.control_period, cfg.reward, cfg.terminate_on_failure, tr.criterion)
        self.u_prev[ids] = u
        return r

    # -- observation -----------------------------------------------------------
    def time(self, ids: np.ndarray) -> np.ndarray:
        """Simulated time of members ``ids``, s."""
        return self.tgrid[self.k[ids]]

    def observe(self, ids: np.ndarray) -> np.ndarray:
        """Observations (len(ids), OBS_DIM), float32 (:func:`aerobat_mj.envs.observation.observation`)."""
        ids = np.asarray(ids, dtype=int)
        rngs = [self.noise[i] for i in ids]
        return observation(self.qpos[ids], self.qvel[ids], self.tracker.R0[ids], self.tracker.has_R0[ids],
                           self.time(ids), self.shift[ids], self.cfg, self.gait, self.ix, rngs,
                           self.noise_sigma[ids], R=self.R[ids])

    def done_by_time(self, ids: np.ndarray) -> np.ndarray:
        """Members whose episode reached the time limit (``truncated``)."""
        return self.k[ids] >= self.cfg.n_start + self.cfg.n_steps * self.cfg.nsub


def _out_of_bounds(qp: np.ndarray, qv: np.ndarray) -> np.ndarray:
    """Members (axis 0) with a non-finite qpos or qvel, or |qvel| > QVEL_LIMIT (simulate_controlled's bound),
    among their samples: NaN propagates through max/min, ±inf shows in one of them."""
    with np.errstate(invalid="ignore"):
        axes = (1, 2)
        ok = np.isfinite(qp.max(axis=axes)) & np.isfinite(qp.min(axis=axes))
        ok &= (qv.max(axis=axes) <= QVEL_LIMIT) & (qv.min(axis=axes) >= -QVEL_LIMIT)
    return ~ok

"""The physics of ``aerobat_mj/Perch-v0``: :class:`PerchEngine`, n episodes in one ``mujoco.rollout`` call a step.

The physics is that of :func:`aerobat_mj.control.simulate_controlled` (the package's controlled
runs), computed natively: the robot with the aerodynamics plugin ``aerobat.strip_aero``
(quasi-steady, 16 strips) and the gait plugin's servo law (``aerobat.gait_constraint``,
``law="servo"``: eight position servos with the package's PD gains, :func:`nominal_gains`, 320 Hz,
and the command ``pd_command(θ_r, θ̇_r, θ̈_r) + a`` at the middle of every physics step, :func:`env_model`),
``implicitfast`` at :data:`aerobat_mj.sim.DEFAULT_PD_TIMESTEP` (0.1 ms), and the initial state of
:func:`aerobat_mj.sim.initial_state` (``"momentum"``) at t = 0.  Every episode is simulated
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

import copy
import functools
import math
import threading
from collections import OrderedDict

import mujoco
import mujoco.rollout
import numpy as np

from .. import perturbation
from ..constraint import GAIT_STATE_SIZE, gait_state, pd_gains, set_pd_gains
from ..control import FLIP_AND_HOLD, FlipAndHold, tilt_from_inverted
from ..control.runs import QVEL_LIMIT
from ..engine import initial_state, member_variants
from ..engine.variants import plugin_state_offset
from ..gait import FlappingGait, smoothstep
from ..model import AerobatIndex, aero_instance, flight_model_xml, gait_instance, load_aero_model, load_model
from ..native import layout
from ..sim import DEFAULT_PD_TIMESTEP
from . import reward
from .config import PerchConfig
from .observation import attitude_matrices, finite, observation

__all__ = ["PerchEngine", "WarmStarts", "base_target", "nominal_gains", "time_grid", "prepared_model", "ramp_command",
           "env_model", "member_model", "initial_states", "warm_up", "reference_commands", "FULL_STATE"]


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


# ----------------------------------------------------------------------------
# The env's physics model, MuJoCo's warnings, warm-ups and the bank of warm starts
# ----------------------------------------------------------------------------

FULL_STATE = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
"""The state each member's rollout starts from and records (time, qpos, qvel, plugin state)."""

WARM_UP_CHUNK = 512
"""Physics steps per rollout call of a warm-up (bounds the recorded states' memory)."""


@functools.lru_cache(maxsize=4)
def _servo_model(timestep: float) -> mujoco.MjModel:
    kp, kv, inertia = nominal_gains()
    spec = mujoco.MjSpec.from_string(flight_model_xml(law="servo", servo_kp=kp, servo_kv=kv, servo_inertia=inertia))
    for sensor in list(spec.sensors):  # the env reads qpos/qvel only; the wrench sensors cost a strip integral
        spec.delete(sensor)
    m = spec.compile()
    m.opt.timestep = timestep
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    return m


def env_model(timestep: float = DEFAULT_PD_TIMESTEP) -> mujoco.MjModel:
    """The env's physics model (a private copy): the flight model whose gait plugin runs its servo law.

    :func:`aerobat_mj.model.flight_model_xml` with ``law="servo"`` and the nominal model's PD gains
    (:func:`nominal_gains`: kp and the acceleration feed-forward inertia in the plugin's config, kv
    as the hinges' joint damping), the air of the aero plugin (quasi-steady, 16 strips), no sensors
    (the env reads the state), ``implicitfast`` at ``timestep`` (s), MuJoCo's auto-reset off.  The
    servo law's command-shaping fields (:data:`aerobat_mj.native.layout.COMMAND_FIELDS`) carry the
    env's base target (the fade-out after t0) and the action's ramp, per member and control step.
    """
    return copy.copy(_servo_model(float(timestep)))


class _WarningCapture:
    """MuJoCo's warnings raised inside ``with``, collected instead of printed (stderr) and logged
    (``MUJOCO_LOG.TXT`` in the working directory).

    The handler (``mujoco.set_mju_user_warning``) is process-wide, so it is installed only around
    the env's own rollout calls and the previous handler is restored after; a lock serialises the
    env's stepping across Python threads while it is installed.  The rollout's worker threads call
    it without the GIL held by the caller (the rollout releases it), and the bindings take the GIL
    for the Python callback, so appending to the list is safe.
    """

    _lock = threading.Lock()

    def __enter__(self) -> list[str]:
        self._lock.acquire()
        self.messages: list[str] = []
        self._prev = mujoco.get_mju_user_warning()
        mujoco.set_mju_user_warning(self.messages.append)
        return self.messages

    def __exit__(self, *exc) -> None:
        try:
            mujoco.set_mju_user_warning(self._prev)
        finally:
            self._lock.release()


def member_model(base: mujoco.MjModel, case: dict) -> mujoco.MjModel:
    """The member model of ``case``: ``base`` with the case's body masses and inertias
    (:func:`aerobat_mj.perturbation.perturbed_model` of the bundled robot, carried over by
    :func:`aerobat_mj.engine.member_variants`, which recomputes the derived constants).  The servo
    gains stay the nominal model's (as the study's controller)."""
    return member_variants(base, [perturbation.perturbed_model(_plain_model(), case)])[0]


@functools.lru_cache(maxsize=1)
def _plain_model() -> mujoco.MjModel:
    return load_model()


def initial_states(models: list, cases: list[dict], cfg: PerchConfig, gait: FlappingGait) -> np.ndarray:
    """(m, nstate) full physics states at t = 0 of the cases on their member models: the
    ``"momentum"`` initial state of the case's shifted gait, the gait and the fade-out as the gait
    plugin's state (no offset), the case's wind as the aero plugin's."""
    m0 = models[0]
    psa = plugin_state_offset(m0)
    g = psa + int(m0.plugin_stateadr[gait_instance(m0)])
    w = psa + int(m0.plugin_stateadr[aero_instance(m0)])
    x = np.empty((len(cases), mujoco.mj_stateSize(m0, FULL_STATE)))
    for j, (m, case) in enumerate(zip(models, cases, strict=True)):
        d = mujoco.MjData(m)
        sg = perturbation.shifted_gait(case, gait)
        d.qpos[:], d.qvel[:] = initial_state(m, sg, None, t0=0.0)
        mujoco.mj_getState(m, d, x[j], FULL_STATE)
        x[j, g:g + GAIT_STATE_SIZE] = gait_state(sg)
        x[j, g + layout.OFFSET["fade_t0"]] = cfg.t0
        x[j, g + layout.OFFSET["fade_T"]] = cfg.t_stop if cfg.after_t0 == "stop" else 0.0
        x[j, w:w + 3] = perturbation.wind(case)
    return x


def warm_up(models: list, x0: np.ndarray, nstep: int, roll: mujoco.rollout.Rollout, datas: list) -> np.ndarray:
    """The states ``x0`` (m, nstate) flown ``nstep`` physics steps on their ``models`` in native rollout
    calls of :data:`WARM_UP_CHUNK` steps (the base target only: the gait before t0); RuntimeError if
    a member diverges (MuJoCo stopped it, or a non-finite state)."""
    x = np.array(x0, dtype=float)
    m = len(models)
    done = 0
    with _WarningCapture() as msgs:
        while done < nstep:
            k = min(WARM_UP_CHUNK, nstep - done)
            out = np.empty((m, k, x.shape[1]))
            roll.rollout(models, datas, x, nstep=k, state=out, sensordata=np.empty((m, k, 0)), skip_checks=True)
            bad = ~np.isfinite(out[:, -1]).all(axis=1) | (np.diff(out[:, :, 0], axis=1) <= 0).any(axis=1)
            if bad.any():
                raise RuntimeError(f"the warm-up diverged in members {np.flatnonzero(bad).tolist()}: "
                                   f"{'; '.join(msgs) or 'non-finite state'}")
            x = out[:, -1].copy()
            done += k
    return x


class WarmStarts:
    """A bank of warm starts: ``size`` cases drawn from the env's distribution and their warm-up states.

    The cases are ``cfg.randomization.sample(numpy.random.default_rng(seed))`` drawn one after the
    other, each flown from t = 0 to the episode's start (t0 − pre_t0) on its own member model in
    one batch of native rollout calls (:func:`warm_up`, the same calls a fresh reset makes), so an
    entry's state is the state a fresh warm-up of its case reaches, bit for bit (tests/test_envs.py).
    A reset that uses the bank draws an entry uniformly with the env's generator: the case of each
    episode is then marginally distributed as the distribution itself (a uniform pick among i.i.d.
    draws), but episodes repeat cases (``size`` distinct physics), and the sensor noise seed is
    the reset's own draw.  Units: s.
    """

    def __init__(self, base: mujoco.MjModel, cfg: PerchConfig, gait: FlappingGait, size: int, seed: int,
                 roll: mujoco.rollout.Rollout, datas: list) -> None:
        rng = np.random.default_rng(int(seed))
        self.size, self.seed = int(size), int(seed)
        self.cases = [cfg.randomization.sample(rng) for _ in range(self.size)]
        self.models = [member_model(base, c) for c in self.cases]
        x0 = initial_states(self.models, self.cases, cfg, gait)
        self.states = warm_up(self.models, x0, cfg.n_start, roll, datas)
        self.states.flags.writeable = False


_BANKS: dict[tuple, WarmStarts] = {}


def _bank_key(cfg: PerchConfig, size: int, seed: int) -> tuple:
    return (cfg.timestep, cfg.t0, cfg.n_start, cfg.after_t0, cfg.t_stop, cfg.randomization, int(size), int(seed))


class PerchEngine:
    """n perching episodes on the native engine (the physics of both envs): one ``mujoco.rollout`` call
    of all members per control step, per-member models and plugin states, no Python per physics step.

    Each member has its own model (its case's masses, :func:`member_model`) and its full physics state
    (``x``), whose gait-plugin state carries the case's phase shift, the base target's fade-out and,
    each control step, the action's ramp (prev → new offset over the period).

    Args:
        n: members.
        cfg: the env's :class:`~aerobat_mj.envs.PerchConfig`.
        nthread: rollout threads (1: the calling thread).
        warm_starts: 0 (every reset flies its warm-up: all members resetting together in one batch of
            native rollout calls), or the size of a bank of warm starts (:class:`WarmStarts`).
        warm_start_seed: the bank's seed (banks are shared between engines of the same settings).
    """

    def __init__(self, n: int, cfg: PerchConfig, nthread: int = 1, warm_starts: int = 0,
                 warm_start_seed: int = 0) -> None:
        self.n, self.cfg = int(n), cfg
        self.model = env_model(cfg.timestep)
        self.ix = AerobatIndex(self.model)
        self.gait = FlappingGait.paper()
        nth = max(1, min(int(nthread), self.n))
        self.nthread = nth
        self._roll: mujoco.rollout.Rollout | None = None   # started on first use (:attr:`roll`)
        self._datas = [mujoco.MjData(self.model) for _ in range(nth)]
        m = self.model
        self.nstate = mujoco.mj_stateSize(m, FULL_STATE)
        self._g = plugin_state_offset(m) + int(m.plugin_stateadr[gait_instance(m)])
        self._prev = slice(self._g + layout.OFFSET["offset_prev"], self._g + layout.OFFSET["offset_prev"] + 8)
        self._next = slice(self._g + layout.OFFSET["offset_next"], self._g + layout.OFFSET["offset_next"] + 8)
        self._ramp_t = self._g + layout.OFFSET["ramp_t"]
        self._ramp_T = self._g + layout.OFFSET["ramp_T"]
        self._q = slice(1, 1 + m.nq)
        self._v = slice(1 + m.nq, 1 + m.nq + m.nv)
        n_end = cfg.n_start + cfg.n_steps * cfg.nsub
        self._k_end = n_end
        self._period = cfg.control_period
        self.tgrid = time_grid(cfg.timestep, n_end + 1)
        self.models: list[mujoco.MjModel] = [m] * self.n
        """Each member's model (its case's masses and inertias)."""
        self.x = np.zeros((self.n, self.nstate))
        """Each member's full physics state (``mjSTATE_FULLPHYSICS``)."""
        self.k = np.zeros(self.n, dtype=int)         # physics step index of each member
        self.shift = np.zeros(self.n)                # gait phase shift, s
        self.noise = [np.random.default_rng(0) for _ in range(self.n)]
        self.noise_sigma = np.zeros((self.n, 2))     # per member: attitude σ deg, body-rate σ rad/s
        self.case: list[dict] = [{} for _ in range(self.n)]
        self._warm_cache: OrderedDict = OrderedDict()
        self.qpos = np.zeros((self.n, m.nq))
        self.qvel = np.zeros((self.n, m.nv))
        self.tracker = FLIP_AND_HOLD.tracker(self.n, cfg.t0)
        self.phi_prev = np.zeros(self.n)             # the reward's potential after the last step
        self.offset = np.zeros((self.n, 8))          # the applied offset at the end of the last step, rad
        self.R = np.tile(np.eye(3), (self.n, 1, 1))  # torso attitude of qpos (attitude_matrices), kept with qpos
        self.warnings: list[str] = [""] * self.n
        """Per member: MuJoCo's warning of its last step ("" if none)."""
        self._sub = np.arange(cfg.nsub)
        self._sub1 = 1 + self._sub                   # a period's samples: physics steps k + 1 … k + nsub
        self._suspect = np.zeros(self.n, dtype=bool)  # qpos/qvel may be non-finite (diverged in the last step)
        self._out = np.empty((self.n, cfg.nsub, self.nstate))
        self._nosens = np.empty((self.n, cfg.nsub, 0))
        self.bank: WarmStarts | None = None
        if warm_starts:
            key = _bank_key(cfg, warm_starts, warm_start_seed)
            if key not in _BANKS:
                _BANKS[key] = WarmStarts(m, cfg, self.gait, warm_starts, warm_start_seed, self.roll, self._datas)
            self.bank = _BANKS[key]

    def set_criterion(self, criterion: FlipAndHold) -> None:
        """Judge success (``terminated``, ``success``, the reward's reach and hold terms) by ``criterion``
        from now on, in running episodes too: a training curriculum's relaxed thresholds
        (scripts/train_perch_ppo.py).  The env's default is :data:`aerobat_mj.control.FLIP_AND_HOLD`."""
        if not isinstance(criterion, FlipAndHold):
            raise ValueError(f"criterion must be an aerobat_mj.control.FlipAndHold, got {type(criterion).__name__}")
        self.tracker.criterion = criterion

    def close(self) -> None:
        """Stop the rollout's threads (a later step or reset starts them again)."""
        if self._roll is not None:
            self._roll.close()
            self._roll = None

    @property
    def roll(self) -> mujoco.rollout.Rollout:
        """The rollout (its thread pool), started on first use."""
        if self._roll is None:
            self._roll = mujoco.rollout.Rollout(nthread=0 if self.nthread == 1 else self.nthread)
        return self._roll

    # -- reset -----------------------------------------------------------------
    def draw_case(self, rng: np.random.Generator) -> dict:
        """One episode's case: ``cfg.randomization.sample(rng)``; with a bank, its physics (masses,
        wind, phase) replaced by those of a bank entry drawn uniformly from ``rng`` (``warm_start``:
        its index); the sensor noise stays the fresh draw's."""
        case = self.cfg.randomization.sample(rng)
        if self.bank is not None:
            j = int(rng.integers(self.bank.size))
            b = self.bank.cases[j]
            case.update(mass_scale=b["mass_scale"].copy(), wind=b["wind"].copy(), phase_shift=b["phase_shift"],
                        warm_start=j)
        return case

    def reset(self, ids: np.ndarray, cases: list[dict]) -> None:
        """Start members ``ids`` on the given cases at t_start = t0 − pre_t0.

        A case holds the keys of :meth:`aerobat_mj.perturbation.Distribution.sample` (``mass_scale``
        (5,), ``wind`` (3,) m/s, ``phase_shift`` wingbeats, ``noise_seed``; ``noise_attitude_deg`` /
        ``noise_rate`` default to the config's distribution's), and ``warm_start`` (a bank index,
        :meth:`draw_case`) when its state is the bank's.  Otherwise the members' warm-ups (t = 0 to
        t_start) are flown together in one batch of native rollout calls; states are cached by the
        case's :func:`~aerobat_mj.perturbation.physics_key` (a case twice is flown once).
        """
        ids = np.asarray(ids, dtype=int)
        todo: dict[tuple, list[int]] = {}
        for i, case in zip(ids, cases, strict=True):
            self._set_case(i, case)
            j = case.get("warm_start")
            if j is not None and self.bank is not None:
                b = self.bank.cases[j]
                if not (np.array_equal(b["mass_scale"], case["mass_scale"]) and np.array_equal(b["wind"], case["wind"])
                        and b["phase_shift"] == case["phase_shift"]):
                    raise ValueError(f"case warm_start={j} does not carry that bank entry's physics; drop "
                                     f"'warm_start' to fly the case's own warm-up")
                self.models[i], self.x[i] = self.bank.models[j], self.bank.states[j]
                continue
            key = perturbation.physics_key({k: v for k, v in case.items() if k != "warm_start"})
            if key in self._warm_cache:
                self._warm_cache.move_to_end(key)
                self.models[i], self.x[i] = self._warm_cache[key]
            else:
                todo.setdefault(key, []).append(int(i))
        if todo:
            first = [v[0] for v in todo.values()]
            models = [member_model(self.model, self.case[i]) for i in first]
            x0 = initial_states(models, [self.case[i] for i in first], self.cfg, self.gait)
            x = warm_up(models, x0, self.cfg.n_start, self.roll, self._datas)
            for (key, members), mm, xi in zip(todo.items(), models, x, strict=True):
                self._warm_cache[key] = (mm, xi)
                for i in members:
                    self.models[i], self.x[i] = mm, xi
            while len(self._warm_cache) > 64:
                self._warm_cache.popitem(last=False)
        self.k[ids] = self.cfg.n_start
        self.qpos[ids] = self.x[ids][:, self._q]
        self.qvel[ids] = self.x[ids][:, self._v]
        self.R[ids] = attitude_matrices(self.qpos[ids, 3:7])
        self.tracker.reset(ids)
        self._suspect[ids] = False                   # (warm-up states are finite: warm_up checks them)
        self.phi_prev[ids] = 0.0
        self.offset[ids] = 0.0
        for i in ids:
            self.warnings[i] = ""

    def _set_case(self, i: int, case: dict) -> None:
        """Member i's case: its gait phase shift and sensor noise (the model and state follow in reset)."""
        self.case[i] = case
        self.shift[i] = case["phase_shift"] * self.gait.period
        self.noise[i] = np.random.default_rng(case["noise_seed"])
        rnd = self.cfg.randomization
        self.noise_sigma[i] = (case.get("noise_attitude_deg", rnd.noise_attitude_deg),
                               case.get("noise_rate", rnd.noise_rate))

    # -- snapshots -------------------------------------------------------------
    _ARRAYS = ("x", "k", "shift", "noise_sigma", "qpos", "qvel", "phi_prev", "offset", "R", "_suspect")
    _TRACKED = ("R0", "has_R0", "reached", "t_reached", "max_rate", "max_tilt", "success", "failed")

    def snapshot(self, ids: np.ndarray, episode: bool = True) -> dict:
        """Members ``ids``' episode state (physics, the criterion's tracker, the reward's potential, the
        applied offset and, with ``episode``, their models and cases, which do not change within an
        episode), copied: :meth:`restore` puts it back in any member.  The sensor noise generators are not
        part of it (:meth:`restore` takes new ones)."""
        ids = np.asarray(ids, dtype=int)
        snap = {name: getattr(self, name)[ids].copy() for name in self._ARRAYS}
        snap.update({"tracker." + name: getattr(self.tracker, name)[ids].copy() for name in self._TRACKED})
        if episode:
            snap["models"] = [self.models[i] for i in ids]
            snap["case"] = [dict(self.case[i]) for i in ids]
        return snap

    def restore(self, ids: np.ndarray, snap: dict, rows: np.ndarray, noise: list) -> None:
        """Members ``ids`` continue the episodes of rows ``rows`` of ``snap`` (:meth:`snapshot`), their sensor
        noise drawn from the generators ``noise`` from now on."""
        ids, rows = np.asarray(ids, dtype=int), np.asarray(rows, dtype=int)
        for name in self._ARRAYS:
            getattr(self, name)[ids] = snap[name][rows]
        for name in self._TRACKED:
            getattr(self.tracker, name)[ids] = snap["tracker." + name][rows]
        for i, r, g in zip(ids, rows, noise, strict=True):
            self.models[i] = snap["models"][r]
            self.case[i] = dict(snap["case"][r])
            self.noise[i] = g
            self.warnings[i] = ""

    # -- step ------------------------------------------------------------------
    def _rollout(self, ids: np.ndarray, offsets: np.ndarray, every: bool) -> tuple[np.ndarray, list[str]]:
        """One control period of members ``ids`` (``every``: all members in order, :meth:`_every`) with
        the new offsets (m, 8) rad: their recorded states (m, nsub, nstate) after each physics step, and
        MuJoCo's warnings of the call."""
        m = len(ids)
        x = self.x if every else self.x[ids]        # (all members: the states themselves, overwritten after)
        x[:, self._prev] = self.offset if every else self.offset[ids]
        x[:, self._next] = offsets
        x[:, self._ramp_t] = x[:, 0]                 # the ramp starts at the period's start ...
        x[:, self._ramp_T] = self._period            # ... and lasts the period
        out = self._out[:m]
        models = self.models if every else [self.models[i] for i in ids]
        with _WarningCapture() as msgs:
            self.roll.rollout(models, self._datas, x, nstep=self.cfg.nsub, state=out, sensordata=self._nosens[:m],
                               skip_checks=True)
        return out, list(msgs)

    def step(self, ids: np.ndarray, offsets: np.ndarray) -> dict:
        """Advance members ``ids`` by one control step with joint offsets (len(ids), 8), rad.

        Returns per-member arrays: reward, success, failed, diverged (bool), the tracker's
        reached/t_reached, and the period's samples qpos, qvel, time.  A member diverged if MuJoCo
        stopped it inside the rollout (an unstable step: its time stops advancing and its last state
        repeats; :attr:`warnings` holds MuJoCo's message), if a state is not finite, or if
        |qvel| > QVEL_LIMIT.
        """
        cfg = self.cfg
        ids = np.asarray(ids, dtype=int)
        every = self._every(ids)
        sel = slice(None) if every else ids          # (all members: the arrays whole, not gathered)
        out, msgs = self._rollout(ids, offsets, every)
        times = self.tgrid[self.k[sel][:, None] + self._sub1]
        qp, qv = out[:, :, self._q], out[:, :, self._v]
        stalled = (out[:, :, 0] != times).any(axis=1)
        diverged = stalled | _out_of_bounds(qp, qv)
        if msgs or any(diverged.tolist()):
            self._attribute(ids, diverged, out[:, -1, 0], msgs)
        self.offset[sel] = offsets
        self.k[sel] += cfg.nsub
        self.x[sel] = out[:, -1]
        self.qpos[sel], self.qvel[sel] = qp[:, -1], qv[:, -1]
        self._suspect[sel] = diverged                # not diverged: its qvel and last qpos are finite
        R = attitude_matrices(self.qpos[sel, 3:7])
        self.R[sel] = R
        was = self.tracker.reached[ids]              # (a copy: the tracker updates reached in place)
        res = self.tracker.update(ids, times, qp[:, :, 3:7], qv[:, :, 3:6], diverged)
        res["reward"] = self._reward(ids, R, res, diverged, was)
        res["diverged"] = diverged
        res["qpos"], res["qvel"], res["time"] = qp, qv, times  # views of the engine's buffer: copy to keep
        return res

    def _every(self, ids: np.ndarray) -> bool:
        """Whether ``ids`` is every member in order (then arrays are used whole, not gathered)."""
        return len(ids) == self.n and ids[0] == 0 and ids[-1] == self.n - 1 and (self.n < 3 or
                                                                                  (np.diff(ids) == 1).all())

    def _attribute(self, ids: np.ndarray, diverged: np.ndarray, t_end: np.ndarray, msgs: list[str]) -> None:
        """MuJoCo's warnings of a step to the members that diverged: by the time the message names
        (``Time = …``, MuJoCo's %.4f of the member's time), all of them to a lone diverged member."""
        bad = np.flatnonzero(diverged)
        for r in bad:
            i = int(ids[r])
            mine = [s for s in msgs if f"Time = {t_end[r] + self.cfg.timestep:.4f}" in s or
                    f"Time = {t_end[r]:.4f}" in s] if len(bad) > 1 else msgs
            self.warnings[i] = "; ".join(mine) if mine else ("|qvel| beyond the divergence limit or a non-finite "
                                                             "state (no MuJoCo warning)")

    def _reward(self, ids: np.ndarray, R: np.ndarray, out: dict, diverged: np.ndarray,
                was_reached: np.ndarray) -> np.ndarray:
        """The step's reward (:func:`aerobat_mj.envs.reward.step_reward`) of members ``ids`` at their
        attitudes R, the tracker's verdicts ``out`` and the band's state before the step.  A member
        that did not diverge has a finite qvel (:meth:`step`'s check), so :func:`finite` is applied
        only when one did (it returns finite arrays as they are)."""
        cfg, tr = self.cfg, self.tracker
        if len(ids) == 1:
            return self._reward_one(int(ids[0]), R[0], out, bool(diverged[0]), bool(was_reached[0]))
        sel = slice(None) if self._every(ids) else ids  # (all members: the arrays whole, not gathered)
        R0, has = tr.R0[sel], tr.has_R0[sel]
        rel22 = R0[:, 0, 2] * R[:, 0, 2] + R0[:, 1, 2] * R[:, 1, 2] + R0[:, 2, 2] * R[:, 2, 2]
        if not all(has.tolist()):                    # (where every member has R0 the np.where selects rel22)
            rel22 = np.where(has, rel22, 1.0)
        u = reward.inversion(rel22)
        w = self.qvel[sel, 3:6]
        if any(diverged.tolist()):
            w = finite(w)
        rate = np.sqrt(w[:, 0] * w[:, 0] + w[:, 1] * w[:, 1] + w[:, 2] * w[:, 2])
        phi = reward.potential(u, rate, cfg.reward)
        keeping = out["reached"] & ~diverged & ~out["failed"]
        memo: list[np.ndarray] = []

        def tilt() -> np.ndarray:                    # tilt from inverted, deg: computed once, if needed
            if not memo:
                memo.append(tilt_from_inverted(rel22))
            return memo[0]
        r = reward.step_reward(phi, self.phi_prev[sel], has & ~diverged, keeping & ~was_reached, keeping,
                               rate, tilt, out["success"], out["failed"], diverged,
                               cfg.control_period, cfg.reward, cfg.terminate_on_failure, tr.criterion)
        self.phi_prev[sel] = phi
        return r

    def _reward_one(self, i: int, R: np.ndarray, out: dict, diverged: bool, was_reached: bool) -> np.ndarray:
        """:meth:`_reward` of the one member i at attitude R (3, 3): its quantities as Python floats with the
        same operations in the same order (R_rel[2, 2] summed j = 0, 1, 2; the rate's sqrt; the potential
        and :func:`~aerobat_mj.envs.reward.step_reward_one`), the tilt by numpy (tilt_from_inverted of
        a one-number array), so the bits of a batch's row (tests/test_envs.py)."""
        cfg, tr = self.cfg, self.tracker
        has = bool(tr.has_R0[i])
        if has:
            a, b = tr.R0[i, :, 2].tolist(), R[:, 2].tolist()
            rel22 = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
        else:
            rel22 = 1.0
        u = reward.inversion(rel22)
        w = self.qvel[i, 3:6]
        w0, w1, w2 = (finite(w) if diverged else w).tolist()
        rate = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        phi = float(reward.potential(u, rate, cfg.reward))
        keeping = bool(out["reached"][0]) and not diverged and not bool(out["failed"][0])
        r = reward.step_reward_one(phi, float(self.phi_prev[i]), has and not diverged, keeping and not was_reached,
                                   keeping, rate, lambda: tilt_from_inverted(np.array([rel22])),
                                   bool(out["success"][0]), bool(out["failed"][0]), diverged,
                                   cfg.control_period, cfg.reward, cfg.terminate_on_failure, tr.criterion)
        self.phi_prev[i] = phi
        return np.array([r])

    # -- observation -----------------------------------------------------------
    def time(self, ids: np.ndarray) -> np.ndarray:
        """Simulated time of members ``ids``, s."""
        return self.tgrid[self.k[ids]]

    def observe(self, ids: np.ndarray) -> np.ndarray:
        """Observations (len(ids), OBS_DIM), float32 (:func:`aerobat_mj.envs.observation.observation`)."""
        ids = np.asarray(ids, dtype=int)
        tr = self.tracker
        if self._every(ids):                         # the same numbers, without gathering copies
            return observation(self.qpos, self.qvel, tr.R0, tr.has_R0, self.tgrid[self.k], self.shift, self.cfg,
                               self.gait, self.ix, self.noise, self.noise_sigma, R=self.R,
                               finite_state=not any(self._suspect.tolist()))
        rngs = [self.noise[i] for i in ids]
        return observation(self.qpos[ids], self.qvel[ids], tr.R0[ids], tr.has_R0[ids],
                           self.time(ids), self.shift[ids], self.cfg, self.gait, self.ix, rngs,
                           self.noise_sigma[ids], R=self.R[ids], finite_state=not any(self._suspect[ids].tolist()))

    def done_by_time(self, ids: np.ndarray) -> np.ndarray:
        """Members whose episode reached the time limit (``truncated``)."""
        return self.k[ids] >= self._k_end

    def episode_end(self, ids: np.ndarray, out: dict) -> tuple[np.ndarray, np.ndarray]:
        """(terminated, truncated) of members ``ids`` after :meth:`step` returned ``out``: terminated on
        success, divergence or, with ``cfg.terminate_on_failure``, failure; truncated at the time limit
        when not terminated.  The one rule of both envs and of guided starts."""
        term = out["success"] | out["diverged"] | (out["failed"] & self.cfg.terminate_on_failure)
        return term, self.done_by_time(ids) & ~term


def reference_commands(cfg: PerchConfig, k: np.ndarray, shift: np.ndarray, prev: np.ndarray, new: np.ndarray,
                       tgrid: np.ndarray) -> np.ndarray:
    """The servo commands (m, nsub, 8), rad, of members at physics steps k (m,) with phase shifts
    ``shift`` (m,) s ramping from offsets ``prev`` to ``new`` (m, 8): the numpy reference of the gait
    plugin's servo law with the env's command shaping (tests/test_envs.py holds the C to it).

    ``pd_command`` of the base target at each physics step's middle t_j + h/2
    (:class:`_BaseCommand`), plus :func:`ramp_command` with the ramp's fraction
    (t_j + h/2 − t_k)/T, T the control period, in the plugin's order of operations.
    """
    kp, kv, inertia = nominal_gains()
    sub = np.arange(cfg.nsub)
    tj = tgrid[k[:, None] + sub[None, :]]
    tm = tj + 0.5 * cfg.timestep
    base = _BaseCommand(FlappingGait.paper(), cfg, kp, kv, inertia)(tm, shift)
    frac = ((tm - tgrid[k][:, None]) / cfg.control_period)[..., None]
    return ramp_command(base, prev[:, None, :], new[:, None, :], frac, kv / kp, cfg.control_period)



def _out_of_bounds(qp: np.ndarray, qv: np.ndarray) -> np.ndarray:
    """Members (axis 0) whose samples have |qvel| > QVEL_LIMIT (simulate_controlled's bound) or a non-finite
    qvel (NaN propagates through the max), or whose last qpos is not finite (MuJoCo stops a member at a
    bad qpos, so a NaN in qpos stays to the end)."""
    m = qv.shape[0]
    with np.errstate(invalid="ignore"):
        big = np.abs(qv.reshape(m, -1)).max(axis=1)
        ok = (big <= QVEL_LIMIT) & np.isfinite(qp[:, -1].sum(axis=1))
    return ~ok

"""``aerobat_mj/Perch-v0``: the upside-down perching manoeuvre as a Gymnasium environment.

The parts, each in its own module: the settings and the domain randomisation
(:mod:`~aerobat_mj.envs.config`), the physics and the control law (:mod:`~aerobat_mj.envs.engine`,
the same as :func:`aerobat_mj.control.simulate_controlled`'s), the observation
(:mod:`~aerobat_mj.envs.observation`, :data:`~aerobat_mj.envs.observation.OBS_LAYOUT`), the
reward (:mod:`~aerobat_mj.envs.reward`), the success criterion
(:class:`aerobat_mj.control.FlipAndHold`) and the perturbations
(:mod:`aerobat_mj.perturbation`); this module is the single env, :mod:`~aerobat_mj.envs.vector`
its vector form.

Time line (s): 0 … t_start = t0 − pre_t0 (warm-up, part of ``reset``) … t0 (the manoeuvre starts)
… t0 + ``horizon`` (time limit, ``truncated``).  Defaults: t0 = 1.0724 (the paper's k2 start),
pre_t0 = 0.05, horizon = 1.45 (the control study's), so an episode is 300 steps of 5 ms.

Action (8,), dimensionless in [−1, 1], paper joint order [θp, θm, θe, θf] left then right: joint
target offsets a·``action_scale`` (rad, :data:`~aerobat_mj.envs.config.DEFAULT_ACTION_SCALE` by
default) added to the base target θ_b(t), one per control period (default 200 Hz: 50 physics
steps), ramped over the period (:func:`~aerobat_mj.envs.engine.ramp_command`: a step of the servo
target makes the 320-Hz servos swing the light hinges at hundreds of rad/s, which the simulation
does not survive).  The action space is ``Box(−1, 1)``; a finite action outside it is clipped
(``info["action_clipped"]``), a NaN/inf or wrongly shaped one raises ValueError.

Success is the flip-and-hold criterion (:data:`aerobat_mj.control.FLIP_AND_HOLD`, with
``RollTarget(t0, sign=-1)``: roll 180° ± 10° relative to t0 within 0.4 s, then 1 s with
|ω_B| < 2 rad/s and tilt ≤ 15°), evaluated on every physics sample: incrementally while stepping
(:class:`~aerobat_mj.control.FlipAndHoldTracker`, for ``terminated``) and, in the single env, by
:func:`~aerobat_mj.control.perching_outcome` on the recorded episode when it ends
(``info["outcome"]``).

Each ``reset`` draws ``Distribution.sample(env.np_random)`` (:mod:`~aerobat_mj.envs.config`), so
``reset(seed=s)`` is deterministic; ``reset(options={"case": distribution.draw(k)})`` runs case k of
a study (the same masses, wind and phase; the sensor-noise sequence is the env's own).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from .. import perturbation
from ..control import PerchingOutcome, perching_outcome
from ..gait import RollTarget
from ..model import AerobatIndex, load_model
from ..trajectory import Trajectory
from .config import PerchConfig, count_setting
from .engine import PerchEngine
from .observation import observation_space
from .render_server import FrameServer

__all__ = ["PerchEnv", "check_action", "action_space", "episode_trajectory"]


def check_action(action, bound, shape: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The action as float64 of ``shape``, clipped to ±bound; ValueError (one line) if it cannot be used.

    Returns (clipped action, per-row bool "was clipped").
    """
    try:
        a = np.asarray(action, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"action must be numbers of shape {shape} (in [-1, 1]), got {type(action).__name__}") \
            from None
    if a.shape != shape:
        raise ValueError(f"action must have shape {shape} (joint offsets / action_scale, paper order), got {a.shape}")
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))[0].tolist()
        raise ValueError(f"action contains NaN or inf at index {bad}; pass finite actions in [-1, 1]")
    if a.ndim == 1:                                 # one action: its few numbers checked as Python floats
        v = a.tolist()
        if not (min(v) < -bound or max(v) > bound):  # within the bounds np.clip returns the numbers as they are
            return a.copy(), np.array([False])
    c = np.clip(a, -bound, bound)
    return c, (c != a).reshape(a.shape[0], -1).any(axis=1) if a.ndim == 2 else np.array([(c != a).any()])


def action_space(cfg: PerchConfig) -> spaces.Box:
    """The Box of one action: [−1, 1]⁸ (float32), an action a meaning the offsets a·``cfg.action_scale`` rad."""
    return spaces.Box(-1.0, 1.0, (8,), dtype=np.float32)


def episode_trajectory(time: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, diverged_at=None) -> Trajectory:
    """A :class:`~aerobat_mj.trajectory.Trajectory` of recorded samples, for :func:`perching_outcome`.

    Only time, qpos, qvel (and what follows from them) are filled; the rest is zero.
    """
    n = len(time)
    ix = AerobatIndex(_plain_model())
    z3, z8, z23 = np.zeros((n, 3)), np.zeros((n, 8)), np.zeros((n, 2, 3))
    return Trajectory(time=np.asarray(time), qpos=qpos, qvel=qvel, joints=ix.joints(qpos),
                      joint_rates=ix.joint_rates(qvel), target=z8, omega_body=qvel[:, 3:6].copy(), euler=z3,
                      angular_momentum=z3, com_pos=z3, com_vel=z3, torque=z8, aero_force=z23, aero_torque=z23,
                      meta={"diverged_at": diverged_at})


@functools.lru_cache(maxsize=1)
def _plain_model() -> mujoco.MjModel:
    return load_model()


class PerchEnv(gym.Env):
    """The perching manoeuvre as a Gymnasium environment (see the module docstring).

    Args:
        control_hz: control rate, Hz (must divide the 10 kHz physics rate).
        t0: start of the manoeuvre, s (a multiple of 0.1 ms; default the paper's 1.0724).
        pre_t0: the episode starts this long before t0, s (rounded to control periods).
        horizon: time limit after t0, s (``truncated``).
        after_t0: ``"stop"`` (the base target stops flapping over t_stop) or ``"flap"``.
        t_stop: s.
        action_scale: rad, a number, 4 (plunge, mediolateral, elbow, feathering; both wings) or 8
            (paper order): the joint offset of an action of ±1 (default
            :data:`~aerobat_mj.envs.config.DEFAULT_ACTION_SCALE`).
        randomize: True (``aerobat_mj.perturbation.Distribution()``, the control study's
            distribution), False (``Distribution.nominal()``), an
            :class:`aerobat_mj.perturbation.Distribution` (its t0 is the env's t0 when ``t0`` is not
            given, and must equal it when it is; ``t0_spread`` must be 0; ``seed`` is unused), a
            :class:`~aerobat_mj.envs.Randomization` (the compatibility form), or a dict of the
            fields of either.  ``env.config.randomization`` is the resulting Distribution.
        reward: :class:`~aerobat_mj.envs.RewardWeights` or a dict of its fields.
        terminate_on_failure: end the episode as soon as success is impossible.
        render_mode: None or ``"rgb_array"`` (the package's EGL renderer, :func:`aerobat_mj.render.render_frames`).
        render_width, render_height: px.
        record: keep every physics sample of the episode, for ``info["outcome"]``
            (perching_outcome on the episode) at its end and :meth:`trajectory`.
        warm_starts: 0 (default: every reset flies its own warm-up from t = 0, natively), or the
            size of a bank of warm starts drawn from the distribution (computed once per process and
            settings, :class:`~aerobat_mj.envs.engine.WarmStarts`): resets then cost a state copy.
        warm_start_seed: the bank's seed.

    ``info`` holds ``success`` and, when the episode ends, ``is_success`` (Stable-Baselines3's key),
    ``outcome`` (``record=True``), ``diverged`` and, for a diverged step, ``mujoco_warning``
    (MuJoCo's message, which is never printed nor written to ``MUJOCO_LOG.TXT``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, control_hz: float = 200.0, t0: float | None = None, pre_t0: float = 0.05,
                 horizon: float = 1.45, after_t0: str = "stop", t_stop: float | None = None,
                 action_scale=None, randomize=True, reward=None, terminate_on_failure: bool = True,
                 render_mode: str | None = None, render_width: int = 480, render_height: int = 360,
                 record: bool = True, warm_starts: int = 0, warm_start_seed: int = 0) -> None:
        self.config = PerchConfig.make(control_hz, t0, pre_t0, horizon, after_t0, t_stop, action_scale,
                                       randomize, reward, terminate_on_failure)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.render_size = (int(render_width), int(render_height))
        self.record = bool(record)
        self.engine = PerchEngine(1, self.config, nthread=1, warm_starts=count_setting("warm_starts", warm_starts),
                                  warm_start_seed=int(warm_start_seed))
        self.action_space = action_space(self.config)
        self.observation_space = observation_space(self.config)
        self._scale = np.asarray(self.config.action_scale, dtype=float)
        self._ids = np.array([0])
        self._done = True
        self._rec: dict[str, list] = {}
        self._frames: FrameServer | None = None

    @property
    def time(self) -> float:
        """Simulated time, s."""
        return float(self.engine.time(self._ids)[0])

    @property
    def case(self) -> dict:
        """This episode's perturbation: the fields of :meth:`aerobat_mj.perturbation.Distribution.sample`
        (mass_scale, wind m/s, phase_shift wingbeats, noise σ deg and rad/s, noise_seed, t0 s)."""
        return dict(self.engine.case[0])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        case = self.engine.draw_case(self.np_random)
        if options:
            unknown = set(options) - {"case"}
            if unknown:
                raise ValueError(f"unknown reset option(s) {sorted(unknown)}; the only option is 'case' "
                                 f"(a dict with some of the fields of env.case, e.g. Distribution.draw(k))")
            case = self._override(case, options["case"])
        self.engine.reset(self._ids, [case])
        self._done = False
        self._rec = {"time": [self.engine.time(self._ids)], "qpos": [self.engine.qpos[:1].copy()],
                     "qvel": [self.engine.qvel[:1].copy()]} if self.record else {}
        self._diverged_at = None
        return self.engine.observe(self._ids)[0], self._info({})

    def _override(self, case: dict, changes) -> dict:
        """:func:`aerobat_mj.perturbation.override_case`, whose t0 must be the env's."""
        out = perturbation.override_case(case, changes)
        t0 = self.config.t0
        if abs(out["t0"] - t0) > 1e-12:
            raise ValueError(f"case t0 = {out['t0']!r} s differs from the env's t0 = {t0!r} s; create the env with "
                             f"t0={out['t0']!r}")
        return out

    def _info(self, out: dict) -> dict:
        tr = self.engine.tracker
        t = self.time
        info = {"success": bool(tr.success[0]), "reached": bool(tr.reached[0]), "time": t,
                "time_since_t0": t - self.config.t0, **out}
        if tr.reached[0]:
            info["t_reached"] = float(tr.t_reached[0])
        return info

    def step(self, action):
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        a, clipped = check_action(action, 1.0, (8,))
        out = self.engine.step(self._ids, (a * self._scale)[None, :])
        if self.record:
            self._rec["time"].append(out["time"][0])
            self._rec["qpos"].append(out["qpos"][0].copy())
            self._rec["qvel"].append(out["qvel"][0].copy())
        diverged = bool(out["diverged"][0])
        if diverged and self._diverged_at is None:
            self._diverged_at = float(out["time"][0][-1])
        term, trunc = self.engine.episode_end(self._ids, out)
        terminated, truncated = bool(term[0]), bool(trunc[0])
        info = self._info({"action_clipped": bool(clipped[0]), "diverged": diverged})
        if diverged:
            info["mujoco_warning"] = self.engine.warnings[0]
        if terminated or truncated:
            info["is_success"] = info["success"]
        if (terminated or truncated) and self.record:
            o = self.outcome()
            info["outcome"] = {k: (None if isinstance(v, float) and math.isnan(v) else v)
                               for k, v in dataclasses.asdict(o).items()} | {"success": o.success}
        self._done = terminated or truncated
        return self.engine.observe(self._ids)[0], float(out["reward"][0]), terminated, truncated, info

    def trajectory(self) -> Trajectory:
        """The episode so far, every physics sample (needs ``record=True``)."""
        if not self.record or not self._rec:
            raise RuntimeError("the episode was not recorded: create the env with record=True and reset it")
        t = np.concatenate([np.atleast_1d(x) for x in self._rec["time"]])
        qp = np.concatenate(self._rec["qpos"])
        qv = np.concatenate(self._rec["qvel"])
        return episode_trajectory(t, qp, qv, self._diverged_at)

    def outcome(self) -> PerchingOutcome:
        """:func:`aerobat_mj.control.perching_outcome` of the episode so far (``RollTarget(t0, sign=-1)``)."""
        traj = self.trajectory()
        if traj.time[-1] < self.config.t0:  # ended (diverged) before the manoeuvre started
            nan = float("nan")
            return PerchingOutcome(False, nan, False, nan, nan, nan)
        return perching_outcome(traj, RollTarget(t0=self.config.t0, sign=-1.0))

    def render(self):
        """The current frame (render_height, render_width, 3) uint8 in ``rgb_array`` mode, else None.

        Rendered in a child process (:mod:`aerobat_mj.envs.render_server`): Mesa's software EGL loads its
        own LLVM, which crashes a later ``import triton`` (torch building a model) in the same process,
        so GL never loads into the env's process.  The child starts on the first call (≈ 1 s) and
        ends with :meth:`close`.
        """
        if self.render_mode != "rgb_array":
            return None
        if self._frames is None:
            self._frames = FrameServer()
        w, h = self.render_size
        return self._frames.frame(self.engine.qpos[0].copy(), w, h)

    def close(self) -> None:
        self._done = True
        self.engine.close()
        if self._frames is not None:
            self._frames.close()
            self._frames = None

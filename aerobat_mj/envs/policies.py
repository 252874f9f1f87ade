"""Policies that act on ``aerobat_mj/Perch-v0`` through its own observations and actions.

* :class:`AttitudeControllerPolicy`: the package's
  :class:`~aerobat_mj.control.PerchingAttitudeController` driven by the
  observation vector alone (attitude relative to t0, body rates, wingbeat
  phase, time since t0) and returning its joint targets as offsets on the
  env's base target, once per control period.
* :func:`zero_policy`: no offset (the gait, stopped after t0).
* :class:`LinearPolicy`: a small linear policy on a few features (the CMA-ES
  example's, scripts/train_perch_cmaes.py), usable on single or batched observations.
* :class:`EnvLawController`: runs any such policy inside
  :func:`aerobat_mj.control.simulate_controlled` with exactly the env's control
  law (base target + held offset, observation every control period), so that
  an env episode can be checked against the package's own controlled runs.

Units: rad, rad/s, s.  Observations are read by entry name (:data:`aerobat_mj.envs.observation.OBS_LAYOUT`).
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from ..constraint import pd_command
from ..control import AttitudeParams, PerchingAttitudeController
from ..gait import FlappingGait, PhaseShiftedGait
from ..model import AerobatIndex, load_model
from ..so3 import quat_to_mat
from .config import PerchConfig
from .engine import base_target, nominal_gains, ramp_command
from .env import check_action
from .observation import OBS_DIM, OBS_LAYOUT, observation

_PHASE = OBS_LAYOUT["phase_sin_cos"]
_TIME = OBS_LAYOUT["time_since_t0"]
_ATTITUDE = OBS_LAYOUT["attitude"]
_BODY_RATE = OBS_LAYOUT["body_rate"]
_JOINTS = OBS_LAYOUT["joints"]

__all__ = ["AttitudeControllerPolicy", "zero_policy", "LinearPolicy", "EnvLawController", "N_FEATURES"]


def zero_policy(obs: np.ndarray) -> np.ndarray:
    """No joint offset, for one (OBS_DIM,) or a batch (n, OBS_DIM) of observations."""
    obs = np.asarray(obs)
    return np.zeros(obs.shape[:-1] + (8,), dtype=np.float32)


class AttitudeControllerPolicy:
    """:class:`~aerobat_mj.control.PerchingAttitudeController` as an env policy.

    At each call (one per control period T): the time t = t0 + (t − t0)
    snapped to the control grid, and, on the first call of an episode, the gait's
    phase shift from the observed wingbeat phase; from t0 on, the controller's
    ``observe`` is given the observed attitude relative to t0 (as a quaternion;
    by the env's definition it is the identity at t0, so "inverted" is −z of the
    t0 attitude, as the controller's own) and the observed body rate; ``advance``
    integrates the controller's offsets over T; the action is the controller's
    joint target at the period's end minus the env's base target there, divided by the env's
    ``action_scale`` (the env ramps the offset to it over the period; an offset beyond the scale
    is clipped to it).  The feedback therefore runs at
    the control rate (200 Hz by default, 1 kHz in the controller's own runs).

    Args:
        config: the env's :class:`~aerobat_mj.envs.PerchConfig` (``env.unwrapped.config``).
        params: :class:`~aerobat_mj.control.AttitudeParams` (default the package's).
    """

    def __init__(self, config: PerchConfig, params: AttitudeParams | None = None) -> None:
        if not isinstance(config, PerchConfig):
            raise ValueError(f"config must be the env's PerchConfig (env.unwrapped.config), got {type(config).__name__}")
        self.config = config
        self.params = params or AttitudeParams()
        if abs(self.params.t_stop - config.t_stop) > 1e-12 and config.after_t0 == "stop":
            raise ValueError(f"the env's t_stop ({config.t_stop} s) must equal the controller's "
                             f"({self.params.t_stop} s)")
        self.gait = FlappingGait.paper()
        self.controller: PerchingAttitudeController | None = None
        self.shift = 0.0

    def reset(self) -> None:
        """Forget the episode (the next call starts a new one)."""
        self.controller = None

    def _start(self, obs: np.ndarray, t: float) -> None:
        s, c = (float(x) for x in obs[_PHASE])
        phi = float(np.arctan2(s, c))
        period = self.gait.period
        self.shift = float((phi / self.gait.omega - t) % period)
        self.controller = PerchingAttitudeController(PhaseShiftedGait(self.gait, self.shift), self.config.t0,
                                                     self.params, update_every=1)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=float)
        if obs.shape != (OBS_DIM,):
            raise ValueError(f"AttitudeControllerPolicy takes one observation of shape ({OBS_DIM},), got {obs.shape}")
        cfg = self.config
        T = cfg.control_period
        t = cfg.t0 + round(float(obs[_TIME][0]) / T) * T
        if self.controller is None:
            self._start(obs, t)
        ctl = self.controller
        if t >= cfg.t0:
            qpos = np.zeros(15)
            qvel = np.zeros(14)
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, obs[_ATTITUDE].copy())
            qpos[3:7] = quat
            qvel[3:6] = obs[_BODY_RATE]
            ctl.observe(t, qpos, qvel)
        ctl.advance(t, obs[_JOINTS], T)
        te = t + T                       # the env's offset ramp reaches the action at the period's end
        target = ctl.target(te)[0]
        base = base_target(self.gait, np.array([te]), self.shift, cfg)[0][0]
        return np.clip((target - base) / np.asarray(cfg.action_scale), -1.0, 1.0).astype(np.float32)


N_FEATURES = 6
"""Features of :class:`LinearPolicy`: four time bumps after t0, then the attitude error e_x, e_y."""


class LinearPolicy:
    """Offsets W·φ(obs) (rad) as the env's action a = clip(W·φ / scale, −1, 1), with a small feature vector φ
    (:data:`N_FEATURES`).

    φ is zero before t0.  After it: four Gaussian bumps in τ = t − t0 centred at
    0.05, 0.15, 0.3, 0.6 s (widths 0.05, 0.05, 0.1, 0.2 s; the open-loop part),
    then the attitude error to inverted in body axes, (e_x, e_y) = (R_rel[2, 1],
    −R_rel[2, 0]) (the x/y components of b × e_z with b = −R_relᵀ·e_z the
    inverted direction in body axes, as the attitude controller's error).  W is
    (8, 6), rad per feature unit.  There is no rate feedback: linear feedback of
    the body rates (±230 rad/s while flapping) made almost every CMA-ES
    candidate diverge within milliseconds.

    Args:
        weights: (8, 6) or (48,) W.
        bound: the env's ``action_scale`` (``config.action_bound``, its alias), rad.
    """

    centres = np.array([0.05, 0.15, 0.3, 0.6])
    widths = np.array([0.05, 0.05, 0.1, 0.2])

    def __init__(self, weights, bound=np.pi) -> None:
        w = np.asarray(weights, dtype=float)
        if w.size != 8 * N_FEATURES or not np.all(np.isfinite(w)):
            raise ValueError(f"weights must be {8 * N_FEATURES} finite numbers, got shape {w.shape}")
        self.W = w.reshape(8, N_FEATURES)
        self.bound = np.broadcast_to(np.asarray(bound, dtype=float), (8,))

    @classmethod
    def features(cls, obs: np.ndarray) -> np.ndarray:
        """φ (…, N_FEATURES) of observations (…, OBS_DIM)."""
        obs = np.asarray(obs, dtype=float)
        tau = obs[..., _TIME]
        on = (tau >= -1e-9).astype(float)
        bumps = np.exp(-0.5 * ((tau - cls.centres) / cls.widths) ** 2)
        R = obs[..., _ATTITUDE].reshape(obs.shape[:-1] + (3, 3))
        # inverted target −e3 of the t0 frame, in body axes: b = −R_relᵀ e3 = −R_rel[2, :]
        b = -R[..., 2, :]
        e = np.stack([-b[..., 1], b[..., 0]], axis=-1)
        return on * np.concatenate([bumps, e], axis=-1)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        a = self.features(obs) @ self.W.T
        return np.clip(a / self.bound, -1.0, 1.0).astype(np.float32)


class EnvLawController:
    """A policy of the env run by :func:`aerobat_mj.control.simulate_controlled` with the env's control law.

    Before t_start = t0 − pre_t0 the offset is zero (the warm-up); from then on,
    every ``config.nsub`` steps, the policy is given the env's observation of the
    state (noise-free); each step's servo command is ``pd_command`` of
    :func:`~aerobat_mj.envs.engine.base_target` at the step's middle plus the
    offset ramp from the previous action to the new one
    (:func:`~aerobat_mj.envs.engine.ramp_command`).  Run it with
    ``simulate_controlled(ctl, duration, aero=None, model=prepared aero model)``
    for the env's physics path (the native plugin), or with the defaults for the
    Python aerodynamics.

    Args:
        policy: obs (OBS_DIM,) → action (8,).
        config: the env's PerchConfig.
        phase_shift: the gait's phase shift, wingbeats (``env.unwrapped.case["phase_shift"]``).
    """

    ki = 0.0

    def __init__(self, policy: Callable[[np.ndarray], np.ndarray], config: PerchConfig,
                 phase_shift: float = 0.0) -> None:
        self.policy, self.config = policy, config
        self.gait = FlappingGait.paper()
        self.shift = float(phase_shift) * self.gait.period
        self.kp, self.kd, self.inertia = nominal_gains()
        self.reference = PhaseShiftedGait(self.gait, self.shift)
        self.ix = AerobatIndex(load_model())
        self._scale = np.asarray(config.action_scale, dtype=float)
        self.reset()

    def reset(self) -> None:
        self._i = 0
        self._R0 = np.eye(3)[None]
        self._has = np.array([False])
        self.offset = np.zeros(8)
        self.prev = np.zeros(8)
        self._j = 0
        if hasattr(self.policy, "reset"):
            self.policy.reset()

    def observe(self, t: float, qpos: np.ndarray, qvel: np.ndarray) -> None:
        cfg = self.config
        if not self._has[0] and t >= cfg.t0:
            self._R0 = quat_to_mat(qpos[None, 3:7])
            self._has = np.array([True])
        i = self._i
        self._i += 1
        if i < cfg.n_start:
            return
        self._j = (i - cfg.n_start) % cfg.nsub
        if self._j:
            return
        obs = observation(qpos[None], qvel[None], self._R0, self._has, np.array([t]), np.array([self.shift]),
                          cfg, self.gait, self.ix, None)[0]
        self.prev = self.offset
        self.offset = check_action(self.policy(obs), 1.0, (8,))[0] * self._scale

    def _frac(self) -> float:
        return (self._j + 0.5) / self.config.nsub

    def target(self, t: float):
        th, thd, thdd = base_target(self.gait, np.array([t]), self.shift, self.config)
        return th[0] + self.prev + (self.offset - self.prev) * self._frac(), thd[0], thdd[0]

    def command(self, t: float, theta: np.ndarray) -> np.ndarray:
        cfg = self.config
        th, thd, thdd = base_target(self.gait, np.array([[t]]), self.shift, cfg)
        frac = np.array([[[self._frac()]]])
        return ramp_command(pd_command(th, thd, thdd, self.kp, self.kd, self.inertia), self.prev[None, None, :],
                            self.offset[None, None, :], frac, self.kd / self.kp, cfg.control_period)[0, 0]

    def advance(self, t: float, theta: np.ndarray, dt: float) -> None:
        return None

"""Train PPO (Stable-Baselines3) from scratch on aerobat_mj/Perch-v0, and evaluate a trained policy.

    .venv/bin/python scripts/train_perch_ppo.py train [--minutes 60] [--timesteps N] [--num-envs 32]
        [--seed 0] [--out results/perch_ppo.zip] [--log out/perch_ppo_log.csv]
    .venv/bin/python scripts/train_perch_ppo.py evaluate --policy results/perch_ppo.zip --seed S
        --episodes N --out FILE.json

Needs the optional extra: ``pip install -e '.[rl]'`` (docs/LEARNING.md).  The policy is a plain
``MlpPolicy`` (no hand-designed controller inside) unless ``--residual`` (NOT from scratch: a residual on
the attitude controller); ``--guide`` lets the controller fly the first steps of training episodes only
(a curriculum, never inside the policy), ``--actions incremental`` makes the output a step on the previous
action; a policy's settings are kept in its ``_training.json``, which ``evaluate`` reads.  Rewards are
normalised by ``VecNormalize``,
whose statistics are saved beside the policy (``<out stem>_vecnormalize.pkl``).  Training episodes
start from a bank of warm starts (``--warm-starts`` cases drawn from the env's distribution with seed
``--bank-seed``, docs/LEARNING.md); evaluation episodes fly their own warm-ups from t = 0 on cases
drawn from ``reset(seed=S + k)``, which no training episode used.

``train`` stops at ``--timesteps`` or ``--minutes`` of wall time, whichever comes first, saving the
policy with the best held-in success rate (over the last 200 training episodes) and the learning
curve (CSV: timesteps, wall s, success rate, mean return, mean length).  Settings and reward design:
docs/LEARNING.md, section 5.
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ENV_SETTINGS: dict = {}
"""The env's keyword arguments for evaluation: the registered defaults."""

TRAIN_ENV_SETTINGS: dict = {"terminate_on_failure": False, "reward": {"still_tilt_deg": 90.0}}
"""Training's: the defaults but an episode whose criterion failed runs on to its time limit (it still
earns the stillness reward for stopping the rotation; success is the same either way), and the
stillness term's tilt range widened to 90° (a gradient towards inverted from half-way: the run with
30° settled at half a turn, return 0.22 for 20 minutes)."""

PPO_SETTINGS = dict(n_steps=256, batch_size=2048, n_epochs=10, gamma=0.995, gae_lambda=0.95, learning_rate=3e-4,
                    clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5)
POLICY_KWARGS = dict(net_arch=dict(pi=[128, 128], vf=[128, 128]), log_std_init=-3.0)
SDE = dict(use_sde=True, sde_sample_freq=-1)
"""gSDE (state-dependent exploration, its noise matrix drawn once per rollout of n_steps, so within an
episode the exploration is a fixed smooth function of the state, a perturbed policy rather than
noise on each action): a single flip-and-hold breaks when a
mediolateral offset changes by 0.005 rad within a 5-ms step during the hold (the arms' reaction spins the
torso past 2 rad/s; measured), so white per-step Gaussian noise of any useful size never lets a
training episode succeed; gSDE's noise is a function of the state, smooth in time and able to shrink
where the state calls for stillness."""
EVAL_EPISODES = 16
"""Deterministic episodes of each periodic evaluation (model selection), on bank cases of their own seed."""


def open_loop_features(obs: np.ndarray) -> np.ndarray:
    """The manoeuvre features of observations (…, OBS_DIM), float32 (…, 3): (t − t0)/0.5 s and the sine
    and cosine of the wingbeat phase at t0, φ0 = φ − ω·(t − t0) (φ, t − t0 from the observation; ω the
    gait's angular frequency).  Both are exact (no sensor noise): a policy of these is a function of time
    within the episode and of the episode's phase, i.e. an open-loop manoeuvre; whatever the masses and
    wind, it cannot react to them.  Why offered (docs/LEARNING.md): the hold breaks on a 0.005-rad arm
    step, and the attitude's sensor noise (1°, 0.1 rad/s) passed through a learnt feedback gain jitters
    the arms.  The hand-designed controller without its feedback succeeds in about a third of the
    episodes (results/env_exploration_tolerance.json), so this input alone cannot reach 50 %."""
    from aerobat_mj.envs.observation import OBS_LAYOUT

    x = np.asarray(obs, dtype=float)
    tau = x[..., OBS_LAYOUT["time_since_t0"]][..., 0]
    s, c = x[..., OBS_LAYOUT["phase_sin_cos"]][..., 0], x[..., OBS_LAYOUT["phase_sin_cos"]][..., 1]
    phi0 = np.arctan2(s, c) - _wingbeat_omega() * tau
    return np.stack([tau / 0.5, np.sin(phi0), np.cos(phi0)], axis=-1).astype(np.float32)


@functools.cache
def _wingbeat_omega() -> float:
    """The paper gait's angular frequency, rad/s (built once, not at every step)."""
    from aerobat_mj.gait import FlappingGait

    return FlappingGait.paper().omega


FEATURES = ("full", "open-loop", "smooth")
"""``--features``: the whole observation through ``learner_features``, :func:`open_loop_features`, or
:class:`SmoothFeatures` (exact signals and low-pass-filtered sensors)."""

SMOOTH_TAU = 0.05
"""Time constant of :class:`SmoothFeatures`' first-order low-pass filter of the noisy sensors, s."""


def feature_function(name: str):
    """The stateless observation → policy input map of ``--features`` ``name`` ("full" or "open-loop")."""
    from aerobat_mj.envs.observation import learner_features

    if name == "smooth":
        raise ValueError("the smooth features are stateful: use featurizer()")
    return learner_features if name == "full" else open_loop_features


class SmoothFeatures:
    """The ``--features smooth`` policy input of n members, float32 (…, 31): exact signals, and the noisy
    sensors through a first-order low-pass filter (time constant :data:`SMOOTH_TAU`).

    Entries: (t − t0)/0.5 s; sin, cos of the phase at t0 (as :func:`open_loop_features`); the hinge angles
    θ/π and rates asinh(θ̇/20 rad/s) (exact readings); the filtered attitude relative to t0 (9 entries of
    R_rel, filtered entry by entry) and asinh(filtered ω_B / 2 rad/s).  Why (docs/LEARNING.md §4): a
    memoryless policy passes the sensor noise (1°, 0.1 rad/s, fresh at every observation) through its gain
    straight to the arms, and white action jitter of 3·10⁻⁴ (action units, 200 Hz) already breaks the
    hold of the hand-designed controller; the filter is the policy's state estimate, not a controller.
    The filter of a member starts at its episode's first observation (:meth:`reset`).

    Args:
        n: members; period: the env's control period, s.
    """

    def __init__(self, n: int, period: float) -> None:
        self.alpha = float(period) / (SMOOTH_TAU + float(period))
        self.att = np.zeros((n, 9))
        self.rate = np.zeros((n, 3))

    def reset(self, obs: np.ndarray, ids=None) -> np.ndarray:
        """Start the filters of members ``ids`` (all: None) at ``obs`` (len(ids), OBS_DIM); their features."""
        from aerobat_mj.envs.observation import OBS_LAYOUT

        ids = np.arange(len(self.att)) if ids is None else np.asarray(ids, dtype=int)
        x = np.asarray(obs, dtype=float)
        self.att[ids] = x[:, OBS_LAYOUT["attitude"]]
        self.rate[ids] = x[:, OBS_LAYOUT["body_rate"]]
        return self._features(x, self.att[ids], self.rate[ids])

    def __call__(self, obs: np.ndarray, ids=None, keep: bool = True) -> np.ndarray:
        """Filter the next observations of members ``ids`` (all: None); their features (``keep=False``:
        without storing the filters' new state, for a terminal observation)."""
        from aerobat_mj.envs.observation import OBS_LAYOUT

        ids = np.arange(len(self.att)) if ids is None else np.asarray(ids, dtype=int)
        x = np.asarray(obs, dtype=float)
        att = self.att[ids] + self.alpha * (x[:, OBS_LAYOUT["attitude"]] - self.att[ids])
        rate = self.rate[ids] + self.alpha * (x[:, OBS_LAYOUT["body_rate"]] - self.rate[ids])
        if keep:
            self.att[ids], self.rate[ids] = att, rate
        return self._features(x, att, rate)

    @staticmethod
    def _features(x: np.ndarray, att: np.ndarray, rate: np.ndarray) -> np.ndarray:
        from aerobat_mj.envs.observation import LEARNER_SCALES, OBS_LAYOUT

        sc = LEARNER_SCALES
        clock = open_loop_features(x).astype(float)
        joints = x[:, OBS_LAYOUT["joints"]] / sc["joints"]
        jrates = np.arcsinh(x[:, OBS_LAYOUT["joint_rates"]] / sc["joint_rates"])
        return np.concatenate([clock, joints, jrates, att, np.arcsinh(rate / sc["body_rate"])],
                              axis=1).astype(np.float32)


class _Stateless:
    """A stateless feature map with :class:`SmoothFeatures`' interface."""

    def __init__(self, fn) -> None:
        self.fn = fn

    def reset(self, obs, ids=None):
        return self.fn(obs)

    def __call__(self, obs, ids=None, keep: bool = True):
        return self.fn(obs)


def featurizer(name: str, n: int, period: float):
    """The ``--features`` map for n members: ``reset(obs, ids)`` at episode starts, ``__call__(obs, ids)``."""
    return SmoothFeatures(n, period) if name == "smooth" else _Stateless(feature_function(name))


def _learner_features_wrapper(features: str = "full"):
    import gymnasium as gym
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class LearnerFeatures(VecEnvWrapper):
        """The observations through the ``--features`` map (terminal ones too; a stateful map restarts
        for the members whose episode ended), an unbounded Box of its size."""

        def __init__(self, venv):
            from aerobat_mj.envs import OBS_DIM

            period = venv.get_attr("config")[0].control_period
            self.feat = featurizer(features, venv.num_envs, period)
            self.n_obs = OBS_DIM                    # columns after it (the previous action) pass through
            width = venv.observation_space.shape[0]
            shape = (featurizer(features, 1, period).reset(np.zeros((1, OBS_DIM)))[0].shape[0] + width - OBS_DIM,)
            space = None if features == "full" and width == OBS_DIM else gym.spaces.Box(-np.inf, np.inf, shape,
                                                                                          np.float32)
            super().__init__(venv, observation_space=space)

        def _join(self, x, obs):
            return np.concatenate([x, obs[:, self.n_obs:]], axis=1).astype(np.float32) if obs.shape[1] > self.n_obs \
                else x

        def reset(self):
            obs = self.venv.reset()
            return self._join(self.feat.reset(obs[:, :self.n_obs]), obs)

        def step_wait(self):
            obs, rew, done, infos = self.venv.step_wait()
            k = self.n_obs
            for i, info in enumerate(infos):
                if "terminal_observation" in info:
                    term = np.asarray(info["terminal_observation"])[None]
                    info["terminal_observation"] = self._join(self.feat(term[:, :k], [i], keep=False), term)[0]
            out = self.feat(obs[:, :k])
            ended = np.flatnonzero(done)
            if ended.size:
                out[ended] = self.feat.reset(obs[ended, :k], ended)
            return self._join(out, obs), rew, done, infos

    return LearnerFeatures


@functools.cache
def clock_sde_policy():
    """The ``--exploration clock-sde`` policy class: SB3's ``ActorCriticPolicy`` with gSDE whose noise is a
    function of the clock alone, drawn once per episode.

    The mean is the MLP of the features, as usual.  The exploration is gSDE's, noise = φ(τ)ᵀ·E with φ the
    :func:`~aerobat_mj.envs.observation.clock_features` of τ (from the features' first entry,
    (t − t0)/0.5 s) instead of the network's last layer, and E (16 × 8, entries N(0, σ²), σ learnt) drawn
    per member at the start of each of its episodes (:meth:`resample`), not per rollout: so an episode's
    exploration is a smooth random function of time, never a jump.  Measured on the hand-designed
    controller (results/env_exploration_tolerance.json): such noise of 10⁻² leaves it 69 % success
    (3·10⁻³: 81 %; none: 78 %), where white noise of 3·10⁻⁴ over the hold leaves none.
    """
    import torch as th
    from stable_baselines3.common.distributions import StateDependentNoiseDistribution
    from stable_baselines3.common.policies import ActorCriticPolicy

    from aerobat_mj.envs.observation import CLOCK_CENTRES, clock_features

    class ClockSDEPolicy(ActorCriticPolicy):
        def _build(self, lr_schedule) -> None:
            super()._build(lr_schedule)
            assert isinstance(self.action_dist, StateDependentNoiseDistribution), "clock-sde needs use_sde=True"
            self.action_net, self.log_std = self.action_dist.proba_distribution_net(
                latent_dim=self.mlp_extractor.latent_dim_pi, latent_sde_dim=len(CLOCK_CENTRES),
                log_std_init=self.log_std_init)
            self.action_net.apply(functools.partial(self.init_weights, gain=0.01))
            self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)
            self._clock = None
            self._rows = 0

        def _set_clock(self, obs) -> None:
            tau = 0.5 * obs[:, 0].detach().cpu().numpy().astype(float)
            self._clock = th.as_tensor(clock_features(tau), dtype=th.float32)

        def extract_features(self, obs, features_extractor=None):  # forward, evaluate_actions
            self._set_clock(obs)
            return super().extract_features(obs, features_extractor)

        def get_distribution(self, obs):  # predict (it calls BasePolicy.extract_features directly)
            self._set_clock(obs)
            return super().get_distribution(obs)

        def _get_action_dist_from_latent(self, latent_pi):
            return self.action_dist.proba_distribution(self.action_net(latent_pi), self.log_std, self._clock)

        def reset_noise(self, n_envs: int = 1) -> None:
            if self._rows != n_envs:  # the first rollout: every member; later ones keep their episodes' draws
                self.action_dist.sample_weights(self.log_std, batch_size=n_envs)
                self._rows = n_envs

        def resample(self, ids) -> None:
            """New exploration matrices for members ``ids`` (their episodes start), with the current σ."""
            if len(ids) == 0 or not self._rows:
                return
            std = self.action_dist.get_std(self.log_std).detach()
            with th.no_grad():
                self.action_dist.exploration_matrices[th.as_tensor(ids)] = th.randn(
                    (len(ids),) + tuple(std.shape)) * std

    return ClockSDEPolicy


CURRICULA = ("hold", "wide")
"""``--curriculum``: which thresholds start relaxed (:func:`curriculum`)."""


def curriculum(frac: float, kind: str = "hold"):
    """The training criterion at fraction ``frac`` of the curriculum (0 → 1, then the real one), linearly.

    ``"hold"``: the hold's rate limit 10 → 2 rad/s and its tilt 30° → 15°; the roll band, the reach
    window and the hold's length are the real ones throughout.  ``"wide"``: besides those (tilt from
    40°), the reach window 1.0 → 0.4 s, the roll band 150° → 170° with |pitch| 30° → 10° (from within
    30° of inverted to within 10°) and the hold 0.5 → 1 s, so that a policy that turns over too slowly
    or arrives a little off still meets a criterion and earns its reach, hold and success rewards.
    """
    from dataclasses import replace

    from aerobat_mj.control import FLIP_AND_HOLD as C

    r = max(0.0, 1.0 - float(frac))
    if r == 0.0:
        return C
    if kind == "hold":
        return replace(C, hold_rate=C.hold_rate + 8.0 * r, hold_tilt_deg=C.hold_tilt_deg + 15.0 * r)
    return replace(C, reach_window=C.reach_window + 0.6 * r, roll_band_deg=C.roll_band_deg - 20.0 * r,
                   pitch_band_deg=C.pitch_band_deg + 20.0 * r, hold=C.hold - 0.5 * r,
                   hold_rate=C.hold_rate + 8.0 * r, hold_tilt_deg=C.hold_tilt_deg + 25.0 * r)


RESIDUAL_SCALE = 0.2
"""``--residual``: the policy's action times this is added to the attitude controller's (action units)."""


def controller_bases(config, n: int) -> list:
    """``--residual``: n fresh attitude controllers (:class:`~aerobat_mj.envs.policies.AttitudeControllerPolicy`),
    one per member, each to be ``reset()`` when its member's episode starts."""
    from aerobat_mj.envs.policies import AttitudeControllerPolicy

    return [AttitudeControllerPolicy(config) for _ in range(n)]


def residual_action(bases: list, obs: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """``--residual``: the env's actions (n, 8): the controllers' for the raw observations obs (n, OBS_DIM)
    plus RESIDUAL_SCALE times the policy's residual (n, 8), clipped to [−1, 1] (action units).  The one
    rule of training, the periodic evaluations and ``evaluate``."""
    base = np.stack([p(o) for p, o in zip(bases, obs, strict=True)])
    return np.clip(base + RESIDUAL_SCALE * np.asarray(residual, dtype=float).reshape(base.shape), -1.0, 1.0)


def _residual_wrapper():
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class ResidualOnController(VecEnvWrapper):
        """NOT from scratch: the env's action is the hand-designed attitude controller's plus RESIDUAL_SCALE
        times the policy's, clipped to [−1, 1] (:func:`residual_action`)."""

        def __init__(self, venv):
            super().__init__(venv)
            self.pols = controller_bases(venv.get_attr("config")[0], venv.num_envs)
            self.obs = None

        def reset(self):
            for p in self.pols:
                p.reset()
            self.obs = self.venv.reset()
            return self.obs

        def step_async(self, actions):
            self.venv.step_async(residual_action(self.pols, self.obs, actions))

        def step_wait(self):
            obs, rew, done, infos = self.venv.step_wait()
            for i in np.flatnonzero(done):
                self.pols[i].reset()
            self.obs = obs
            return obs, rew, done, infos

    return ResidualOnController


ACTIONS = ("absolute", "incremental")
"""``--actions``: the policy's output is the env's action, or an increment on the previous one (:func:`increment_action`)."""

INCREMENT = 0.04
"""``--actions incremental``: the largest change of an action entry in one control step (action units; 0.04 a
5-ms step is 8 /s, the hand-designed controller's swing to its flip pose, 0.74 in 0.1 s, with margin)."""


def increment_action(prev: np.ndarray, u: np.ndarray, increment: float) -> np.ndarray:
    """``--actions incremental``: the env's action clip(prev + increment·clip(u, −1, 1), −1, 1) (action units),
    prev the member's previous action (zero at an episode's start, the guide's last with ``--guide``).

    Why (docs/LEARNING.md §4): an output of 0 keeps the arms where they are, so a learner handed an episode
    mid-way (``--guide``) starts by holding the guide's pose instead of jumping from it, and exploration
    noise on u moves the offsets by increment·u a step, never by a jump.  The previous action is part of
    the policy's input (its state, as the filters of ``--features smooth``), not a controller.
    """
    return np.clip(prev + increment * np.clip(u, -1.0, 1.0), -1.0, 1.0)


def _incremental_wrapper(increment: float):
    import gymnasium as gym
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class IncrementalActions(VecEnvWrapper):
        """The policy's actions as increments (:func:`increment_action`); the observation gains the member's
        previous action (8 entries after the env's OBS_DIM, in the terminal observation the episode's last)."""

        def __init__(self, venv):
            width = venv.observation_space.shape[0] + 8
            super().__init__(venv, observation_space=gym.spaces.Box(-np.inf, np.inf, (width,), np.float32))
            self.prev = np.zeros((venv.num_envs, 8))

        def _start(self) -> np.ndarray:  # the vector env's last action: 0, or the guide's at the handover
            return np.array(self.venv.get_attr("last_action")[0], dtype=float)

        def reset(self):
            obs = self.venv.reset()
            self.prev = self._start()
            return np.concatenate([obs, self.prev], axis=1).astype(np.float32)

        def step_async(self, actions):
            self.prev = increment_action(self.prev, np.asarray(actions, dtype=float).reshape(self.prev.shape),
                                         increment)
            self.venv.step_async(self.prev)

        def step_wait(self):
            obs, rew, done, infos = self.venv.step_wait()
            ended = np.flatnonzero(done)
            for i in ended:
                term = np.asarray(infos[i]["terminal_observation"], dtype=np.float32)
                infos[i]["terminal_observation"] = np.concatenate([term, self.prev[i].astype(np.float32)])
            if ended.size:
                self.prev[ended] = self._start()[ended]
            return np.concatenate([obs, self.prev], axis=1).astype(np.float32), rew, done, infos

    return IncrementalActions


class JumpStart:
    """``--guide``: how many control steps the hand-designed controller flies at the start of each training
    episode (:class:`aerobat_mj.envs.guide.GuidedStarts`' ``steps``), a curriculum that hands the learner
    ever more of the episode (jump-start RL, Uchendu et al. 2023).

    An episode's h is 0 (the whole episode is the learner's) with probability ``full``, otherwise uniform
    in [frontier, min(frontier + window, h_max)].  The frontier starts at ``h_max`` and moves ``step``
    steps earlier once at least ``batch`` episodes started in its window since the last move and
    ``threshold`` of all of them succeeded (all: a gate on a sliding window of 48 passed by chance at a
    true rate of 0.38, measured); it is never later than the schedule h_max·(1 − t/``minutes``), which
    reaches 0 at ``minutes`` of training.  Units: control steps, minutes.
    """

    def __init__(self, h_max: int = 240, window: int = 20, step: int = 10, threshold: float = 0.4,
                 batch: int = 64, full: float = 0.1, minutes: float = 45.0) -> None:
        self.h_max, self.window, self.step, self.threshold = int(h_max), int(window), int(step), float(threshold)
        self.batch, self.full, self.minutes = int(batch), float(full), float(minutes)
        self.frontier = self.h_max
        self._succ: list[float] = []

    def __call__(self, rng: np.random.Generator) -> int:
        if rng.random() < self.full:
            return 0
        return int(rng.integers(self.frontier, min(self.frontier + self.window, self.h_max) + 1))

    def record(self, h: int, success: bool) -> None:
        """A finished training episode: its guided steps and success."""
        if h >= self.frontier and h > 0:
            self._succ.append(float(success))

    def update(self, elapsed_s: float) -> None:
        """Move the frontier (at a rollout's end): by performance, and never behind the schedule."""
        if len(self._succ) >= self.batch and np.mean(self._succ) >= self.threshold:
            self.frontier, self._succ = max(0, self.frontier - self.step), []
        due = int(math.floor(self.h_max * max(0.0, 1.0 - elapsed_s / (60.0 * self.minutes))))
        if due < self.frontier:
            self.frontier, self._succ = due, []

    def frontier_success(self) -> float | None:
        """The success rate of the episodes at the frontier since it last moved (None: none yet)."""
        return float(np.mean(self._succ)) if self._succ else None


class Actor:
    """A trained policy flying n members of an env from their episodes' first step, as training flew it:
    its ``--features`` map, its action interface (``--actions``) and, with ``--residual``, the controller
    it is a residual on.  ``act(obs, start)``: the env's actions (n, 8) for observations (n, OBS_DIM),
    ``start`` at the episodes' first observation (every member starts together)."""

    def __init__(self, model, settings: dict, config, n: int, deterministic: bool = True, norm=None) -> None:
        self.model, self.deterministic, self.norm = model, deterministic, norm
        self.feat = featurizer(settings["features"], n, config.control_period)
        self.increment = settings["increment"] if settings["actions"] == "incremental" else None
        self.bases = controller_bases(config, n) if settings["residual"] else None
        self.prev = np.zeros((n, 8))

    def act(self, obs: np.ndarray, start: bool = False) -> np.ndarray:
        obs = np.asarray(obs)
        if start:
            self.prev[:] = 0.0
            for b in self.bases or ():
                b.reset()
        x = self.feat.reset(obs) if start else self.feat(obs)
        if self.increment is not None:
            x = np.concatenate([x, self.prev], axis=1).astype(np.float32)
        if self.norm is not None and self.norm.norm_obs:
            x = self.norm.normalize_obs(x)
        u, _ = self.model.predict(x, deterministic=self.deterministic)
        if self.bases is not None:
            a = residual_action(self.bases, obs, u)
        elif self.increment is not None:
            a = increment_action(self.prev, np.asarray(u, dtype=float), self.increment)
        else:
            a = np.clip(np.asarray(u, dtype=float), -1.0, 1.0)
        self.prev = np.asarray(a, dtype=float).reshape(self.prev.shape)
        return self.prev.copy()


def _training_settings(policy: Path) -> dict:
    """The ``settings`` of a trained policy's ``<stem>_training.json`` ({} for a policy without one)."""
    meta = policy.with_name(policy.stem + "_training.json")
    return json.loads(meta.read_text()).get("settings", {}) if meta.exists() else {}


def _custom_objects(policy: Path) -> dict | None:
    """PPO.load's replacement of the policy class for a policy trained with ``--exploration clock-sde``
    (the class is built at run time), read from its ``_training.json``; None for any other."""
    return {"policy_class": clock_sde_policy()} if _training_settings(policy).get("exploration") == "clock-sde" else None


def _vecnormalize_path(policy: Path) -> Path:
    return policy.with_name(policy.stem + "_vecnormalize.pkl")


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def train(args) -> None:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    from aerobat_mj.control import FLIP_AND_HOLD
    from aerobat_mj.envs import make_sb3_vec_env

    LearnerFeatures = _learner_features_wrapper(args.features)
    env_settings = {**ENV_SETTINGS, "control_hz": args.control_hz}
    torch.manual_seed(args.seed)
    jump = guide = None
    if args.guide:
        from aerobat_mj.envs.guide import GuidedStarts
        from aerobat_mj.envs.policies import AttitudeControllerPolicy

        jump = JumpStart(h_max=args.guide_max, minutes=args.guide_minutes)
        guide = GuidedStarts(AttitudeControllerPolicy, jump, seed=args.seed)
    venv = make_sb3_vec_env(args.num_envs, seed=args.seed, nthread=args.nthread, warm_starts=args.warm_starts,
                            warm_start_seed=args.bank_seed, torch_threads=1, control_hz=args.control_hz,
                            guide=guide, **TRAIN_ENV_SETTINGS)
    if args.residual:
        venv = _residual_wrapper()(venv)
    if args.actions == "incremental":
        venv = _incremental_wrapper(args.increment)(venv)
    venv = LearnerFeatures(venv)
    ppo = {**PPO_SETTINGS, **{k: v for k, v in (("n_steps", args.n_steps), ("batch_size", args.batch_size),
                                                ("gamma", args.gamma), ("n_epochs", args.n_epochs),
                                                ("learning_rate", args.learning_rate)) if v is not None}}
    if args.init_policy is not None:  # its reward statistics continue with it
        venv = VecNormalize.load(str(_vecnormalize_path(Path(args.init_policy))), venv)
    else:
        venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=ppo["gamma"])
    sde = SDE if args.exploration in ("gsde", "clock-sde") else {"use_sde": False}
    if args.sde_sample_freq is not None and args.exploration == "gsde":
        sde = {**sde, "sde_sample_freq": args.sde_sample_freq}
    pk = POLICY_KWARGS if args.log_std_init is None else {**POLICY_KWARGS, "log_std_init": args.log_std_init}
    if args.net is not None:
        pk = {**pk, "net_arch": dict(pi=list(args.net), vf=list(args.net))}
    if args.init_policy is not None:
        model = PPO.load(args.init_policy, env=venv, device="cpu", seed=args.seed, custom_objects=_custom_objects(Path(args.init_policy)))
    else:
        policy = clock_sde_policy() if args.exploration == "clock-sde" else "MlpPolicy"
        model = PPO(policy, venv, seed=args.seed, verbose=0, policy_kwargs=pk, device="cpu", **sde, **ppo)
    resample = getattr(model.policy, "resample", None)
    from aerobat_mj.envs import PerchVectorEnv

    ev = PerchVectorEnv(EVAL_EPISODES, nthread=args.nthread, warm_starts=args.warm_starts,
                        warm_start_seed=args.bank_seed + 1, **env_settings)

    interface = {"features": args.features, "actions": args.actions, "increment": args.increment,
                 "residual": bool(args.residual)}
    """How the policy is flown (:class:`Actor`): stored in its ``_training.json``, read by :func:`policy_settings`."""

    def det_success(seed: int) -> float:
        """Deterministic success rate of the current policy on EVAL_EPISODES episodes (the real criterion);
        with ``--residual``, of the controller plus the residual, as training and ``evaluate`` fly it."""
        obs, _ = ev.reset(seed=seed)
        actor = Actor(model, interface, ev.config, EVAL_EPISODES)
        act = actor.act(obs, start=True)
        done = np.zeros(EVAL_EPISODES, bool)
        succ = np.zeros(EVAL_EPISODES, bool)
        while not done.all():
            obs, _, te, tr, info = ev.step(act)
            end = (te | tr) & ~done
            succ |= end & info["success"]
            done |= te | tr
            act = actor.act(obs)  # members already done are ignored (their next episodes are not counted)
        return float(succ.mean())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    log = Path(args.log)
    log.parent.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    deadline = wall0 + 60.0 * args.minutes

    class Log(BaseCallback):
        def __init__(self):
            super().__init__()
            self.rows, self.best = [], -1.0
            self.crit = FLIP_AND_HOLD
            self.succ: list[float] = []
            self.rets: list[float] = []
            self.lens: list[int] = []
            self.reach: list[float] = []
            self.div: list[float] = []
            self.full: list[float] = []            # --guide: successes of the episodes flown from step 0

        def _on_step(self) -> bool:
            if resample is not None:
                resample(np.flatnonzero(self.locals["dones"]))
            for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
                if done:
                    if jump is not None:
                        jump.record(info["guided_steps"], info["is_success"])
                        if info["guided_steps"] == 0:
                            self.full.append(float(info["is_success"]))
                    self.succ.append(float(info["is_success"]))
                    self.rets.append(info["episode"]["r"])
                    self.lens.append(info["episode"]["l"])
                    self.reach.append(float(info["reached"]))
                    self.div.append(float(info.get("diverged", False)))
            return time.perf_counter() < deadline

        def _write_log(self) -> None:
            keys = list(dict.fromkeys(k for r in self.rows for k in r))
            with log.open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=keys)
                w.writeheader()
                w.writerows(self.rows)

        def _on_rollout_end(self) -> None:
            frac = (time.perf_counter() - wall0) / max(1e-9, 60.0 * args.curriculum_minutes)
            self.crit = curriculum(frac, args.curriculum) if args.curriculum_minutes > 0 else FLIP_AND_HOLD
            venv.env_method("set_criterion", self.crit)
            if jump is not None:
                at = jump.frontier_success()
                jump.update(time.perf_counter() - wall0)
            if not self.succ:
                return
            k = 200
            sr, ret, ln = np.mean(self.succ[-k:]), np.mean(self.rets[-k:]), np.mean(self.lens[-k:])
            row = {"timesteps": self.num_timesteps, "wall_s": round(time.perf_counter() - wall0, 1),
                   "episodes": len(self.succ), "success_rate": round(float(sr), 4), "mean_return": round(float(ret), 4),
                   "mean_length": round(float(ln), 1), "reached": round(float(np.mean(self.reach[-k:])), 4),
                   "diverged": round(float(np.mean(self.div[-k:])), 4), "hold_rate": self.crit.hold_rate,
                   "hold_tilt_deg": self.crit.hold_tilt_deg, "reach_window": self.crit.reach_window,
                   "roll_band_deg": self.crit.roll_band_deg, "hold_s": self.crit.hold, "load1": round(os.getloadavg()[0], 2)}
            log_std = getattr(self.model.policy, "log_std", None)
            if log_std is not None:  # the exploration's σ (gSDE: the mean of its matrix), action units
                row["sigma"] = round(float(torch.exp(log_std.detach()).mean()), 5)
            if jump is not None:
                row.update(guide_frontier=jump.frontier, frontier_success=None if at is None else round(at, 4),
                           full_episodes=len(self.full),
                           full_success=round(float(np.mean(self.full[-k:])), 4) if self.full else None)
            self.rows.append(row)
            print(json.dumps(row), flush=True)
            if len(self.rows) % args.eval_every == 0:
                ds = det_success(10_000 + len(self.rows))
                row["deterministic_success"] = ds
                print(json.dumps({"timesteps": self.num_timesteps, "deterministic_success": ds}), flush=True)
                if ds >= self.best:
                    self.best = ds
                    self.model.save(out)
                    venv.save(str(_vecnormalize_path(out)))
                    write_meta(complete=False)
            self._write_log()

    cb = Log()

    def write_meta(complete: bool) -> None:
        """The run's settings and curve beside the policy (also at every save, so that a run stopped early
        has them: evaluate reads its features, control rate and policy class from them)."""
        settings = {"ppo": ppo, "policy_kwargs": pk, "num_envs": args.num_envs,
                    "curriculum_minutes": args.curriculum_minutes, "curriculum": args.curriculum,
                    "init_policy": args.init_policy, "warm_starts": args.warm_starts,
                    "bank_seed": args.bank_seed, "seed": args.seed, **interface, "exploration": args.exploration,
                    "guide": None if jump is None else {"policy": "AttitudeControllerPolicy (training episodes' first "
                                                        "steps only; never in the policy)", **vars(jump) | {"_succ": None}},
                    "train_env": {**TRAIN_ENV_SETTINGS, "control_hz": args.control_hz}, "eval_env": env_settings}
        meta = {"settings": settings, "complete": complete, "wall_s": round(time.perf_counter() - wall0, 1),
                "timesteps": model.num_timesteps, "best_deterministic_success": cb.best, "sde": sde,
                "log_std_init": pk["log_std_init"], "eval_episodes": EVAL_EPISODES, "curve": cb.rows}
        _write_json(out.with_name(out.stem + "_training.json"), meta)

    model.learn(total_timesteps=args.timesteps, callback=cb, progress_bar=False)
    if cb.best < 0:  # never had a full window: keep the last
        model.save(out)
        venv.save(str(_vecnormalize_path(out)))
    write_meta(complete=True)
    venv.close()


def policy_settings(policy: Path) -> dict:
    """The features and evaluation env of a trained policy, from its ``<stem>_training.json`` (the
    defaults, full features at 200 Hz, for a policy without one)."""
    st = _training_settings(policy)
    return {"features": st.get("features", "full"), "eval_env": st.get("eval_env", ENV_SETTINGS),
            "residual": bool(st.get("residual", False)), "actions": st.get("actions", "absolute"),
            "increment": st.get("increment", INCREMENT)}


def evaluate_policy_file(policy: Path, seed: int, episodes: int, deterministic: bool = True,
                         residual: bool = False) -> dict:
    """{"success_rate", "episodes": [{"seed", "success", "return", "steps", "t_reached"}]} of the policy on
    ``episodes`` randomised episodes ``reset(seed=seed + k)`` (fresh warm-ups)."""
    import pickle

    from stable_baselines3 import PPO

    from aerobat_mj.envs import PerchEnv

    model = PPO.load(policy, device="cpu", custom_objects=_custom_objects(policy))
    settings = policy_settings(policy)
    norm_path = _vecnormalize_path(policy)
    norm = None
    if norm_path.exists():
        with norm_path.open("rb") as f:
            norm = pickle.load(f)
    env = PerchEnv(record=False, **settings["eval_env"])
    residual = residual or settings["residual"]
    actor = Actor(model, {**settings, "residual": residual}, env.config, 1, deterministic=deterministic, norm=norm)
    rows = []
    for k in range(episodes):
        s = seed + k
        obs, _ = env.reset(seed=s)
        ret, n = 0.0, 0
        start = True
        while True:
            act = actor.act(obs[None], start=start)[0]
            start = False
            obs, r, te, tr, info = env.step(act)
            ret, n = ret + r, n + 1
            if te or tr:
                break
        rows.append({"seed": s, "success": bool(info["is_success"]), "return": round(float(ret), 6), "steps": n,
                     "t_reached": None if not info["reached"] else round(float(info["t_reached"]) - env.config.t0, 4),
                     "diverged": bool(info["diverged"])})
        print(json.dumps(rows[-1]), flush=True)
    env.close()
    return {"policy": str(policy), "seed": seed, "episodes": rows, "residual_on_attitude_controller": residual,
            "success_rate": sum(r["success"] for r in rows) / max(1, len(rows))}


def plot_curve(log: Path, out: Path, title: str) -> None:
    """The learning curve of a training log (CSV): success rate, reached fraction and mean return against
    environment steps and wall time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with log.open() as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(r["timesteps"]) for r in rows]) / 1e6
    wall = np.array([float(r["wall_s"]) for r in rows]) / 60
    fig, ax = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    ax[0].plot(t, [float(r["success_rate"]) for r in rows], label="success (criterion of the moment)")
    ax[0].plot(t, [float(r["reached"]) for r in rows], label="roll band reached", alpha=0.7)
    ax[0].plot(t, [float(r["diverged"]) for r in rows], label="diverged", alpha=0.7)
    if rows[0].get("guide_frontier"):               # --guide: the jump-start frontier, and the unguided episodes
        ax[0].plot(t, [float(r["full_success"] or 0) for r in rows], label="success, episodes flown from step 0")
        ax0b = ax[0].twinx()
        ax0b.plot(t, [float(r["guide_frontier"]) for r in rows], "k:", label="guide frontier (steps the controller flies)")
        ax0b.set_ylabel("guide frontier, control steps")
        ax0b.legend(loc="center right", fontsize=8)
    elif "hold_rate" in rows[0] and len({r["hold_rate"] for r in rows}) > 1:   # a curriculum: its hold rate
        ax0b = ax[0].twinx()
        ax0b.plot(t, [float(r["hold_rate"]) for r in rows], "k:", label="curriculum: hold rate limit")
        ax0b.set_ylabel("hold rate limit, rad/s")
        ax0b.legend(loc="center right", fontsize=8)
    ax[0].set_ylabel("fraction of the last 200 episodes")
    ax[0].legend(loc="upper left", fontsize=8)
    ax[0].set_title(title, fontsize=10)
    ax[1].plot(t, [float(r["mean_return"]) for r in rows])
    ax[1].set_ylabel("mean return")
    ax[1].set_xlabel("environment steps, millions")
    top = ax[1].secondary_xaxis("top", functions=(lambda x: np.interp(x, t, wall), lambda m: np.interp(m, wall, t)))
    top.set_xlabel("wall time, min")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def _train_input_problem(args) -> str | None:
    """One line naming a bad ``train`` option and its fix, or None (checked before anything is built)."""
    from aerobat_mj.envs import PerchConfig

    try:
        cfg = PerchConfig.make(control_hz=args.control_hz)
    except ValueError as e:
        return f"--control-hz: {e}"
    if args.actions == "incremental" and args.residual:
        return "--actions incremental and --residual do not combine: a residual is added to the controller's action"
    if not (math.isfinite(args.increment) and 0.0 < args.increment <= 1.0):
        return f"--increment must be in (0, 1] (action units a step), got {args.increment}"
    if args.guide:
        if not 1 <= args.guide_max < cfg.n_steps:
            return f"--guide-max must be 1 .. {cfg.n_steps - 1} control steps (the episode's), got {args.guide_max}"
        if not (math.isfinite(args.guide_minutes) and args.guide_minutes > 0):
            return f"--guide-minutes must be a positive number of minutes, got {args.guide_minutes}"
    if args.init_policy is not None:
        init = Path(args.init_policy)
        for f in (init, _vecnormalize_path(init)):
            if not f.is_file():
                return f"--init-policy {init}: {f} does not exist (a policy saved by train, with its VecNormalize beside it)"
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train PPO from scratch")
    t.add_argument("--timesteps", type=int, default=50_000_000)
    t.add_argument("--minutes", type=float, default=60.0, help="wall-time budget")
    t.add_argument("--num-envs", type=int, default=32)
    t.add_argument("--nthread", type=int, default=None, help="rollout threads (default min(N, CPUs))")
    t.add_argument("--warm-starts", type=int, default=256, help="size of the bank of warm starts")
    t.add_argument("--bank-seed", type=int, default=12345)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--eval-every", type=int, default=20, help="rollouts between deterministic evaluations")
    t.add_argument("--exploration", choices=("gsde", "gaussian", "clock-sde"), default="gsde",
                   help="gSDE (SDE settings), white Gaussian noise on each action, or gSDE on clock features "
                        "drawn once per episode (clock_sde_policy)")
    t.add_argument("--log-std-init", type=float, default=None, help="instead of POLICY_KWARGS' log_std_init")
    t.add_argument("--curriculum", choices=CURRICULA, default="hold", help="which thresholds start relaxed")
    t.add_argument("--curriculum-minutes", type=float, default=15.0,
                   help="wall minutes over which the hold's thresholds tighten to the real ones (0: none)")
    t.add_argument("--features", choices=FEATURES, default="full",
                   help="policy input: the observation (learner_features), the open-loop manoeuvre features, "
                        "or exact signals with the sensors low-pass filtered (SmoothFeatures)")
    t.add_argument("--control-hz", type=float, default=200.0, help="the env's control rate, Hz (training and evaluation)")
    t.add_argument("--sde-sample-freq", type=int, default=None, help="gSDE: steps between noise draws (-1: per rollout)")
    t.add_argument("--net", type=int, nargs="+", default=None, help="hidden layer sizes of both networks")
    t.add_argument("--n-steps", type=int, default=None, help="PPO n_steps (per member and update)")
    t.add_argument("--batch-size", type=int, default=None)
    t.add_argument("--gamma", type=float, default=None)
    t.add_argument("--n-epochs", type=int, default=None, help="PPO epochs over each rollout")
    t.add_argument("--learning-rate", type=float, default=None)
    t.add_argument("--init-policy", default=None,
                   help="continue training this saved policy (its VecNormalize beside it) instead of a fresh one; "
                        "its PPO settings are its own, and its earlier training time counts towards any budget")
    t.add_argument("--out", default="results/perch_ppo.zip")
    t.add_argument("--residual", action="store_true",
                   help="NOT from scratch: learn a residual on top of the attitude controller")
    t.add_argument("--log", default="out/perch_ppo_log.csv")
    t.add_argument("--actions", choices=ACTIONS, default="absolute",
                   help="the policy's output: the env's action, or an increment on the previous one (increment_action)")
    t.add_argument("--increment", type=float, default=INCREMENT, help="--actions incremental: the largest step, action units")
    t.add_argument("--guide", action="store_true",
                   help="the hand-designed controller flies each training episode's first steps, ever fewer "
                        "(JumpStart; never inside the policy, evaluation flies it alone)")
    t.add_argument("--guide-max", type=int, default=240, help="--guide: the curriculum's first frontier, control steps")
    t.add_argument("--guide-minutes", type=float, default=45.0,
                   help="--guide: the frontier reaches step 0 by this wall time at the latest")
    e = sub.add_parser("evaluate", help="evaluate a trained policy on randomised episodes")
    e.add_argument("--policy", required=True)
    e.add_argument("--seed", type=int, required=True)
    e.add_argument("--episodes", type=int, default=20)
    e.add_argument("--out", required=True)
    e.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean")
    e.add_argument("--residual", action="store_true",
                   help="the policy is a residual on the attitude controller (read from its _training.json when "
                        "it was trained with --residual)")
    pl = sub.add_parser("plot", help="plot a training log's learning curve")
    pl.add_argument("--log", required=True)
    pl.add_argument("--out", required=True)
    pl.add_argument("--title", default="PPO from scratch on aerobat_mj/Perch-v0")
    args = ap.parse_args(argv)
    if args.cmd == "plot":
        plot_curve(Path(args.log), Path(args.out), args.title)
        return 0
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print("train_perch_ppo: Stable-Baselines3 is not installed: pip install -e '.[rl]'", file=sys.stderr)
        return 2
    if args.cmd == "train":
        if args.num_envs < 1 or args.timesteps < 1 or not (math.isfinite(args.minutes) and args.minutes > 0):
            print("train_perch_ppo: --num-envs, --timesteps and --minutes must be positive", file=sys.stderr)
            return 2
        problem = _train_input_problem(args)
        if problem:
            print(f"train_perch_ppo: {problem}", file=sys.stderr)
            return 2
        train(args)
        return 0
    policy = Path(args.policy)
    if not policy.is_file():
        print(f"train_perch_ppo: --policy {policy}: no such file", file=sys.stderr)
        return 2
    if args.episodes < 1:
        print(f"train_perch_ppo: --episodes must be >= 1, got {args.episodes}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if not out.parent.is_dir():
        print(f"train_perch_ppo: --out {out}: the folder {out.parent} does not exist", file=sys.stderr)
        return 2
    res = evaluate_policy_file(policy, args.seed, args.episodes, deterministic=not args.stochastic,
                               residual=args.residual)
    _write_json(out, res)
    print(f"success rate {res['success_rate']:.2f} over {args.episodes} episodes -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

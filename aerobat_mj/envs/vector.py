"""The vector form of ``aerobat_mj/Perch-v0``: N episodes on the native engine, one rollout call a step.

``gymnasium.make_vec("aerobat_mj/Perch-v0", num_envs=N)`` builds a :class:`PerchVectorEnv` (the
registration's ``vector_entry_point``).  Each ``step`` runs all N members' control period in **one**
native ``mujoco.rollout`` call on ``nthread`` threads (per-member models and plugin states: the gait
plugin's servo law applies each member's base target and action ramp, :mod:`~aerobat_mj.envs.engine`);
members are bit-identical to single :class:`~aerobat_mj.envs.PerchEnv` instances with the same seeds
(member i of ``reset(seed=s)`` is ``PerchEnv.reset(seed=s + i)``, and each member's random stream
continues through its autoresets as a single env's does).

Autoreset (``autoreset_mode``): ``AutoresetMode.NEXT_STEP`` (gymnasium's default) — the step after a
member's episode ended resets that member (its action is ignored) and returns its first
observation with reward 0 and terminated = truncated = False; or ``AutoresetMode.SAME_STEP`` — a
member whose episode ends in a step is reset in that step: the returned observation is the new
episode's first, the last one is ``info["final_obs"]`` and that step's info ``info["final_info"]``
(gymnasium's convention; Stable-Baselines3's adapter, :mod:`~aerobat_mj.envs.sb3`, uses it).
Resetting members fly their warm-ups together in one batch of native rollout calls, or copy a
bank's warm start (``warm_starts``).

``info`` holds, per member, ``success``, ``reached``, ``t_reached`` (s), ``time_since_t0`` (s),
``diverged``, ``action_clipped``, ``is_success`` (meaningful where an episode ended: its success),
``guided_steps`` (the steps a guide flew in the episode, :mod:`~aerobat_mj.envs.guide`; 0 without one)
and ``mujoco_warning`` ("" unless the member diverged in this step), each with the gymnasium
``_key`` mask.  Rendering is not offered here (use a single env).

Public methods beyond gymnasium's: :meth:`PerchVectorEnv.reset_members` (restart some members),
:meth:`PerchVectorEnv.observe` (the current observations) and :meth:`PerchVectorEnv.set_criterion`
(judge success by other thresholds: a training curriculum).
"""

from __future__ import annotations

import os

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .config import PerchConfig, count_setting
from .engine import PerchEngine
from .env import action_space, check_action
from .guide import MAX_RESTARTS, GuidedStarts, guide_step
from .observation import observation_space

__all__ = ["PerchVectorEnv", "default_nthread"]


def default_nthread(n: int) -> int:
    """The rollout threads of an N-member env by default: min(N, CPUs)."""
    return max(1, min(n, os.cpu_count() or 1))


class PerchVectorEnv(VectorEnv):
    """N perching episodes stepped together (see the module docstring).

    Args:
        num_envs: N.
        nthread: rollout threads (default: :func:`default_nthread`, min(N, CPUs)).
        autoreset_mode: ``AutoresetMode.NEXT_STEP`` (default) or ``AutoresetMode.SAME_STEP`` (or
            their names ``"NextStep"``, ``"SameStep"``).
        max_episode_steps: accepted for ``make_vec`` and ignored unless given:
            then it must not be less than the episode's own length.
        guide: a :class:`~aerobat_mj.envs.guide.GuidedStarts`: another policy flies the first steps of
            each episode (a training curriculum; default None, the learner flies every step).
        **kwargs: those of :class:`~aerobat_mj.envs.PerchEnv` but
            ``render_mode`` (None only) and ``record``.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, *, nthread: int | None = None, autoreset_mode=AutoresetMode.NEXT_STEP,
                 max_episode_steps: int | None = None, render_mode: str | None = None, control_hz: float = 200.0,
                 t0: float | None = None, pre_t0: float = 0.05, horizon: float = 1.45, after_t0: str = "stop",
                 t_stop: float | None = None, action_scale=None, randomize=True, reward=None,
                 terminate_on_failure: bool = True, warm_starts: int = 0, warm_start_seed: int = 0,
                 guide: GuidedStarts | None = None, **ignored) -> None:
        if isinstance(num_envs, bool) or not (isinstance(num_envs, (int, np.integer)) and num_envs >= 1):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if render_mode is not None:
            raise ValueError(f"the vector env does not render (render_mode={render_mode!r}); render a single "
                             "gymnasium.make('aerobat_mj/Perch-v0', render_mode='rgb_array') instead")
        unknown = set(ignored) - {"record", "render_width", "render_height"}
        if unknown:
            raise ValueError(f"unknown argument(s) {sorted(unknown)} for aerobat_mj/Perch-v0")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(f"autoreset_mode must be AutoresetMode.NEXT_STEP or SAME_STEP, got {autoreset_mode!r}") \
                from None
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {mode}")
        self.metadata = {**self.metadata, "autoreset_mode": mode}
        self.config = PerchConfig.make(control_hz, t0, pre_t0, horizon, after_t0, t_stop, action_scale,
                                       randomize, reward, terminate_on_failure)
        if max_episode_steps is not None and max_episode_steps < self.config.n_steps:
            raise ValueError(f"max_episode_steps = {max_episode_steps} is shorter than an episode "
                             f"({self.config.n_steps} steps); use horizon= to shorten episodes")
        self.num_envs = int(num_envs)
        nth = default_nthread(self.num_envs) if nthread is None else count_setting("nthread", nthread) or 1
        self.engine = PerchEngine(self.num_envs, self.config, nthread=nth,
                                  warm_starts=count_setting("warm_starts", warm_starts), warm_start_seed=int(warm_start_seed))
        self.single_action_space = action_space(self.config)
        self.single_observation_space = observation_space(self.config)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.render_mode = None
        self._scale = np.asarray(self.config.action_scale, dtype=float)
        self._rngs = [seeding.np_random()[0] for _ in range(self.num_envs)]
        self._needs_reset = np.ones(self.num_envs, dtype=bool)
        self._all = np.arange(self.num_envs)
        self.last_action = np.zeros((self.num_envs, 8))
        """Each member's action of its last step, env units (zeros at an episode's start; with a guide,
        the guide's last action there)."""
        if guide is not None and not isinstance(guide, GuidedStarts):
            raise ValueError(f"guide must be an aerobat_mj.envs.guide.GuidedStarts or None, got {type(guide).__name__}")
        self.guide = guide
        self._guides = [None] * self.num_envs if guide is not None else None
        self.guided_steps = np.zeros(self.num_envs, dtype=int)
        """Each member's guided steps in its current episode (0 without a guide)."""

    @property
    def autoreset_mode(self) -> AutoresetMode:
        return self.metadata["autoreset_mode"]

    def reset_members(self, ids, seeds=None) -> np.ndarray:
        """Start new episodes in members ``ids`` (each drawing its case from its own generator, reseeded
        first where ``seeds`` gives an int; None keeps the stream); returns their first observations
        (len(ids), OBS_DIM)."""
        ids = np.asarray(ids, dtype=int).reshape(-1)
        self._restart(ids, seeds)
        return self.engine.observe(ids)

    def _restart(self, ids: np.ndarray, seeds=None) -> None:
        if seeds is not None:
            seeds = list(seeds)
            if len(seeds) != len(ids):
                raise ValueError(f"seeds must give one seed (or None) per member, got {len(seeds)} for {len(ids)}")
            for i, s in zip(ids, seeds, strict=True):
                if s is not None:
                    self._rngs[i] = seeding.np_random(int(s))[0]
        cases = [self.engine.draw_case(self._rngs[i]) for i in ids]
        self.engine.reset(ids, cases)
        self._needs_reset[ids] = False
        self.last_action[ids] = 0.0
        self.guided_steps[ids] = 0
        if self.guide is not None:
            self._fly_guides(ids)

    def _fly_guides(self, ids: np.ndarray) -> None:
        """The guided steps of members ``ids``, which have just restarted (:mod:`~aerobat_mj.envs.guide`): one
        engine step a control step for the members still guided, each observing and acting as through
        :meth:`step`; an episode that ends in them restarts (new case, new h), at most MAX_RESTARTS times."""
        if self.engine.bank is not None:
            self._recorded_guides(ids)
            return
        g, cfg = self.guide, self.config
        left, tries = {}, {}
        for i in ids:
            i = int(i)
            if self._guides[i] is None:
                self._guides[i] = g.policy(cfg)
            self._guides[i].reset()
            left[i], tries[i] = g.draw(cfg.n_steps), 0
        live = [i for i in left if left[i] > 0]
        while live:
            L = np.array(live)
            act, ended = guide_step(self.engine, self._guides, L, self._scale)
            self.last_action[L] = act
            nxt = []
            for r, i in enumerate(live):
                if ended[r]:
                    tries[i] += 1
                    self.engine.reset(np.array([i]), [self.engine.draw_case(self._rngs[i])])
                    self.last_action[i] = 0.0
                    self._guides[i].reset()
                    left[i] = g.draw(cfg.n_steps) if tries[i] <= MAX_RESTARTS else 0
                    self.guided_steps[i] = 0
                else:
                    left[i] -= 1
                    self.guided_steps[i] += 1
                if left[i] > 0:
                    nxt.append(i)
            live = nxt

    def _recorded_guides(self, ids: np.ndarray) -> None:
        """Guided starts on a bank of warm starts: each member's episode (its bank entry j, drawn by
        :meth:`~aerobat_mj.envs.engine.PerchEngine.draw_case`) continues the guide's recorded episode of
        entry j at step h (:class:`~aerobat_mj.envs.guide.GuideRecord`, recorded on first use), with the
        member's own sensor-noise stream from there; h < the step at which that episode ended."""
        rec = self.guide.record_for(self)
        cfg = self.config
        for i in ids:
            i = int(i)
            case = self.engine.case[i]
            j = int(case["warm_start"])
            h = min(self.guide.draw(cfg.n_steps), int(rec.end[j]) - 1)
            if h <= 0:
                continue
            self.engine.restore(np.array([i]), rec.state(h), np.array([j]),
                                [np.random.default_rng(case["noise_seed"])])
            self.engine.case[i] = case
            self.last_action[i] = rec.last_action[h, j]
            self.guided_steps[i] = h

    def set_criterion(self, criterion) -> None:
        """Judge success by ``criterion`` (an :class:`aerobat_mj.control.FlipAndHold`) from now on
        (:meth:`aerobat_mj.envs.engine.PerchEngine.set_criterion`: a training curriculum)."""
        self.engine.set_criterion(criterion)

    def observe(self) -> np.ndarray:
        """The current observations of all members (N, OBS_DIM), float32 (fresh sensor noise)."""
        return self.engine.observe(self._all)

    def reset(self, *, seed=None, options: dict | None = None):
        super().reset(seed=seed if isinstance(seed, int) or seed is None else None)
        if options:
            raise ValueError(f"the vector env takes no reset options, got {sorted(options)}")
        seeds = None
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, (int, np.integer)) else list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be an int or {self.num_envs} ints, got {len(seeds)}")
        obs = self.reset_members(self._all, seeds)
        zeros = np.zeros(self.num_envs, bool)
        return obs, self._infos(zeros, zeros, zeros)

    def _infos(self, clipped: np.ndarray, diverged: np.ndarray, ended: np.ndarray) -> dict:
        tr = self.engine.tracker
        info = {"success": tr.success.copy(), "reached": tr.reached.copy(), "t_reached": tr.t_reached.copy(),
                "time_since_t0": self.engine.time(self._all) - self.config.t0,
                "diverged": diverged, "action_clipped": clipped, "is_success": tr.success & ended,
                "guided_steps": self.guided_steps.copy(),
                "mujoco_warning": np.array([self.engine.warnings[i] if diverged[i] else "" for i in self._all],
                                           dtype=object)}
        for k in list(info):
            info["_" + k] = np.ones(self.num_envs, dtype=bool)
        return info

    def step(self, actions):
        a, clipped = check_action(actions, 1.0, (self.num_envs, 8))
        rew = np.zeros(self.num_envs)
        term = np.zeros(self.num_envs, dtype=bool)
        trunc = np.zeros(self.num_envs, dtype=bool)
        diverged = np.zeros(self.num_envs, dtype=bool)
        resetting = np.flatnonzero(self._needs_reset)
        live = np.flatnonzero(~self._needs_reset)
        if live.size:
            out = self.engine.step(live, a[live] * self._scale)
            self.last_action[live] = a[live]
            rew[live] = out["reward"]
            diverged[live] = out["diverged"]
            term[live], trunc[live] = self.engine.episode_end(live, out)
        ended = term | trunc
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            info = self._infos(clipped, diverged, ended)
            obs = self.engine.observe(self._all)
            done = np.flatnonzero(ended)
            if done.size:
                final_obs = obs.copy()
                final_info = info
                obs = obs.copy()
                obs[done] = self.reset_members(done)
                info = self._infos(clipped, np.zeros(self.num_envs, bool), np.zeros(self.num_envs, bool))
                info["final_obs"], info["_final_obs"] = final_obs, ended.copy()
                info["final_info"], info["_final_info"] = final_info, ended.copy()
            return obs, rew, term, trunc, info
        if resetting.size:
            self._restart(resetting)
            clipped[resetting] = False  # their actions were ignored
        self._needs_reset = ended
        return self.engine.observe(self._all), rew, term, trunc, self._infos(clipped, diverged, ended)

    def close_extras(self, **kwargs) -> None:
        self._needs_reset[:] = True
        self.engine.close()

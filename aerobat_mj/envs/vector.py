"""The vector form of ``aerobat_mj/Perch-v0``: N episodes on one :class:`mujoco.batch.Batch`.

``gymnasium.make_vec("aerobat_mj/Perch-v0", num_envs=N)`` builds a
:class:`PerchVectorEnv` (the registration's ``vector_entry_point``).  Each
``step`` computes the servo commands of all N members for all physics substeps
of the control period in numpy ((N, nsub, 8)) and runs them in **one** native
``Batch.rollout`` call on ``nthread`` threads; members are bit-identical to
single :class:`~aerobat_mj.envs.PerchEnv` instances with the same seeds
(member i of ``reset(seed=s)`` is ``PerchEnv.reset(seed=s + i)``, and each
member's random stream continues through its autoresets as a single env's does).

Autoreset: ``AutoresetMode.NEXT_STEP`` (gymnasium's default): the step after a
member's episode ended resets that member (its action is ignored) and returns
its first observation with reward 0 and terminated = truncated = False.  The
reset's warm-up (the gait flown from t = 0 to t0 − pre_t0) runs for the
resetting members only, again in one rollout call.

``info`` holds, per member, ``success``, ``reached``, ``t_reached`` (s),
``time_since_t0`` (s), ``diverged`` and ``action_clipped`` (each with the
gymnasium ``_key`` mask).  Rendering is not offered here (use a single env).
"""

from __future__ import annotations

import os

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .config import PerchConfig
from .engine import PerchEngine
from .env import action_space, check_action
from .observation import observation_space

__all__ = ["PerchVectorEnv"]


def _nthread(n: int, nthread: int | None) -> int:
    """The batch's threads: ``nthread``, or min(n, CPUs)."""
    return max(1, min(n, os.cpu_count() or 1)) if nthread is None else int(nthread)


class PerchVectorEnv(VectorEnv):
    """N perching episodes stepped together (see the module docstring).

    Args:
        num_envs: N.
        nthread: threads of the batch (default: min(N, CPUs)).
        max_episode_steps: accepted for ``make_vec`` and ignored unless given:
            then it must not be less than the episode's own length.
        **kwargs: those of :class:`~aerobat_mj.envs.PerchEnv` but
            ``render_mode`` (None only) and ``record``.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, *, nthread: int | None = None, max_episode_steps: int | None = None,
                 render_mode: str | None = None, control_hz: float = 200.0, t0: float | None = None,
                 pre_t0: float = 0.05, horizon: float = 1.45, after_t0: str = "stop", t_stop: float | None = None,
                 action_bound=np.pi, randomize=True, reward=None, terminate_on_failure: bool = True,
                 **ignored) -> None:
        if isinstance(num_envs, bool) or not (isinstance(num_envs, (int, np.integer)) and num_envs >= 1):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if render_mode is not None:
            raise ValueError(f"the vector env does not render (render_mode={render_mode!r}); render a single "
                             "gymnasium.make('aerobat_mj/Perch-v0', render_mode='rgb_array') instead")
        unknown = set(ignored) - {"record", "render_width", "render_height"}
        if unknown:
            raise ValueError(f"unknown argument(s) {sorted(unknown)} for aerobat_mj/Perch-v0")
        self.config = PerchConfig.make(control_hz, t0, pre_t0, horizon, after_t0, t_stop, action_bound,
                                       randomize, reward, terminate_on_failure)
        if max_episode_steps is not None and max_episode_steps < self.config.n_steps:
            raise ValueError(f"max_episode_steps = {max_episode_steps} is shorter than an episode "
                             f"({self.config.n_steps} steps); use horizon= to shorten episodes")
        self.num_envs = int(num_envs)
        self.engine = PerchEngine(self.num_envs, self.config, nthread=_nthread(self.num_envs, nthread))
        self.single_action_space = action_space(self.config)
        self.single_observation_space = observation_space()
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.render_mode = None
        self._bound = np.asarray(self.config.action_bound, dtype=float)
        self._rngs = [seeding.np_random()[0] for _ in range(self.num_envs)]
        self._needs_reset = np.ones(self.num_envs, dtype=bool)
        self._all = np.arange(self.num_envs)

    def _reset_members(self, ids: np.ndarray) -> None:
        cases = [self.config.randomization.sample(self._rngs[i]) for i in ids]
        self.engine.reset(ids, cases)
        self._needs_reset[ids] = False

    def reset(self, *, seed=None, options: dict | None = None):
        super().reset(seed=seed if isinstance(seed, int) or seed is None else None)
        if options:
            raise ValueError(f"the vector env takes no reset options, got {sorted(options)}")
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, (int, np.integer)) else list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be an int or {self.num_envs} ints, got {len(seeds)}")
            self._rngs = [seeding.np_random(int(s))[0] for s in seeds]
        self._reset_members(self._all)
        return self.engine.observe(self._all), self._infos(np.zeros(self.num_envs, bool), np.zeros(self.num_envs, bool))

    def _infos(self, clipped: np.ndarray, diverged: np.ndarray) -> dict:
        tr = self.engine.tracker
        info = {"success": tr.success.copy(), "reached": tr.reached.copy(), "t_reached": tr.t_reached.copy(),
                "time_since_t0": self.engine.time(self._all) - self.config.t0,
                "diverged": diverged, "action_clipped": clipped}
        for k in list(info):
            info["_" + k] = np.ones(self.num_envs, dtype=bool)
        return info

    def step(self, actions):
        a, clipped = check_action(actions, self._bound, (self.num_envs, 8))
        rew = np.zeros(self.num_envs)
        term = np.zeros(self.num_envs, dtype=bool)
        trunc = np.zeros(self.num_envs, dtype=bool)
        diverged = np.zeros(self.num_envs, dtype=bool)
        resetting = np.flatnonzero(self._needs_reset)
        live = np.flatnonzero(~self._needs_reset)
        if live.size:
            out = self.engine.step(live, a[live])
            rew[live] = out["reward"]
            diverged[live] = out["diverged"]
            term[live] = out["success"] | out["diverged"] | (out["failed"] & self.config.terminate_on_failure)
            trunc[live] = self.engine.done_by_time(live) & ~term[live]
        if resetting.size:
            self._reset_members(resetting)
            clipped[resetting] = False  # their actions were ignored
        self._needs_reset = term | trunc
        return self.engine.observe(self._all), rew, term, trunc, self._infos(clipped, diverged)

    def close_extras(self, **kwargs) -> None:
        self._needs_reset[:] = True

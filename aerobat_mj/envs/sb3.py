"""Stable-Baselines3 on the batched engine: :func:`make_sb3_vec_env` and its adapter.

``PPO("MlpPolicy", make_sb3_vec_env(16))`` trains on one :class:`~aerobat_mj.envs.PerchVectorEnv`
(16 members, one native rollout call a step), with SB3's ``VecEnv`` semantics:

* ``step_wait`` returns (obs, rewards float32, dones, infos), ``dones = terminated | truncated``;
  a finished member is reset in the same step (the vector env's ``AutoresetMode.SAME_STEP``): its
  returned observation is the new episode's first, the last one is ``info["terminal_observation"]``,
  ``info["TimeLimit.truncated"]`` is truncated and not terminated, ``info["is_success"]`` is the
  episode's flip-and-hold success (SB3 logs it as ``rollout/success_rate``), and ``info["episode"]``
  = {"r": return, "l": length, "t": wall time} as SB3's ``Monitor`` writes it (``ep_rew_mean``);
  ``info["mujoco_warning"]`` carries MuJoCo's message of a diverged step;
* ``seed(s)`` makes the next ``reset()`` start member i from seed s + i (SB3's rule); member i of
  ``make_sb3_vec_env(n, seed=s)`` after ``reset()`` is then ``PerchEnv().reset(seed=s + i)``, and
  later episodes continue each member's own stream, bit for bit as a single env's autoresets.

The adapter's logic is :class:`PerchSB3Adapter`, which needs neither SB3 nor torch (the CI tests its
contract); :func:`make_sb3_vec_env` returns it as a subclass of SB3's ``VecEnv`` (SB3 required:
``pip install -e '.[rl]'``).

Threads: the engine steps its members on ``nthread`` threads (default min(N, CPUs)), and torch's
intra-op (OpenMP) threads compete for the same cores: on 2 cores training was 8.5× slower with
both at their defaults.  ``make_sb3_vec_env`` therefore sets ``torch.set_num_threads(torch_threads)``
(default 1: the small policy networks gain nothing from more) unless ``torch_threads=None``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode

from .vector import PerchVectorEnv

__all__ = ["PerchSB3Adapter", "make_sb3_vec_env", "SB3_MISSING"]

SB3_MISSING = ("Stable-Baselines3 is not installed: pip install -e '.[rl]' (stable-baselines3 and the CPU "
               "build of torch; docs/LEARNING.md)")
"""The message of the ImportError when SB3 is missing."""


def _indices(n: int, indices) -> list[int]:
    if indices is None:
        return list(range(n))
    if isinstance(indices, (int, np.integer)):
        return [int(indices)]
    return [int(i) for i in indices]


class PerchSB3Adapter:
    """SB3's ``VecEnv`` protocol on a :class:`~aerobat_mj.envs.PerchVectorEnv` (see the module docstring).

    Args:
        num_envs: N members.
        seed: None, or the seed of the first ``reset()`` (member i: seed + i).
        **env_kwargs: those of :class:`~aerobat_mj.envs.PerchVectorEnv` (``nthread``, ``warm_starts``,
            ``randomize``, ``reward``, ``action_scale``, ...; not ``autoreset_mode``).
    """

    def __init__(self, num_envs: int, seed: int | None = None, **env_kwargs) -> None:
        if "autoreset_mode" in env_kwargs:
            raise ValueError("make_sb3_vec_env sets autoreset_mode itself (SB3 resets in the same step)")
        self.venv = PerchVectorEnv(num_envs, autoreset_mode=AutoresetMode.SAME_STEP, **env_kwargs)
        self.num_envs = self.venv.num_envs
        self.observation_space = self.venv.single_observation_space
        self.action_space = self.venv.single_action_space
        self.render_mode = None
        self.metadata = {"render_modes": []}
        self.reset_infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        self._seeds: list[int | None] = [None] * self.num_envs
        self._options: list[dict] = [{} for _ in range(self.num_envs)]
        self._actions: np.ndarray | None = None
        self._ret = np.zeros(self.num_envs)
        self._len = np.zeros(self.num_envs, dtype=int)
        self._t0 = time.perf_counter()
        if seed is not None:
            self.seed(seed)

    # -- the VecEnv protocol ------------------------------------------------------
    def seed(self, seed: int | None = None) -> list[int | None]:
        """Seeds of the next ``reset()``: member i gets seed + i (a random seed when None, as SB3)."""
        if seed is None:
            seed = int(np.random.default_rng().integers(0, np.iinfo(np.uint32).max))
        self._seeds = [int(seed) + i for i in range(self.num_envs)]
        return list(self._seeds)

    def reset(self) -> np.ndarray:
        """Start every member afresh (with the seeds of :meth:`seed`, if any); their observations (N, OBS_DIM)."""
        if any(self._options):
            raise ValueError("aerobat_mj/Perch-v0's vector env takes no reset options")
        seeds = self._seeds if any(s is not None for s in self._seeds) else None
        obs = self.venv.reset_members(np.arange(self.num_envs), seeds)
        self._seeds = [None] * self.num_envs
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._ret[:] = 0.0
        self._len[:] = 0
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async(actions)")
        actions, self._actions = self._actions, None
        obs, rew, term, trunc, info = self.venv.step(actions.reshape(self.num_envs, -1))
        dones = term | trunc
        self._ret += rew
        self._len += 1
        fin = info.get("final_info", info)
        infos: list[dict] = []
        for i in range(self.num_envs):
            d = {"success": bool(fin["success"][i]), "reached": bool(fin["reached"][i]),
                 "time_since_t0": float(fin["time_since_t0"][i]), "guided_steps": int(fin["guided_steps"][i])}
            if fin["diverged"][i]:
                d["diverged"] = True
                d["mujoco_warning"] = fin["mujoco_warning"][i]
            if dones[i]:
                d["terminal_observation"] = info["final_obs"][i]
                d["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
                d["is_success"] = bool(fin["is_success"][i])
                d["episode"] = {"r": float(self._ret[i]), "l": int(self._len[i]),
                                "t": round(time.perf_counter() - self._t0, 6)}
                self._ret[i], self._len[i] = 0.0, 0
            infos.append(d)
        return obs, rew.astype(np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices=None) -> list:
        """The vector env's attribute (or the adapter's, e.g. ``render_mode``), once per index."""
        obj = self if attr_name == "render_mode" else self.venv
        value = getattr(obj, attr_name)
        return [value for _ in _indices(self.num_envs, indices)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        """Set an attribute of the vector env (members share it)."""
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        """Call a method of the vector env once; its result repeated per index."""
        out = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [out for _ in _indices(self.num_envs, indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        """No member is a wrapped gymnasium env."""
        return [False for _ in _indices(self.num_envs, indices)]

    def get_images(self) -> list:
        raise NotImplementedError("the vector env does not render: use a single "
                                  "gymnasium.make('aerobat_mj/Perch-v0', render_mode='rgb_array')")

    def step(self, actions: np.ndarray):
        self.step_async(actions)
        return self.step_wait()


def _sb3_class():
    try:
        from stable_baselines3.common.vec_env import VecEnv  # lazy: SB3 imports torch
    except ImportError:
        raise ImportError(SB3_MISSING) from None

    class PerchSB3VecEnv(PerchSB3Adapter, VecEnv):
        """:class:`PerchSB3Adapter` as a Stable-Baselines3 ``VecEnv``."""

        def __init__(self, num_envs: int, seed: int | None = None, **env_kwargs) -> None:
            PerchSB3Adapter.__init__(self, num_envs, None, **env_kwargs)
            VecEnv.__init__(self, self.num_envs, self.observation_space, self.action_space)
            if seed is not None:
                self.seed(seed)

        step = VecEnv.step
        seed = PerchSB3Adapter.seed

    return PerchSB3VecEnv


def make_sb3_vec_env(num_envs: int, seed: int | None = None, *, torch_threads: int | None = 1, **env_kwargs):
    """A Stable-Baselines3 ``VecEnv`` of ``num_envs`` members of ``aerobat_mj/Perch-v0`` on the batched engine.

    Args:
        num_envs: N.
        seed: None, or the first reset's seed (member i: seed + i).
        torch_threads: ``torch.set_num_threads`` of the process (default 1, see the module
            docstring); None leaves torch's setting alone.
        **env_kwargs: :class:`~aerobat_mj.envs.PerchVectorEnv`'s (e.g. ``nthread``, ``warm_starts=256``
            for cheap resets, ``randomize``, ``reward``, ``action_scale``).

    Raises:
        ImportError: SB3 is not installed (one line: the install command).
    """
    cls = _sb3_class()
    if torch_threads is not None:
        import torch  # lazy: only with SB3, which needs it

        torch.set_num_threads(int(torch_threads))
    return cls(num_envs, seed, **env_kwargs)

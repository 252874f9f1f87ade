"""Gymnasium environments of the Aerobat (docs/LEARNING.md).

``import aerobat_mj.envs`` registers:

* ``aerobat_mj/Perch-v0``: the upside-down perching manoeuvre
  (:class:`~aerobat_mj.envs.env.PerchEnv`); ``gymnasium.make_vec(...,
  num_envs=N)`` gives :class:`~aerobat_mj.envs.vector.PerchVectorEnv`, N
  episodes on one ``mujoco.batch.Batch``.

The env in parts, one concept a module: :mod:`.config` (settings, reward weights, the
randomisation adapter), :mod:`.observation` (:data:`OBS_LAYOUT` and the observation),
:mod:`.reward` (each reward term), :mod:`.engine` (:class:`PerchEngine`: physics and control law
on one batch), :mod:`.env` (the single env), :mod:`.vector` (its vector form), :mod:`.guide`
(:class:`GuidedStarts`: another policy flies each training episode's first steps, a curriculum).

:mod:`aerobat_mj.envs.policies` holds policies acting through the env's own
observations and actions: the package's attitude controller, the zero-offset
baseline and a linear policy (the CMA-ES example's).

Domain randomisation is :class:`aerobat_mj.perturbation.Distribution` (re-exported here as
``Distribution``), the distribution of ``aerobat study control``; :class:`Randomization`
is the older parametrisation, an adapter onto it.
"""

from __future__ import annotations

import gymnasium as gym

from ..perturbation import Distribution
from .config import DEFAULT_ACTION_SCALE, PerchConfig, Randomization, RewardWeights
from .engine import PerchEngine, base_target
from .env import PerchEnv
from .guide import GuidedStarts
from .observation import OBS_DIM, OBS_LAYOUT
from .sb3 import make_sb3_vec_env
from .vector import PerchVectorEnv

__all__ = ["OBS_DIM", "OBS_LAYOUT", "Distribution", "GuidedStarts", "PerchConfig", "PerchEngine", "PerchEnv", "PerchVectorEnv",
           "Randomization", "RewardWeights", "base_target", "ENV_ID", "MAX_EPISODE_STEPS", "DEFAULT_ACTION_SCALE",
           "make_sb3_vec_env"]

ENV_ID = "aerobat_mj/Perch-v0"

MAX_EPISODE_STEPS = PerchConfig().n_steps
"""Control steps of a default episode (300: 5 ms each, t0 − 0.05 s to t0 + 1.45 s): the registered
spec's ``max_episode_steps`` (gymnasium.make's TimeLimit, which then coincides with the env's own
``truncated``).  An env made with other timing (``control_hz``, ``pre_t0``, ``horizon``) needs
``gymnasium.make(ENV_ID, max_episode_steps=PerchConfig.make(...).n_steps, ...)``, or the TimeLimit
truncates its episodes after 300 steps."""

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="aerobat_mj.envs.env:PerchEnv",
                 vector_entry_point="aerobat_mj.envs.vector:PerchVectorEnv",
                 max_episode_steps=MAX_EPISODE_STEPS, disable_env_checker=False)

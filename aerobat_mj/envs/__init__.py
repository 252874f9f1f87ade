"""Gymnasium environments of the Aerobat (docs/LEARNING.md).

``import aerobat_mj.envs`` registers:

* ``aerobat_mj/Perch-v0``: the upside-down perching manoeuvre
  (:class:`~aerobat_mj.envs.env.PerchEnv`); ``gymnasium.make_vec(...,
  num_envs=N)`` gives :class:`~aerobat_mj.envs.vector.PerchVectorEnv`, N
  episodes on one ``mujoco.batch.Batch``.

The env in parts, one concept a module: :mod:`.config` (settings, reward weights, the
randomisation adapter), :mod:`.observation` (:data:`OBS_LAYOUT` and the observation),
:mod:`.reward` (each reward term), :mod:`.engine` (:class:`PerchEngine`: physics and control law
on one batch), :mod:`.env` (the single env), :mod:`.vector` (its vector form).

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
from .config import PerchConfig, Randomization, RewardWeights
from .engine import PerchEngine, base_target
from .env import PerchEnv
from .observation import OBS_DIM, OBS_LAYOUT
from .vector import PerchVectorEnv

__all__ = ["OBS_DIM", "OBS_LAYOUT", "Distribution", "PerchConfig", "PerchEngine", "PerchEnv", "PerchVectorEnv",
           "Randomization", "RewardWeights", "base_target", "ENV_ID"]

ENV_ID = "aerobat_mj/Perch-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="aerobat_mj.envs.env:PerchEnv",
                 vector_entry_point="aerobat_mj.envs.vector:PerchVectorEnv",
                 disable_env_checker=False)

"""Gymnasium environments of the Aerobat (docs/LEARNING.md).

``import aerobat_mj.envs`` registers:

* ``aerobat_mj/Perch-v0``: the upside-down perching manoeuvre
  (:class:`~aerobat_mj.envs.perch.PerchEnv`); ``gymnasium.make_vec(...,
  num_envs=N)`` gives :class:`~aerobat_mj.envs.vector.PerchVectorEnv`, N
  episodes on one ``mujoco.batch.Batch``.

:mod:`aerobat_mj.envs.policies` holds policies acting through the env's own
observations and actions: the package's attitude controller, the zero-offset
baseline and a linear policy (the CMA-ES example's).

Domain randomisation is :class:`aerobat_mj.studies.Distribution` (re-exported here as
``Distribution``), the distribution of ``aerobat study control``; :class:`Randomization`
is the older parametrisation, an adapter onto it.
"""

from __future__ import annotations

import gymnasium as gym

from ..studies import Distribution
from .perch import OBS_DIM, OBS_LAYOUT, PerchConfig, PerchEnv, Randomization, RewardWeights, base_target
from .vector import PerchVectorEnv

__all__ = ["OBS_DIM", "OBS_LAYOUT", "Distribution", "PerchConfig", "PerchEnv", "PerchVectorEnv", "Randomization",
           "RewardWeights", "base_target", "ENV_ID"]

ENV_ID = "aerobat_mj/Perch-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="aerobat_mj.envs.perch:PerchEnv",
                 vector_entry_point="aerobat_mj.envs.vector:PerchVectorEnv",
                 disable_env_checker=False)

"""The former home of the env (one 1.2k-line module): its public names, now in the modules of one concept each.

Import them from :mod:`aerobat_mj.envs` or their modules: :mod:`.config`, :mod:`.observation`,
:mod:`.reward`, :mod:`.engine`, :mod:`.env`.  Kept so that code importing ``aerobat_mj.envs.perch``
keeps working.
"""

from __future__ import annotations

from ..perturbation import Distribution
from .config import PerchConfig, Randomization, RewardWeights
from .engine import PerchEngine, base_target, nominal_gains, prepared_model, ramp_command, time_grid
from .env import PerchEnv, check_action, episode_trajectory
from .observation import OBS_DIM, OBS_LAYOUT, observation

__all__ = ["OBS_DIM", "OBS_LAYOUT", "Distribution", "Randomization", "RewardWeights", "PerchConfig", "PerchEnv",
           "base_target", "observation", "prepared_model", "PerchEngine", "episode_trajectory", "check_action",
           "nominal_gains", "time_grid", "ramp_command"]

"""aerobat-mj: the Aerobat flapping bat robot in MuJoCo.

Units are SI throughout (m, kg, s, rad, N); see :mod:`aerobat_mj.params`.
The top-level names are imported lazily, so that ``import aerobat_mj.reference``
(the MuJoCo-free reference model) does not load MuJoCo.
"""

from __future__ import annotations

import importlib
import sys
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("aerobat-mj")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0+unknown"

_EXPORTS = {
    "PAPER": "params",
    "AerobatParams": "params",
    "AerobatIndex": "model",
    "load_model": "model",
    "model_path": "model",
    "FlappingGait": "gait",
    "PerchingGait": "gait",
    "PerchingOffset": "gait",
    "RollTarget": "gait",
    "simulate": "sim",
    "SimulationDiverged": "sim",
    "Trajectory": "trajectory",
    "simulate_batch": "batch",
    "validate": "validate",
    "limit_cycle": "limit_cycle",
}

__all__ = ["__version__", *_EXPORTS]


if "mujoco" in sys.modules:  # MuJoCo is loaded already: make sure the native plugins are registered
    from .native import register as _register

    _register()


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module 'aerobat_mj' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)

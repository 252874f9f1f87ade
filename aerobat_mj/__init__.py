"""aerobat-mj: the Aerobat flapping bat robot in MuJoCo.

Units are SI throughout (m, kg, s, rad, N); see :mod:`aerobat_mj.params`.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from .gait import FlappingGait, PerchingGait, PerchingOffset, RollTarget
from .model import AerobatIndex, load_model, model_path
from .params import PAPER, AerobatParams

try:
    __version__ = version("aerobat-mj")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0+unknown"

__all__ = [
    "__version__",
    "PAPER",
    "AerobatParams",
    "AerobatIndex",
    "load_model",
    "model_path",
    "FlappingGait",
    "PerchingGait",
    "PerchingOffset",
    "RollTarget",
]

"""The paper's two optimisations (Sections IV-B and IV-C) as scripted, resumable runs.

The package, by concept:

* :mod:`.problems`: :class:`GaitProblem` (eq. optimizer) and :class:`PerchProblem`
  (eq. optimizer_2), their bounds, :data:`DIVERGED_COST`;
* :mod:`.evaluators`: the costs of many points: :class:`SerialEvaluator`,
  :class:`ProcessEvaluator` (a pool), :class:`BatchEvaluator` (one native batch),
  :class:`RayEvaluator` (chunks on Ray);
* :mod:`.optimisers`: the registry of optimisers (name → adaptor) and the ranges of their settings;
* :mod:`.journal`: the append-and-fsync JSON-lines file that runs resume from (also the studies');
* :mod:`.interrupt`: SIGINT/SIGTERM during a run (:class:`OptimizationInterrupted`);
* :mod:`.driver`: :func:`optimize`, :class:`OptimizationResult`, the evaluation log, the
  fingerprint and the checkpoints.

Every public name is importable from here (``from aerobat_mj.optimize import optimize``).  They
are loaded on first use, so reading the registry (:mod:`.optimisers`, as ``aerobat optimize
--help`` does) or the journal (as :mod:`aerobat_mj.studies` does) loads neither MuJoCo nor the
engine.  Inside the package imports point one way: the driver imports the evaluators, which
import the problems; journal, interrupt and optimisers import nothing of the engine, and no module
outside imports the driver except the command line.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "GAIT_BOUNDS_DEG": "problems",
    "PERCH_BOUNDS": "problems",
    "DIVERGED_COST": "problems",
    "GaitProblem": "problems",
    "PerchProblem": "problems",
    "SerialEvaluator": "evaluators",
    "ProcessEvaluator": "evaluators",
    "BatchEvaluator": "evaluators",
    "RayEvaluator": "evaluators",
    "Journal": "journal",
    "OPTIMISERS": "optimisers",
    "SearchSettings": "optimisers",
    "OptimizationInterrupted": "interrupt",
    "EvaluationLog": "driver",
    "OptimizationResult": "driver",
    "evaluation_log_path": "driver",
    "checkpoint_path": "driver",
    "optimize": "driver",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

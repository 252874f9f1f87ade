"""The committed optima reproduce: each results/*.json optimum, re-evaluated by the evaluator that
found it on today's engine, costs what the file says.

Error model.  The files were written by earlier versions of the engine whose arithmetic differs
from today's only in round-off (the exact λ from sparse LDLᵀ solves before, one dense 6×6 solve
now; the PD air from a numba kernel before, the C plugin now; the cost's summation grouping, which
follows the chunking of the rollout).  The exact runs: λ agrees to ~1e-12 relative per stage, which
moves the 2-s state by at most QPOS_2S = 1e-9 m (tests/test_gait_plugin.py) on a trajectory of
~0.1 m, so each squared term of the cost moves by ≤ 2·1e-8 relative: EXACT_REL = 2e-8.  The PD
runs (implicitfast, servo-damped): ≤ n_steps·16 roundings of each quantity (tests/test_engine.py),
2·2e4·16·eps ≈ 1.4e-10 relative on the cost: PD_REL = 2e-10.  A different optimum, or a cost
evaluated with another constraint, step or window, is off by ≥ 1e-3 (asserted for the PD/exact
pair below).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from aerobat_mj import native
from aerobat_mj.optimize import BatchEvaluator, GaitProblem, PerchProblem, SerialEvaluator

pytestmark = pytest.mark.skipif(not native.available(), reason="native plugins not built")

RESULTS = Path(__file__).resolve().parent.parent / "results"
EXACT_REL = 2e-8
PD_REL = 2e-10

# The evaluator each file was found with.  Files written before the settings recorded it
# ("evaluator" absent): the serial exact evaluator, or (``*_batch``) the batch evaluator of that
# time, PD mode at its 0.1-ms OPTIM_TIMESTEP (docs/REPRODUCTION.md).
EVALUATORS = {
    "gait_cmaes_exact.json": {"type": "serial"},
    "gait_cmaes_batch.json": {"type": "batch", "constraint": "pd", "timestep": 1e-4},
    "gait_trustconstr_batch.json": {"type": "batch", "constraint": "pd", "timestep": 1e-4},
    "perch_cmaes.json": {"type": "serial"},
}


def _optima() -> list[Path]:
    return sorted(p for p in RESULTS.glob("*_*.json") if p.stem.split("_")[0] in ("gait", "perch")
                  and not p.name.endswith(".checkpoint.json") and not p.name.startswith("perch_ppo"))


def _problem(settings: dict):
    s = dict(settings["problem"])
    kind = s.pop("kind")
    s = {k: tuple(v) if isinstance(v, list) else v for k, v in s.items()}
    return GaitProblem(**s) if kind == "gait" else PerchProblem(**s)


def _evaluator(path: Path, problem):
    ev = json.loads(path.read_text())["settings"].get("evaluator") or EVALUATORS[path.name]
    if ev["type"] == "serial":
        return SerialEvaluator(problem), EXACT_REL
    rel = EXACT_REL if ev["constraint"] == "exact" else PD_REL
    return BatchEvaluator(problem, constraint=ev["constraint"], timestep=ev["timestep"]), rel


def test_every_committed_optimum_is_covered():
    names = {p.name for p in _optima()}
    assert len(names) >= 7 and set(EVALUATORS) <= names
    for p in _optima():
        data = json.loads(p.read_text())
        assert "evaluator" in data["settings"] or p.name in EVALUATORS, p.name


@pytest.mark.parametrize("path", _optima(), ids=lambda p: p.name)
def test_the_committed_optimum_costs_what_its_file_says(path):
    data = json.loads(path.read_text())
    problem = _problem(data["settings"])
    evaluator, rel = _evaluator(path, problem)
    cost = float(evaluator([np.asarray(data["x"], dtype=float)])[0])
    assert cost == pytest.approx(data["cost"], rel=rel, abs=0)


def test_the_pd_and_exact_optima_differ_beyond_the_tolerances():
    """The tolerances separate what they must: the PD optimum's cost on the exact path is ≥ 1e-3 off."""
    data = json.loads((RESULTS / "gait_cmaes_pd_native.json").read_text())
    problem = _problem(data["settings"])
    exact = float(SerialEvaluator(problem)([np.asarray(data["x"], dtype=float)])[0])
    assert abs(exact / data["cost"] - 1.0) > 1e-3

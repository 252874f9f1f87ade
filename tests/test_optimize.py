"""Optimisation runs: they descend, respect bounds, record everything, and resume exactly."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _problems import Bowl
from _states import roundoff

from aerobat_mj import native
from aerobat_mj.optimize import (
    BatchEvaluator,
    EvaluationLog,
    GaitProblem,
    PerchProblem,
    SerialEvaluator,
    optimize,
)


class Interrupting:
    """Evaluator that dies (like a kill) after a number of evaluations."""

    def __init__(self, problem, after):
        self.problem, self.left = problem, after

    def __call__(self, xs):
        return np.array(list(self.imap(xs)))

    def imap(self, xs):
        for x in xs:
            if self.left == 0:
                raise KeyboardInterrupt
            self.left -= 1
            yield self.problem.cost(x)


@pytest.mark.parametrize("method", ["cmaes", "trust-constr"])
def test_resume_equals_uninterrupted(tmp_path, method):
    p = Bowl()
    full = optimize(p, method=method, out=tmp_path / "full.json", max_iter=6, evaluator=SerialEvaluator(p),
                    progress=False, log=None, popsize=6)
    with pytest.raises(KeyboardInterrupt):
        optimize(p, method=method, out=tmp_path / "cut.json", max_iter=6, evaluator=Interrupting(p, 17),
                 progress=False, log=None, popsize=6)
    assert not (tmp_path / "cut.json").exists()  # no half result
    res = optimize(p, method=method, out=tmp_path / "cut.json", max_iter=6, evaluator=SerialEvaluator(p),
                   resume=True, progress=False, log=None, popsize=6)
    # bit-identical: a resume replays the logged (exact hex) costs into the same seeded optimiser, which
    # then performs the same operations as the uninterrupted run
    assert res.x == full.x and res.cost == full.cost and res.n_evaluations == full.n_evaluations
    assert res.n_computed == full.n_computed - 17  # nothing computed before the kill is redone
    assert res.cost < res.cost0


def test_torn_log_line_is_ignored(tmp_path):
    p = Bowl()
    log = EvaluationLog(tmp_path / "r.evals.jsonl", {"a": 1}, resume=False)
    log.evaluate([np.array([0.0, 0.0, 0.0])], SerialEvaluator(p))
    log.close()
    with open(tmp_path / "r.evals.jsonl", "a") as fh:
        fh.write('{"x": ["0x1.0p+0"')  # a kill in the middle of a write
    log2 = EvaluationLog(tmp_path / "r.evals.jsonl", {"a": 1}, resume=True)
    assert len(log2.cache) == 1
    log2.close()
    with pytest.raises(ValueError, match="different settings"):
        EvaluationLog(tmp_path / "r.evals.jsonl", {"a": 2}, resume=True)
    with pytest.raises(FileExistsError, match="--resume"):
        EvaluationLog(tmp_path / "r.evals.jsonl", {"a": 1}, resume=False)


def test_gait_run_descends_within_bounds(tmp_path):
    p = GaitProblem(duration=0.1)
    res = optimize(p, method="cmaes", out=tmp_path / "g.json", max_iter=1, popsize=4,
                   evaluator=SerialEvaluator(p), progress=False, log=None, sigma0=0.15)
    assert res.cost < res.cost0
    lines = (tmp_path / "g.evals.jsonl").read_text().splitlines()[1:]
    xs = np.array([[float.fromhex(h) for h in json.loads(ln)["x"]] for ln in lines])
    # x = lo + clip(u, 0, 1)·(hi − lo): the width, the product and the sum each round once, so a point
    # may leave the box by 3 roundings of |lo| + |hi| (the hex log is exact).  An unclipped CMA-ES sample
    # leaves it by O(σ·width)
    lo, hi = np.array(p.lower), np.array(p.upper)
    slack = roundoff(3, np.abs(lo) + np.abs(hi))
    assert np.all(xs >= lo - slack) and np.all(xs <= hi + slack)
    out = json.loads((tmp_path / "g.json").read_text())
    # bit-identical: k1_rad is np.deg2rad of the same k1_deg, and JSON floats round-trip exactly (repr)
    np.testing.assert_array_equal(np.deg2rad(out["params"]["k1_deg"]), out["params"]["k1_rad"])
    for key in ("cost", "n_evaluations", "wall_time_s", "versions", "history", "settings"):
        assert key in out
    assert out["versions"]["mujoco"]
    ck = json.loads((tmp_path / "g.checkpoint.json").read_text())
    assert ck["iteration"] == res.n_iterations and ck["best_cost"] == res.cost


def test_perching_optimiser_improves_on_no_offset(tmp_path):
    """From d = 0 (no offset: no roll, so the cost is the whole Σ φ̇_r²) a few CMA-ES generations must
    find offsets that roll the robot towards the target: at least 10 % lower cost (measured: 20 % after
    4 generations of 6).  A broken optimiser, cost or constraint leaves the start as the best point.
    The native exact batch evaluates each population at once (the serial exact evaluator where the
    plugins are not built); an early manoeuvre keeps it short (the paper's window is t0 ≈ 1.07 s)."""
    p = PerchProblem(lower=(0.2, -90, -45, -60, -60), upper=(0.25, 90, 45, 60, 60))
    x0 = [0.22, 0.0, 0.0, 0.0, 0.0]
    ev = BatchEvaluator(p, nthread=2) if native.available() else SerialEvaluator(p)
    res = optimize(p, method="cmaes", out=tmp_path / "p.json", max_iter=4, popsize=6,
                   x0=x0, evaluator=ev, progress=False, log=None)
    assert res.cost < 0.9 * res.cost0
    # the batch and the serial evaluator run the same simulation (bit-identical states); their sums of
    # ~2000 squares differ only in order: ≤ 2000 · eps relative
    rel = 2000 * np.finfo(float).eps
    assert res.cost0 == pytest.approx(p.cost(x0), rel=rel, abs=0)
    assert p.cost(res.x) == pytest.approx(res.cost, rel=rel, abs=0)


def test_bad_bounds_and_parameters_are_clear(tmp_path):
    with pytest.raises(ValueError, match="lower bounds must be below"):
        GaitProblem(lower=(0,) * 11, upper=(0,) * 11)
    with pytest.raises(ValueError, match="11 values"):
        GaitProblem(lower=(0, 1), upper=(1, 2))
    with pytest.raises(ValueError, match="finite"):
        PerchProblem(lower=(1.0, np.nan, 0, 0, 0))
    p = Bowl()
    with pytest.raises(ValueError, match="outside the bounds"):
        optimize(p, out=tmp_path / "x.json", x0=[5.0, 0, 0], evaluator=SerialEvaluator(p), progress=False)
    with pytest.raises(ValueError, match="method"):
        optimize(p, method="sgd", out=tmp_path / "x.json", evaluator=SerialEvaluator(p), progress=False)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        optimize(p, out=tmp_path / "no" / "x.json", evaluator=SerialEvaluator(p), progress=False)


_KILL_SCRIPT = r"""
import sys, time
import numpy as np
sys.path.insert(0, {tests!r})
from test_optimize import Bowl
from aerobat_mj.optimize import SerialEvaluator, optimize

class Slow(SerialEvaluator):
    def imap(self, xs):
        for x in xs:
            time.sleep(0.02)
            yield self.problem.cost(x)

p = Bowl()
optimize(p, method="cmaes", out={out!r}, max_iter=8, evaluator=Slow(p), progress=False, log=None,
         popsize=6, resume={resume})
"""


def test_resume_after_sigkill(tmp_path):
    """A run killed with SIGKILL mid-generation resumes to the uninterrupted result."""
    tests = str(Path(__file__).parent)
    p = Bowl()
    full = optimize(p, method="cmaes", out=tmp_path / "full.json", max_iter=8, evaluator=SerialEvaluator(p),
                    progress=False, log=None, popsize=6)
    out = str(tmp_path / "killed.json")
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT.format(tests=tests, out=out, resume=False)])
    log = Path(out).with_suffix(".evals.jsonl")
    deadline = time.time() + 60
    while time.time() < deadline:
        if log.exists() and len(log.read_text().splitlines()) > 20:
            break
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not Path(out).exists()
    def parses(line):
        try:
            json.loads(line)
            return True
        except json.JSONDecodeError:
            return False

    done = sum(parses(ln) for ln in log.read_text().splitlines()[1:])  # a torn last line does not count
    assert 0 < done < full.n_evaluations
    subprocess.run([sys.executable, "-c", _KILL_SCRIPT.format(tests=tests, out=out, resume=True)], check=True)
    res = json.loads(Path(out).read_text())
    assert res["x"] == full.x and res["cost"] == full.cost  # bit-identical: as in test_resume_equals_uninterrupted
    assert res["n_computed"] == full.n_computed - done


def test_resume_can_extend_a_finished_run(tmp_path):
    p = Bowl()
    kw = dict(method="cmaes", evaluator=SerialEvaluator(p), progress=False, log=None, popsize=6)
    long = optimize(p, out=tmp_path / "long.json", max_iter=8, **kw)
    optimize(p, out=tmp_path / "ext.json", max_iter=4, **kw)
    ext = optimize(p, out=tmp_path / "ext.json", max_iter=8, resume=True, **kw)
    assert ext.x == long.x and ext.n_evaluations == long.n_evaluations  # bit-identical: same seeded replay
    with pytest.raises(ValueError, match="different settings"):
        optimize(p, out=tmp_path / "ext.json", max_iter=8, resume=True, seed=2, **kw)

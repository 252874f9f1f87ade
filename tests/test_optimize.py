"""Optimisation runs: they descend, respect bounds, record everything, and resume exactly; every
argument is checked before anything is created; the committed runs in results/ still resume to their
recorded optima; the evaluators compute the problems' costs; the package has no import cycles."""

from __future__ import annotations

import ast
import json
import math
import os
import shutil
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
from aerobat_mj.batch import simulate_batch
from aerobat_mj.optimize import (
    DIVERGED_COST,
    BatchEvaluator,
    EvaluationLog,
    GaitProblem,
    PerchProblem,
    ProcessEvaluator,
    SerialEvaluator,
    optimize,
)
from aerobat_mj.optimize.driver import run_fingerprint
from aerobat_mj.optimize.optimisers import OPTIMISERS, SETTINGS, SearchSettings
from aerobat_mj.sim import simulate

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
COMMITTED_RUNS = sorted(p.name[:-len(".evals.jsonl")] for p in RESULTS.glob("*.evals.jsonl"))
needs_native = pytest.mark.skipif(not native.available(), reason="the native plugins are not built")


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


# ---------------------------------------------------------------------------
# every argument checked before anything is created; a failed start leaves nothing
# ---------------------------------------------------------------------------

@pytest.mark.parametrize(("kw", "name"), [
    ({"popsize": 1}, "popsize"), ({"popsize": 0}, "popsize"), ({"popsize": 2.5}, "popsize"),
    ({"sigma0": math.nan}, "sigma0"), ({"sigma0": -1.0}, "sigma0"), ({"sigma0": 0.0}, "sigma0"),
    ({"sigma0": 1.5}, "sigma0"), ({"seed": -5}, "seed"), ({"seed": 0}, "seed"), ({"seed": 2**32}, "seed"),
    ({"workers": -2}, "workers"), ({"workers": 0}, "workers"), ({"max_iter": 0}, "max_iter"),
    ({"max_iter": True}, "max_iter"), ({"fd_step": 0.0}, "fd_step"), ({"fd_step": 0.6}, "fd_step"),
    ({"fd_step": math.inf}, "fd_step"), ({"method": "sgd"}, "method"),
])
def test_bad_search_settings_are_refused_before_anything_is_created(tmp_path, kw, name):
    p = Bowl()
    with pytest.raises(ValueError, match=rf"^{name} must be .*got {kw[name]!r}") as info:
        optimize(p, out=tmp_path / "x.json", evaluator=SerialEvaluator(p), progress=False, log=None, **kw)
    assert len(str(info.value).splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_search_settings_admit_their_ends_and_nothing_beyond():
    """Each setting's ends: an admitted end is admitted, and the next representable value beyond it is not
    (so the messages' ranges are the checks' ranges); every default is admitted."""
    for st in SETTINGS.values():
        step = 1 if st.kind is int else None
        beyond_low = st.low - 1 if step else np.nextafter(st.low, -np.inf)
        assert st.admits(st.low) != st.low_open and not st.admits(beyond_low)
        if st.high is not None:
            beyond_high = st.high + 1 if step else np.nextafter(st.high, np.inf)
            assert st.admits(st.high) and not st.admits(beyond_high)
        assert st.check(st.default) == st.default
    assert SETTINGS["popsize"].check(None) is None and SETTINGS["seed"].check(np.int64(7)) == 7


def test_the_run_record_keeps_the_fingerprint_of_existing_logs(monkeypatch):
    """SearchSettings has one field per setting; the record holds every always-recorded one in the order of
    the committed logs, and a setting added later only where it leaves its default (so adding one cannot
    change the fingerprint, hence the resume, of any existing log)."""
    import dataclasses

    assert [f.name for f in dataclasses.fields(SearchSettings)] == ["method", *SETTINGS]
    assert list(SearchSettings().record()) == ["max_iter", "sigma0", "popsize", "seed", "fd_step"]
    monkeypatch.setitem(SETTINGS, "fd_step", dataclasses.replace(SETTINGS["fd_step"], always_recorded=False))
    assert "fd_step" not in SearchSettings().record()
    assert SearchSettings(fd_step=0.01).record()["fd_step"] == 0.01


def test_evaluator_constructors_name_the_bad_argument():
    p = GaitProblem(duration=0.01)
    for make, name in ((lambda: ProcessEvaluator(p, 0), "workers"), (lambda: ProcessEvaluator(p, -2), "workers"),
                       (lambda: BatchEvaluator(p, nthread=0), "nthread"),
                       (lambda: BatchEvaluator(p, timestep=math.nan), "timestep"),
                       (lambda: BatchEvaluator(p, constraint="servo"), "constraint")):
        with pytest.raises(ValueError, match=rf"^{name} must"):
            make()


class _FailsAtStart(SerialEvaluator):
    def imap(self, xs):
        raise RuntimeError("the evaluator cannot run")
        yield  # pragma: no cover - a generator that fails on its first item


def test_a_failed_start_leaves_nothing_and_the_rerun_needs_no_resume(tmp_path):
    p = Bowl()
    kw = dict(method="cmaes", max_iter=2, popsize=4, progress=False, log=None)
    with pytest.raises(RuntimeError, match="cannot run"):
        optimize(p, out=tmp_path / "r.json", evaluator=_FailsAtStart(p), **kw)
    assert list(tmp_path.iterdir()) == []  # no log that would block the rerun, no checkpoint, no temp file
    res = optimize(p, out=tmp_path / "r.json", evaluator=SerialEvaluator(p), **kw)
    assert res.n_computed == res.n_evaluations and (tmp_path / "r.evals.jsonl").exists()


def test_a_failure_after_some_evaluations_keeps_them_for_resume(tmp_path):
    p = Bowl()
    kw = dict(method="cmaes", max_iter=3, popsize=4, progress=False, log=None)
    full = optimize(p, out=tmp_path / "full.json", evaluator=SerialEvaluator(p), **kw)
    with pytest.raises(KeyboardInterrupt):
        optimize(p, out=tmp_path / "cut.json", evaluator=Interrupting(p, 6), **kw)
    assert (tmp_path / "cut.evals.jsonl").read_text().count("\n") == 1 + 6
    # a failure of a resumed run that logs nothing new keeps the log (it was not this run's to remove)
    with pytest.raises(KeyboardInterrupt):
        optimize(p, out=tmp_path / "cut.json", evaluator=Interrupting(p, 0), resume=True, **kw)
    assert (tmp_path / "cut.evals.jsonl").read_text().count("\n") == 1 + 6
    res = optimize(p, out=tmp_path / "cut.json", evaluator=SerialEvaluator(p), resume=True, **kw)
    assert res.x == full.x and res.n_computed == full.n_computed - 6


# ---------------------------------------------------------------------------
# the committed runs of results/
# ---------------------------------------------------------------------------

def _committed(name: str) -> tuple[dict, object]:
    """(result JSON, problem rebuilt from its settings) of a committed run."""
    res = json.loads((RESULTS / f"{name}.json").read_text())
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in res["settings"]["problem"].items()}
    problem = GaitProblem(**fields) if fields["kind"] == "gait" else PerchProblem(**fields)
    return res, problem


class _Replay:
    """An evaluator that must never be asked for a cost (every point is in the log); ``describe`` as given."""

    def __init__(self, described: dict | None) -> None:
        if described is not None:
            self.describe = lambda: described

    def __call__(self, xs):
        raise AssertionError(f"the replay asked for {len(xs)} new evaluations")


CMAES_PATH_NOT_REPRODUCED_HERE = {"gait_cmaes_native", "gait_cmaes_pd_native", "perch_cmaes_native"}
"""Committed runs whose CMA-ES path this machine does not retrace bit for bit from their own logs: from
generation 2 on, cma asks for points ≈ 1e-12 relative (1e-10 deg) away from the logged ones, the same with
the pre-package optimize.py (main 868a5cc), while the other runs (made earlier) replay exactly here and
cma's arithmetic is unaffected by an in-process native batch.  So these three were made where numpy/cma
round differently (another host or library build); rerunning them here would regenerate them."""


@pytest.mark.parametrize("name", COMMITTED_RUNS)
def test_committed_runs_resume_to_their_recorded_optimum_bit_for_bit(tmp_path, name):
    """Resuming a committed run (on a copy of its log) recomputes nothing and returns the committed
    optimum exactly: its settings still hash to the fingerprint of the settings in the log's header
    (which the driver recomputes: the oldest log, gait_cmaes_exact, stores a fingerprint made by an
    earlier rule that also hashed max_iter), and the optimiser, replayed against the logged costs
    (exact hex), makes the same operations as when it ran.  For CMAES_PATH_NOT_REPRODUCED_HERE the
    first generation (sampled from the seed alone) is replayed instead."""
    res, problem = _committed(name)
    s = res["settings"]
    head = json.loads((RESULTS / f"{name}.evals.jsonl").read_text().split("\n", 1)[0])
    assert run_fingerprint(s) == run_fingerprint(head["settings"])
    if "evaluator" in s:  # today's evaluator of that kind still describes itself the same way
        ev = BatchEvaluator(problem, constraint=s["evaluator"]["constraint"])
        assert ev.describe() == s["evaluator"]
    shutil.copy(RESULTS / f"{name}.evals.jsonl", tmp_path / "run.evals.jsonl")
    whole = name not in CMAES_PATH_NOT_REPRODUCED_HERE
    again = optimize(problem, method=s["method"], out=tmp_path / "run.json", resume=True,
                     max_iter=s["max_iter"] if whole else 1, evaluator=_Replay(s.get("evaluator")), x0=s["x0"],
                     sigma0=s["sigma0"], popsize=s["popsize"], seed=s["seed"], fd_step=s["fd_step"],
                     progress=False, log=None)
    assert again.n_computed == 0
    if whole:
        assert again.x == res["x"] and again.cost == res["cost"] and again.n_evaluations == res["n_evaluations"]
    else:
        assert again.history[0] == res["history"][0]
    assert (tmp_path / "run.evals.jsonl").read_bytes() == (RESULTS / f"{name}.evals.jsonl").read_bytes()


def _logged(name: str, n: int) -> list[tuple[np.ndarray, float]]:
    lines = (RESULTS / f"{name}.evals.jsonl").read_text().splitlines()[1:1 + n]
    recs = [json.loads(ln) for ln in lines]
    return [(np.array([float.fromhex(h) for h in r["x"]]), r["cost"]) for r in recs]


COMMITTED_COST_REL = 1e-6
"""How closely today's evaluators must reproduce costs logged by the committed runs.  The logs were
written by earlier versions of the engine whose arithmetic differed by round-off (e.g. another, equivalent
λ solve).  Such a change perturbs each of the n = 1e4–2e4 steps of a 2-s flight by O(eps), and the stable,
non-chaotic flight carries it to the cost with a gain κ: ≈ n·eps·κ = 4e-12·κ, so 1e-6 allows κ up to 2e5.
Any change of what is simulated (step, integrator, constraint, aero reading, wind, duration, servo law)
changes these costs by 1e-3 relative or more (docs/BATCH.md: the PD step alone moves them by percent)."""


@needs_native
@pytest.mark.parametrize(("name", "constraint"), [("gait_cmaes_pd_native", "pd"), ("gait_cmaes_native", "exact"),
                                                  ("perch_cmaes_native", "exact")])
def test_batch_evaluator_reproduces_the_committed_batch_runs(name, constraint):
    """The batch evaluator as `aerobat optimize --evaluator batch [--batch-constraint pd]` builds it
    recomputes the first logged costs of the committed runs (results/gait_cmaes_pd_native.json: the
    native servo law at 0.1 ms)."""
    res, problem = _committed(name)
    assert res["settings"]["evaluator"]["constraint"] == constraint
    recs = _logged(name, 3)
    got = BatchEvaluator(problem, constraint=constraint)([x for x, _ in recs])
    np.testing.assert_allclose(got, [c for _, c in recs], rtol=COMMITTED_COST_REL, atol=0)


def test_serial_cost_reproduces_the_committed_exact_run():
    _, problem = _committed("gait_cmaes_exact")
    ((x, cost),) = _logged("gait_cmaes_exact", 1)
    assert problem.cost(x) == pytest.approx(cost, rel=COMMITTED_COST_REL, abs=0)


# ---------------------------------------------------------------------------
# the batch evaluator's semantics
# ---------------------------------------------------------------------------

@needs_native
def test_batch_evaluator_matches_problem_semantics(tmp_path, monkeypatch):
    """PD mode on the native servo law.  Each member is the batch-of-one run simulate() makes, so the
    states are bit-identical; the costs are sums over n samples formed in another order: n·eps relative.
    A diverging member costs DIVERGED_COST; the others are unaffected."""
    monkeypatch.chdir(tmp_path)  # the diverging member's MuJoCo warnings go to ./MUJOCO_LOG.TXT
    gp = GaitProblem(duration=0.05)
    ev = BatchEvaluator(gp, timestep=2e-4, constraint="pd")
    xs = [gp.x0, gp.x0 * 1.02, gp.x0 * 200.0]
    c = ev(xs)
    assert c[2] == DIVERGED_COST and list(ev.last_result.failed) == [2]
    for x, ci in zip(xs[:2], c[:2], strict=True):
        tr = simulate(gp.gait(x), 0.05, constraint="pd", timestep=2e-4)
        assert ci == pytest.approx(tr.gait_cost(), rel=len(tr) * np.finfo(float).eps, abs=0)
    assert ev([]).shape == (0,)
    fine = BatchEvaluator(gp, constraint="pd")  # 0.1 ms, costs rescaled to the problem's 0.2-ms sampling
    assert fine.timestep == 1e-4
    ref = simulate_batch([gp.gait(gp.x0)], 0.05, timestep=1e-4, returns="costs", constraint="pd").costs[0]
    # bit-identical: the same run, and the rescale 1e-4/2e-4 is exactly 0.5 (fl(2e-4) = 2·fl(1e-4))
    assert fine([gp.x0])[0] == ref * 0.5

    pp = PerchProblem(lower=(0.02, -90, -45, -60, -60), upper=(0.04, 90, 45, 60, 60), T=0.02)
    xs = [np.array([0.02, -40.0, 0.0, 0.0, -10.0]), np.array([0.035, 20.0, 5.0, -5.0, 3.0])]
    c = BatchEvaluator(pp, timestep=2e-4, constraint="pd")(xs)
    for x, ci in zip(xs, c, strict=True):
        tr = simulate(pp.gait(x), pp.duration_for(x), constraint="pd", timestep=2e-4)
        assert ci == pytest.approx(pp.cost_of(tr, x[0]), rel=len(tr) * np.finfo(float).eps, abs=0)
    with pytest.raises(ValueError, match="GaitProblem"):
        BatchEvaluator(object())


# ---------------------------------------------------------------------------
# structure: the registry, no import cycles
# ---------------------------------------------------------------------------

def test_a_registered_optimiser_runs_through_the_driver(tmp_path, monkeypatch):
    """The registry is the one place an optimiser is named: an adaptor added to it runs through
    optimize(), with the log, the checkpoint and resume, and nothing else changes."""
    def grid(search, u0, s):  # 3 iterations of a coarse grid search along the first axis
        for k in range(min(3, s.max_iter)):
            search.evaluate([np.r_[t, u0[1:]] for t in np.linspace(0, 1, 5) + 0.01 * k])
            search.end_iteration()

    from aerobat_mj.optimize.optimisers import Optimiser

    monkeypatch.setitem(OPTIMISERS, "grid", Optimiser("grid", "a test grid search", grid))
    p = Bowl()
    res = optimize(p, method="grid", out=tmp_path / "g.json", max_iter=3, evaluator=SerialEvaluator(p),
                   progress=False, log=None)
    assert res.method == "grid" and res.n_iterations == 3 and res.n_evaluations == 1 + 15
    again = optimize(p, method="grid", out=tmp_path / "g.json", max_iter=3, evaluator=_Replay(None), resume=True,
                     progress=False, log=None)
    assert again.x == res.x and again.n_computed == 0


def _package_imports() -> dict[str, set[str]]:
    """module → package modules it imports, anywhere in its source (function-local imports included); a
    name taken from a lazy package (``_EXPORTS``) counts as an import of the submodule that defines it."""
    pkg = ROOT / "aerobat_mj"
    files = {".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): f
             for f in pkg.rglob("*.py")}
    exports: dict[str, dict[str, str]] = {}
    for mod, f in files.items():
        for node in ast.parse(f.read_text()).body:
            if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "_EXPORTS" for t in node.targets):
                exports[mod] = {k: f"{mod}.{v}" for k, v in ast.literal_eval(node.value).items()}
    graph: dict[str, set[str]] = {m: set() for m in files}
    for mod, f in files.items():
        here = mod if f.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = here.split(".")[:len(here.split(".")) - node.level + 1]
                    base = ".".join(up + ([node.module] if node.module else []))
                for a in node.names:
                    target = exports.get(base, {}).get(a.name) or (f"{base}.{a.name}" if f"{base}.{a.name}" in files
                                                                   else base)
                    graph[mod].add(target)
            elif isinstance(node, ast.Import):
                graph[mod].update(a.name for a in node.names)
        graph[mod] = {t for t in graph[mod] if t in files and t != mod}
    return graph


def test_no_import_cycles_and_studies_use_only_the_journal():
    graph = _package_imports()
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for t in sorted(graph[m]):
            assert state.get(t) != 1, f"import cycle: {' -> '.join(path[path.index(t):] + [t])}"
            if t not in state:
                visit(t, path + [t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    from_studies = {t for t in graph["aerobat_mj.studies"] if t.startswith("aerobat_mj.optimize")}
    assert from_studies == {"aerobat_mj.optimize.journal"}
    light = ("aerobat_mj.optimize.journal", "aerobat_mj.optimize.optimisers", "aerobat_mj.optimize.interrupt",
             "aerobat_mj.executors")
    for m in light:  # the modules the CLI's parser and the studies load import nothing of the engine
        assert graph[m] <= {"aerobat_mj._atomic", "aerobat_mj.optimize"}, (m, graph[m])

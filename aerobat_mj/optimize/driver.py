"""The driver: :func:`optimize` runs a registered optimiser on a problem through an evaluator, with the
evaluation log, the checkpoint and the result file.

Every evaluation is appended to the evaluation log (``<out>.evals.jsonl``, a
:class:`~aerobat_mj.optimize.journal.Journal`) as soon as it finishes, so a run killed at any
point, even by SIGKILL, resumes with ``resume=True`` by replaying the deterministic optimiser
against the log: no logged evaluation is repeated, and the result equals an uninterrupted run
bit for bit (the optimiser receives the same costs, exact through their hex record, and performs
the same operations).  The log's header holds the run's settings and their fingerprint; a
resume with other settings (anything but ``max_iter``) is refused.  A checkpoint JSON (best so
far) is written atomically every iteration, and the result JSON at the end.

Every argument is checked before anything is created or started; a start that fails anyway
(e.g. the evaluator cannot run) removes the log it created, so the same command can be rerun.
Signals: :mod:`aerobat_mj.optimize.interrupt`.  Units: those of the problem.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from tqdm import tqdm

from .. import __version__
from .._atomic import atomic_output, json_default
from ..executors import check_workers
from .evaluators import ProcessEvaluator
from .interrupt import InterruptGuard, OptimizationInterrupted, critical_section
from .journal import Journal
from .optimisers import SETTINGS, SearchSettings
from .problems import DIVERGED_COST

__all__ = ["optimize", "OptimizationResult", "EvaluationLog", "evaluation_log_path", "checkpoint_path",
           "check_output", "run_fingerprint"]


def evaluation_log_path(out: str | os.PathLike) -> Path:
    """The evaluation log that belongs to the result file ``out``: ``out`` with suffix ``.evals.jsonl``."""
    return Path(out).with_suffix(".evals.jsonl")


def checkpoint_path(out: str | os.PathLike) -> Path:
    """The checkpoint that belongs to the result file ``out``: ``out`` with suffix ``.checkpoint.json``."""
    return Path(out).with_suffix(".checkpoint.json")


def check_output(out: str | os.PathLike) -> Path:
    """``out`` as a Path, if the result, its log and its checkpoint can be written next to it.

    Raises:
        FileNotFoundError: the directory does not exist.
        PermissionError: the directory is not writable (e.g. a read-only mount).
        IsADirectoryError: ``out`` is a directory.
    """
    out = Path(out)
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"output directory {parent} does not exist; create it first (mkdir -p {parent})")
    if out.is_dir():
        raise IsADirectoryError(f"{out} is a directory; give a result file name such as {out / 'run.json'}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PermissionError(f"cannot write {out}: its directory {parent} is not writable; choose another --out")
    return out


def run_fingerprint(settings: dict) -> str:
    """Hash of the settings that shape the search path (the iteration limit does not).

    ``settings`` as stored in a log header (JSON types); the hash of the committed logs in
    ``results/`` is this function of their headers' settings, so it must never change.
    """
    core = {k: v for k, v in settings.items() if k != "max_iter"}
    return hashlib.sha256(json.dumps(core, sort_keys=True).encode()).hexdigest()[:16]


def _x_key(x: np.ndarray) -> str:
    """The cache key of a point: its float64 bytes (exact)."""
    return np.ascontiguousarray(x, dtype=np.float64).tobytes().hex()


def _record_key(rec: dict) -> str:
    """Key of a log record ``{"x": [hex, ...], "cost": c}`` (raises for anything else)."""
    float(rec["cost"])
    return _x_key(np.array([float.fromhex(h) for h in rec["x"]], dtype=np.float64))


class EvaluationLog:
    """The optimiser's journal (``<out>.evals.jsonl``): every evaluation, the resume mechanism.

    Line 1 is the header ``{"fingerprint": ..., "settings": {...}}``; each further line is
    ``{"x": [...], "cost": c}`` with x as exact float64 hex strings.  The file rules (atomic
    header, one write and fsync per record, the torn-line rule) are
    :class:`~aerobat_mj.optimize.journal.Journal`'s: a torn last line is cut off on opening
    (``n_dropped`` is then 1) and that point evaluated again; a damaged line is refused.

    ``resume=True`` with no log at ``path`` starts a new log (``resumed`` is then False).

    Raises:
        FileExistsError: the log exists and ``resume`` is False.
        ValueError: the log is not an evaluation log, is damaged, or has other settings.
    """

    WHAT = "an aerobat evaluation log"

    def __init__(self, path: str | os.PathLike, settings: dict, *, resume: bool) -> None:
        self.path = Path(path)
        self.settings = json.loads(json.dumps(settings, sort_keys=True, default=str))
        self.fingerprint = run_fingerprint(self.settings)
        self._journal = Journal(self.path, {"fingerprint": self.fingerprint, "settings": self.settings},
                                key=_record_key, check_header=self._check_header, resume=resume, what=self.WHAT)
        self.resumed = not self._journal.created
        self.n_dropped = int(self._journal.torn)
        self.cache: dict[str, float] = {k: float(r["cost"]) for k, r in self._journal.records.items()}

    def _check_header(self, head: dict) -> None:
        if isinstance(head.get("settings"), dict):
            theirs = run_fingerprint(head["settings"])
        elif "fingerprint" in head:
            theirs = head["fingerprint"]
        else:
            raise ValueError(f"{self.path} is not {self.WHAT} (no settings in its header); choose a new --out, "
                             f"or delete it to start over")
        if theirs != self.fingerprint:
            raise ValueError(
                f"{self.path} was written by a run with different settings (fingerprint "
                f"{theirs} vs {self.fingerprint}); resume with the same problem and optimiser "
                f"(only --max-iter may change), or choose a new --out")

    def evaluate(self, xs: Sequence[np.ndarray], evaluator: Callable) -> tuple[np.ndarray, int]:
        """Costs of ``xs``: cached ones from the log, the rest computed and logged.

        An evaluator with ``imap_unordered(xs)`` (``(index, cost)`` as each finishes) or
        ``imap(xs)`` (costs in order) has each result logged as it arrives, so an interruption
        loses nothing already computed.  A non-finite cost is recorded as
        :data:`~aerobat_mj.optimize.DIVERGED_COST`.

        Returns:
            (costs, number newly computed).
        """
        xs = [np.asarray(x, dtype=np.float64) for x in xs]
        costs = np.empty(len(xs))
        todo = []
        for i, x in enumerate(xs):
            k = _x_key(x)
            if k in self.cache:
                costs[i] = self.cache[k]
            else:
                todo.append(i)
        if not todo:
            return costs, 0
        pts = [xs[i] for i in todo]
        if hasattr(evaluator, "imap_unordered"):
            stream = evaluator.imap_unordered(pts)
        elif hasattr(evaluator, "imap"):
            stream = enumerate(evaluator.imap(pts))
        else:
            stream = enumerate(np.asarray(evaluator(pts), float))
        n = 0
        for j, c in stream:
            i = todo[j]
            c = float(c) if math.isfinite(c) else DIVERGED_COST
            with critical_section():  # a signal here waits until the result is in the cache and the log
                costs[i] = c
                self.cache[_x_key(xs[i])] = c
                self._journal.append({"x": [v.hex() for v in xs[i].tolist()], "cost": c})
            n += 1
        if n != len(todo):
            raise RuntimeError(f"the evaluator returned {n} costs for {len(todo)} points")
        return costs, len(todo)

    def close(self) -> None:
        self._journal.close()

    def remove_if_empty(self) -> bool:
        """Close; delete the log if this object created it and logged nothing (a failed start)."""
        return self._journal.remove_if_empty()


@dataclass
class OptimizationResult:
    """The outcome of :func:`optimize` (also written as JSON)."""

    problem: str
    method: str
    x: list
    cost: float
    x0: list
    cost0: float
    n_evaluations: int
    n_computed: int
    n_iterations: int
    wall_time_s: float
    history: list = field(default_factory=list)
    params: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    versions: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return asdict(self)


def _versions() -> dict:
    import scipy  # lazy: only its version string is needed here; pool workers never load it

    return {"aerobat_mj": __version__, "mujoco": mujoco.__version__, "numpy": np.__version__,
            "scipy": scipy.__version__}


def _write_json(path: Path, obj: dict) -> None:
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1, default=json_default) + "\n")


# --------------------------------------------------------------------------
# one run
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class RunPlan:
    """Everything one checked run needs (what :func:`optimize` hands to the loop).

    Attributes:
        problem: the problem.
        search: the optimiser and its settings.
        out: the result JSON (its log and checkpoint go next to it).
        settings: the run's recorded settings (the log header's; the fingerprint's input).
        lo, hi, start: the bounds and the start, in the problem's units.
        progress: show a progress bar.
        log: called with one line per iteration (None: silent).
    """

    problem: Any
    search: SearchSettings
    out: Path
    settings: dict
    lo: np.ndarray
    hi: np.ndarray
    start: np.ndarray
    progress: bool = True
    log: Callable[[str], None] | None = print


class _Search:
    """The state of one run, as the optimisers see it (:class:`~aerobat_mj.optimize.optimisers.Search`):
    points of the unit cube in, logged costs out; the best point, the history and the checkpoint."""

    def __init__(self, plan: RunPlan, evlog: EvaluationLog, evaluator: Callable) -> None:
        self.plan, self.evlog, self.evaluator = plan, evlog, evaluator
        self.width = plan.hi - plan.lo
        self.u0 = (plan.start - plan.lo) / self.width
        self.n_evals = self.n_computed = self.n_iter = 0
        self.history: list = []
        self.best_x, self.best_cost = plan.start.copy(), math.inf
        label = f"{plan.problem.kind} {plan.search.method}"
        self.bar = tqdm(desc=label, unit="eval") if plan.progress else None

    def evaluate(self, us: Sequence[np.ndarray]) -> np.ndarray:
        lo = self.plan.lo
        xs = [lo + np.clip(np.asarray(u, float), 0.0, 1.0) * self.width for u in us]
        c, k = self.evlog.evaluate(xs, self.evaluator)
        self.n_evals += len(xs)
        self.n_computed += k
        for x, ci in zip(xs, c, strict=True):
            if ci < self.best_cost:
                self.best_x, self.best_cost = x.copy(), float(ci)
        if self.bar is not None:
            self.bar.update(len(xs))
            self.bar.set_postfix(best=f"{self.best_cost:.4g}")
        return c

    def end_iteration(self) -> None:
        p = self.plan
        self.n_iter += 1
        self.history.append({"iteration": self.n_iter, "best_cost": self.best_cost, "n_evaluations": self.n_evals})
        _write_json(checkpoint_path(p.out), {
            "iteration": self.n_iter, "best_cost": self.best_cost, "best_x": self.best_x.tolist(),
            "n_evaluations": self.n_evals, "settings": p.settings})
        if p.log is not None:
            msg = (f"[{p.problem.kind} {p.search.method}] iter {self.n_iter:3d}  best {self.best_cost:.6g}  "
                   f"evals {self.n_evals} ({self.n_computed} computed)")
            if p.log is print and self.bar is not None:
                self.bar.write(msg)
            else:
                p.log(msg)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def result(self, cost0: float, wall_s: float) -> OptimizationResult:
        p = self.plan
        return OptimizationResult(
            problem=p.problem.kind, method=p.search.method, x=self.best_x.tolist(), cost=self.best_cost,
            x0=p.start.tolist(), cost0=cost0, n_evaluations=self.n_evals, n_computed=self.n_computed,
            n_iterations=self.n_iter, wall_time_s=wall_s, history=self.history,
            params={**p.problem.to_result(self.best_x), "names": p.problem.names},
            settings=p.settings, versions=_versions())


def _run(plan: RunPlan, held: dict) -> OptimizationResult:
    """The loop of :func:`optimize`, inside its interrupt guard.

    On success it closes the log and the pool it was given to own (``held["pool"]``) and writes the
    result; on failure the caller releases what ``held`` records.
    """
    search = _Search(plan, held["log"], held["evaluator"])
    wall0 = time.perf_counter()
    try:
        cost0 = float(search.evaluate([search.u0])[0])
        plan.search.optimiser.run(search, search.u0, plan.search)
    finally:
        search.close()
    held["log"].close()
    if "pool" in held:
        held.pop("pool").close()
    result = search.result(cost0, time.perf_counter() - wall0)
    _write_json(plan.out, result.to_json())
    return result


# --------------------------------------------------------------------------
# the entry point
# --------------------------------------------------------------------------

def _problem_settings(problem) -> dict:
    try:
        return asdict(problem)
    except TypeError:
        return {"repr": repr(problem)}


def _check_start(problem, x0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lo, hi, start) of ``problem`` and ``x0`` (default ``problem.x0``), the start inside the bounds."""
    lo, hi = np.asarray(problem.lower, float), np.asarray(problem.upper, float)
    n = lo.size
    start = np.asarray(problem.x0 if x0 is None else x0, float)
    if start.shape != (n,) or not np.all(np.isfinite(start)):
        raise ValueError(f"x0 must be {n} finite values, got {start.tolist()}")
    outside = np.flatnonzero((start < lo) | (start > hi))
    if outside.size:
        raise ValueError(f"x0 entries {[problem.names[i] for i in outside]} lie outside the bounds")
    return lo, hi, start


def _plan(problem, search: SearchSettings, out, x0, evaluator, progress: bool, log) -> RunPlan:
    """Check everything a run needs (nothing is created) and record its settings."""
    lo, hi, start = _check_start(problem, x0)
    out = check_output(out)
    rest = search.record()
    settings = {"problem": _problem_settings(problem), "method": search.method, "max_iter": rest.pop("max_iter"),
                "x0": start.tolist(), **rest}  # this order and these keys: the fingerprint of existing logs
    described = getattr(evaluator, "describe", None)
    if callable(described):  # an evaluator whose costs differ from the exact pool's (the batch)
        settings["evaluator"] = described()
    return RunPlan(problem, search, out, settings, lo, hi, start, progress, log)


def _release(held: dict) -> tuple[Path | None, int]:
    """Release what a failed run holds: kill the pool, close the log (removed if it logged nothing).

    Returns:
        (the log, evaluations in it), or (None, 0) if there is no log left.
    """
    if "pool" in held:
        held.pop("pool").terminate()  # do not wait on busy workers
    evlog = held.get("log")
    if evlog is None or evlog.remove_if_empty():
        return None, 0
    return evlog.path, len(evlog.cache)


def optimize(problem, *, method: str = "cmaes", out: str | os.PathLike, resume: bool = False,
             max_iter: int = SETTINGS["max_iter"].default, evaluator: Callable | None = None,
             workers: int | None = None, x0=None, sigma0: float = SETTINGS["sigma0"].default,
             popsize: int | None = SETTINGS["popsize"].default, seed: int = SETTINGS["seed"].default,
             fd_step: float = SETTINGS["fd_step"].default, progress: bool = True,
             log: Callable[[str], None] | None = print, **more_settings) -> OptimizationResult:
    """Run an optimisation and write ``out`` (result JSON) plus ``out``.evals.jsonl and .checkpoint.json.

    Args:
        problem: :class:`~aerobat_mj.optimize.GaitProblem` or :class:`~aerobat_mj.optimize.PerchProblem`
            (or any object with ``lower``, ``upper``, ``x0``, ``cost(x)``, ``to_result(x)``, ``names``,
            ``kind``).
        method: a name in :data:`aerobat_mj.optimize.optimisers.OPTIMISERS`: ``"cmaes"``
            (derivative-free, the ``cma`` package) or ``"trust-constr"`` (scipy's
            interior-point/trust-region method, as the paper's interior point; forward-difference
            gradients evaluated as one batch).
        out: result JSON path; its folder must exist and be writable.
        resume: continue the run recorded in ``out``.evals.jsonl (only ``max_iter`` may differ, to
            extend or cut short a run); with no log there, a new run starts (the command line
            refuses that case instead).
        max_iter: optimiser iterations, ≥ 1 (CMA-ES generations / trust-constr iterations; default 40).
        evaluator: maps a list of parameter vectors to costs (default: a
            :class:`~aerobat_mj.optimize.ProcessEvaluator` over ``problem.cost``).
        workers: processes of the default pool, ≥ 1 (default: all CPUs).
        x0: start (default: the paper's values clipped into the bounds).
        sigma0: CMA-ES step size, a fraction of each bound's width, in (0, 1].
        popsize: CMA-ES population, ≥ 2 (default: the library's 4 + 3 ln n).
        seed: CMA-ES seed, 1 … 2³² − 1 (runs are deterministic given it).
        fd_step: finite-difference step, a fraction of each bound's width, in (0, 0.5].
        progress: show a progress bar.
        log: called with one line per iteration (None: silent).
        more_settings: any further setting registered in
            :data:`aerobat_mj.optimize.optimisers.SETTINGS` (for an optimiser added there).

    Raises:
        ValueError: a bad argument (named, with its range), before anything is created.
        OptimizationInterrupted: SIGINT or SIGTERM arrived (handled only when called from the main
            thread); the log holds every finished evaluation, the workers are stopped, and
            ``resume=True`` continues.
        FileExistsError: the log exists and ``resume`` is False.
    """
    search = SearchSettings(method=method, max_iter=max_iter, sigma0=sigma0, popsize=popsize, seed=seed,
                            fd_step=fd_step, **more_settings)
    workers = check_workers(workers)
    plan = _plan(problem, search, out, x0, evaluator, progress, log)
    held: dict = {}  # what to release if the run fails: "log", and "pool" if we made one
    with InterruptGuard() as guard:
        try:
            held["log"] = EvaluationLog(evaluation_log_path(plan.out), plan.settings, resume=resume)
            if evaluator is None:
                evaluator = held["pool"] = ProcessEvaluator(problem, workers)
            held["evaluator"] = evaluator
            return _run(plan, held)
        except BaseException as exc:
            guard.hold()  # from here on signals are only recorded: the shutdown below must finish
            where = _release(held)
            if isinstance(exc, OptimizationInterrupted):
                exc.log_path, exc.n_logged = where
                raise
            if guard.signum is None:
                raise
            # e.g. the pool broke because the same signal also reached its workers
            raise OptimizationInterrupted(guard.signum, *where) from exc

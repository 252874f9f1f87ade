"""Evaluators: the costs of many parameter vectors of a problem, computed in this process, on a
process pool, as one native batch, or on Ray.

The protocol :func:`aerobat_mj.optimize.optimize` relies on: ``evaluator(xs) -> (len(xs),)`` costs;
optionally ``imap(xs)`` (costs in order, each as soon as it is known) or ``imap_unordered(xs)``
(``(index, cost)`` pairs as they finish), so the driver logs every cost as it arrives;
``close()``; ``terminate()`` for a pool to stop without waiting; and ``describe()`` where the
costs are not the problem's own ``cost(x)`` (it becomes part of the run's settings, so a resume
with another kind of evaluator is refused).

=================  ==============================  ===========================================
evaluator          runs                            costs
=================  ==============================  ===========================================
SerialEvaluator    ``problem.cost`` in turn        the problem's own
ProcessEvaluator   ``problem.cost`` on a pool      the problem's own
BatchEvaluator     one ``simulate_batch`` a call   exact: the serial costs up to summation order;
                                                   pd: the servos' approximation (``describe()``)
RayEvaluator       chunks as Ray tasks             the problem's own, or the exact batch's
=================  ==============================  ===========================================

Pools and Ray come from :mod:`aerobat_mj.executors`.  Units: s.
"""

from __future__ import annotations

import contextlib
import math
import numbers
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED
from concurrent.futures import wait as _wait_futures
from concurrent.futures.process import BrokenProcessPool

import numpy as np

from .. import native
from ..batch import BatchResult, roll_rate_cost, simulate_batch
from ..engine import DEFAULT_PD_TIMESTEP, DEFAULT_TIMESTEP
from ..executors import (
    KILL_WAIT_S,
    check_ray_address,
    check_workers,
    chunks,
    kill_pool,
    process_pool,
    ray_session,
)
from .interrupt import critical_section
from .problems import DIVERGED_COST

__all__ = ["SerialEvaluator", "ProcessEvaluator", "BatchEvaluator", "RayEvaluator", "BATCH_CONSTRAINTS"]

BATCH_CONSTRAINTS = ("exact", "pd")
"""The constraints a :class:`BatchEvaluator` runs: the native exact λ, or the gait plugin's servo law."""


class SerialEvaluator:
    """Evaluate parameter sets one after another in this process (``problem.cost``)."""

    def __init__(self, problem) -> None:
        self.problem = problem

    def __call__(self, xs: Sequence[np.ndarray]) -> np.ndarray:
        return np.array(list(self.imap(xs)))

    def imap(self, xs: Sequence[np.ndarray]) -> Iterator[float]:
        for x in xs:
            yield self.problem.cost(x)

    def close(self) -> None:
        pass


def _cost_worker(args):
    problem, x = args
    return problem.cost(x)


class ProcessEvaluator:
    """Evaluate parameter sets on a pool of worker processes (each runs ``problem.cost``, one simulation).

    Workers ignore SIGINT (:func:`aerobat_mj.executors.worker_init`).  :meth:`close` waits for
    running evaluations; :meth:`terminate` (used on interrupts and errors) does not: it cancels
    what is pending and kills the workers (:func:`aerobat_mj.executors.kill_pool`).

    Args:
        problem: a problem (pickled to the workers with every task).
        workers: processes, ≥ 1 (default: all CPUs).

    Raises:
        ValueError: ``workers`` is not None or a whole number ≥ 1.
    """

    KILL_WAIT_S = KILL_WAIT_S
    """Longest wait for killed workers and the pool's manager thread to finish, s."""

    def __init__(self, problem, workers: int | None = None) -> None:
        workers = check_workers(workers)
        self.problem = problem
        self.workers = workers or os.cpu_count() or 1
        self._pool = process_pool(self.workers)

    def __call__(self, xs: Sequence[np.ndarray]) -> np.ndarray:
        return np.array(list(self.imap(xs)))

    def _submit(self, xs: Sequence[np.ndarray]) -> list:
        if self._pool is None:
            raise RuntimeError("this ProcessEvaluator was closed; make a new one")
        # no signal may land inside the executor's bookkeeping (e.g. between a fork and
        # the record of the new worker): defer it to the end of the submissions
        with critical_section():
            return [self._pool.submit(_cost_worker, (self.problem, np.asarray(x))) for x in xs]

    def imap(self, xs: Sequence[np.ndarray]) -> Iterator[float]:
        """Costs in order, each yielded as soon as it (and those before it) are done."""
        futs = self._submit(xs)
        try:
            for f in futs:
                yield self._result(f)
        finally:
            for f in futs:
                f.cancel()

    def imap_unordered(self, xs: Sequence[np.ndarray]) -> Iterator[tuple[int, float]]:
        """``(index, cost)`` pairs in the order the evaluations finish."""
        futs = self._submit(xs)
        index = {f: i for i, f in enumerate(futs)}
        pending = set(futs)
        try:
            while pending:
                done, pending = _wait_futures(pending, return_when=FIRST_COMPLETED)
                for f in sorted(done, key=index.__getitem__):
                    yield index[f], self._result(f)
        finally:
            for f in pending:
                f.cancel()

    @staticmethod
    def _result(fut):
        try:
            return fut.result()
        except BrokenProcessPool:
            raise RuntimeError("a worker process died (killed, or out of memory); the evaluations "
                               "finished so far are logged: run again with --resume (resume=True)") from None

    def close(self) -> None:
        """Finish running evaluations, cancel pending ones, stop the workers."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def terminate(self) -> None:
        """Stop now: cancel pending evaluations and kill the workers (waits at most ~2·KILL_WAIT_S)."""
        pool, self._pool = self._pool, None
        kill_pool(pool, self.KILL_WAIT_S)


class BatchEvaluator:
    """Costs of many parameter vectors of a gait or perching problem, one :func:`simulate_batch` per call.

    ``evaluator(xs) -> (len(xs),)`` costs, as :class:`SerialEvaluator`, but every simulation is a
    member of one native batch:

    * ``GaitProblem``: the gait cost of ``problem.gait(x)`` over ``problem.duration`` with
      weights ``problem.Q``;
    * ``PerchProblem``: Σ (ω_B,x − φ̇_r)² over each member's own window [t0, t0 + 2T]
      (:func:`aerobat_mj.batch.roll_rate_cost`), each member simulated for its own
      ``problem.duration_for(x)``.

    ``constraint="exact"`` (the default when the problem's constraint is exact and the native
    plugins are built): every member is the exact constraint at the problem's step, and equals
    the serial evaluator's simulation bit for bit (the costs differ only in summation order).
    ``constraint="pd"``: the gait plugin's servo law, position servos on the gait (PD mode
    commands the closed-loop target's reference θ_r, as ``simulate(constraint="pd")`` does; the
    servos, not the kp = kd = 120 constraint, then smooth the offset's kinks), a cheaper
    approximate search (docs/BATCH.md).  In PD mode the costs, sums over samples, are rescaled
    by dt / dt_problem (dt_problem = ``problem.timestep`` or 0.2 ms, the step the exact
    evaluator samples at) to keep the exact evaluator's scale.  Failed members cost
    :data:`aerobat_mj.optimize.DIVERGED_COST`.

    Args:
        problem: a ``GaitProblem`` or ``PerchProblem`` (``kind`` "gait" or "perch").
        nthread: batch threads, ≥ 1 (default: as many as members and CPUs allow).
        timestep: s, > 0; default ``problem.timestep`` if set, else
            :data:`aerobat_mj.engine.DEFAULT_TIMESTEP` (exact, 0.2 ms) or
            :data:`aerobat_mj.engine.DEFAULT_PD_TIMESTEP` (pd, 0.1 ms).
        constraint: "exact", "pd", or None (exact if the problem's is and the plugins are built).

    Raises:
        ValueError: a bad argument (named).
    """

    def __init__(self, problem, *, nthread: int | None = None, timestep: float | None = None,
                 constraint: str | None = None) -> None:
        kind = getattr(problem, "kind", None)
        if kind not in ("gait", "perch"):
            raise ValueError(f"BatchEvaluator needs a GaitProblem or PerchProblem (kind 'gait'/'perch'), "
                             f"got {type(problem).__name__}")
        self.problem = problem
        self.nthread = check_workers(nthread, "nthread")
        if constraint is None:
            exact = getattr(problem, "constraint", "exact") == "exact" and native.available()
            constraint = "exact" if exact else "pd"
        if constraint not in BATCH_CONSTRAINTS:
            raise ValueError(f"constraint must be 'exact' or 'pd', got {constraint!r}")
        self.constraint = constraint
        ts = timestep if timestep is not None else getattr(problem, "timestep", None)
        if ts is not None and not (isinstance(ts, numbers.Real) and not isinstance(ts, bool) and math.isfinite(ts) and ts > 0):
            raise ValueError(f"timestep must be a positive finite number of seconds, got {ts!r}")
        dflt = DEFAULT_TIMESTEP if constraint == "exact" else DEFAULT_PD_TIMESTEP
        self.timestep = float(ts) if ts is not None else dflt
        self.last_result: BatchResult | None = None

    def __call__(self, xs: Sequence) -> np.ndarray:
        pts = [np.asarray(x, dtype=float) for x in xs]
        if not pts:
            return np.zeros(0)
        p = self.problem
        gaits = [p.gait(x) for x in pts]
        # every argument explicit, from simulate_batch's stable interface (its defaults may move)
        common = {"aero": p.aero, "wind": p.wind, "timestep": self.timestep, "initial": p.initial,
                  "n_strips": p.n_strips, "nthread": self.nthread, "returns": "costs",
                  "constraint": self.constraint}
        if p.kind == "gait":
            res = simulate_batch(gaits, p.duration, cost_weights=p.Q, **common)
            costs = res.costs.copy()
        else:
            targets = [p.roll_target(x[0]) for x in pts]
            res = simulate_batch(gaits, [p.duration_for(x) for x in pts], cost_fn=roll_rate_cost(targets),
                                 **common)
            costs = res.user_costs.copy()
        costs *= self.timestep / (p.timestep if p.timestep is not None else DEFAULT_TIMESTEP)
        costs[~res.ok] = DIVERGED_COST
        self.last_result = res
        return costs

    def describe(self) -> dict:
        """What this evaluator computes (part of an optimisation's settings, so a resumed log matches)."""
        return {"type": "batch", "constraint": self.constraint, "timestep": self.timestep}

    def close(self) -> None:
        """Nothing to release (the batch lives for one call)."""


def _cost_chunk(problem, xs: list, inner: str) -> list[float]:
    """Costs of one chunk (one Ray task): one exact :func:`simulate_batch` (``inner="batch"``) or the
    problem's cost per point."""
    if inner == "batch":
        return BatchEvaluator(problem, nthread=1, constraint="exact")(xs).tolist()
    return [float(problem.cost(np.asarray(x, dtype=float))) for x in xs]


RAY_INNER = ("batch", "exact")
"""What a :class:`RayEvaluator` task runs: one exact batch, or the problem's own cost per point."""


class RayEvaluator:
    """Evaluate populations (and finite-difference stencils) on Ray.

    The evaluator protocol: ``evaluator(xs) -> costs``, ``imap_unordered(xs)`` yielding
    ``(index, cost)`` as chunks finish, ``close()``.  Each chunk of ``chunk_size`` points is one Ray
    task (retried ``max_retries`` times if its worker or node dies): with ``inner="batch"`` (the
    default where the native plugins are built and the problem is a gait or perching problem with
    the exact constraint) one ``simulate_batch(..., constraint="exact")``, whose costs equal
    :class:`BatchEvaluator`'s (so ``describe()`` is the same and a run may be resumed with either);
    with ``inner="exact"`` the problem's own cost per point (the default process pool's costs).

    Args:
        problem: the optimisation problem (pickled once into the object store).
        address: None (a local Ray instance with ``num_cpus``), "auto" or HOST:PORT.
        num_cpus: CPUs of a local instance, ≥ 1 (default: all).
        chunk_size: points per task, ≥ 1 (default: the population split evenly over the cluster's CPUs).
        max_retries: retries of a task whose worker or node died, ≥ 0.
        inner: "batch", "exact" or None (see above).

    Raises:
        ValueError: a bad argument (named), before Ray is started.
    """

    def __init__(self, problem, *, address: str | None = None, num_cpus: int | None = None,
                 chunk_size: int | None = None, max_retries: int = 3, inner: str | None = None) -> None:
        check_ray_address(address)
        check_workers(num_cpus, "num_cpus")
        if inner is None:
            ok = getattr(problem, "kind", None) in ("gait", "perch") and getattr(problem, "constraint", "exact") == "exact"
            inner = "batch" if ok and native.available() else "exact"
        if inner not in RAY_INNER:
            raise ValueError(f"inner must be 'batch' or 'exact', got {inner!r}")
        check_workers(chunk_size, "chunk_size")
        if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
            raise ValueError(f"max_retries must be a whole number ≥ 0, got {max_retries!r}")
        self.problem = problem
        self.inner = inner
        self.chunk_size = chunk_size
        self.max_retries = max_retries
        if inner == "batch":
            self.describe = BatchEvaluator(problem, constraint="exact").describe
        self._session = ray_session(address, num_cpus)
        self._ray = self._session.__enter__()
        self._problem_ref = self._ray.put(problem)
        self._task = self._ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(_cost_chunk)
        self._cpus = max(1, int(self._ray.cluster_resources().get("CPU", 1)))

    def __call__(self, xs: Sequence) -> np.ndarray:
        costs = np.empty(len(xs))
        for i, c in self.imap_unordered(xs):
            costs[i] = c
        return costs

    def imap_unordered(self, xs: Sequence) -> Iterator[tuple[int, float]]:
        """``(index, cost)`` pairs as the chunks finish."""
        if self._ray is None:
            raise RuntimeError("this RayEvaluator was closed; make a new one")
        ray = self._ray
        pts = [np.asarray(x, dtype=float) for x in xs]
        if not pts:
            return
        size = self.chunk_size or max(1, math.ceil(len(pts) / self._cpus))
        refs = {self._task.remote(self._problem_ref, [pts[i] for i in ch], self.inner): ch
                for ch in chunks(range(len(pts)), size)}
        try:
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.2)
                for ref in ready:
                    ch = refs.pop(ref)
                    try:
                        costs = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        raise RuntimeError(f"a Ray evaluation task failed ({type(exc).__name__}); the finished "
                                           f"evaluations are logged: run again with --resume") from None
                    yield from zip(ch, costs, strict=True)
        finally:
            for ref in refs:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)

    def close(self) -> None:
        """Shut down the Ray instance if this evaluator started it."""
        if self._ray is not None:
            self._ray = None
            self._session.__exit__(None, None, None)

    terminate = close

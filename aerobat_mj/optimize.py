"""The paper's two optimisations, as scripted, resumable runs (Sections IV-B and IV-C).

Gait (eq. optimizer): minimise Σ_i z_iᵀ·Q·z_i, z = [Π; ṗ_B,z], Q = diag(5, 5, 5, 1e-5),
over the 11 gait parameters k1 (degrees), in a 2-s open-loop simulation with
v_air = [−2, 0, 0] m/s.

Perching (eq. optimizer_2): minimise Σ_i (ω_B,x − φ̇_r)² over [t0, t0 + 2T] over
k2 = [t0 (s), d_p, d_m, d_e, d_f (degrees)], with T = 0.2 s, the closed-loop
constraint θ̈_c = −120(θ − θ_r) − 120(θ̇ − θ̇_r) (+ θ̈_r feed-forward by default)
and θ_r = gait + triangular offset.

Every evaluation is appended to a JSON-lines log (one ``write`` per line, then
fsync) as soon as it finishes, so a run killed at any point, even by SIGKILL,
resumes with ``resume=True`` by replaying the deterministic optimiser against
the log: no logged evaluation is repeated, and the result equals an
uninterrupted run.  A checkpoint JSON (best so far) is written atomically every
iteration, and the result JSON at the end.

Interrupts: while :func:`optimize` runs in the main thread, the first SIGINT or
SIGTERM raises :class:`OptimizationInterrupted`; the process pool is then torn
down without waiting on its workers (they ignore SIGINT and are killed), and
further signals during that shutdown are recorded but do not interrupt it.
Units: s, rad; parameters in degrees where the paper gives them.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor
from concurrent.futures import wait as _wait_futures
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path

import mujoco
import numpy as np
from tqdm import tqdm

from . import __version__, native
from ._atomic import atomic_output, create_new, json_default, write_all
from .batch import OPTIM_TIMESTEP, BatchResult, roll_rate_cost, simulate_batch
from .gait import ClosedLoopTarget, FlappingGait, PerchingGait, PerchingOffset, RollTarget
from .params import (
    CLOSED_LOOP_KD,
    CLOSED_LOOP_KP,
    COST_WEIGHTS,
    PAPER_K1_DEG,
    PAPER_K2,
    PAPER_T0,
    PERCH_RAMP_T,
)
from .sim import DEFAULT_TIMESTEP, SimulationDiverged, simulate

__all__ = [
    "GAIT_BOUNDS_DEG",
    "PERCH_BOUNDS",
    "GaitProblem",
    "PerchProblem",
    "EvaluationLog",
    "SerialEvaluator",
    "ProcessEvaluator",
    "BatchEvaluator",
    "OptimizationInterrupted",
    "OptimizationResult",
    "evaluation_log_path",
    "optimize",
    "DIVERGED_COST",
]

GAIT_BOUNDS_DEG = np.array([
    # θ̄p     θ̄m    θ̄e    θ̄f    Ap   Am   Ae   Af    φm     φe     φf
    [-120.0, -45.0, -90.0, -45.0, 0.0, 0.0, 0.0, 0.0, -180.0, -180.0, -180.0],
    [-30.0, 45.0, 0.0, 45.0, 60.0, 30.0, 45.0, 45.0, 180.0, 180.0, 180.0],
])
"""Bounds of k1, degrees (the paper gives none; docs/REPRODUCTION.md explains these)."""

PERCH_BOUNDS = np.array([[1.0, -90.0, -45.0, -60.0, -60.0], [1.1, 90.0, 45.0, 60.0, 60.0]])
"""Bounds of k2 = [t0 (s), dp, dm, de, df (deg)]; t0 ∈ [1.0, 1.1] s as in the paper."""

DIVERGED_COST = 1e6
"""Cost assigned to a parameter set whose simulation diverges."""

Q_PAPER = COST_WEIGHTS


def _check_bounds(name: str, lower, upper, n: int) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    if lo.shape != (n,) or hi.shape != (n,):
        raise ValueError(f"{name} bounds must be two vectors of {n} values, got {lo.shape} and {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError(f"{name} bounds must be finite, got {lo.tolist()} / {hi.tolist()}")
    bad = np.flatnonzero(lo >= hi)
    if bad.size:
        raise ValueError(f"{name} lower bounds must be below the upper bounds; entries {bad.tolist()} are not")
    return lo, hi


@dataclass(frozen=True)
class GaitProblem:
    """eq. optimizer: the zero-angular-momentum gait.

    Attributes:
        lower, upper: bounds of k1, degrees (default :data:`GAIT_BOUNDS_DEG`).
        duration: simulated time per evaluation, s (paper: 2).
        aero, wind, constraint, timestep, initial, n_strips: passed to
            :func:`aerobat_mj.sim.simulate`.
        Q: the weights of z = [Π; ṗ_B,z].
    """

    lower: tuple = tuple(GAIT_BOUNDS_DEG[0])
    upper: tuple = tuple(GAIT_BOUNDS_DEG[1])
    duration: float = 2.0
    aero: str | None = "quasi-steady"
    wind: tuple = (-2.0, 0.0, 0.0)
    constraint: str = "exact"
    timestep: float | None = None
    initial: str = "momentum"
    n_strips: int | None = None
    Q: tuple = Q_PAPER
    kind: str = "gait"

    def __post_init__(self) -> None:
        _check_bounds("gait (k1)", self.lower, self.upper, 11)
        if not (self.duration > 0):
            raise ValueError(f"duration must be positive seconds, got {self.duration!r}")

    @property
    def names(self) -> list[str]:
        return ["mean_p", "mean_m", "mean_e", "mean_f", "amp_p", "amp_m", "amp_e", "amp_f",
                "phase_m", "phase_e", "phase_f"]

    @property
    def x0(self) -> np.ndarray:
        """The paper's k1 (clipped into the bounds), degrees."""
        return np.clip(PAPER_K1_DEG, self.lower, self.upper)

    def gait(self, k1_deg):
        return FlappingGait.from_k1(k1_deg)

    def cost(self, k1_deg) -> float:
        """The gait cost of k1 (degrees); :data:`DIVERGED_COST` if the run diverges."""
        try:
            tr = simulate(self.gait(k1_deg), self.duration, constraint=self.constraint, aero=self.aero,
                          wind=self.wind, timestep=self.timestep, initial=self.initial, n_strips=self.n_strips)
        except SimulationDiverged:
            return DIVERGED_COST
        return tr.gait_cost(self.Q)

    def to_result(self, x) -> dict:
        x = np.asarray(x, float)
        return {"k1_deg": x.tolist(), "k1_rad": np.deg2rad(x).tolist()}


@dataclass(frozen=True)
class PerchProblem:
    """eq. optimizer_2: the upside-down perching offsets.

    Attributes:
        lower, upper: bounds of k2 = [t0 (s), dp, dm, de, df (deg)].
        k1_deg: the underlying gait (default: the paper's).
        T: ramp time, s.  kp, kd: closed-loop constraint gains.
        feedforward: add θ̈_r to the closed-loop constraint (False = the paper's literal form).
        literal_rate: use the paper's printed φ̇_r (half the derivative).
        roll_sign: direction of the target roll; −1 (default) rolls towards
            −180°, the direction the paper's own k2 rolls this model and the
            paper's Fig. 7 reports.
        symmetry: offset convention (see :class:`aerobat_mj.gait.PerchingOffset`).
    """

    lower: tuple = tuple(PERCH_BOUNDS[0])
    upper: tuple = tuple(PERCH_BOUNDS[1])
    k1_deg: tuple = tuple(PAPER_K1_DEG)
    T: float = PERCH_RAMP_T
    kp: float = CLOSED_LOOP_KP
    kd: float = CLOSED_LOOP_KD
    feedforward: bool = True
    literal_rate: bool = False
    roll_sign: float = -1.0
    symmetry: str = "paper"
    aero: str | None = "quasi-steady"
    wind: tuple = (-2.0, 0.0, 0.0)
    timestep: float | None = None
    initial: str = "momentum"
    n_strips: int | None = None
    kind: str = "perch"

    def __post_init__(self) -> None:
        lo, hi = _check_bounds("perching (k2)", self.lower, self.upper, 5)
        if not (self.T > 0):
            raise ValueError(f"T must be positive seconds, got {self.T!r}")
        if lo[0] < 0:
            raise ValueError(f"t0 bounds must be non-negative seconds, got {lo[0]}")

    @property
    def names(self) -> list[str]:
        return ["t0", "d_p", "d_m", "d_e", "d_f"]

    @property
    def x0(self) -> np.ndarray:
        """The paper's k2 (clipped into the bounds)."""
        return np.clip([PAPER_T0, *PAPER_K2[1]], self.lower, self.upper)

    def roll_target(self, t0: float):
        return RollTarget(t0=float(t0), T=self.T, literal=self.literal_rate, sign=self.roll_sign)

    def gait(self, k2):
        k2 = np.asarray(k2, float)
        off = PerchingOffset(d=np.deg2rad(k2[1:]), t0=float(k2[0]), T=self.T, symmetry=self.symmetry)
        ref = PerchingGait(FlappingGait.from_k1(self.k1_deg), off)
        return ClosedLoopTarget(ref, kp=self.kp, kd=self.kd, feedforward=self.feedforward)

    def duration_for(self, k2) -> float:
        return float(k2[0]) + 2.0 * self.T

    def cost_of(self, traj, t0: float) -> float:
        rt = self.roll_target(t0)
        w = rt.window(traj.time)
        return float(np.sum((traj.omega_body[w, 0] - rt.rate(traj.time[w])) ** 2))

    def cost(self, k2) -> float:
        """Σ (ω_B,x − φ̇_r)² over [t0, t0 + 2T]; :data:`DIVERGED_COST` if the run diverges."""
        k2 = np.asarray(k2, float)
        try:
            tr = simulate(self.gait(k2), self.duration_for(k2), constraint="exact", aero=self.aero,
                          wind=self.wind, timestep=self.timestep, initial=self.initial, n_strips=self.n_strips)
        except SimulationDiverged:
            return DIVERGED_COST
        return self.cost_of(tr, k2[0])

    def to_result(self, x) -> dict:
        x = np.asarray(x, float)
        return {"k2": {"t0": float(x[0]), "d_deg": x[1:].tolist(), "d_rad": np.deg2rad(x[1:]).tolist()}}


# --------------------------------------------------------------------------
# interrupts: SIGINT/SIGTERM while optimize() runs
# --------------------------------------------------------------------------

class OptimizationInterrupted(KeyboardInterrupt):
    """:func:`optimize` was stopped by SIGINT or SIGTERM; everything evaluated so far is in the log.

    Attributes:
        signum: the first signal received (``signal.SIGINT`` or ``signal.SIGTERM``).
        log_path: the evaluation log, or None if the run had not created it yet.
        n_logged: evaluations recorded in the log.
        exit_code: the conventional shell status, 128 + signum (130 for SIGINT, 143 for SIGTERM).
    """

    def __init__(self, signum: int, log_path: Path | None = None, n_logged: int = 0) -> None:
        super().__init__(signum)
        self.signum = int(signum)
        self.log_path = log_path
        self.n_logged = int(n_logged)

    @property
    def signal_name(self) -> str:
        try:
            return signal.Signals(self.signum).name
        except ValueError:
            return f"signal {self.signum}"

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    def __str__(self) -> str:
        where = f"{self.n_logged} evaluations are saved in {self.log_path}; " if self.log_path else ""
        return f"interrupted by {self.signal_name}; {where}run again with resume=True (--resume) to continue"


class _InterruptGuard:
    """SIGINT/SIGTERM handlers for the duration of one :func:`optimize` call (main thread only).

    The first signal raises :class:`OptimizationInterrupted` where the main
    thread is, unless it is inside :meth:`critical` (then it is raised when
    that section ends).  After that, or after :meth:`hold`, signals are only
    recorded, so the shutdown that follows cannot be interrupted into a
    second blocking wait.  The previous handlers are restored on exit.
    """

    _SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._depth = 0
        self._raised = False
        self._old: dict[int, object] = {}

    def __enter__(self) -> _InterruptGuard:
        global _ACTIVE_GUARD
        if threading.current_thread() is threading.main_thread():
            for s in self._SIGNALS:
                if signal.getsignal(s) is not signal.SIG_IGN:  # e.g. SIGINT in a background job stays ignored
                    self._old[s] = signal.signal(s, self._handler)
            _ACTIVE_GUARD = self
        return self

    def __exit__(self, *exc) -> None:
        global _ACTIVE_GUARD
        if _ACTIVE_GUARD is self:
            _ACTIVE_GUARD = None
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()

    def _handler(self, signum: int, frame) -> None:
        if self.signum is None:
            self.signum = signum
        if not (self._raised or self._depth):
            self._raised = True
            raise OptimizationInterrupted(signum)

    def hold(self) -> None:
        """From now on only record signals (used while shutting down)."""
        self._raised = True

    @contextlib.contextmanager
    def critical(self) -> Iterator[None]:
        """Defer a signal that arrives inside the block to its end."""
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
        if self.signum is not None and not self._raised and not self._depth:
            self._raised = True
            raise OptimizationInterrupted(self.signum)


_ACTIVE_GUARD: _InterruptGuard | None = None


def _critical():
    """The active guard's :meth:`_InterruptGuard.critical` section (a no-op outside optimize())."""
    g = _ACTIVE_GUARD
    if g is None or threading.current_thread() is not threading.main_thread():
        return contextlib.nullcontext()
    return g.critical()


# --------------------------------------------------------------------------
# evaluation: serial, process pool, one batch per call
# --------------------------------------------------------------------------

def _cost_worker(args):
    problem, x = args
    return problem.cost(x)


def _worker_init() -> None:
    """Pool initializer: a terminal's Ctrl-C reaches the whole process group, but only
    the parent acts on it; SIGTERM gets its default action back (a forked worker
    inherits the parent's handler), so a worker told to stop stops at once."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class SerialEvaluator:
    """Evaluate parameter sets one after another in this process."""

    def __init__(self, problem) -> None:
        self.problem = problem

    def __call__(self, xs: Sequence[np.ndarray]) -> np.ndarray:
        return np.array(list(self.imap(xs)))

    def imap(self, xs: Sequence[np.ndarray]):
        for x in xs:
            yield self.problem.cost(x)

    def close(self) -> None:
        pass


class ProcessEvaluator:
    """Evaluate parameter sets on a pool of worker processes (each runs :func:`simulate`).

    Workers ignore SIGINT.  :meth:`close` waits for running evaluations;
    :meth:`terminate` (used on interrupts and errors) does not: it cancels
    what is pending and kills the workers, which hold nothing that needs
    cleaning up (results reach the log through the parent only).
    """

    KILL_WAIT_S = 1.0
    """Longest wait for killed workers and the pool's manager thread to finish, s."""

    def __init__(self, problem, workers: int | None = None) -> None:
        self.problem = problem
        self.workers = workers or os.cpu_count() or 1
        self._pool: ProcessPoolExecutor | None = ProcessPoolExecutor(max_workers=self.workers,
                                                                     initializer=_worker_init)

    def __call__(self, xs: Sequence[np.ndarray]) -> np.ndarray:
        return np.array(list(self.imap(xs)))

    def _submit(self, xs: Sequence[np.ndarray]) -> list:
        if self._pool is None:
            raise RuntimeError("this ProcessEvaluator was closed; make a new one")
        # no signal may land inside the executor's bookkeeping (e.g. between a fork and
        # the record of the new worker): defer it to the end of the submissions
        with _critical():
            return [self._pool.submit(_cost_worker, (self.problem, np.asarray(x))) for x in xs]

    def imap(self, xs: Sequence[np.ndarray]):
        """Costs in order, each yielded as soon as it (and those before it) are done."""
        futs = self._submit(xs)
        try:
            for f in futs:
                yield self._result(f)
        finally:
            for f in futs:
                f.cancel()

    def imap_unordered(self, xs: Sequence[np.ndarray]):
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
        if pool is None:
            return
        procs = list((getattr(pool, "_processes", None) or {}).values())
        manager = getattr(pool, "_executor_manager_thread", None)
        # shutdown(wait=False) alone can leave the interpreter's exit waiting on busy
        # workers (the pool's atexit hook joins its manager thread, which waits for them)
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            with contextlib.suppress(Exception):
                proc.kill()
        deadline = time.monotonic() + self.KILL_WAIT_S
        for proc in procs:
            with contextlib.suppress(Exception):
                proc.join(max(0.0, deadline - time.monotonic()))
        if manager is not None and manager.is_alive():
            manager.join(self.KILL_WAIT_S)


class BatchEvaluator:
    """Costs of many parameter vectors of an :mod:`aerobat_mj.optimize` problem, one batch per call.

    ``evaluator(xs) -> (len(xs),)`` costs, as :class:`aerobat_mj.optimize.SerialEvaluator`,
    but every simulation is a PD-mode member of one :func:`simulate_batch`:

    * ``GaitProblem``: the gait cost of ``problem.gait(x)`` over
      ``problem.duration`` with weights ``problem.Q``;
    * ``PerchProblem``: Σ (ω_B,x − φ̇_r)² over each member's own window
      [t0, t0 + 2T] (:func:`roll_rate_cost`), each member simulated for its own
      ``problem.duration_for(x)``.  PD mode commands the closed-loop target's
      reference θ_r (as ``simulate(constraint="pd")`` does); the servos, not the
      kp = kd = 120 constraint, then smooth the offset's kinks.

    With ``constraint="exact"`` (the default when the problem's constraint is
    exact and the native plugins are built) every member is instead the exact
    constraint with RK4 at the problem's step, natively (no approximation
    between the optimiser and the model), and equals the serial exact
    evaluator's simulation bit for bit.  In PD mode both costs are sums over
    samples, so they are rescaled by dt / dt_problem (dt_problem =
    ``problem.timestep`` or 0.2 ms, the step the exact evaluator samples at) to
    keep the exact evaluator's scale.  Failed members cost
    :data:`aerobat_mj.optimize.DIVERGED_COST`.

    Args:
        problem: a ``GaitProblem`` or ``PerchProblem`` (``kind`` "gait" or "perch").
        nthread: batch threads (default: CPUs).
        timestep: s; default ``problem.timestep`` if set, else :data:`OPTIM_TIMESTEP` (PD) or
            :data:`aerobat_mj.sim.DEFAULT_TIMESTEP` (exact).
        constraint: "exact", "pd", or None (exact if the problem's is and the plugins are built).
        backend: :func:`simulate_batch`'s ``backend``: None (native wherever it serves the batch:
            PD mode then runs the gait plugin's servo law), "native" or "python" (the Python PD loop).
    """

    def __init__(self, problem, *, nthread: int | None = None, timestep: float | None = None,
                 constraint: str | None = None, backend: str | None = None) -> None:
        kind = getattr(problem, "kind", None)
        if kind not in ("gait", "perch"):
            raise ValueError(f"BatchEvaluator needs a GaitProblem or PerchProblem (kind 'gait'/'perch'), "
                             f"got {type(problem).__name__}")
        self.problem = problem
        self.nthread = nthread
        if constraint is None:
            constraint = "exact" if getattr(problem, "constraint", "exact") == "exact" and native.available() else "pd"
        if constraint not in ("exact", "pd"):
            raise ValueError(f"constraint must be 'exact' or 'pd', got {constraint!r}")
        self.constraint = constraint
        ts = timestep if timestep is not None else getattr(problem, "timestep", None)
        dflt = DEFAULT_TIMESTEP if constraint == "exact" else OPTIM_TIMESTEP
        self.timestep = float(ts) if ts is not None else dflt
        if backend not in (None, "native", "python"):
            raise ValueError(f"backend must be 'native', 'python' or None, got {backend!r}")
        self.backend = backend
        self.last_result: BatchResult | None = None

    def __call__(self, xs: Sequence) -> np.ndarray:
        pts = [np.asarray(x, dtype=float) for x in xs]
        if not pts:
            return np.zeros(0)
        p = self.problem
        gaits = [p.gait(x) for x in pts]
        common = {"aero": p.aero, "wind": p.wind, "timestep": self.timestep, "initial": p.initial,
                  "n_strips": p.n_strips, "nthread": self.nthread, "returns": "costs",
                  "constraint": self.constraint, "backend": self.backend}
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
        out = {"type": "batch", "constraint": self.constraint, "timestep": self.timestep}
        if self.backend is not None:
            out["backend"] = self.backend
        return out

    def close(self) -> None:
        """Nothing to release (the batch lives for one call)."""


def evaluation_log_path(out: str | Path) -> Path:
    """The evaluation log that belongs to the result file ``out``: ``out`` with suffix ``.evals.jsonl``."""
    return Path(out).with_suffix(".evals.jsonl")


class EvaluationLog:
    """Append-only JSON-lines record of every evaluation: the resume mechanism.

    Line 1 is a header with the problem/optimiser fingerprint; each further
    line is ``{"x": [...], "cost": c}`` with x as exact float64 hex strings.
    The header file is created atomically; each record is appended with one
    ``write`` and fsync'd.  A line that does not parse (a torn last line, from
    a kill in the middle of a write, or a damaged record) is dropped on
    loading, which only means that point is evaluated again; a torn last line
    is cut off before new records are appended.

    ``resume=True`` with no log at ``path`` starts a new log (``resumed`` is then False).
    """

    def __init__(self, path: str | Path, fingerprint: dict, *, resume: bool) -> None:
        self.path = Path(path)
        self.cache: dict[str, float] = {}
        self.settings = json.loads(json.dumps(fingerprint, sort_keys=True, default=str))
        self.fingerprint = self._fingerprint(self.settings)
        self.n_dropped = 0
        self.resumed = self.path.exists()
        if self.resumed:
            if not resume:
                raise FileExistsError(
                    f"{self.path} exists; pass --resume (resume=True) to continue it, or choose a new --out")
            self._load()
        else:
            if not self.path.parent.is_dir():
                raise FileNotFoundError(f"output directory {self.path.parent} does not exist; create it first")
            header = json.dumps({"fingerprint": self.fingerprint, "settings": self.settings}) + "\n"
            try:
                create_new(self.path, header.encode())
            except FileExistsError:
                raise FileExistsError(
                    f"{self.path} exists; pass --resume (resume=True) to continue it, or choose a new --out"
                ) from None
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_APPEND)

    @staticmethod
    def _fingerprint(settings: dict) -> str:
        """Hash of the settings that shape the search path (the iteration limit does not)."""
        core = {k: v for k, v in settings.items() if k != "max_iter"}
        return hashlib.sha256(json.dumps(core, sort_keys=True).encode()).hexdigest()[:16]

    def _load(self) -> None:
        data = self.path.read_bytes()
        end = data.rfind(b"\n") + 1  # bytes up to the last complete line
        try:
            head = json.loads(data[:data.find(b"\n")] if end else b"")
            if not isinstance(head, dict):
                raise ValueError
        except ValueError:
            raise ValueError(f"{self.path} is not an aerobat evaluation log (no header line); "
                             f"choose a new --out, or delete it to start over") from None
        theirs = self._fingerprint(head.get("settings", {})) if "settings" in head else head.get("fingerprint")
        if theirs != self.fingerprint:
            raise ValueError(
                f"{self.path} was written by a run with different settings (fingerprint "
                f"{theirs} vs {self.fingerprint}); resume with the same problem and optimiser "
                f"(only --max-iter may change), or choose a new --out")
        lines = data[:end].split(b"\n")[1:-1]
        tail = data[end:]
        tail_rec = self._parse(tail) if tail.strip() else None
        for ln in lines:
            rec = self._parse(ln)
            if rec is None:
                self.n_dropped += 1
            else:
                self.cache[self._key(rec[0])] = rec[1]
        if tail_rec is not None:  # a whole record missing only its newline
            self.cache[self._key(tail_rec[0])] = tail_rec[1]
            with open(self.path, "ab") as fh:
                fh.write(b"\n")
        elif tail:  # a torn last line: cut it off, or the next record would be glued to it
            self.n_dropped += 1
            os.truncate(self.path, end)

    @staticmethod
    def _parse(line: bytes) -> tuple[np.ndarray, float] | None:
        try:
            rec = json.loads(line)
            x = np.array([float.fromhex(h) for h in rec["x"]], dtype=np.float64)
            return x, float(rec["cost"])
        except (ValueError, KeyError, TypeError):
            return None

    @staticmethod
    def _key(x: np.ndarray) -> str:
        return np.ascontiguousarray(x, dtype=np.float64).tobytes().hex()

    def _append(self, x: np.ndarray, cost: float) -> None:
        if self._fd is None:
            raise RuntimeError(f"evaluation log {self.path} is closed")
        line = json.dumps({"x": [v.hex() for v in x.tolist()], "cost": cost}) + "\n"
        write_all(self._fd, line.encode())
        os.fsync(self._fd)

    def evaluate(self, xs: Sequence[np.ndarray], evaluator: Callable) -> tuple[np.ndarray, int]:
        """Costs of ``xs``: cached ones from the log, the rest computed and logged.

        An evaluator with ``imap_unordered(xs)`` (``(index, cost)`` as each
        finishes) or ``imap(xs)`` (costs in order) has each result logged as it
        arrives, so an interruption loses nothing already computed.

        Returns (costs, number newly computed).
        """
        xs = [np.asarray(x, dtype=np.float64) for x in xs]
        costs = np.empty(len(xs))
        todo = []
        for i, x in enumerate(xs):
            k = self._key(x)
            if k in self.cache:
                costs[i] = self.cache[k]
            else:
                todo.append(i)
        if todo:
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
                with _critical():  # a signal here waits until the result is in the cache and the log
                    costs[i] = c
                    self.cache[self._key(xs[i])] = c
                    self._append(xs[i], c)
                n += 1
            if n != len(todo):
                raise RuntimeError(f"the evaluator returned {n} costs for {len(todo)} points")
        return costs, len(todo)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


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



def optimize(problem, *, method: str = "cmaes", out: str | Path, resume: bool = False,
             max_iter: int = 50, evaluator: Callable | None = None, workers: int | None = None,
             x0=None, sigma0: float = 0.1, popsize: int | None = None, seed: int = 1,
             fd_step: float = 1e-3, progress: bool = True, log: Callable[[str], None] | None = print
             ) -> OptimizationResult:
    """Run an optimisation and write ``out`` (result JSON) plus ``out``.evals.jsonl and .checkpoint.json.

    Args:
        problem: :class:`GaitProblem` or :class:`PerchProblem` (or any object with
            ``lower``, ``upper``, ``cost(x)``, ``to_result(x)``, ``names``, ``kind``).
        method: ``"cmaes"`` (derivative-free, the ``cma`` package) or
            ``"trust-constr"`` (scipy's interior-point/trust-region method, as
            the paper's interior-point; forward-difference gradients evaluated
            as one batch).
        out: result JSON path; its folder must exist.
        resume: continue the run recorded in ``out``.evals.jsonl (only ``max_iter``
            may differ, to extend or cut short a run); with no log there, a new
            run starts (the command line refuses that case instead).
        max_iter: optimiser iterations (CMA-ES generations / trust-constr iterations).
        evaluator: maps a list of parameter vectors to costs (default: a process
            pool over :meth:`problem.cost`, or ``aerobat_mj.batch`` when given).
        x0: start (default: the paper's values clipped into the bounds).
        sigma0: CMA-ES step size, as a fraction of each bound's width.
        popsize: CMA-ES population (default: the library's 4 + 3 ln n).
        seed: CMA-ES seed (runs are deterministic given it).
        fd_step: finite-difference step, as a fraction of each bound's width.

    Raises:
        OptimizationInterrupted: SIGINT or SIGTERM arrived (handled only when
            called from the main thread); the log holds every finished
            evaluation, the workers are stopped, and ``resume=True`` continues.
        FileExistsError: the log exists and ``resume`` is False.
    """
    if method not in ("cmaes", "trust-constr"):
        raise ValueError(f"method must be 'cmaes' or 'trust-constr', got {method!r}")
    if not (isinstance(max_iter, int) and max_iter >= 1):
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    lo, hi = np.asarray(problem.lower, float), np.asarray(problem.upper, float)
    n = lo.size
    start = np.asarray(problem.x0 if x0 is None else x0, float)
    if start.shape != (n,) or not np.all(np.isfinite(start)):
        raise ValueError(f"x0 must be {n} finite values, got {start.tolist()}")
    outside = np.flatnonzero((start < lo) | (start > hi))
    if outside.size:
        raise ValueError(f"x0 entries {[problem.names[i] for i in outside]} lie outside the bounds")
    out = Path(out)
    if not out.parent.is_dir():
        raise FileNotFoundError(f"output directory {out.parent} does not exist; create it first")
    settings = {"problem": _problem_settings(problem), "method": method, "max_iter": max_iter,
                "x0": start.tolist(), "sigma0": sigma0, "popsize": popsize, "seed": seed, "fd_step": fd_step}
    described = getattr(evaluator, "describe", None)
    if callable(described):  # an evaluator whose costs differ from the exact pool's (the batch)
        settings["evaluator"] = described()
    log_file = evaluation_log_path(out)
    held: dict = {}  # what to release if the run fails: "log", and "pool" if we made one
    with _InterruptGuard() as guard:
        try:
            held["log"] = EvaluationLog(log_file, settings, resume=resume)
            return _run(problem, method, out, settings, held, evaluator, workers, start, lo, hi, sigma0,
                        popsize, seed, max_iter, fd_step, progress, log)
        except BaseException as exc:
            guard.hold()  # from here on signals are only recorded: the shutdown below must finish
            if "pool" in held:
                held["pool"].terminate()  # do not wait on busy workers
            evlog = held.get("log")
            if evlog is not None:
                evlog.close()
            where = (log_file, len(evlog.cache)) if evlog is not None else (None, 0)
            if isinstance(exc, OptimizationInterrupted):
                exc.log_path, exc.n_logged = where
                raise
            if guard.signum is None:
                raise
            # e.g. the pool broke because the same signal also reached its workers
            raise OptimizationInterrupted(guard.signum, *where) from exc


def _run(problem, method, out, settings, held, evaluator, workers, start, lo, hi, sigma0, popsize, seed,
         max_iter, fd_step, progress, log) -> OptimizationResult:
    """The body of :func:`optimize`, inside its interrupt guard.

    On success it closes the log and the pool it made; on failure the caller
    releases what ``held`` records.
    """
    evlog = held["log"]
    n = lo.size
    width = hi - lo
    to_x = lambda u: lo + np.clip(u, 0.0, 1.0) * width  # noqa: E731
    u0 = (start - lo) / width
    counters = {"evals": 0, "computed": 0, "iter": 0}
    history: list = []
    best = {"x": start.copy(), "cost": math.inf}
    bar = None
    if progress:
        bar = tqdm(desc=f"{problem.kind} {method}", unit="eval")
    wall0 = time.perf_counter()

    def evaluate(us) -> np.ndarray:
        xs = [to_x(np.asarray(u, float)) for u in us]
        c, k = evlog.evaluate(xs, ev)
        counters["evals"] += len(xs)
        counters["computed"] += k
        for x, ci in zip(xs, c, strict=True):
            if ci < best["cost"]:
                best["x"], best["cost"] = x.copy(), float(ci)
        if bar is not None:
            bar.update(len(xs))
            bar.set_postfix(best=f"{best['cost']:.4g}")
        return c

    def end_iteration() -> None:
        counters["iter"] += 1
        history.append({"iteration": counters["iter"], "best_cost": best["cost"], "n_evaluations": counters["evals"]})
        _write_json(out.with_suffix(".checkpoint.json"), {
            "iteration": counters["iter"], "best_cost": best["cost"], "best_x": best["x"].tolist(),
            "n_evaluations": counters["evals"], "settings": settings})
        if log is not None:
            msg = (f"[{problem.kind} {method}] iter {counters['iter']:3d}  best {best['cost']:.6g}  "
                   f"evals {counters['evals']} ({counters['computed']} computed)")
            if log is print and bar is not None:
                bar.write(msg)
            else:
                log(msg)

    if evaluator is None:
        ev = held["pool"] = ProcessEvaluator(problem, workers)
    else:
        ev = evaluator
    try:
        cost0 = float(evaluate([u0])[0])
        if method == "cmaes":
            _run_cmaes(evaluate, end_iteration, u0, n, sigma0, popsize, seed, max_iter)
        else:
            _run_trust_constr(evaluate, end_iteration, u0, n, fd_step, max_iter)
    finally:
        if bar is not None:
            bar.close()
    evlog.close()
    if evaluator is None:
        ev.close()
    result = OptimizationResult(
        problem=problem.kind, method=method, x=best["x"].tolist(), cost=best["cost"], x0=start.tolist(),
        cost0=cost0, n_evaluations=counters["evals"], n_computed=counters["computed"],
        n_iterations=counters["iter"], wall_time_s=time.perf_counter() - wall0, history=history,
        params={**problem.to_result(best["x"]), "names": problem.names},
        settings=settings, versions=_versions())
    _write_json(out, result.to_json())
    return result


def _problem_settings(problem) -> dict:
    try:
        d = asdict(problem)
    except TypeError:
        d = {"repr": repr(problem)}
    return d


def _run_cmaes(evaluate, end_iteration, u0, n, sigma0, popsize, seed, max_iter) -> None:
    import cma  # lazy: cma loads matplotlib and scipy; only a CMA-ES run needs it

    opts = {"bounds": [0.0, 1.0], "seed": seed, "verbose": -9, "maxiter": max_iter}
    if popsize:
        opts["popsize"] = popsize
    es = cma.CMAEvolutionStrategy(list(u0), sigma0, opts)
    while not es.stop():
        us = es.ask()
        es.tell(us, evaluate(us).tolist())
        end_iteration()


def _run_trust_constr(evaluate, end_iteration, u0, n, fd_step, max_iter) -> None:
    from scipy.optimize import BFGS, Bounds, minimize  # lazy: slow to load; only trust-constr needs it

    cache: dict = {}

    def fun_and_grad(u):
        key = np.asarray(u, float).tobytes()
        if key not in cache:
            h = fd_step
            # forward differences away from the upper bound, as one batch with the centre
            steps = np.where(u + h <= 1.0, h, -h)
            pts = [np.asarray(u, float)] + [np.asarray(u, float) + steps[i] * np.eye(n)[i] for i in range(n)]
            c = evaluate(pts)
            cache.clear()
            cache[key] = (c[0], (c[1:] - c[0]) / steps)
        return cache[key]

    minimize(lambda u: fun_and_grad(u)[0], u0, jac=lambda u: fun_and_grad(u)[1], hess=BFGS(),
             method="trust-constr", bounds=Bounds(np.zeros(n), np.ones(n)),
             callback=lambda *a: end_iteration(), options={"maxiter": max_iter, "verbose": 0})

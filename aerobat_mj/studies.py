"""Monte-Carlo studies of the perching controllers, on this machine or on a Ray cluster.

:func:`control_study` runs N perturbed perching cases (the distribution of
:class:`Distribution`, formerly ``scripts/control_study.py``'s ``draw_case``) of a
controller, writes one JSON line per finished case, resumes a file after any kill,
and summarises (success rate with a 95 % Wilson interval, failures by perturbation bin).
:class:`RayEvaluator` evaluates :mod:`aerobat_mj.optimize` populations on Ray.
docs/SCALING.md has the file format, the chunk-size measurement and cluster recipes.

Determinism: case k's perturbation is a function of (seed, k) only
(``numpy.random.default_rng([seed, k])``) and every case runs on its own fresh model
copy, so every field of a row except ``wall_s`` is identical whatever the executor,
the number of workers and the chunk size.  Units: s, m/s, rad/s, deg where named ``_deg``.

The perturbations and how a case changes a run are :mod:`aerobat_mj.perturbation` (``Distribution`` and
``features`` are re-exported here, their former home); the judge is the flip-and-hold criterion
(:class:`aerobat_mj.control.FlipAndHold`).  Ray is imported inside the functions that use it.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import math
import os
import re
import signal
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import perturbation
from ._atomic import atomic_output, check_output_path, create_new, write_all
from .control import FLIP_AND_HOLD, FlipAndHold
from .perturbation import Distribution, features

__all__ = [
    "Distribution",
    "StudySpec",
    "CONTROLLERS",
    "DEFAULT_CHUNK_SIZE",
    "FILE_FORMAT",
    "ResultsFile",
    "control_study",
    "run_case",
    "judge",
    "run_chunk",
    "resolve_controller",
    "check_ray_address",
    "summarise",
    "format_summary",
    "wilson_interval",
    "plot_study",
    "study_figure",
    "RayEvaluator",
]

FILE_FORMAT = "aerobat-study-1"
"""The ``format`` field of a results file's header line."""

DEFAULT_CHUNK_SIZE = 2
"""Cases per task (docs/SCALING.md: a full-horizon case costs seconds, a Ray task ~ms, so
Ray's overhead is below 1 % already at 1; 2 halves the task count while keeping ≥ 4 chunks per
worker for load balance in studies of ≥ 8·workers cases, and a lost node costs ≤ 2 cases each)."""

NONDETERMINISTIC_KEYS = ("wall_s",)
"""Row fields that depend on the machine (everything else is a function of the settings and the case)."""


@dataclass(frozen=True)
class StudySpec:
    """Everything that determines a study's rows (the results file's header ``settings``).

    ``controller``: "attitude" (:class:`~aerobat_mj.control.PerchingAttitudeController`),
    "pid" (:class:`~aerobat_mj.control.JointPID` with the paper's gains on the paper's perching
    offset) or ``"module:callable"``, a factory ``callable(case: dict, model: mujoco.MjModel)``
    returning a controller for :func:`~aerobat_mj.control.simulate_controlled` (``case`` is a
    row of :meth:`Distribution.draw`; ``model`` the nominal model, which does not know the
    perturbed masses).  Each case simulates 0 … t0 + ``horizon`` s and is judged by
    :func:`judge` (the flip-and-hold criterion with a hold of ``hold`` s).
    """

    controller: str = "attitude"
    distribution: Distribution = field(default_factory=Distribution)
    horizon: float = 1.45
    hold: float = 1.0

    def __post_init__(self) -> None:
        for name in ("horizon", "hold"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")

    def settings(self) -> dict:
        return {"controller": self.controller, "distribution": asdict(self.distribution) | {
            "wind": list(self.distribution.wind)}, "horizon": float(self.horizon), "hold": float(self.hold)}

    @classmethod
    def from_settings(cls, s: dict) -> StudySpec:
        d = dict(s["distribution"])
        d["wind"] = tuple(d["wind"])
        return cls(controller=s["controller"], distribution=Distribution(**d), horizon=s["horizon"], hold=s["hold"])


# --------------------------------------------------------------------------
# one case, one chunk (what a worker runs)
# --------------------------------------------------------------------------

def resolve_controller(spec: str) -> Callable:
    """The controller factory of ``spec`` ("attitude", "pid" or "module:callable").

    Raises:
        ValueError: ``spec`` is none of these, or its module/attribute does not import (one line).
    """
    if spec in CONTROLLERS:
        return CONTROLLERS[spec]
    if not isinstance(spec, str) or spec.count(":") != 1 or not all(spec.split(":")):
        raise ValueError(f"controller {spec!r} is not one of {', '.join(CONTROLLERS)} or 'module:callable'")
    mod_name, attr = spec.split(":")
    try:
        mod = importlib.import_module(mod_name)
    except Exception as exc:  # any import failure is the user's spec
        raise ValueError(f"controller {spec!r}: module {mod_name!r} does not import "
                         f"({type(exc).__name__}: {exc}); check the name and PYTHONPATH") from None
    obj = mod
    for part in attr.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise ValueError(f"controller {spec!r}: {mod_name} has no attribute {attr!r}")
    if not callable(obj):
        raise ValueError(f"controller {spec!r}: {attr} is not callable (it must be factory(case, model))")
    return obj


def _attitude(case: dict, model):
    from .control import PerchingAttitudeController

    return PerchingAttitudeController(perturbation.shifted_gait(case), case["t0"], model=model,
                                      **perturbation.sensor_noise(case))


def _pid(case: dict, model):
    from .control import PID_PAPER_GAINS, JointPID
    from .gait import PerchingGait, PerchingOffset

    off = PerchingOffset.paper()
    off = PerchingOffset(d=off.d, t0=case["t0"])
    return JointPID(PerchingGait(perturbation.shifted_gait(case), off), **PID_PAPER_GAINS)


CONTROLLERS: dict[str, Callable] = {"attitude": _attitude, "pid": _pid}
"""The built-in controllers, name → factory(case, model); anything else must be ``module:callable``."""

_CACHE: dict = {}


def _models():
    """(nominal plain model, base model the perturbed cases copy), compiled once per process."""
    if "models" not in _CACHE:
        from . import native
        from .model import load_aero_model, load_model

        nominal = load_model()
        base = load_aero_model() if native.available() else nominal
        _CACHE["models"] = (nominal, base)
    return _CACHE["models"]


def _clean(v):
    """JSON value: NaN/inf → None, numpy → Python."""
    if v is None or isinstance(v, bool):
        return v
    if isinstance(v, (np.bool_,)):
        return bool(v)
    v = float(v)
    return v if math.isfinite(v) else None


def judge(spec: StudySpec, traj, t0: float) -> dict:
    """The outcome fields of a row: the flip-and-hold criterion (:class:`~aerobat_mj.control.FlipAndHold`,
    hold ``spec.hold`` s) on the case's trajectory, ``RollTarget(t0, sign=-1)``, t0 in s."""
    from .gait import RollTarget

    out = FlipAndHold(hold=spec.hold).judge(traj, RollTarget(t0=t0, sign=-1.0))
    return {"success": bool(out.success), "reached": bool(out.reached),
            "t_reached_after_t0": _clean(out.t_reached - t0) if out.reached else None, "held": bool(out.held),
            "max_rate_after": _clean(out.max_rate_after) if out.reached else None,
            "max_tilt_after_deg": _clean(out.max_tilt_after) if out.reached else None,
            "tracking_rms": _clean(out.tracking_rms), "diverged_at": _clean(traj.meta.get("diverged_at"))}


def run_case(spec: StudySpec, k: int, factory: Callable | None = None) -> dict:
    """Simulate and judge case ``k`` of ``spec``: the row that goes into the results file.

    The case (:meth:`Distribution.draw`) changes the run through :mod:`aerobat_mj.perturbation`:
    the robot's model (:func:`~aerobat_mj.perturbation.perturbed_model`), the air
    (:func:`~aerobat_mj.perturbation.wind`), and the controller's gait and sensor noise (built by
    the factory from the case); 0 … t0 + ``spec.horizon`` s are simulated, then :func:`judge`.
    """
    from .control import simulate_controlled

    factory = factory or resolve_controller(spec.controller)
    case = spec.distribution.draw(k)
    nominal, base = _models()
    ctrl = factory(case, nominal)
    t0 = case["t0"]
    wall = time.perf_counter()
    tr = simulate_controlled(ctrl, t0 + spec.horizon, wind=perturbation.wind(case),
                             model=perturbation.perturbed_model(base, case), stop_on_divergence=False)
    wall = time.perf_counter() - wall
    return {**case, "controller": spec.controller, **judge(spec, tr, t0),
            "sim_s": float(tr.time[-1] - tr.time[0]), "wall_s": wall}


def run_chunk(settings: dict, cases: Sequence[int]) -> list[dict]:
    """Rows of ``cases`` (a chunk: one task of an executor), in order."""
    spec = StudySpec.from_settings(settings)
    factory = resolve_controller(spec.controller)
    return [run_case(spec, int(k), factory) for k in cases]


# --------------------------------------------------------------------------
# results file
# --------------------------------------------------------------------------

class ResultsFile:
    """The JSON-lines results of a study.

    Line 1 is the header ``{"format": FILE_FORMAT, "settings": {...}}`` (created atomically);
    each further line is one finished case (a row of :func:`run_case`), appended with one
    ``os.write`` of the whole line to a file opened ``O_APPEND`` and fsync'd, so a kill leaves at
    most a torn last line, which opening the file drops (it is truncated away).  Rows are keyed by
    ``case``: a case already present is never written again.
    """

    def __init__(self, path: str | os.PathLike, settings: dict, *, resume: bool = False) -> None:
        self.path = Path(path)
        self.settings = settings
        self.rows: dict[int, dict] = {}
        if self.path.exists():
            if not resume:
                raise FileExistsError(f"{self.path} exists; pass --resume (resume=True) to continue it, "
                                      f"or choose another --out")
            self._load()
        else:
            header = json.dumps({"format": FILE_FORMAT, "settings": settings}, allow_nan=False) + "\n"
            create_new(self.path, header.encode())
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)

    def _load(self) -> None:
        data = self.path.read_bytes()
        lines = data.split(b"\n")
        good = len(data) if data.endswith(b"\n") else len(data) - len(lines[-1])
        tail = lines[-1]
        lines = lines[:-1]  # the last element is b"" (complete file) or a torn line
        if not lines:
            raise ValueError(f"{self.path} has no header line; it is not a study results file (choose another --out)")
        try:
            head = json.loads(lines[0])
        except ValueError:
            raise ValueError(f"{self.path}: the first line is not JSON; not a study results file") from None
        if not isinstance(head, dict) or head.get("format") != FILE_FORMAT:
            raise ValueError(f"{self.path} is not a study results file (format {FILE_FORMAT!r}); choose another --out")
        if head.get("settings") != self.settings:
            raise ValueError(f"{self.path} was written with other settings {json.dumps(head.get('settings'))}; "
                             f"rerun with those or choose another --out")
        offset = len(lines[0]) + 1
        for i, line in enumerate(lines[1:], start=2):
            try:
                row = json.loads(line)
                k = int(row["case"])
            except (ValueError, KeyError, TypeError):
                if i == len(lines):  # a last line that does not parse: torn (e.g. by a full disk)
                    good = offset
                    break
                raise ValueError(f"{self.path}: line {i} is not a result row; repair or remove it") from None
            offset += len(line) + 1
            self.rows.setdefault(k, row)
        if tail or good < len(data):
            os.truncate(self.path, good)

    def append(self, row: dict) -> bool:
        """Write ``row`` unless its case is already in the file; True if written."""
        k = int(row["case"])
        if k in self.rows:
            return False
        write_all(self._fd, (json.dumps(row, allow_nan=False) + "\n").encode())
        os.fsync(self._fd)
        self.rows[k] = row
        return True

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> ResultsFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_results(path: str | os.PathLike) -> tuple[dict, list[dict]]:
    """(settings, rows sorted by case) of a results file (a torn last line is ignored, not truncated)."""
    lines = Path(path).read_bytes().split(b"\n")
    head = json.loads(lines[0])
    rows: dict[int, dict] = {}
    for line in lines[1:]:
        with contextlib.suppress(ValueError, KeyError, TypeError):
            row = json.loads(line)
            rows.setdefault(int(row["case"]), row)
    return head["settings"], [rows[k] for k in sorted(rows)]


# --------------------------------------------------------------------------
# executors: each yields lists of rows as chunks finish
# --------------------------------------------------------------------------

_RAY_ADDRESS = re.compile(r"^(?:ray://)?(?P<host>[A-Za-z0-9.\-]+|\[[0-9A-Fa-f:]+\]):(?P<port>\d{1,5})$")


def check_ray_address(address: str | None) -> str | None:
    """``None`` (start a local Ray), ``"auto"`` (the cluster this machine belongs to) or ``HOST:PORT``.

    Raises:
        ValueError: anything else (one line naming the value).
    """
    if address is None or address == "auto":
        return address
    m = _RAY_ADDRESS.match(str(address))
    if not m or not 0 < int(m.group("port")) < 65536:
        raise ValueError(f"--ray-address {address!r} is not 'auto' or HOST:PORT (e.g. 127.0.0.1:6379, the "
                         f"head's GCS port printed by `ray start --head`)")
    return address


def _worker_init() -> None:
    """Local pool workers leave Ctrl-C to the parent and die at once on SIGTERM."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _local_stream(settings: dict, chunks: list[list[int]], workers: int) -> Iterator[list[dict]]:
    if workers <= 1:
        for ch in chunks:
            yield run_chunk(settings, ch)
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork"), initializer=_worker_init)
    try:
        pending = {pool.submit(run_chunk, settings, ch) for ch in chunks}
        while pending:
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            for f in done:
                try:
                    yield f.result()
                except BrokenProcessPool:
                    raise RuntimeError("a local worker process died (killed, or out of memory); the finished "
                                       "cases are in the results file: run again with --resume") from None
    finally:
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:  # a chunk may take seconds: do not wait for it
            with contextlib.suppress(Exception):
                p.kill()
        for p in procs:
            with contextlib.suppress(Exception):
                p.join(1.0)


RAY_OBJECT_STORE_BYTES = 100_000_000
"""Object store of a Ray instance this module starts itself, bytes (rows are ~1 kB: little is needed)."""


@contextlib.contextmanager
def ray_session(address: str | None, num_cpus: int | None = None) -> Iterator:
    """``ray`` initialised: a local instance (``address=None``, ``num_cpus`` CPUs) or the cluster at
    ``address``; shut down at the end if this call started it."""
    address = check_ray_address(address)
    try:
        import ray
    except ImportError:
        raise RuntimeError("the ray executor needs Ray: pip install 'ray>=2.50'") from None
    started = False
    if not ray.is_initialized():
        kw = {"include_dashboard": False, "log_to_driver": False, "configure_logging": True,
              "logging_level": "error"}
        if address is None:  # "local": a new instance even if this machine is part of a cluster
            kw.update(num_cpus=num_cpus, object_store_memory=RAY_OBJECT_STORE_BYTES)
        try:
            ray.init(address=address or "local", **kw)
        except ConnectionError as exc:
            raise ConnectionError(f"cannot join the Ray cluster at {address!r} ({str(exc).splitlines()[0]}); "
                                  f"check `ray status` on the head and the address") from None
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _ray_stream(settings: dict, chunks: list[list[int]], address: str | None, workers: int | None,
                max_retries: int) -> Iterator[list[dict]]:
    with ray_session(address, workers) as ray:
        task = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(run_chunk)
        cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
        window = 2 * cpus  # tasks in flight: every CPU busy, one queued behind it, little in the object store
        todo = list(chunks)[::-1]
        inflight: dict = {}
        try:
            while todo or inflight:
                while todo and len(inflight) < window:
                    ch = todo.pop()
                    inflight[task.remote(settings, ch)] = ch
                ready, _ = ray.wait(list(inflight), num_returns=1, timeout=0.2)
                for ref in ready:
                    ch = inflight.pop(ref)
                    try:
                        rows = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:  # the code raised: not retried, report it
                        raise RuntimeError(f"cases {ch[0]}–{ch[-1]} failed: {exc.cause!r}") from None
                    except ray.exceptions.RayError as exc:
                        raise RuntimeError(f"cases {ch[0]}–{ch[-1]} were lost after {max_retries} retries "
                                           f"({type(exc).__name__}); run again with --resume") from None
                    yield rows
        finally:
            for ref in inflight:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)


# --------------------------------------------------------------------------
# the study
# --------------------------------------------------------------------------

def _chunks(cases: list[int], size: int) -> list[list[int]]:
    return [cases[i:i + size] for i in range(0, len(cases), size)]


def control_study(n_cases: int, *, controller: str = "attitude", seed: int = 2024,
                  distribution: Distribution | None = None, horizon: float = 1.45, hold: float = 1.0,
                  executor: str = "local", workers: int | None = None, ray_address: str | None = None,
                  chunk_size: int | None = None, max_retries: int = 3, out: str | os.PathLike = "study.jsonl",
                  resume: bool = False, progress: bool | Callable[[dict, int, int], None] = False) -> dict:
    """Run cases 0 … n_cases − 1 of a perching study; returns :func:`summarise` of the whole file.

    Args:
        n_cases: cases including the nominal case 0.
        controller: "attitude", "pid" or "module:callable" (see :class:`StudySpec`).
        seed: the distribution's seed (ignored if ``distribution`` is given).
        distribution: the perturbations (default :class:`Distribution` with ``seed``).
        horizon, hold: s after t0 simulated; s of the hold judged.
        executor: "local" (processes on this machine; ``workers`` default all CPUs, 1 runs in this
            process) or "ray" (a local Ray instance with ``workers`` CPUs, or the cluster at
            ``ray_address``: "auto" or HOST:PORT).
        chunk_size: cases per task (default :data:`DEFAULT_CHUNK_SIZE`).
        max_retries: Ray retries of a task whose worker or node died.
        out: the ``.jsonl`` results file (see :class:`ResultsFile`); must not exist unless ``resume``.
        resume: continue ``out`` (same settings): finished cases are skipped, never counted twice.
        progress: True for a progress bar on stderr, or ``callback(row, n_done, n_total)`` per new row.

    Ctrl-C (KeyboardInterrupt) stops the workers at once and leaves ``out`` valid for ``resume``.
    """
    if not (isinstance(n_cases, (int, np.integer)) and not isinstance(n_cases, bool) and n_cases >= 1):
        raise ValueError(f"n_cases must be a positive integer, got {n_cases!r}")
    if executor not in ("local", "ray"):
        raise ValueError(f"executor must be 'local' or 'ray', got {executor!r}")
    if executor == "local" and ray_address is not None:
        raise ValueError("ray_address is only for executor='ray' (--executor ray)")
    check_ray_address(ray_address)
    chunk_size = DEFAULT_CHUNK_SIZE if chunk_size is None else chunk_size
    for name, v in (("chunk_size", chunk_size), ("workers", workers if workers is not None else 1),
                    ("max_retries", max_retries + 1)):
        if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1):
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    resolve_controller(controller)  # fails here, before any work, if it does not import
    spec = StudySpec(controller, distribution or Distribution(seed=seed), horizon, hold)
    settings = spec.settings()
    out = check_output_path(out, (".jsonl",))
    with ResultsFile(out, settings, resume=resume) as results:
        todo = [k for k in range(n_cases) if k not in results.rows]
        chunks = _chunks(todo, int(chunk_size))
        if executor == "local":
            stream = _local_stream(settings, chunks, workers or os.cpu_count() or 1)
        else:
            stream = _ray_stream(settings, chunks, ray_address, workers, max_retries)
        bar = None
        if progress is True:
            from tqdm import tqdm

            bar = tqdm(total=n_cases, initial=n_cases - len(todo), desc="cases", unit="case", file=sys.stderr)
        n_done = sum(1 for k in results.rows if k < n_cases)
        try:
            for rows in stream:
                for row in rows:
                    if results.append(row):
                        n_done += 1
                        if bar is not None:
                            bar.update(1)
                        elif callable(progress):
                            progress(row, n_done, n_cases)
        finally:
            with contextlib.suppress(Exception):
                stream.close()
            if bar is not None:
                bar.close()
        rows = [results.rows[k] for k in sorted(results.rows) if k < n_cases]
    return summarise(rows, spec.distribution)


# --------------------------------------------------------------------------
# summary and plot
# --------------------------------------------------------------------------

Z95 = 1.959963984540054
"""The standard normal's 97.5 % quantile."""


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a success probability from ``k`` of ``n`` (95 % by default)."""
    if n <= 0:
        return (0.0, 1.0)
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if k == 0 else max(0.0, mid - half)  # the exact ends at k = 0 and k = n (not round-off)
    hi = 1.0 if k == n else min(1.0, mid + half)
    return (lo, hi)


def summarise(rows: Iterable[dict], distribution: Distribution | None = None, n_bins: int = 4) -> dict:
    """Success rate of the perturbed cases (95 % Wilson interval), the nominal case's success, and the
    failures grouped by perturbation: for each feature, ``n_bins`` equal bins over its range."""
    rows = sorted(rows, key=lambda r: r["case"])
    pert = [r for r in rows if r["case"] != 0]
    nom = [r for r in rows if r["case"] == 0]
    k = sum(bool(r["success"]) for r in pert)
    s: dict = {"cases": len(rows), "perturbed_cases": len(pert), "perturbed_successes": k,
               "perturbed_success_rate": k / len(pert) if pert else None,
               "ci95": list(wilson_interval(k, len(pert))) if pert else None,
               "nominal_success": nom[0]["success"] if nom else None,
               "failures": [r["case"] for r in rows if not r["success"]],
               "sim_s": float(sum(r.get("sim_s", 0.0) for r in rows)),
               "wall_s": float(sum(r.get("wall_s", 0.0) for r in rows))}
    ranges = (distribution or Distribution()).ranges()
    bins: dict = {}
    for name, (lo, hi) in ranges.items():
        if not hi > lo:
            continue
        edges = np.linspace(lo, hi, n_bins + 1)
        tab = []
        for i in range(n_bins):
            inside = [r for r in pert if (edges[i] <= features(r)[name] < edges[i + 1])
                      or (i == n_bins - 1 and features(r)[name] == edges[-1])]
            tab.append({"range": [float(edges[i]), float(edges[i + 1])], "cases": len(inside),
                        "failures": sum(not r["success"] for r in inside)})
        bins[name] = tab
    s["failures_by_bin"] = bins
    return s


def format_summary(s: dict) -> str:
    """The summary as text (a few lines; bins listed only for features with failures)."""
    lines = [f"{s['cases']} cases"]
    if s["perturbed_cases"]:
        lo, hi = s["ci95"]
        lines.append(f"perturbed: {s['perturbed_successes']}/{s['perturbed_cases']} succeeded = "
                     f"{100 * s['perturbed_success_rate']:.1f} % (95 % Wilson interval {100 * lo:.1f}–{100 * hi:.1f} %)")
    if s["nominal_success"] is not None:
        lines.append(f"nominal case 0: {'success' if s['nominal_success'] else 'failure'}")
    lines.append(f"failed cases: {s['failures'] if s['failures'] else 'none'}")
    for name, tab in s["failures_by_bin"].items():
        if any(b["failures"] for b in tab):
            cells = "  ".join(f"[{b['range'][0]:.3g},{b['range'][1]:.3g}): {b['failures']}/{b['cases']}" for b in tab)
            lines.append(f"  failures by {name}: {cells}")
    return "\n".join(lines)


def study_figure(rows: Sequence[dict], distribution: Distribution | None = None):
    """The outcome against each perturbation feature, a matplotlib :class:`~matplotlib.figure.Figure`:
    per feature of ``distribution.ranges()`` that varies, the max tilt after reaching the flip (deg)
    against the feature, successes green, failures red; cases that never reached the flip are drawn at
    the top of each panel; the dashed line is the criterion's hold tilt."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # lazy: only the figure needs matplotlib
    from matplotlib.figure import Figure

    names = [n for n, (lo, hi) in (distribution or Distribution()).ranges().items() if hi > lo]
    pert = [r for r in rows if r["case"] != 0] or list(rows)
    ncol = 4
    nrow = max(1, math.ceil(len(names) / ncol))
    fig = Figure(figsize=(3.2 * ncol, 2.6 * nrow))
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrow, ncol, squeeze=False)
    tilts = [r["max_tilt_after_deg"] for r in pert if r["max_tilt_after_deg"] is not None]
    top = max([30.0] + tilts) * 1.1
    for ax, name in zip(axes.flat, names, strict=False):
        for ok, colour, marker in ((True, "tab:green", "o"), (False, "tab:red", "x")):
            sel = [r for r in pert if bool(r["success"]) == ok]
            x = [features(r)[name] for r in sel]
            y = [r["max_tilt_after_deg"] if r["max_tilt_after_deg"] is not None else top for r in sel]
            ax.scatter(x, y, s=12, c=colour, marker=marker, label="success" if ok else "failure")
        ax.axhline(FLIP_AND_HOLD.hold_tilt_deg, color="0.6", lw=0.8, ls="--")
        ax.set_xlabel(name)
        ax.set_ylabel("max tilt after flip, deg")
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle("perching study: outcome against each perturbation (flip never reached: drawn at the top of "
                 "each panel)")
    fig.tight_layout()
    return fig


def plot_study(rows: Sequence[dict], path: str | os.PathLike, distribution: Distribution | None = None) -> Path:
    """:func:`study_figure` written atomically to ``path`` (.png/.pdf/.svg); returns the path."""
    p = check_output_path(path, (".png", ".pdf", ".svg"))
    fig = study_figure(rows, distribution)
    with atomic_output(p) as tmp:
        fig.savefig(tmp, format=p.suffix[1:])
    return p


# --------------------------------------------------------------------------
# optimisation populations on Ray
# --------------------------------------------------------------------------

def _cost_chunk(problem, xs: list, inner: str) -> list[float]:
    """Costs of one chunk: one exact :func:`simulate_batch` (``inner="batch"``) or the problem's cost per point."""
    if inner == "batch":
        from .optimize import BatchEvaluator

        return BatchEvaluator(problem, nthread=1, constraint="exact")(xs).tolist()
    return [float(problem.cost(np.asarray(x, dtype=float))) for x in xs]


class RayEvaluator:
    """Evaluate :mod:`aerobat_mj.optimize` populations (and finite-difference stencils) on Ray.

    The evaluator protocol of :func:`aerobat_mj.optimize.optimize`: ``evaluator(xs) -> costs``,
    ``imap_unordered(xs)`` yielding ``(index, cost)`` as chunks finish, ``close()``.  Each chunk of
    ``chunk_size`` points is one Ray task (retried ``max_retries`` times if its worker or node dies):
    with ``inner="batch"`` (the default where the native plugins are built and the problem is a gait
    or perching problem with the exact constraint) one ``simulate_batch(..., constraint="exact")``,
    whose costs equal :class:`~aerobat_mj.optimize.BatchEvaluator`'s (so ``describe()`` is the same and
    a run may be resumed with either); with ``inner="exact"`` the problem's own cost per point (the
    default process pool's costs).

    Args:
        problem: the optimisation problem (pickled once into the object store).
        address: None (a local Ray instance with ``num_cpus``), "auto" or HOST:PORT.
        chunk_size: points per task (default: the population split evenly over the cluster's CPUs).
    """

    def __init__(self, problem, *, address: str | None = None, num_cpus: int | None = None,
                 chunk_size: int | None = None, max_retries: int = 3, inner: str | None = None) -> None:
        check_ray_address(address)
        if inner is None:
            from . import native

            ok = getattr(problem, "kind", None) in ("gait", "perch") and getattr(problem, "constraint", "exact") == "exact"
            inner = "batch" if ok and native.available() else "exact"
        if inner not in ("batch", "exact"):
            raise ValueError(f"inner must be 'batch' or 'exact', got {inner!r}")
        if chunk_size is not None and not (isinstance(chunk_size, int) and chunk_size >= 1):
            raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
        self.problem = problem
        self.inner = inner
        self.chunk_size = chunk_size
        self.max_retries = max_retries
        self._session = ray_session(address, num_cpus)
        self._ray = self._session.__enter__()
        self._problem_ref = self._ray.put(problem)
        self._task = self._ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(_cost_chunk)
        self._cpus = max(1, int(self._ray.cluster_resources().get("CPU", 1)))
        if inner == "batch":
            from .optimize import BatchEvaluator

            self.describe = BatchEvaluator(problem, constraint="exact").describe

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
        size = self.chunk_size or max(1, math.ceil(len(pts) / self._cpus))
        idx = list(range(len(pts)))
        refs = {self._task.remote(self._problem_ref, [pts[i] for i in ch], self.inner): ch
                for ch in _chunks(idx, size)}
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

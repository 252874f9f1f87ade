"""Monte-Carlo studies of the perching controllers, on this machine or on a Ray cluster.

:func:`control_study` runs N perturbed perching cases (the distribution of
:class:`Distribution`, formerly ``scripts/control_study.py``'s ``draw_case``) of a
controller, writes one JSON line per finished case, resumes a file after any kill,
and summarises (success rate with a 95 % Wilson interval, failures by perturbation bin).
The results file is a :class:`~aerobat_mj.optimize.journal.Journal` (the optimiser's evaluation log
is one too); pools and Ray come from :mod:`aerobat_mj.executors`.  docs/SCALING.md has the file
format, the chunk-size measurement and cluster recipes.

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
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import perturbation
from ._atomic import atomic_output, check_output_path
from .control import FLIP_AND_HOLD, FlipAndHold
from .executors import check_ray_address, kill_pool, process_pool, ray_session
from .executors import chunks as _chunks
from .optimize.journal import Journal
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
    "probe_controller",
    "CONTROLLER_PROTOCOL",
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


CONTROLLER_PROTOCOL = ("kp", "kd", "reference", "reset", "command", "advance")
"""What a controller factory's object must have (see :func:`aerobat_mj.control.simulate_controlled`)."""


def probe_controller(spec: StudySpec) -> None:
    """Build ``spec``'s controller for case 0 on the nominal model and check it is a controller
    (:data:`CONTROLLER_PROTOCOL`), before any work: a one-line ValueError naming the spec otherwise."""
    factory = resolve_controller(spec.controller)
    try:
        ctrl = factory(spec.distribution.draw(0), _models()[0])
    except Exception as exc:  # the user's factory: any failure is its own
        raise ValueError(f"controller {spec.controller!r}: factory(case, model) failed on case 0 "
                         f"({type(exc).__name__}: {exc})") from None
    missing = [a for a in CONTROLLER_PROTOCOL if not hasattr(ctrl, a)]
    if missing:
        raise ValueError(f"controller {spec.controller!r}: factory(case, model) returned a {type(ctrl).__name__}, "
                         f"which lacks {', '.join(missing)} (a controller has {', '.join(CONTROLLER_PROTOCOL)})")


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

def _case_key(row: dict) -> int:
    """A results row's key: its case number (raises for a line that is not a row)."""
    return int(row["case"])


class ResultsFile:
    """The JSON-lines results of a study: a :class:`~aerobat_mj.optimize.journal.Journal`.

    Line 1 is the header ``{"format": FILE_FORMAT, "settings": {...}}``; each further line is one
    finished case (a row of :func:`run_case`), keyed by ``case``: a case already present is never
    written again.  The file rules are the journal's: the header is created atomically, each row
    is one write of the whole line and fsync'd, a torn last line (the only thing a kill can leave)
    is cut off on opening, a damaged complete line is refused (ValueError naming the line), and a
    file this object created is removed if the study fails before its first row.

    Raises:
        FileExistsError: ``path`` exists and ``resume`` is False.
        ValueError: ``path`` is not a results file, is damaged, or has other settings.
    """

    WHAT = "a study results file"

    def __init__(self, path: str | os.PathLike, settings: dict, *, resume: bool = False) -> None:
        self.path = Path(path)
        self.settings = settings
        self._journal = Journal(self.path, {"format": FILE_FORMAT, "settings": settings}, key=_case_key,
                                check_header=self._check_header, resume=resume, what=self.WHAT)
        self.rows: dict[int, dict] = self._journal.records

    def _check_header(self, head: dict) -> None:
        if head.get("format") != FILE_FORMAT:
            raise ValueError(f"{self.path} is not a study results file (format {FILE_FORMAT!r}); choose another --out")
        if head.get("settings") != self.settings:
            raise ValueError(f"{self.path} was written with other settings {json.dumps(head.get('settings'))}; "
                             f"rerun with those or choose another --out")

    def append(self, row: dict) -> bool:
        """Write ``row`` unless its case is already in the file; True if written."""
        return self._journal.append(row)

    def close(self) -> None:
        self._journal.close()

    def __enter__(self) -> ResultsFile:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self._journal.__exit__(exc_type, exc, tb)


def read_results(path: str | os.PathLike) -> tuple[dict, list[dict]]:
    """(settings, rows sorted by case) of a results file, without changing it (a torn last line is
    ignored, not cut off; a damaged line raises ValueError)."""
    head, rows = Journal.read(path, _case_key, ResultsFile.WHAT)
    return head.get("settings"), [rows[k] for k in sorted(rows)]


# --------------------------------------------------------------------------
# executors: each yields lists of rows as chunks finish
# --------------------------------------------------------------------------

def _local_stream(settings: dict, chunks: list[list[int]], workers: int) -> Iterator[list[dict]]:
    if workers <= 1:
        for ch in chunks:
            yield run_chunk(settings, ch)
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    pool = process_pool(workers, mp.get_context("fork"))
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
        kill_pool(pool)  # a chunk may take seconds: do not wait for it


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
    spec = StudySpec(controller, distribution or Distribution(seed=seed), horizon, hold)
    probe_controller(spec)  # fails here, before any work, if it does not import or make a controller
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

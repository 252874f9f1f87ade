"""``aerobat study control``: Monte-Carlo perching studies, local or on Ray (argument parsing and printing only)."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import signal
import sys
from pathlib import Path

from ..params import PAPER_T0
from .args import (
    DefaultsHelpFormatter,
    Vector3Action,
    alternatives,
    nonnegative_float,
    nonnegative_int,
    output_file,
    positive_float,
    positive_int,
    user_input,
)
from .control import CONTROLLERS

__all__ = ["register"]

DEFAULT_OUT = Path("out") / "study_control.jsonl"


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM stops the study as Ctrl-C does (workers killed, the results file left valid)."""

    def handler(signum, frame):
        raise KeyboardInterrupt

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _saved(out: Path, n_cases: int) -> str:
    """What an interrupted study left: the cases saved in ``out`` and how to continue."""
    from .. import studies  # lazy: the study imports MuJoCo (see aerobat_mj.cli)

    try:
        _, rows = studies.read_results(out)
    except (OSError, ValueError):
        return "no case had finished, so nothing was saved"
    k = len([r for r in rows if r["case"] < n_cases])
    return f"{k} of {n_cases} cases saved in {out}; run the same command with --resume to continue"


def _cmd(args: argparse.Namespace) -> int:
    from .. import studies  # lazy: the study imports MuJoCo (see aerobat_mj.cli)

    studies.check_ray_address(args.ray_address)
    if args.executor == "local" and args.ray_address is not None:
        raise ValueError("--ray-address needs --executor ray")
    # one option per field of the distribution, each with the field's name as its dest
    dist = studies.Distribution(**{f.name: getattr(args, f.name) for f in dataclasses.fields(studies.Distribution)})
    with user_input("--controller", args.controller, "attitude, pid, or a module:factory(case, model) returning "
                    "a controller"):
        studies.probe_controller(studies.StudySpec(args.controller, dist, args.horizon, args.hold))
    out = args.out
    if out == DEFAULT_OUT and not out.parent.is_dir():
        out.parent.mkdir(parents=True)
    try:
        with _sigterm_as_interrupt():
            summary = studies.control_study(
                args.cases, controller=args.controller, distribution=dist, horizon=args.horizon, hold=args.hold,
                executor=args.executor, workers=args.workers, ray_address=args.ray_address,
                chunk_size=args.chunk_size, max_retries=args.max_retries, out=out, resume=args.resume,
                progress=not args.no_progress)
    except KeyboardInterrupt:
        print(f"aerobat study: interrupted; {_saved(out, args.cases)}", file=sys.stderr, flush=True)
        return 130
    print(studies.format_summary(summary))
    print(f"results in {out}")
    if args.json:
        print(json.dumps(summary, indent=1))
    if args.plot is not None:
        _, rows = studies.read_results(out)
        print(f"wrote {studies.plot_study(rows[:args.cases], args.plot, dist)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("study", help="Monte-Carlo studies (control: the perching controllers under perturbations), "
                                     "on this machine or a Ray cluster")
    kinds = s.add_subparsers(dest="study", required=True, parser_class=type(s))
    c = kinds.add_parser("control", help="N perturbed perching cases of a controller",
                         formatter_class=DefaultsHelpFormatter,
                         description="Distribution, file format and cluster use: docs/SCALING.md.")
    c.add_argument("--cases", type=positive_int, default=100, help="cases including the nominal case 0")
    c.add_argument("--controller", default="attitude",
                   help=f"{alternatives((*CONTROLLERS, 'module:callable'))} (a factory(case, model) returning a "
                        f"controller; the built-in ones are aerobat_mj.studies.CONTROLLERS)")
    c.add_argument("--seed", type=nonnegative_int, default=2024, help="the distribution's seed")
    c.add_argument("--mass-spread", type=nonnegative_float, default=0.1,
                   help="each body's mass and inertia × U(1 − s, 1 + s)")
    c.add_argument("--wind", action=Vector3Action, default=(-2.0, 0.0, 0.0), help="mean air velocity, m/s")
    c.add_argument("--wind-spread", type=nonnegative_float, default=1.0, help="wind + U(−s, s)³ m/s")
    c.add_argument("--phase-spread", type=nonnegative_float, default=1.0,
                   help="gait shifted by U(0, s) wingbeats (the phase at t0)")
    c.add_argument("--noise-attitude", dest="noise_attitude_deg", type=nonnegative_float, default=1.0,
                   help="attitude sensor noise σ, deg per axis")
    c.add_argument("--noise-rate", type=nonnegative_float, default=0.1, help="rate sensor noise σ, rad/s per axis")
    c.add_argument("--t0", type=positive_float, default=PAPER_T0, help="manoeuvre start, s")
    c.add_argument("--t0-spread", type=nonnegative_float, default=0.0, help="t0 + U(−s, s) s")
    c.add_argument("--horizon", type=positive_float, default=1.45, help="s simulated after t0")
    c.add_argument("--hold", type=positive_float, default=1.0, help="s the inverted hold is judged over")
    c.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="local: processes on this machine; ray: a Ray instance or cluster")
    c.add_argument("--workers", type=positive_int, default=None,
                   help="local processes (1: this process) or local Ray CPUs (default: all cores)")
    c.add_argument("--ray-address", default=None,
                   help="with --executor ray: 'auto' or HOST:PORT joins that cluster (default: start a local Ray)")
    c.add_argument("--chunk-size", type=positive_int, default=None, help="cases per task (default 2, docs/SCALING.md)")
    c.add_argument("--max-retries", type=nonnegative_int, default=3, help="ray: retries of a task whose node died")
    c.add_argument("--out", type=output_file((".jsonl",), "the study results"), default=DEFAULT_OUT,
                   help="results, one JSON line per case; never overwritten (use --resume)")
    c.add_argument("--resume", action="store_true", help="continue --out: finished cases are skipped")
    c.add_argument("--plot", type=output_file((".png", ".pdf", ".svg"), "the study figure"), default=None,
                   help="write a figure of the outcome against each perturbation")
    c.add_argument("--json", action="store_true", help="also print the summary as JSON")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(func=_cmd)

"""``aerobat optimize gait|perch`` (argument parsing and printing only).

The ``--method`` choices and their help come from the optimiser registry
(:data:`aerobat_mj.optimize.optimisers.OPTIMISERS`), and the search options (``--max-iter``,
``--popsize``, ``--sigma``, ``--seed``, ``--fd-step``: their checks, defaults and the ranges in
``--help``) from its :data:`~aerobat_mj.optimize.optimisers.SETTINGS`, so an optimiser or a setting
added there is on the command line with no change here.  The registry module loads only numpy, so
reading it keeps ``aerobat --help`` fast.  Every option is checked before
anything is created or started (exit 2, one line naming the option, the value and the fix).
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

import numpy as np

from ..executors import check_ray_address
from ..gaitfile import load_k1_deg
from ..optimize.optimisers import OPTIMISERS, SETTINGS, Setting
from .args import DefaultsHelpFormatter, positive_float, positive_int

__all__ = ["register", "EVALUATORS"]

EVALUATORS = ("exact", "batch", "ray")
"""``--evaluator``: a process pool over the exact simulator, one native batch per population, or Ray."""

BATCH_CONSTRAINTS = ("exact", "pd")
"""``--batch-constraint``: :data:`aerobat_mj.optimize.evaluators.BATCH_CONSTRAINTS`, written out because
that module loads the engine, which ``--help`` must not (tests/test_optimize_cli.py checks they agree)."""


def _setting_type(setting: Setting):
    """argparse type: a value of ``setting``'s kind in its range (the optimiser's own check)."""

    def parse(text: str):
        try:
            value = setting.kind(text)
        except ValueError:
            value = None
        if value is None or not setting.admits(value):
            why = f" ({setting.why})" if setting.why else ""
            raise argparse.ArgumentTypeError(f"expected {setting.describe()}{why}, got {text!r}")
        return value

    parse.__name__ = setting.name
    return parse


def _check_combinations(args: argparse.Namespace) -> None:
    """Options that are only meaningful together (checked before anything is created)."""
    if args.batch_constraint is not None and args.evaluator != "batch":
        raise ValueError("--batch-constraint needs --evaluator batch")
    if args.ray_address is not None and args.evaluator != "ray":
        raise ValueError("--ray-address needs --evaluator ray")
    check_ray_address(args.ray_address)


def _evaluator(args, problem):
    """The evaluator of ``--evaluator`` (None: the driver's process pool over the exact simulator)."""
    if args.evaluator == "batch":
        from ..optimize import BatchEvaluator  # lazy: the engine imports MuJoCo (see aerobat_mj.cli)

        return BatchEvaluator(problem, nthread=args.workers, constraint=args.batch_constraint)
    if args.evaluator == "ray":
        from ..optimize import RayEvaluator  # lazy: Ray and the engine

        return RayEvaluator(problem, address=args.ray_address, num_cpus=args.workers)
    return None


def _k1_from(path: str | None):
    """k1 (degrees) of ``--gait`` through the one gait loader (:mod:`aerobat_mj.gaitfile`), or None."""
    if path is None:
        return None
    return tuple(float(v) for v in load_k1_deg(path))


DEFAULT_OUT_DIR = Path("out")
"""Where results go without --out (never the tracked ``results/``)."""


def _out_path(args: argparse.Namespace) -> Path:
    """The result JSON, checked against --resume before any work (one-line errors)."""
    from ..optimize.driver import check_output, evaluation_log_path  # lazy: the driver imports the engine

    if args.out is None:
        out = DEFAULT_OUT_DIR / f"{args.problem}_{args.method}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
    else:
        out = Path(args.out)
    out = check_output(out)
    log = evaluation_log_path(out)
    if args.resume and not log.exists():
        raise ValueError(f"--resume: nothing to resume, {log} does not exist; "
                         f"run without --resume to start a new run at {out}")
    if not args.resume and log.exists():
        raise ValueError(f"{log} exists; pass --resume to continue it, or choose a new --out")
    if not args.resume and out.exists():
        raise ValueError(f"{out} exists (with no evaluation log to resume); choose a new --out, or delete it")
    return out


def _check_start(spec: str, k1, problem) -> None:
    lo, hi = np.asarray(problem.lower), np.asarray(problem.upper)
    bad = [f"{nm}={v:g}" for nm, v, a, b in zip(problem.names, k1, lo, hi, strict=True) if not a <= v <= b]
    if bad:
        raise ValueError(f"--gait {spec}: k1 {', '.join(bad)} (deg) lies outside the optimisation bounds "
                         f"(aerobat_mj.optimize.GAIT_BOUNDS_DEG); start from a gait inside them")


def _problem(args: argparse.Namespace):
    """(problem, x0) of the command line (x0 None: the problem's own start)."""
    from ..optimize import GaitProblem, PerchProblem  # lazy: MuJoCo

    aero = None if args.aero == "none" else args.aero
    if args.problem == "gait":
        problem = GaitProblem(duration=args.duration, aero=aero)
        x0 = None
        if args.gait is not None:  # the starting point of the search
            x0 = _k1_from(args.gait)
            _check_start(args.gait, x0, problem)
        return problem, x0
    kw = {}
    k1 = _k1_from(args.gait)
    if k1 is not None:
        kw["k1_deg"] = k1
    return PerchProblem(aero=aero, feedforward=not args.literal_constraint, literal_rate=args.literal_rate,
                        roll_sign=args.roll_sign, **kw), None


def _interrupted(exc) -> int:
    # the run is stopped and its log closed: further signals must not interrupt the exit
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    if exc.log_path is None:
        tail = "nothing was logged yet; run the same command again to start"
    else:
        tail = f"{exc.n_logged} evaluations saved in {exc.log_path}; run the same command with --resume to continue"
    print(f"aerobat optimize: interrupted by {exc.signal_name}; {tail}", file=sys.stderr, flush=True)
    return exc.exit_code


def _cmd(args: argparse.Namespace) -> int:
    from ..optimize import OptimizationInterrupted, optimize  # lazy: MuJoCo

    _check_combinations(args)
    problem, x0 = _problem(args)
    out = _out_path(args)
    evaluator = _evaluator(args, problem)
    try:
        res = optimize(problem, method=args.method, out=out, resume=args.resume, evaluator=evaluator,
                       workers=args.workers, x0=x0, progress=not args.quiet, **_search_settings(args))
    except OptimizationInterrupted as exc:
        return _interrupted(exc)
    finally:
        if evaluator is not None:
            evaluator.close()
    names = res.params["names"]
    print(f"{args.problem} optimum after {res.n_iterations} iterations, {res.n_evaluations} evaluations "
          f"({res.wall_time_s:.0f} s): cost {res.cost:.6g} (start {res.cost0:.6g})")
    for nm, v in zip(names, res.x, strict=True):
        print(f"  {nm:8s} {v:10.4f}{' s' if nm == 't0' else ' deg'}")
    print(f"wrote {out}")
    return 0


def _add_search_options(s: argparse.ArgumentParser) -> None:
    """--method and one option per search setting, from the registry."""
    s.add_argument("--method", choices=list(OPTIMISERS), default=next(iter(OPTIMISERS)),
                   help="; ".join(f"{o.name}: {o.summary}" for o in OPTIMISERS.values()))
    for st in SETTINGS.values():
        dflt = f" (default: {st.none_means})" if st.default is None and st.none_means else ""
        s.add_argument(st.option, dest=st.name, metavar=st.option[2:].upper().replace("-", "_"),
                       type=_setting_type(st), default=st.default, help=f"{st.label}, {st.range_text()}{dflt}")


def _search_settings(args: argparse.Namespace) -> dict:
    """The search settings of the command line, as keywords of optimize()."""
    return {name: getattr(args, name) for name in SETTINGS}


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("optimize", help="the paper's gait (eq. optimizer) or perching (eq. optimizer_2) optimisation",
                       formatter_class=DefaultsHelpFormatter)
    s.add_argument("problem", choices=["gait", "perch"], help="gait: k1 (11 angles); perch: k2 (t0 and 4 offsets)")
    s.add_argument("--out", default=None,
                   help="result JSON; its evaluation log (.evals.jsonl) and checkpoint (.checkpoint.json) go next "
                        "to it. An existing log is never overwritten: pass --resume or choose a new --out "
                        f"(default {DEFAULT_OUT_DIR}/<problem>_<method>.json)")
    s.add_argument("--resume", action="store_true",
                   help="continue the run logged next to --out with the same settings (only --max-iter may "
                        "change); refused if there is no log. Ctrl-C (exit 130) or SIGTERM (143) stops a run "
                        "within about a second, keeping every finished evaluation for --resume")
    _add_search_options(s)
    s.add_argument("--workers", type=positive_int, default=None,
                   help="processes (exact), threads (batch) or local Ray CPUs, ≥ 1 (default: all cores)")
    s.add_argument("--evaluator", choices=list(EVALUATORS), default="exact",
                   help="exact: one simulation per evaluation in a process pool; batch: each population at "
                        "once on MuJoCo's native engine (the exact constraint with RK4 where the native "
                        "plugins are built, else PD servos); ray: each population in chunks on Ray, one "
                        "exact batch per chunk (docs/SCALING.md)")
    s.add_argument("--batch-constraint", choices=list(BATCH_CONSTRAINTS), default=None,
                   help="with --evaluator batch: exact (the default where the native plugins are built: "
                        "RK4 at 0.2 ms) or pd (the gait plugin's servo law, implicitfast at 0.1 ms: the cheap "
                        "approximate search of docs/BATCH.md)")
    s.add_argument("--ray-address", default=None,
                   help="with --evaluator ray: 'auto' or HOST:PORT joins that cluster (default: start a local Ray)")
    s.add_argument("--duration", type=positive_float, default=2.0, help="gait: simulated s per evaluation, > 0")
    s.add_argument("--aero", choices=["quasi-steady", "paper", "none"], default="quasi-steady",
                   help="wing aerodynamics reading")
    s.add_argument("--gait", default=None,
                   help="gait: the starting point (x0) of the search; perch: the gait to superimpose the "
                        "offsets on. 'paper', a JSON with k1_deg, or an `aerobat optimize gait` result "
                        "(default: the paper's k1)")
    s.add_argument("--literal-rate", action="store_true", help="perch: the paper's printed φ̇_r (half the derivative)")
    s.add_argument("--literal-constraint", action="store_true",
                   help="perch: closed-loop constraint without θ̈_r feed-forward (the paper's printed form)")
    s.add_argument("--roll-sign", type=float, choices=[-1.0, 1.0], default=-1.0, help="perch: direction of the flip")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd)

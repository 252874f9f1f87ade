"""``aerobat optimize gait|perch`` (argument parsing and printing only)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["register"]


def _evaluator(args, problem):
    if args.evaluator == "batch":
        from .batch import BatchEvaluator

        return BatchEvaluator(problem, nthread=args.workers)
    return None  # process pool over the exact simulator


def _k1_from(path: str | None):
    if path is None:
        return None
    data = json.loads(Path(path).read_text())
    k1 = data.get("params", {}).get("k1_deg") or data.get("k1_deg")
    if k1 is None:
        raise ValueError(f"{path} holds no k1_deg (a result of `aerobat optimize gait`, or {{'k1_deg': [...]}})")
    return tuple(float(v) for v in k1)


def _cmd(args: argparse.Namespace) -> int:
    from .optimize import GaitProblem, PerchProblem, optimize

    aero = None if args.aero == "none" else args.aero
    if args.problem == "gait":
        problem = GaitProblem(duration=args.duration, aero=aero)
    else:
        kw = {}
        k1 = _k1_from(args.gait)
        if k1 is not None:
            kw["k1_deg"] = k1
        problem = PerchProblem(aero=aero, feedforward=not args.literal_constraint,
                               literal_rate=args.literal_rate, roll_sign=args.roll_sign, **kw)
    out = Path(args.out or f"results/{args.problem}_{args.method}.json")
    if not out.parent.exists():
        raise FileNotFoundError(f"output directory {out.parent} does not exist; create it first")
    res = optimize(problem, method=args.method, out=out, resume=args.resume, max_iter=args.max_iter,
                   evaluator=_evaluator(args, problem), workers=args.workers, popsize=args.popsize,
                   sigma0=args.sigma, seed=args.seed, progress=not args.quiet)
    names = res.params["names"]
    print(f"{args.problem} optimum after {res.n_iterations} iterations, {res.n_evaluations} evaluations "
          f"({res.wall_time_s:.0f} s): cost {res.cost:.6g} (start {res.cost0:.6g})")
    for nm, v in zip(names, res.x, strict=True):
        print(f"  {nm:8s} {v:10.4f}{' s' if nm == 't0' else ' deg'}")
    print(f"wrote {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("optimize", help="the paper's gait (eq. optimizer) or perching (eq. optimizer_2) optimisation")
    s.add_argument("problem", choices=["gait", "perch"])
    s.add_argument("--method", choices=["cmaes", "trust-constr"], default="cmaes",
                   help="cmaes (derivative-free) or trust-constr (interior point, as the paper)")
    s.add_argument("--out", default=None, help="result JSON (default results/<problem>_<method>.json)")
    s.add_argument("--resume", action="store_true", help="continue the run logged next to --out")
    s.add_argument("--max-iter", type=int, default=40)
    s.add_argument("--workers", type=int, default=None, help="processes / threads (default: all cores)")
    s.add_argument("--evaluator", choices=["exact", "batch"], default="exact",
                   help="exact: Lagrange-multiplier simulations in a process pool; batch: PD servos on mujoco.batch")
    s.add_argument("--popsize", type=int, default=None, help="CMA-ES population")
    s.add_argument("--sigma", type=float, default=0.1, help="CMA-ES initial step, fraction of the bounds")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--duration", type=float, default=2.0, help="gait: simulated s per evaluation")
    s.add_argument("--aero", choices=["quasi-steady", "paper", "none"], default="quasi-steady")
    s.add_argument("--gait", default=None, help="perch: gait result JSON to superimpose on (default: paper k1)")
    s.add_argument("--literal-rate", action="store_true", help="perch: the paper's printed φ̇_r (half the derivative)")
    s.add_argument("--literal-constraint", action="store_true",
                   help="perch: closed-loop constraint without θ̈_r feed-forward (the paper's printed form)")
    s.add_argument("--roll-sign", type=float, choices=[-1.0, 1.0], default=-1.0)
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_cmd)

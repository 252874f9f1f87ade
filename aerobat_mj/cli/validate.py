"""``aerobat validate``: MuJoCo vs the SO(3) reference (argument parsing and printing only)."""

from __future__ import annotations

import argparse
import json

from .._atomic import atomic_output, json_default
from ..gaitfile import load_gait
from .args import (
    DefaultsHelpFormatter,
    add_wind_arg,
    nonnegative_float,
    output_file,
    positive_float,
    positive_int,
)

__all__ = ["register"]


def _cmd(args: argparse.Namespace) -> int:
    from ..validate import TOLERANCES, validate  # lazy: the engine and the reference import MuJoCo

    gait = load_gait(args.gait)
    rep = validate(gait, duration=args.duration, aero=None if args.aero == "none" else args.aero,
                   wind=tuple(args.wind), n_states=args.states, cost_duration=args.cost_duration,
                   verbose=not args.quiet)
    scale = args.tolerance_scale
    limits = {k: tol * scale for k, tol in TOLERANCES.items()}
    failures = [k for k, tol in limits.items() if not (getattr(rep, k) <= tol)]
    print(rep)
    if scale != 1.0:
        print(f"--tolerance-scale {scale:g}: the verdict below uses the limits above × {scale:g}")
    if args.json:
        doc = rep.to_json()
        doc["tolerances"], doc["failures"], doc["tolerance_scale"] = limits, failures, scale
        with atomic_output(args.json) as tmp:
            tmp.write_text(json.dumps(doc, indent=1, default=json_default) + "\n")
        print(f"wrote {args.json}")
    if failures:
        print(f"validation FAILED: {', '.join(f'{k} {getattr(rep, k):.3e} > {limits[k]:.1e}' for k in failures)}")
        return 1
    print("validation passed")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("validate", help="cross-validate MuJoCo against the independent SO(3) reference model "
                                        "(exit status 1 if a difference exceeds its limit)",
                       formatter_class=DefaultsHelpFormatter)
    s.add_argument("--gait", default="paper",
                   help="'paper', a JSON with k1_deg, or an `aerobat optimize gait` result/checkpoint")
    s.add_argument("--duration", type=positive_float, default=0.3, help="trajectory comparison horizon, s")
    s.add_argument("--cost-duration", type=positive_float, default=None,
                   help="also compare the gait cost over this horizon, s (2 = the paper's; ~1 min)")
    s.add_argument("--aero", choices=["quasi-steady", "paper", "none"], default="quasi-steady",
                   help="wing aerodynamics reading")
    add_wind_arg(s)
    s.add_argument("--states", type=positive_int, default=100, help="random states for M, h and aero")
    s.add_argument("--tolerance-scale", type=nonnegative_float, default=1.0,
                   help="multiply every pass/fail limit by this (0.1 demands 10x closer agreement)")
    s.add_argument("--json", type=output_file((".json",), "the report"), default=None, help="write the report here")
    s.add_argument("--quiet", action="store_true", help="no progress lines")
    s.set_defaults(func=_cmd)

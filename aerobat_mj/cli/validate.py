"""``aerobat validate``: MuJoCo vs the SO(3) reference (argument parsing and printing only).

The report goes to stdout.  On stderr: a one-line estimate of the wall time first (unless
``--quiet``), then a line at each phase's start and end when stderr is a terminal or with
``--progress``.  A check longer than :data:`aerobat_mj.validate.MAX_REFERENCE_SIM_S` of the
reference model is refused before anything runs unless ``--allow-long``.
"""

from __future__ import annotations

import argparse
import json
import sys

from .._atomic import atomic_output, json_default
from ..gaitfile import load_gait
from .args import (
    DefaultsHelpFormatter,
    add_wind_arg,
    fmt,
    lazy_help,
    nonnegative_float,
    output_file,
    positive_float,
    positive_int,
)

__all__ = ["register"]


class _Progress:
    """validate()'s progress lines on stderr: the first (the estimate) always, the others if ``all_lines``."""

    def __init__(self, all_lines: bool) -> None:
        self.all_lines, self.n = all_lines, 0

    def __call__(self, line: str) -> None:
        if self.all_lines or self.n == 0:
            print(line, file=sys.stderr, flush=True)
        self.n += 1


def _cmd(args: argparse.Namespace) -> int:
    from ..validate import check_length, validate  # lazy: the engine and the reference import MuJoCo

    gait = load_gait(args.gait)
    check_length(args.duration, args.cost_duration, args.allow_long, n_states=args.states,
                 names=("--duration", "--cost-duration", "--states", "--allow-long"))
    progress = None if args.quiet else _Progress(args.progress or sys.stderr.isatty())
    rep = validate(gait, duration=args.duration, aero=None if args.aero == "none" else args.aero,
                   wind=tuple(args.wind), n_states=args.states, cost_duration=args.cost_duration,
                   progress=progress, allow_long=True)
    scale = args.tolerance_scale
    limits = rep.limits(scale)
    failures = rep.failures_at(scale)
    print(rep.format(scale))
    if args.json:
        doc = rep.to_json()
        doc["tolerances"], doc["failures"], doc["tolerance_scale"] = limits, failures, scale
        with atomic_output(args.json) as tmp:
            tmp.write_text(json.dumps(doc, indent=1, default=json_default) + "\n")
        print(f"wrote {args.json}")
    if failures:
        print("validation FAILED: " + ", ".join(f"{k} {fmt(abs(getattr(rep, k)), '.3e')} > {limits[k]:.2g}"
                                                  for k in failures)
              + (f" (limits × {scale:g})" if scale != 1.0 else ""))
        return 1
    print("validation passed" + (f" (limits × {scale:g})" if scale != 1.0 else ""))
    return 0


def _allow_long_help() -> str:
    """The ``--allow-long`` help, with the limits read from aerobat_mj.validate (only when shown)."""
    from ..validate import MAX_REFERENCE_SIM_S, MAX_STATES, REFERENCE_S_PER_SIM_S  # lazy: imports MuJoCo

    return (f"run a check whose reference model would simulate more than {MAX_REFERENCE_SIM_S:g} s "
            f"(validate.MAX_REFERENCE_SIM_S: the longer of --duration and --cost-duration, plus --cost-duration "
            f"again; about {REFERENCE_S_PER_SIM_S:g} s of wall time per simulated second idle) or compare more than "
            f"{MAX_STATES} --states (validate.MAX_STATES), instead of refusing it")


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("validate", help="cross-validate MuJoCo against the independent SO(3) reference model "
                                        "(exit status 1 if a difference exceeds its limit)",
                       formatter_class=DefaultsHelpFormatter)
    s.add_argument("--gait", default="paper",
                   help="'paper', a JSON with k1_deg, or an `aerobat optimize gait` result/checkpoint")
    s.add_argument("--duration", type=positive_float, default=0.3, help="trajectory comparison horizon, s")
    s.add_argument("--cost-duration", type=positive_float, default=None,
                   help="also compare the gait cost over this horizon, s (2 = the paper's; about 30 s of wall "
                        "time idle, as the reference model runs 2 × 2 s)")
    lazy_help(s.add_argument("--allow-long", action="store_true", help="run a long check instead of refusing it"),
              _allow_long_help)
    s.add_argument("--aero", choices=["quasi-steady", "paper", "none"], default="quasi-steady",
                   help="wing aerodynamics reading")
    add_wind_arg(s)
    s.add_argument("--states", type=positive_int, default=100, help="random states for M, h and aero")
    s.add_argument("--tolerance-scale", type=nonnegative_float, default=1.0,
                   help="multiply every pass/fail limit by this (0.1 demands 10x closer agreement)")
    s.add_argument("--json", type=output_file((".json",), "the report"), default=None, help="write the report here")
    s.add_argument("--progress", action="store_true",
                   help="a line at each phase's start and end on stderr even when it is not a terminal")
    s.add_argument("--quiet", action="store_true", help="nothing on stderr (no estimate, no progress lines)")
    s.set_defaults(func=_cmd)

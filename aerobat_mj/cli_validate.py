"""``aerobat validate``: MuJoCo vs the SO(3) reference (argument parsing and printing only)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["register"]


def _cmd(args: argparse.Namespace) -> int:
    from ._atomic import atomic_output, json_default
    from .cli_commands import load_gait
    from .validate import validate

    if args.json and not Path(args.json).parent.exists():
        raise FileNotFoundError(f"output directory {Path(args.json).parent} does not exist; create it first")
    rep = validate(load_gait(args.gait), duration=args.duration, aero=None if args.aero == "none" else args.aero,
                   wind=tuple(args.wind), n_states=args.states, cost_duration=args.cost_duration,
                   verbose=not args.quiet)
    print(rep)
    if args.json:
        with atomic_output(args.json) as tmp:
            tmp.write_text(json.dumps(rep.to_json(), indent=1, default=json_default) + "\n")
        print(f"wrote {args.json}")
    if not rep.ok:
        print(f"validation FAILED: {', '.join(rep.failures)}")
        return 1
    print("validation passed")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("validate", help="cross-validate MuJoCo against the independent SO(3) reference model")
    s.add_argument("--gait", default="paper", help="'paper' or a JSON with k1_deg")
    s.add_argument("--duration", type=float, default=0.3, help="trajectory comparison horizon, s")
    s.add_argument("--cost-duration", type=float, default=None,
                   help="also compare the gait cost over this horizon (2 = the paper's; ~1 min)")
    s.add_argument("--aero", choices=["quasi-steady", "paper", "none"], default="quasi-steady")
    s.add_argument("--wind", type=float, nargs=3, default=[-2.0, 0.0, 0.0])
    s.add_argument("--states", type=int, default=100, help="random states for M, h and aero")
    s.add_argument("--json", default=None, help="write the report here")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_cmd)

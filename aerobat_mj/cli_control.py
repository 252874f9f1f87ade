"""``aerobat control <name>``: closed-loop perching runs (argument parsing and printing only)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

__all__ = ["register", "CONTROLLERS"]

CONTROLLERS: dict = {}
"""name → factory(args) returning a controller; extended by other controller modules."""


def _pid_factory(args):
    from .control import JointPID

    return JointPID(_reference(args), kp=args.kp, kd=args.kd, ki=args.ki)


CONTROLLERS["pid"] = _pid_factory


def _reference(args):
    from .gait import FlappingGait, PerchingGait, PerchingOffset

    k1 = None
    if args.gait:
        data = json.loads(Path(args.gait).read_text())
        k1 = data.get("params", {}).get("k1_deg") or data.get("k1_deg")
    base = FlappingGait.from_k1(k1) if k1 is not None else FlappingGait.paper()
    if args.perch:
        data = json.loads(Path(args.perch).read_text())
        k2 = data.get("params", {}).get("k2") or data.get("k2")
        off = PerchingOffset(d=np.deg2rad(k2["d_deg"]), t0=k2["t0"])
    else:
        off = PerchingOffset.paper()
    return PerchingGait(base, off)


def _cmd(args: argparse.Namespace) -> int:
    from .control import perching_outcome, simulate_controlled
    from .gait import RollTarget

    if args.out and not Path(args.out).parent.exists():
        raise FileNotFoundError(f"output directory {Path(args.out).parent} does not exist; create it first")
    ctrl = CONTROLLERS[args.name](args)
    tr = simulate_controlled(ctrl, args.duration, aero=None if args.aero == "none" else args.aero,
                             stop_on_divergence=False)
    t0 = ctrl.reference.offset.t0 if hasattr(ctrl.reference, "offset") else 1.0724
    target = RollTarget(t0=t0, sign=args.roll_sign)
    tr.meta["roll_target"] = {"t0": target.t0, "T": target.T, "sign": target.sign}
    out = perching_outcome(tr, target)
    roll = np.rad2deg(np.unwrap(tr.euler[:, 0]))
    i0 = int(np.searchsorted(tr.time, t0))
    print(f"controller {args.name}: simulated {tr.time[-1]:.3f} s"
          + (f" (diverged at {tr.meta['diverged_at']:.3f} s)" if tr.meta.get("diverged_at") else ""))
    print(f"  roll change from t0: min {np.min(roll[i0:] - roll[i0]):+.1f} deg, max {np.max(roll[i0:] - roll[i0]):+.1f} deg")
    print(f"  reached 180±10 deg within 0.4 s: {out.reached}" + (f" at t = {out.t_reached:.3f} s" if out.reached else ""))
    print(f"  held for 1 s (|ω| < 2 rad/s, within 15 deg of inverted): {out.held} "
          f"(max rate {out.max_rate_after:.2f} rad/s, max tilt {out.max_tilt_after:.1f} deg)")
    print(f"  roll-rate tracking RMS over [t0, t0+2T]: {out.tracking_rms:.3f} rad/s")
    print(f"  max joint tracking error: {np.rad2deg(np.abs(tr.joints - tr.target).max()):.1f} deg")
    if args.out:
        print(f"saved {tr.save(args.out)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("control", help="closed-loop perching with a controller (pid: the paper's Section V)")
    s.add_argument("name", choices=sorted(CONTROLLERS), help="controller")
    s.add_argument("--duration", type=float, default=2.5, help="simulated s (default %(default)s)")
    s.add_argument("--gait", default=None, help="gait result JSON (default: paper k1)")
    s.add_argument("--perch", default=None, help="perching result JSON (default: paper k2)")
    s.add_argument("--kp", type=float, default=0.0012)
    s.add_argument("--kd", type=float, default=0.0012)
    s.add_argument("--ki", type=float, default=0.006)
    s.add_argument("--aero", choices=["quasi-steady", "paper", "none"], default="quasi-steady")
    s.add_argument("--roll-sign", type=float, choices=[-1.0, 1.0], default=-1.0)
    s.add_argument("--out", default=None, help="save the trajectory (.npz)")
    s.set_defaults(func=_cmd)

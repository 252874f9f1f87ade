"""``aerobat control <name>``: closed-loop perching runs (argument parsing and printing only)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

__all__ = ["register", "CONTROLLERS", "make_controller"]

CONTROLLERS: dict = {}
"""name → factory(args) returning a controller; extended by other controller modules."""


def _base_gait(args):
    from .control import PhaseShiftedGait
    from .gait import FlappingGait

    k1 = None
    if args.gait:
        data = json.loads(Path(args.gait).read_text())
        k1 = data.get("params", {}).get("k1_deg") or data.get("k1_deg")
    base = FlappingGait.from_k1(k1) if k1 is not None else FlappingGait.paper()
    phase = getattr(args, "phase", 0.0) or 0.0
    if not np.isfinite(phase):
        raise ValueError(f"--phase must be a finite number of wingbeats, got {phase!r}")
    return PhaseShiftedGait(base, phase * base.period) if phase else base


def _offset(args):
    from .gait import PerchingOffset

    if args.perch:
        data = json.loads(Path(args.perch).read_text())
        k2 = data.get("params", {}).get("k2") or data.get("k2")
        return PerchingOffset(d=np.deg2rad(k2["d_deg"]), t0=k2["t0"])
    return PerchingOffset.paper()


def _reference(args):
    from .gait import PerchingGait

    return PerchingGait(_base_gait(args), _offset(args))


def _pid_factory(args):
    from .control import JointPID

    return JointPID(_reference(args), kp=args.kp, kd=args.kd, ki=args.ki)


def _attitude_factory(args):
    from .control import AttitudeParams, PerchingAttitudeController

    for name in ("noise_attitude", "noise_rate"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"--{name.replace('_', '-')} must be a finite non-negative number, got {v!r}")
    return PerchingAttitudeController(_base_gait(args), _offset(args).t0, AttitudeParams(roll_sign=args.roll_sign),
                                      noise_attitude=np.deg2rad(args.noise_attitude), noise_rate=args.noise_rate,
                                      seed=args.seed)


CONTROLLERS["pid"] = _pid_factory
CONTROLLERS["attitude"] = _attitude_factory


def make_controller(name: str, args: argparse.Namespace):
    """The controller ``name`` built from parsed arguments; ValueError for an unknown name."""
    try:
        factory = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; choose one of {sorted(CONTROLLERS)}") from None
    return factory(args)


def _cmd(args: argparse.Namespace) -> int:
    from .control import perching_outcome, relative_attitude, simulate_controlled
    from .gait import RollTarget

    if args.out and not Path(args.out).parent.exists():
        raise FileNotFoundError(f"output directory {Path(args.out).parent} does not exist; create it first")
    wind = np.asarray(args.wind, dtype=float)
    if wind.shape != (3,) or not np.all(np.isfinite(wind)):
        raise ValueError(f"--wind must be three finite numbers (m/s), got {args.wind!r}")
    ctrl = make_controller(args.name, args)
    tr = simulate_controlled(ctrl, args.duration, aero=None if args.aero == "none" else args.aero,
                             wind=tuple(wind), stop_on_divergence=False)
    t0 = getattr(ctrl, "t0", None)
    if t0 is None:
        t0 = ctrl.reference.offset.t0 if hasattr(ctrl.reference, "offset") else 1.0724
    target = RollTarget(t0=t0, sign=args.roll_sign)
    tr.meta["roll_target"] = {"t0": target.t0, "T": target.T, "sign": target.sign}
    out = perching_outcome(tr, target)
    roll, _, tilt, i0 = relative_attitude(tr, t0)
    print(f"controller {args.name}: simulated {tr.time[-1]:.3f} s"
          + (f" (diverged at {tr.meta['diverged_at']:.3f} s)" if tr.meta.get("diverged_at") else ""))
    print(f"  roll relative to t0 = {t0:.4f} s: final {np.rad2deg(roll[-1]):+.1f} deg, "
          f"min tilt from inverted {tilt[i0:].min():.1f} deg")
    print(f"  reached 180±10 deg within 0.4 s: {out.reached}" + (f" at t = {out.t_reached:.3f} s" if out.reached else ""))
    print(f"  held for 1 s (|ω| < 2 rad/s, within 15 deg of inverted): {out.held} "
          f"(max rate {out.max_rate_after:.2f} rad/s, max tilt {out.max_tilt_after:.1f} deg)")
    print(f"  success: {out.success}")
    print(f"  roll-rate tracking RMS over [t0, t0+2T]: {out.tracking_rms:.3f} rad/s")
    print(f"  max joint tracking error: {np.rad2deg(np.abs(tr.joints - tr.target).max()):.1f} deg")
    if hasattr(ctrl, "timing"):
        tm = ctrl.timing()
        print(f"  compute: {tm['update_us']:.0f} µs per feedback update, {tm['command_us']:.0f} µs per servo command")
    if args.out:
        print(f"saved {tr.save(args.out)}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("control", help="closed-loop perching with a controller "
                                       "(pid: the paper's Section V; attitude: stop, flip and hold)")
    s.add_argument("name", choices=sorted(CONTROLLERS), help="controller")
    s.add_argument("--duration", type=float, default=2.5, help="simulated s (default %(default)s)")
    s.add_argument("--gait", default=None, help="gait result JSON (default: paper k1)")
    s.add_argument("--perch", default=None, help="perching result JSON (default: paper k2; attitude uses its t0)")
    s.add_argument("--kp", type=float, default=0.0012, help="pid: N·m/rad")
    s.add_argument("--kd", type=float, default=0.0012, help="pid: N·m·s/rad")
    s.add_argument("--ki", type=float, default=0.006, help="pid: N·m/(rad·s)")
    s.add_argument("--noise-attitude", type=float, default=0.0, help="attitude: sensor noise σ, deg per axis")
    s.add_argument("--noise-rate", type=float, default=0.0, help="attitude: rate sensor noise σ, rad/s per axis")
    s.add_argument("--seed", type=int, default=0, help="attitude: noise seed")
    s.add_argument("--phase", type=float, default=0.0, help="start the gait this many wingbeats ahead")
    s.add_argument("--wind", type=float, nargs=3, default=[-2.0, 0.0, 0.0], help="air velocity, m/s, world frame")
    s.add_argument("--aero", choices=["quasi-steady", "paper", "none"], default="quasi-steady")
    s.add_argument("--roll-sign", type=float, choices=[-1.0, 1.0], default=-1.0)
    s.add_argument("--out", default=None, help="save the trajectory (.npz)")
    s.set_defaults(func=_cmd)

"""``aerobat control <name>``: closed-loop perching runs (argument parsing and printing only)."""

from __future__ import annotations

import argparse

import numpy as np

from ..gait import PerchingGait, PerchingOffset, RollTarget
from ..gaitfile import load_gait, load_perching
from ..params import PAPER_T0, PID_PAPER_GAINS
from .args import (
    DefaultsHelpFormatter,
    RegistryChoices,
    add_wind_arg,
    finite_float,
    nonnegative_float,
    nonnegative_int,
    output_file,
    positive_float,
)

__all__ = ["register", "CONTROLLERS", "make_controller"]

CONTROLLERS: dict = {}
"""name → factory(args) returning a controller; extended by other controller modules.  The built-in names
are those of the study's registry, :data:`aerobat_mj.studies.CONTROLLERS` (tests/test_control.py checks it)."""


def _base_gait(args):
    from ..gait import PhaseShiftedGait

    base = load_gait(getattr(args, "gait", None) or "paper")
    phase = getattr(args, "phase", 0.0) or 0.0
    if not np.isfinite(phase):
        raise ValueError(f"--phase must be a finite number of wingbeats, got {phase!r}")
    return PhaseShiftedGait(base, phase * base.period) if phase else base


def _offset(args):
    t0, d_deg = load_perching(getattr(args, "perch", None) or "paper")
    return PerchingOffset(d=np.deg2rad(d_deg), t0=t0)


def _reference(args):
    return PerchingGait(_base_gait(args), _offset(args))


def _pid_factory(args):
    from ..control import JointPID  # lazy: imports MuJoCo

    return JointPID(_reference(args), kp=args.kp, kd=args.kd, ki=args.ki)


def _attitude_factory(args):
    from ..control import AttitudeParams, PerchingAttitudeController  # lazy: imports MuJoCo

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


def _manoeuvre_start(ctrl) -> float:
    """t0 (s) of the controller's perching manoeuvre."""
    t0 = getattr(ctrl, "t0", None)
    if t0 is None:
        ref = getattr(ctrl, "reference", None)
        t0 = ref.offset.t0 if hasattr(ref, "offset") else PAPER_T0
    return float(t0)


def _cmd(args: argparse.Namespace) -> int:
    from ..control import FLIP_AND_HOLD, relative_attitude, simulate_controlled  # lazy: imports MuJoCo

    ctrl = make_controller(args.name, args)
    t0 = _manoeuvre_start(ctrl)
    if args.duration <= t0:
        raise ValueError(f"--duration {args.duration:g} s ends before the manoeuvre starts at t0 = {t0:.4f} s; "
                         f"use at least {t0 + 1.4:.1f} s (t0 + 0.4 s to flip + 1 s to hold, the criterion's)")
    tr = simulate_controlled(ctrl, args.duration, aero=None if args.aero == "none" else args.aero,
                             wind=tuple(args.wind), stop_on_divergence=False)
    target = RollTarget(t0=t0, sign=args.roll_sign)
    tr.meta["roll_target"] = {"t0": target.t0, "T": target.T, "sign": target.sign}
    saved = tr.save(args.out) if args.out else None
    if tr.time[-1] < t0:  # diverged before the manoeuvre: nothing to judge
        print(f"controller {args.name}: diverged at {tr.meta.get('diverged_at', tr.time[-1]):.3f} s, "
              f"before the manoeuvre starts at t0 = {t0:.4f} s")
        print("  success: False")
        if saved is not None:
            print(f"saved {saved}")
        return 0
    crit = FLIP_AND_HOLD
    out = crit.judge(tr, target)
    roll, _, tilt, i0 = relative_attitude(tr, t0)
    print(f"controller {args.name}: simulated {tr.time[-1]:.3f} s"
          + (f" (diverged at {tr.meta['diverged_at']:.3f} s)" if tr.meta.get("diverged_at") else ""))
    print(f"  roll relative to t0 = {t0:.4f} s: final {np.rad2deg(roll[-1]):+.1f} deg, "
          f"min tilt from inverted {tilt[i0:].min():.1f} deg")
    print(f"  reached {crit.reach_text()}: {out.reached}" + (f" at t = {out.t_reached:.3f} s" if out.reached else ""))
    if out.reached:
        print(f"  {crit.hold_text()}: {out.held} "
              f"(max rate {out.max_rate_after:.2f} rad/s, max tilt {out.max_tilt_after:.1f} deg)")
    else:
        print(f"  {crit.hold_text()}: False (not judged: the flip was not reached within {crit.reach_window:g} s)")
    print(f"  success: {out.success}")
    if np.isfinite(out.tracking_rms):
        print(f"  roll-rate tracking RMS over [t0, t0+2T]: {out.tracking_rms:.3f} rad/s")
    print(f"  max joint tracking error: {np.rad2deg(np.abs(tr.joints - tr.target).max()):.1f} deg")
    if hasattr(ctrl, "timing"):
        tm = ctrl.timing()
        print(f"  compute: {tm['update_us']:.0f} µs per feedback update, {tm['command_us']:.0f} µs per servo command")
    if saved is not None:
        print(f"saved {saved}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("control", help="closed-loop perching with a controller "
                                       "(pid: the paper's Section V; attitude: stop, flip and hold)",
                       formatter_class=DefaultsHelpFormatter)
    s.add_argument("name", choices=sorted(CONTROLLERS), help="controller")
    s.add_argument("--duration", type=positive_float, default=2.5, help="simulated s")
    s.add_argument("--gait", default=None,
                   help="gait: 'paper', a JSON with k1_deg or an `aerobat optimize gait` result (None: paper k1)")
    s.add_argument("--perch", default=None,
                   help="perching k2: a JSON with t0 and d_deg or an `aerobat optimize perch` result "
                        "(None: paper k2; attitude uses its t0)")
    s.add_argument("--kp", type=positive_float, default=PID_PAPER_GAINS["kp"], help="pid: N·m/rad")
    s.add_argument("--kd", type=nonnegative_float, default=PID_PAPER_GAINS["kd"], help="pid: N·m·s/rad")
    s.add_argument("--ki", type=nonnegative_float, default=PID_PAPER_GAINS["ki"], help="pid: N·m/(rad·s)")
    s.add_argument("--noise-attitude", type=nonnegative_float, default=0.0,
                   help="attitude: sensor noise σ, deg per axis")
    s.add_argument("--noise-rate", type=nonnegative_float, default=0.0,
                   help="attitude: rate sensor noise σ, rad/s per axis")
    s.add_argument("--seed", type=nonnegative_int, default=0, help="attitude: noise seed (≥ 0)")
    s.add_argument("--phase", type=finite_float, default=0.0, help="start the gait this many wingbeats ahead")
    add_wind_arg(s)
    s.add_argument("--aero", choices=RegistryChoices("aerobat_mj.aero", "AERO_MODELS", ("none",)),
                   default="quasi-steady", metavar="AERO",
                   help="wing aerodynamics reading: %(choices)s (aerobat_mj.aero.AERO_MODELS, or none)")
    s.add_argument("--roll-sign", type=float, choices=[-1.0, 1.0], default=-1.0,
                   help="direction of the flip: -1 or 1")
    s.add_argument("--out", type=output_file((".npz",), "a trajectory"), default=None,
                   help="save the trajectory (.npz)")
    s.set_defaults(func=_cmd)

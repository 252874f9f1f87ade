"""``aerobat render`` and ``aerobat plot`` (argument parsing and printing only)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..trajectory import Trajectory
from .args import DefaultsHelpFormatter, output_file, positive_float, positive_int

__all__ = ["register"]

_VIDEO_OUT = output_file((".mp4", ".gif", ".png"), "a video or filmstrip")
_PLOT_OUT = output_file((".png",), "a figure")

_PLOT_KINDS = ("gait", "perching", "control")


def _default_out(src: str, suffix: str) -> Path:
    p = Path(src)
    return p.with_name(p.stem + suffix)


def _cmd_render(args: argparse.Namespace) -> int:
    from ..render import render_trajectory  # lazy: EGL, MuJoCo and mediapy load only when rendering

    out = args.out if args.out else _VIDEO_OUT(str(_default_out(args.input, ".mp4")))
    traj = Trajectory.load(args.input)
    t0 = time.perf_counter()
    p = render_trajectory(traj, out, fps=args.fps, width=args.width, height=args.height,
                          speed=args.speed, camera=args.camera, show_forces=args.forces,
                          fast=args.fast, progress=sys.stderr.isatty())
    dt = time.perf_counter() - t0
    print(f"wrote {p} ({traj.time[-1] - traj.time[0]:.3f} s simulated at {args.speed:g}x, "
          f"{args.fps:g} fps, {args.width}x{args.height}, camera {args.camera}) in {dt:.1f} s")
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from .. import plots  # lazy: matplotlib loads only when plotting

    out = args.out if args.out else _PLOT_OUT(str(_default_out(args.input, f"_{args.kind}.png")))
    traj = Trajectory.load(args.input)
    fn = {"gait": plots.plot_gait, "perching": plots.plot_perching, "control": plots.plot_control}[args.kind]
    p = fn(traj, out)
    print(f"wrote {p} ({args.kind} figure, {len(traj)} samples)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``render`` and ``plot`` subcommands to an argparse subparsers object."""
    s = sub.add_parser("render", help="render a saved trajectory (.npz) headlessly to .mp4, .gif or a .png filmstrip",
                       formatter_class=DefaultsHelpFormatter)
    s.add_argument("input", help="trajectory .npz written by Trajectory.save")
    s.add_argument("--out", type=_VIDEO_OUT, default=None,
                   help="output .mp4, .gif or .png (filmstrip); default: the input's name with .mp4")
    s.add_argument("--fps", type=positive_float, default=30.0, help="video frames per second (default 30)")
    s.add_argument("--width", type=positive_int, default=640, help="image width, px (default 640, max 1280)")
    s.add_argument("--height", type=positive_int, default=480, help="image height, px (default 480, max 720)")
    s.add_argument("--speed", type=positive_float, default=1.0,
                   help="simulated seconds per video second: 1 real time, 0.25 slow motion (default 1)")
    s.add_argument("--forces", action="store_true", help="draw the aerodynamic force on each wing (1 N = 0.5 m)")
    s.add_argument("--camera", default="follow",
                   help="'follow' (default: free camera on the robot's CoM), 'free', or a model camera "
                        "such as 'track' or 'side'")
    s.add_argument("--fast", action="store_true",
                   help="no shadows, floor reflection or anti-aliasing: ~3-5x faster on software Mesa")
    s.set_defaults(func=_cmd_render)

    s = sub.add_parser("plot", help="plot a saved trajectory (.npz) as the paper's Fig. 5, 6 or 7 (PNG)",
                       formatter_class=DefaultsHelpFormatter)
    s.add_argument("input", help="trajectory .npz written by Trajectory.save")
    s.add_argument("--kind", choices=_PLOT_KINDS, default="gait",
                   help="gait (Fig. 5), perching (Fig. 6) or control (Fig. 7); default gait")
    s.add_argument("--out", type=_PLOT_OUT, default=None, help="output .png; default: <input>_<kind>.png")
    s.set_defaults(func=_cmd_plot)

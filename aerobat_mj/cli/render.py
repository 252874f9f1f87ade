"""``aerobat render`` and ``aerobat plot`` (argument parsing and printing only)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..trajectory import Trajectory
from .args import (
    DefaultsHelpFormatter,
    UserInputError,
    lazy_help,
    named_options,
    one_line,
    output_file,
    positive_float,
    positive_int,
)

__all__ = ["register"]

_VIDEO_OUT = output_file((".mp4", ".gif", ".png"), "a video or filmstrip")
_PLOT_OUT = output_file((".png",), "a figure")

_PLOT_KINDS = ("gait", "perching", "control")


def _default_out(src: str, suffix: str, check) -> Path:
    """The output next to the input (``run.npz`` → ``run.mp4``), checked as ``--out`` would be."""
    p = Path(src)
    p = p.with_name(p.stem + suffix)
    try:
        return check(str(p))
    except argparse.ArgumentTypeError as err:
        raise UserInputError(f"--out (default {p}): {one_line(err)}; pass --out elsewhere") from None


def _camera_help() -> str:
    """The ``--camera`` help, with the scene's camera names read from the model (only when shown)."""
    from ..model import load_model  # lazy: MuJoCo loads only when the help is shown
    from ..render import camera_names

    names = camera_names(load_model(scene=True))
    return (f"{', '.join(names)} (read from the scene model; 'follow', the default, looks at the robot's "
            f"centre of mass from its front-left, moving with it; 'free' is MuJoCo's default free camera)")


def _size_help(side: str, default: int) -> str:
    """The ``--width``/``--height`` help, with the scene's offscreen buffer size (only when shown)."""
    from ..model import load_model  # lazy: MuJoCo loads only when the help is shown

    g = load_model(scene=True).vis.global_
    return f"image {side}, px (default {default}, at most {g.offwidth if side == 'width' else g.offheight}: " \
           f"the scene's offscreen buffer)"


def _cmd_render(args: argparse.Namespace) -> int:
    from .. import render  # lazy: EGL, MuJoCo and mediapy load only when rendering
    from ..model import load_model

    out = args.out if args.out else _default_out(args.input, ".mp4", _VIDEO_OUT)
    traj = Trajectory.load(args.input)
    scene = load_model(scene=True)
    names = render.camera_names(scene)
    if args.camera not in names:
        raise UserInputError(f"--camera {args.camera}: not a camera of the scene; choose one of {', '.join(names)}")
    duration = float(traj.time[-1] - traj.time[0])
    t0 = time.perf_counter()
    with named_options(width="--width", height="--height", fps="--fps", speed="--speed"):
        if duration > 0:
            render.check_video_size(duration, fps=args.fps, speed=args.speed, width=args.width, height=args.height,
                                    model=scene)
        p = render.render_trajectory(traj, out, model=scene, fps=args.fps, width=args.width, height=args.height,
                                     speed=args.speed, camera=args.camera, show_forces=args.forces,
                                     fast=args.fast, progress=sys.stderr.isatty())
    dt = time.perf_counter() - t0
    print(f"wrote {p} ({duration:.3f} s simulated at {args.speed:g}x, "
          f"{args.fps:g} fps, {args.width}x{args.height}, camera {args.camera}) in {dt:.1f} s")
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from .. import plots  # lazy: matplotlib loads only when plotting

    out = args.out if args.out else _default_out(args.input, f"_{args.kind}.png", _PLOT_OUT)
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
    for side, default in (("width", 640), ("height", 480)):
        lazy_help(s.add_argument(f"--{side}", type=positive_int, default=default, help=f"image {side}, px"),
                  lambda side=side, default=default: _size_help(side, default))
    s.add_argument("--speed", type=positive_float, default=1.0,
                   help="simulated seconds per video second: 1 real time, 0.25 slow motion (default 1)")
    s.add_argument("--forces", action="store_true", help="draw the aerodynamic force on each wing (1 N = 0.5 m)")
    lazy_help(s.add_argument("--camera", default="follow", help="a camera of the scene (see aerobat render --help)"),
              _camera_help)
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

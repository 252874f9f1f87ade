"""``aerobat view``: the robot flying live in ``mujoco.viewer`` or MuJoCo Studio's web viewer (argument
parsing and printing only; :mod:`aerobat_mj.view` and :mod:`aerobat_mj.studio_plugin` do the work)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..gaitfile import load_gait
from .args import DefaultsHelpFormatter, positive_float

__all__ = ["register"]

_DEFAULT_SCENE = "models/scene_flight.xml"  # the name shown; aerobat_mj.view.DEFAULT_SCENE is the file


def port_number(text: str) -> int:
    """argparse type: a TCP port, 0 (the first free one from 8080) to 65535."""
    try:
        v = int(text)
    except ValueError:
        v = -1
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 0-65535 (0: the first free one from 8080), "
                                         f"got {text!r}")
    return v


def _check(args: argparse.Namespace) -> None:
    """Every argument, before MuJoCo loads."""
    if args.input is not None:
        p = Path(args.input)
        if p.suffix.lower() not in (".xml", ".npz"):
            raise ValueError(f"{args.input!r} is neither a scene (.xml) nor a saved run (.npz); "
                             f"e.g. aerobat view {_DEFAULT_SCENE}")
        if not p.is_file():
            raise FileNotFoundError(f"{'scene' if p.suffix.lower() == '.xml' else 'run'} file not found: {p}")
        if p.suffix.lower() == ".npz" and args.gait is not None:
            raise ValueError("--gait does not apply to a saved run, which replays as recorded; drop --gait")
    if not args.web:
        given = [f"--{k}" for k in ("port", "host") if getattr(args, k) is not None]
        if given:
            raise ValueError(f"{' and '.join(given)} set{'s' if len(given) == 1 else ''} up the web viewer; "
                             "add --web")


def _cmd_view(args: argparse.Namespace) -> int:
    _check(args)
    gait_name = args.gait or "paper"
    gait = load_gait(gait_name)
    from .. import view  # lazy: MuJoCo and the native plugins load only now (see aerobat_mj.cli)

    if not args.web:
        view.require_display()
    src = Path(args.input) if args.input is not None else view.DEFAULT_SCENE
    if src.suffix.lower() == ".npz":
        from ..trajectory import Trajectory

        traj = Trajectory.load(src)
        show = view.Replay(traj)
        what = f"{src}: {traj.time[-1] - traj.time[0]:.3f} s replayed (looping) in {show.path.name}"
    else:
        show = view.LiveFlight(src)
        if show.has_gait_plugin or args.gait is not None:  # an explicit --gait on another scene: the error
            show.fly(gait)
        what = f"{src}, live" + (f", gait {gait_name}" if show.gait is not None else "")
    if args.web:
        from ..studio_plugin import DEFAULT_HOST, view_web  # lazy: Studio's web server and UI

        host = args.host or DEFAULT_HOST

        def ready(port: int) -> None:
            print(f"aerobat view: {what}: open http://{'localhost' if host == DEFAULT_HOST else host}:{port}/ "
                  "in a browser; Ctrl-C stops", flush=True)

        view_web(show, host=host, port=args.port or 0, on_ready=ready)
    else:
        def opened() -> None:
            print(f"aerobat view: {what}: close the window or Ctrl-C to stop (space pauses)", flush=True)

        view.view_desktop(show, speed=args.speed, on_open=opened)
    print("aerobat view: stopped", file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``view`` subcommand to an argparse subparsers object."""
    s = sub.add_parser("view", help="watch the robot fly live (desktop viewer, or MuJoCo Studio in a browser with "
                                    "--web), or replay a saved run", formatter_class=DefaultsHelpFormatter,
                       description="Open a scene with the package's native physics running live, or replay a "
                                   "saved run; the camera follows the robot.  docs/VIEWING.md has the details.")
    s.add_argument("input", nargs="?", default=None,
                   help=f"a scene .xml (default {_DEFAULT_SCENE}: air and the exact constraint, flying the gait) "
                        "or a run .npz from `aerobat simulate --out` (replayed in models/scene.xml)")
    s.add_argument("--gait", default=None,
                   help="for a flight scene: 'paper' (default), a JSON with k1_deg, or an `aerobat optimize gait` "
                        "result/checkpoint; the run starts as `aerobat simulate --gait` does")
    s.add_argument("--web", action="store_true",
                   help="serve MuJoCo Studio's web viewer instead of opening a window (physics here, drawing in "
                        "the browser)")
    s.add_argument("--port", type=port_number, default=None,
                   help="with --web: the port (default 0: the first free one from 8080)")
    s.add_argument("--host", default=None,
                   help="with --web: the interface to listen on (default 127.0.0.1, this machine only; Studio's "
                        "server has no authentication: use e.g. 0.0.0.0 only on a trusted network)")
    s.add_argument("--speed", type=positive_float, default=1.0,
                   help="desktop viewer: simulated seconds per wall second (Studio has its own speed control)")
    s.set_defaults(func=_cmd_view)

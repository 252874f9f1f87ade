"""Subcommands of ``aerobat``: simulate, demo (argument parsing and printing only)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

__all__ = ["register", "load_gait", "summary"]


def load_gait(spec: str):
    """'paper' or a JSON file holding k1 in degrees (a list, or {"k1_deg": [...]})."""
    from .gait import FlappingGait

    if spec == "paper":
        return FlappingGait.paper()
    p = Path(spec)
    if not p.is_file():
        raise FileNotFoundError(f"gait file not found: {p} (use 'paper' or a JSON file with k1_deg)")
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{p} is not valid JSON: {err}") from None
    k1 = data.get("k1_deg") if isinstance(data, dict) else data
    if k1 is None:
        raise ValueError(f"{p} has no 'k1_deg' entry (11 angles in degrees)")
    return FlappingGait.from_k1(k1)


def summary(traj) -> str:
    """The run summary printed by ``aerobat simulate``."""
    pi = traj.angular_momentum.mean(axis=0)
    pitch = np.rad2deg(traj.euler[:, 1])
    return "\n".join([
        f"simulated {traj.time[-1]:.3f} s ({len(traj) - 1} steps of {traj.meta.get('timestep', 0) * 1e3:.2f} ms, "
        f"{traj.meta.get('constraint')} constraint, aero {traj.meta.get('aero')}), "
        f"wall {traj.meta.get('wall_time_s', 0):.1f} s",
        f"mean Π            [{pi[0]:+.3e}, {pi[1]:+.3e}, {pi[2]:+.3e}] kg·m²/s",
        f"mean ṗ_B,z        {traj.body_vel[:, 2].mean():+.4f} m/s",
        f"pitch range       {pitch.min():+.1f} .. {pitch.max():+.1f} deg (mean {pitch.mean():+.1f})",
        f"max |θ − θ_c|     {np.rad2deg(np.abs(traj.joints - traj.target).max()):.2e} deg",
        f"gait cost Σ zᵀQz  {traj.gait_cost():.6g}   (z = [Π; ṗ_B,z], Q = diag(5, 5, 5, 1e-5))",
    ])


def _progress(total: float, enabled: bool):
    if not enabled:
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=round(total, 6), unit="sim-s", bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} sim-s [{elapsed}<{remaining}]")
    state = {"last": 0.0}

    def cb(t: float) -> None:
        if t - state["last"] >= 0.01 or t >= total - 1e-12:
            bar.update(t - state["last"])
            state["last"] = t

    return cb, bar


def _run_sim(args: argparse.Namespace):
    from .sim import simulate

    gait = load_gait(args.gait)
    cb, bar = _progress(args.duration, not args.quiet)
    try:
        traj = simulate(gait, args.duration, constraint=args.constraint,
                        aero=None if args.aero == "none" else args.aero, wind=tuple(args.wind),
                        timestep=args.timestep, integrator=args.integrator, initial=args.initial,
                        n_strips=args.strips, progress=cb)
    finally:
        if bar is not None:
            bar.close()
    return traj


def _cmd_simulate(args: argparse.Namespace) -> int:
    if args.out is not None and not Path(args.out).parent.exists():
        raise FileNotFoundError(f"output directory {Path(args.out).parent} does not exist; create it first")
    traj = _run_sim(args)
    print(summary(traj))
    if args.out:
        p = traj.save(args.out)
        print(f"saved {p}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    args.gait, args.constraint, args.aero, args.wind = "paper", "exact", "quasi-steady", [-2.0, 0.0, 0.0]
    args.timestep = args.integrator = args.strips = None
    args.initial = "momentum"
    traj = _run_sim(args)
    print(summary(traj))
    p = traj.save(out / "demo.npz")
    print(f"saved {p}")
    try:
        from . import render
    except ImportError:  # pragma: no cover - rendering lands separately
        return 0
    video = render.render_trajectory(traj, out / "demo.mp4", fps=30, speed=args.speed,
                                     width=args.width, height=args.height, progress=not args.quiet)
    print(f"rendered {video}")
    return 0


def _add_sim_args(s: argparse.ArgumentParser, duration: float) -> None:
    s.add_argument("--duration", type=float, default=duration, help="simulated time, s (default %(default)s)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("simulate", help="simulate a gait and save the trajectory (.npz)")
    s.add_argument("--gait", default="paper", help="'paper' or a JSON file with k1_deg (default: paper)")
    _add_sim_args(s, 2.0)
    s.add_argument("--constraint", choices=["exact", "pd"], default="exact")
    s.add_argument("--aero", choices=["quasi-steady", "paper", "none"], default="quasi-steady")
    s.add_argument("--wind", type=float, nargs=3, default=[-2.0, 0.0, 0.0], metavar=("VX", "VY", "VZ"),
                   help="air velocity, world frame, m/s")
    s.add_argument("--timestep", type=float, default=None, help="s (default 2e-4)")
    s.add_argument("--integrator", choices=["RK4", "implicitfast", "euler", "implicit"], default=None)
    s.add_argument("--initial", choices=["momentum", "rest"], default="momentum")
    s.add_argument("--strips", type=int, default=None, help="aero strips per wing")
    s.add_argument("--out", default=None, help="write the trajectory here (.npz)")
    s.set_defaults(func=_cmd_simulate)

    s = sub.add_parser("demo", help="the main job: a short simulation + render on defaults")
    _add_sim_args(s, 0.5)
    s.add_argument("--out", default="out", help="output folder (default: ./out)")
    s.add_argument("--speed", type=float, default=0.25, help="playback speed (0.25 = 4× slow motion)")
    s.add_argument("--width", type=int, default=480)
    s.add_argument("--height", type=int, default=360)
    s.set_defaults(func=_cmd_demo)

"""``aerobat simulate`` and ``aerobat demo`` (argument parsing and printing only)."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..gaitfile import load_gait
from ..limit_cycle import limit_cycle
from ..params import DEFAULT_N_STRIPS, MAX_N_STRIPS
from .args import (
    DefaultsHelpFormatter,
    UserInputError,
    add_wind_arg,
    alternatives,
    int_range,
    named_options,
    output_dir,
    output_file,
    positive_float,
    positive_int,
    without_negative_zeros,
)

__all__ = ["register", "summary", "REFERENCE_STEP", "LIMIT_CYCLE_MIN_DURATION", "PEAK_BYTES_PER_STEP"]

REFERENCE_STEP = 2e-4
"""The step (s) the printed gait cost is normalised to: the paper's 0.2 ms."""


LIMIT_CYCLE_MIN_DURATION = 2.0
"""Runs at least this long (s) get the limit-cycle lines in :func:`summary` (a shorter run of the
paper's gait is still in its transient)."""


def _limit_cycle_lines(traj) -> list[str]:
    """The limit-cycle lines of :func:`summary` (:func:`aerobat_mj.limit_cycle.limit_cycle` over its
    default window, the run's last second), or none for a run shorter than
    :data:`LIMIT_CYCLE_MIN_DURATION`."""
    if traj.time[-1] - traj.time[0] < LIMIT_CYCLE_MIN_DURATION - 1e-9:
        return []
    try:
        lc = limit_cycle(traj)
    except ValueError as err:
        return [f"limit cycle       not analysed: {err}"]
    verdict = (f"settled since {lc.settling_time_s:.1f} s" if lc.settled else "not settled")
    cmp = "<=" if lc.settled else ">"
    pi, v = lc.mean_angular_momentum, lc.mean_com_velocity_m_s
    return [
        f"limit cycle       {verdict}: per-wingbeat state spread {lc.spread:.2e} {cmp} tolerance "
        f"{lc.tolerance:.2e} (relative; pitch spread {lc.pitch_spread_deg:.2g} deg)",
        f"                  over [{lc.start_s:.2f}, {lc.end_s:.2f}] s ({lc.n_wingbeats} wingbeats of {lc.period_s * 1e3:.1f} ms): "
        f"mean pitch {lc.mean_pitch_deg:+.2f} deg continuous, {lc.mean_pitch_other_branch_deg:+.2f} deg on the "
        f"other ZYX branch (range {lc.pitch_range_deg:.1f} deg)",
        f"                  mean Π [{pi[0]:+.3e}, {pi[1]:+.3e}, {pi[2]:+.3e}] kg·m²/s, mean CoM velocity "
        f"[{v[0]:+.3f}, {v[1]:+.3f}, {v[2]:+.3f}] m/s, "
        + (f"planar (out of plane {lc.out_of_plane_deg:.1e} deg)" if lc.planar
           else f"not planar (out of plane {lc.out_of_plane_deg:.2g} deg)"),
    ]


def summary(traj) -> str:
    """The run summary printed by ``aerobat simulate`` (with the limit-cycle lines for runs of
    :data:`LIMIT_CYCLE_MIN_DURATION` or more)."""
    pi = traj.angular_momentum.mean(axis=0)
    pitch = np.rad2deg(traj.euler[:, 1])
    dt = traj.meta.get("timestep") or 0.0
    return "\n".join([
        f"simulated {traj.time[-1]:.3f} s ({len(traj) - 1} steps of {dt * 1e3:.2f} ms, "
        f"{traj.meta.get('constraint')} constraint, aero {traj.meta.get('aero')}), "
        f"wall {traj.meta.get('wall_time_s', 0):.1f} s",
        f"mean Π            [{pi[0]:+.3e}, {pi[1]:+.3e}, {pi[2]:+.3e}] kg·m²/s",
        f"mean ṗ_B,z        {traj.body_vel[:, 2].mean():+.4f} m/s",
        f"pitch range       {pitch.min():+.1f} .. {pitch.max():+.1f} deg (mean {pitch.mean():+.1f})",
        f"max |θ − θ_c|     {np.rad2deg(np.abs(traj.joints - traj.target).max()):.2e} deg",
        f"gait cost         {traj.gait_cost(reference_step=REFERENCE_STEP):.6g}   "
        f"(Σ zᵀQz normalised to 0.2-ms steps: sum over steps × dt/0.2 ms; "
        f"z = [Π; ṗ_B,z], Q = diag(5, 5, 5, 1e-5))",
        *_limit_cycle_lines(traj),
    ])


class _Progress:
    """A tqdm bar in simulated seconds, opened at the first callback (so that input errors raised
    before the run starts print no bar)."""

    def __init__(self, total: float, enabled: bool) -> None:
        self.total, self.enabled, self.bar, self.last = total, enabled, None, 0.0

    def __call__(self, t: float) -> None:
        if self.bar is None:
            self.bar = tqdm(total=round(self.total, 6), unit="sim-s",
                            bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} sim-s [{elapsed}<{remaining}]")
        if t - self.last >= 0.01 or t >= self.total - 1e-12:
            self.bar.update(t - self.last)
            self.last = t

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


PEAK_BYTES_PER_STEP = 2000
"""Peak memory of a run per recorded step, bytes: measured 1.87 kB (the growth of the peak RSS over a
4-s exact run, 20 001 samples; the Trajectory itself holds 712 B a sample, the engine's state and
sensor records the rest).  :func:`_check_memory` refuses a ``--duration`` whose record would not fit."""

_SIM_OPTIONS = {"duration": "--duration", "timestep": "--timestep", "integrator": "--integrator",
                "n_strips": "--strips", "wind": "--wind", "constraint": "--constraint", "aero": "--aero"}
"""simulate()'s arguments by the option that sets them: a package ValueError names the option."""


def _available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux ``MemAvailable``), or None where unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _check_memory(duration: float, timestep: float) -> None:
    """Refuse a ``--duration`` (s) whose recorded run (:data:`PEAK_BYTES_PER_STEP` a step of ``timestep`` s)
    needs more memory than is available, before the run starts."""
    avail = _available_memory()
    n_steps = duration / timestep
    need = n_steps * PEAK_BYTES_PER_STEP
    if avail is None or need <= avail:
        return
    fits = avail / PEAK_BYTES_PER_STEP * timestep
    raise UserInputError(f"--duration {duration:g} s is {n_steps:.3g} steps of {timestep * 1e3:g} ms; recording "
                         f"them needs about {need / 1e9:.3g} GB of memory and {avail / 1e9:.3g} GB are available; "
                         f"simulate at most {fits:.3g} s at a time")


def _check_settings(args: argparse.Namespace) -> bool:
    """Check the run's settings before anything slow (one-line errors naming the options), including
    its memory (:func:`_check_memory`); returns whether ``--timestep`` (s, with its ``--constraint`` and
    ``--integrator``) is within :data:`aerobat_mj.sim.MAX_VALIDATED_TIMESTEP`.  A step beyond it raises
    naming ``--allow-unvalidated-timestep`` unless that flag was given."""
    from ..constraint import DEFAULT_BANDWIDTH_HZ  # lazy: the engine imports MuJoCo (see aerobat_mj.cli)
    from ..sim import MAX_VALIDATED_TIMESTEP, SimConfig, max_validated_timestep

    with warnings.catch_warnings(), named_options(**_SIM_OPTIONS):
        warnings.simplefilter("ignore", UserWarning)  # the step is judged below, with the CLI's words
        cfg = SimConfig.make(duration=args.duration, constraint=args.constraint, aero=args.aero,
                             wind=tuple(args.wind), timestep=args.timestep, integrator=args.integrator,
                             n_strips=args.strips, aero_update="stage", bandwidth_hz=DEFAULT_BANDWIDTH_HZ,
                             allow_unvalidated_timestep=True)
    _check_memory(cfg.duration, cfg.timestep)
    if cfg.timestep_validated or getattr(args, "allow_unvalidated_timestep", False):
        return cfg.timestep_validated
    limit = max_validated_timestep(cfg.constraint, cfg.integrator)
    if limit is None:
        known = tuple(f"{i} (--timestep <= {v:g})" for (c, i), v in MAX_VALIDATED_TIMESTEP.items()
                      if c == cfg.constraint)
        fix = f"use --integrator {alternatives(known)}, or pass" if known else "pass"
        raise ValueError(f"--integrator {cfg.integrator} has no validated timestep with --constraint "
                         f"{cfg.constraint}; {fix} --allow-unvalidated-timestep to run it anyway")
    raise ValueError(f"--timestep {cfg.timestep:g} s is beyond the {limit:g} s the convergence study validated "
                     f"for --integrator {cfg.integrator} with --constraint {cfg.constraint}; use "
                     f"--timestep {limit:g} or less, or pass --allow-unvalidated-timestep to run it anyway")


def _run_sim(args: argparse.Namespace):
    from ..sim import simulate  # lazy: imports MuJoCo (see aerobat_mj.cli)

    gait = load_gait(args.gait)
    validated = _check_settings(args)
    progress = _Progress(args.duration, not args.quiet)
    try:
        with warnings.catch_warnings():
            if not validated:  # announced once, on one line, below
                warnings.simplefilter("ignore", UserWarning)
            traj = simulate(gait, args.duration, constraint=args.constraint,
                            aero=None if args.aero == "none" else args.aero, wind=tuple(args.wind),
                            timestep=args.timestep, integrator=args.integrator, initial=args.initial,
                            n_strips=args.strips, progress=progress if progress.enabled else None,
                            allow_unvalidated_timestep=not validated)
    finally:
        progress.close()
    if not validated:
        print(f"aerobat {args.command}: warning: --timestep {traj.meta.get('timestep', args.timestep):g} s is "
              f"beyond what the convergence study validated for {traj.meta.get('integrator')}; the run is "
              f"marked timestep_validated=false in its metadata", file=sys.stderr)
    return traj


def _cmd_simulate(args: argparse.Namespace) -> int:
    traj = _run_sim(args)
    saved = traj.save(args.out) if args.out else None  # before printing: a closed stdout must not lose it
    print(without_negative_zeros(summary(traj)))
    if saved is not None:
        print(f"saved {saved}")
    return 0


DEMO_FPS = 30.0
"""The demo video's frame rate, frames per second of video."""


def _check_video(args: argparse.Namespace) -> None:
    """The demo video's size (against the scene's offscreen buffer) and its frames' memory, before the
    simulation starts."""
    from ..render import check_video_size  # lazy: imports MuJoCo (see aerobat_mj.cli)

    with named_options(width="--width", height="--height", speed="--speed", duration="--duration"):
        check_video_size(args.duration, fps=DEMO_FPS, speed=args.speed, width=args.width, height=args.height)


def _cmd_demo(args: argparse.Namespace) -> int:
    out = Path(args.out)
    for name in ("demo.npz", "demo.mp4"):
        if (out / name).is_dir():
            raise UserInputError(f"--out {out}: {out / name} is a directory; remove it or give another --out")
    _check_video(args)
    args.gait, args.constraint, args.aero, args.wind = "paper", "exact", "quasi-steady", (-2.0, 0.0, 0.0)
    args.timestep = args.integrator = args.strips = None
    args.initial = "momentum"
    args.allow_unvalidated_timestep = False  # demo runs the default, validated step
    _check_settings(args)
    out.mkdir(parents=True, exist_ok=True)
    traj = _run_sim(args)
    p = traj.save(out / "demo.npz")
    print(without_negative_zeros(summary(traj)))
    print(f"saved {p}")
    from .. import render  # lazy: EGL and mediapy/matplotlib load only when a video is made

    video = render.render_trajectory(traj, out / "demo.mp4", fps=DEMO_FPS, speed=args.speed,
                                     width=args.width, height=args.height, progress=not args.quiet)
    print(f"rendered {video}")
    return 0


def _add_sim_args(s: argparse.ArgumentParser, duration: float) -> None:
    s.add_argument("--duration", type=positive_float, default=duration, help="simulated time, s")
    s.add_argument("--quiet", action="store_true", help="no progress bar")


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("simulate", help="simulate a gait and save the trajectory (.npz)", formatter_class=DefaultsHelpFormatter)
    s.add_argument("--gait", default="paper",
                   help="'paper', a JSON with k1_deg, or an `aerobat optimize gait` result/checkpoint")
    _add_sim_args(s, 2.0)
    s.add_argument("--constraint", choices=["exact", "pd"], default="exact",
                   help="exact Lagrange multiplier, or the model's PD servos")
    s.add_argument("--aero", choices=["quasi-steady", "paper", "none"], default="quasi-steady",
                   help="wing aerodynamics reading")
    add_wind_arg(s)
    s.add_argument("--timestep", type=positive_float, default=None, help="s, at most 0.01 (None: 2e-4 exact, 1e-4 pd)")
    s.add_argument("--integrator", choices=["RK4", "implicitfast", "euler", "implicit"], default=None,
                   help="MuJoCo integrator (None: RK4 exact, implicitfast pd)")
    s.add_argument("--allow-unvalidated-timestep", action="store_true",
                   help="run a --timestep beyond what the convergence study validated for the constraint and "
                        "integrator (1 ms exact/RK4, 0.2 ms pd/implicitfast or implicit; "
                        "sim.MAX_VALIDATED_TIMESTEP) instead of refusing it; the run is marked unvalidated "
                        "in its metadata (timestep_validated: false)")
    s.add_argument("--initial", choices=["momentum", "rest"], default="momentum",
                   help="initial state: zero Π with the gait's rates, or at rest")
    s.add_argument("--strips", type=int_range(1, MAX_N_STRIPS, "strips per wing"), default=None,
                   help=f"aero strips per wing, 1–{MAX_N_STRIPS} (None: {DEFAULT_N_STRIPS})")
    s.add_argument("--out", type=output_file((".npz",), "a trajectory"), default=None,
                   help="write the trajectory here (.npz)")
    s.set_defaults(func=_cmd_simulate)

    s = sub.add_parser("demo", help="the main job: a short simulation + render on defaults", formatter_class=DefaultsHelpFormatter)
    _add_sim_args(s, 0.5)
    s.add_argument("--out", type=output_dir, default="out",
                   help="output folder (demo.npz, demo.mp4); made if missing, and checked for writing before the run")
    s.add_argument("--speed", type=positive_float, default=0.25, help="playback speed (0.25 = 4× slow motion)")
    s.add_argument("--width", type=positive_int, default=480, help="video width, px")
    s.add_argument("--height", type=positive_int, default=360, help="video height, px")
    s.set_defaults(func=_cmd_demo)

"""Subcommands of ``aerobat`` beyond ``info`` (argument parsing and printing only)."""

from __future__ import annotations

import argparse

__all__ = ["register"]


def _cmd_demo(args: argparse.Namespace) -> int:
    import mujoco
    import numpy as np

    from .gait import FlappingGait
    from .model import AerobatIndex, load_model

    m = load_model()
    ix = AerobatIndex(m)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 1)
    g = FlappingGait.paper()
    n = int(round(args.duration / m.opt.timestep))
    err = 0.0
    for _ in range(n):
        th, _, _ = g(d.time)
        d.ctrl[ix.actuator_id] = th
        mujoco.mj_step(m, d)
        err = max(err, float(np.max(np.abs(ix.joints(d.qpos) - g(d.time)[0]))))
    print(f"simulated {d.time:.2f} s of the paper gait on the servos (no aero): "
          f"max joint error {np.rad2deg(err):.2f} deg")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("demo", help="the main job: a short simulation (and render) on defaults")
    s.add_argument("--duration", type=float, default=0.3, help="simulated time, s")
    s.set_defaults(func=_cmd_demo)

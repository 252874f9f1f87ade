"""Cost of one simulated second with the aero callback, as a ratio to the bare MuJoCo step.

    python benchmarks/aero_callback.py [--repeats 7]

All timings are measured in this run on this machine; medians over repeats.
The callback is the readable numpy reference of the native plugin (benchmarks/plugin.py times the
plugin itself).
"""

from __future__ import annotations

import argparse
import statistics
import time

import mujoco
from _common import Rows, add_jsonl_arg

from aerobat_mj import aero
from aerobat_mj.constraint import inert_actuators
from aerobat_mj.gait import FlappingGait
from aerobat_mj.model import load_model
from aerobat_mj.sim import initial_state


def _time_steps(m, d, n, repeats):
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(n):
            mujoco.mj_step(m, d)
        out.append((time.perf_counter() - t) / n)
    return statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--quick", action="store_true", help="200 steps, one repeat (a smoke test, not figures)")
    add_jsonl_arg(ap)
    args = ap.parse_args()
    if args.quick:
        args.repeats, args.steps = 1, 200
    m = inert_actuators(load_model())
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    m.opt.timestep = 2e-4
    qpos, qvel = initial_state(m, FlappingGait.paper())
    rows = []
    for label, hook in (("bare RK4 step", None), ("aero callback (numpy reference)", aero.AeroForce(m))):
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = qpos, qvel
        if hook is None:
            dt = _time_steps(m, d, args.steps, args.repeats)
        else:
            with aero.control_callback(hook):
                mujoco.mj_step(m, d)  # compile / warm up
                dt = _time_steps(m, d, args.steps, args.repeats)
        rows.append((label, dt))
    base = rows[0][1]
    steps_per_s = 1.0 / m.opt.timestep
    print(f"MuJoCo {mujoco.__version__}, RK4 at {m.opt.timestep * 1e3:.1f} ms, median of {args.repeats}")
    print(f"{'path':32s} {'µs/step':>9s} {'s per sim-s':>12s} {'ratio':>7s}")
    out = Rows("aero_callback", args.jsonl)
    for i, (label, dt) in enumerate(rows):
        print(f"{label:32s} {dt * 1e6:9.1f} {dt * steps_per_s:12.3f} {dt / base:7.2f}")
        if i == 0:
            out.add(f"{label}, plain model, RK4 0.2 ms", None, dt * 1e6, unit="µs")
        else:
            out.add(f"{label}, plain model, RK4 0.2 ms", "bare RK4 step", dt * 1e6, base * 1e6, unit="µs")


if __name__ == "__main__":
    main()

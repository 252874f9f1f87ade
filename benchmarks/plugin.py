"""Cost of the native aerodynamics plugin: one step of the aero model against the plain model.

    .venv/bin/python benchmarks/plugin.py            # about 1 minute
    .venv/bin/python benchmarks/plugin.py --repeats 9

Every number is a ratio of medians measured in this run, interleaved so that a change in machine
load affects both sides alike (these 2-core machines are noisy: read them as ±20 %).

* native plugin: ``mj_step`` of ``aerobat_aero.xml`` against ``aerobat.xml``, with the same
  integrator and step: RK4 at 0.2 ms with the servos off (as the exact constraint runs it) and the
  file's own integrator with its servos holding the paper-gait keyframe.  Single ``MjData``, and
  ``mujoco.batch`` with 16 and 128 members (``Batch.step``).  Target: at most 1.2×.
* for comparison, the Python callback path: ``mj_step`` with ``aero.aero_callback`` installed
  (the numpy reference writing ``xfrc_applied`` at every stage), against the bare step.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import mujoco
import mujoco.batch
from _common import Rows, add_jsonl_arg, ratio

from aerobat_mj import aero
from aerobat_mj.model import load_aero_model, load_model


def _variant(m: mujoco.MjModel, integrator: str) -> mujoco.MjModel:
    if integrator == "RK4":
        m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
        m.opt.timestep = 2e-4
        m.actuator_gainprm[:] = 0
        m.actuator_biasprm[:] = 0
    return m


def _start(m: mujoco.MjModel) -> mujoco.MjData:
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("paper_gait").id)
    return d


def _single(m: mujoco.MjModel, nstep: int) -> float:
    """Seconds per mj_step."""
    d = _start(m)
    t = time.perf_counter()
    for _ in range(nstep):
        mujoco.mj_step(m, d)
    return (time.perf_counter() - t) / nstep


def _callback(m: mujoco.MjModel, nstep: int) -> float:
    d = _start(m)
    with aero.aero_callback(m):
        mujoco.mj_step(m, d)  # warm up outside the timing
        t = time.perf_counter()
        for _ in range(nstep):
            mujoco.mj_step(m, d)
        return (time.perf_counter() - t) / nstep


def _batch(m: mujoco.MjModel, nsim: int, nstep: int, nthread: int) -> float:
    """Seconds per member-step of Batch.step."""
    b = mujoco.batch.Batch(m, nsim=nsim, nthread=nthread)
    b.reset(keyframe=m.key("paper_gait").id)
    b.step(nstep=2)
    t = time.perf_counter()
    b.step(nstep=nstep)
    return (time.perf_counter() - t) / (nstep * nsim)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5, help="interleaved repeats per figure (median)")
    p.add_argument("--nthread", type=int, default=2, help="batch threads")
    p.add_argument("--quick", action="store_true", help="fewer steps, one repeat (a smoke test, not figures)")
    add_jsonl_arg(p)
    args = p.parse_args(argv)
    if args.quick:
        args.repeats = 1
    rows = []
    for integ in ("RK4", "file"):
        plain = _variant(load_model(), integ)
        withair = _variant(load_aero_model(), integ)
        name = "RK4 0.2 ms, servos off" if integ == "RK4" else \
            f"{mujoco.mjtIntegrator(plain.opt.integrator).name.removeprefix('mjINT_').lower()} {plain.opt.timestep * 1e3:g} ms, servos on"
        n1 = 400 if args.quick else 4000
        ta, tb, r = ratio(partial(_single, withair, n1), partial(_single, plain, n1), args.repeats)
        rows.append((name, "single MjData, native plugin", ta, tb, r))
        ta, tb, r = ratio(partial(_callback, plain, n1), partial(_single, plain, n1), args.repeats)
        rows.append((name, "single MjData, Python callback", ta, tb, r))
        for nsim in (16, 128):
            nb = max(20, (800 if args.quick else 8000) // nsim)
            ta, tb, r = ratio(partial(_batch, withair, nsim, nb, args.nthread),
                               partial(_batch, plain, nsim, nb, args.nthread), args.repeats)
            rows.append((name, f"mujoco.batch {nsim} members, native plugin", ta, tb, r))
    out = Rows("plugin", args.jsonl)
    print(f"{'integrator':<28} {'what':<42} {'with air µs':>11} {'plain µs':>9} {'ratio':>6}")
    for name, what, ta, tb, r in rows:
        print(f"{name:<28} {what:<42} {ta * 1e6:>11.2f} {tb * 1e6:>9.2f} {r:>5.2f}×")
        out.add(f"{name}: {what}", "the plain model's step, same integrator", ta * 1e6, tb * 1e6, unit="µs", ratio=r,
                target_max=1.2 if "native plugin" in what else None)
    print("target: native plugin at most 1.2× the plain step; the Python callback is shown for comparison "
          "(the batch cannot run a Python callback at all)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

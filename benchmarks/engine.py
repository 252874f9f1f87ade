"""The native engine against bare MuJoCo stepping of the same model, in one run.

    .venv/bin/python benchmarks/engine.py            # about 2 minutes
    .venv/bin/python benchmarks/engine.py --repeats 5
    .venv/bin/python benchmarks/engine.py --quick    # shorter runs, one repeat: a smoke test, not figures

Every figure is a ratio of medians measured in this run, interleaved (these 2-core machines are
noisy: read them as ±20 %).

* ``simulate(paper gait, 2 s)``, exact constraint, RK4 0.2 ms, the whole call (set-up, recording,
  Trajectory assembly) against a bare Python loop of ``mj_step`` on the same model (the flight
  model: both plugins) and step; and against the plain model (no air, no constraint).
  Target: ≤ 1.5× (it was 9.4× with the Python callbacks, shown as ``backend="python"``).
* ``simulate_batch``, 16 members × 0.5 s, the whole call, against a bare ``Batch.step`` loop of the
  same model: exact (RK4 0.2 ms, target ≤ 1.5×) and PD (the gait plugin's servo law, implicitfast
  0.1 ms, target ≤ 1.2×; the reference loop, ``backend="python"``, one member, shown against the
  bundled servos' model).
* thread scaling of the exact batch: nthread = 1 over nthread = 2 (target ≥ 1.7).
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import mujoco
import mujoco.batch
from _common import Rows, add_jsonl_arg, ratio

from aerobat_mj.batch import simulate_batch
from aerobat_mj.constraint import DEFAULT_BANDWIDTH_HZ
from aerobat_mj.engine import (
    SimConfig,
    aero_base_model,
    native_exact_model,
    native_variant,
    reference_variant,
)
from aerobat_mj.gait import FlappingGait
from aerobat_mj.sim import simulate

G = FlappingGait.paper()


def _bare_loop(m: mujoco.MjModel, nstep: int) -> float:
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("paper_gait").id)
    t = time.perf_counter()
    for _ in range(nstep):
        mujoco.mj_step(m, d)
    return time.perf_counter() - t


def _bare_batch(m: mujoco.MjModel, nsim: int, nstep: int, nthread: int) -> float:
    b = mujoco.batch.Batch(m, nsim=nsim, nthread=nthread)
    b.reset(keyframe=m.key("paper_gait").id)
    t = time.perf_counter()
    b.step(nstep=nstep)
    return time.perf_counter() - t


def _timed(f) -> float:
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3, help="interleaved repeats per figure (median)")
    p.add_argument("--quick", action="store_true", help="0.2-s runs instead of 2 s, one repeat (not for figures)")
    add_jsonl_arg(p)
    args = p.parse_args(argv)
    repeats = 1 if args.quick else args.repeats
    rows = []
    flight = native_exact_model("quasi-steady", 16)
    simulate(G, 0.01)  # warm caches (model compile) outside the timings
    T = 0.2 if args.quick else 2.0
    n2 = int(round(T / 2e-4))
    rows.append((f"simulate exact {T:g} s, native", "bare mj_step loop, same model",
                 *ratio(partial(_timed, partial(simulate, G, T)), partial(_bare_loop, flight, n2), repeats)))
    plain = reference_variant(None, SimConfig.make(T, "exact", None, (0, 0, 0), None, None, None, "stage",
                                               DEFAULT_BANDWIDTH_HZ))[0]
    rows.append((f"simulate exact {T:g} s, native", "bare mj_step loop, plain model",
                 *ratio(partial(_timed, partial(simulate, G, T)), partial(_bare_loop, plain, n2), repeats)))
    rows.append((f"simulate exact {T:g} s, backend=python", "bare mj_step loop, same model",
                 *ratio(partial(_timed, partial(simulate, G, T, backend="python")),
                         partial(_bare_loop, flight, n2), 1)))
    nsim, dur = 16, (0.1 if args.quick else 0.5)
    for nth in (2, 1):
        rows.append((f"simulate_batch exact 16 × {dur:g} s, nthread {nth}", "bare Batch.step, same model",
                     *ratio(partial(_timed, partial(simulate_batch, [G] * nsim, dur, constraint="exact",
                                                     nthread=nth, returns="costs")),
                             partial(_bare_batch, flight, nsim, int(dur / 2e-4), nth), repeats)))
    scale = rows[-1][2] / rows[-2][2]
    pd_cfg = SimConfig.make(dur, "pd", "quasi-steady", (-2, 0, 0), None, None, None, "step", DEFAULT_BANDWIDTH_HZ)
    servo = native_variant(pd_cfg)  # the flight model with the gait plugin's servo law, implicitfast 0.1 ms
    rows.append((f"simulate_batch pd 16 × {dur:g} s, nthread 2", "bare Batch.step, same model",
                 *ratio(partial(_timed, partial(simulate_batch, [G] * nsim, dur, constraint="pd", nthread=2,
                                                returns="costs")),
                         partial(_bare_batch, servo, nsim, int(dur / 1e-4), 2), repeats)))
    pd_model = reference_variant(aero_base_model("quasi-steady", 16), pd_cfg)[0]
    rows.append((f"simulate pd {dur:g} s, backend=python", "bare mj_step loop, PD model with air",
                 *ratio(partial(_timed, partial(simulate, G, dur, constraint="pd", backend="python")),
                         partial(_bare_loop, pd_model, int(dur / 1e-4)), 1)))
    out = Rows("engine", args.jsonl)
    print(f"{'what':<44} {'baseline':<32} {'s':>7} {'base s':>7} {'ratio':>6}")
    for what, base, ta, tb, r in rows:
        print(f"{what:<44} {base:<32} {ta:>7.3f} {tb:>7.3f} {r:>5.2f}×")
        target = {"simulate exact": 1.5, "simulate_batch exact": 1.5, "simulate_batch pd": 1.2}
        tmax = next((v for k, v in target.items() if what.startswith(k) and "python" not in what
                     and base.endswith("same model")), None)
        out.add(what, base, ta, tb, ratio=r, target_max=tmax)
    out.add("bare mj_step, plain model (no air, no constraint), RK4 0.2 ms", None, rows[1][3] / n2 * 1e6, unit="µs")
    out.add("exact batch thread scaling: simulate_batch nthread 1", "nthread 2", rows[4][2], rows[3][2],
            ratio=scale, target_min=1.7)
    print(f"exact batch thread scaling (nthread 1 / nthread 2 wall time): {scale:.2f}×")
    print("targets: simulate exact ≤ 1.5×; simulate_batch exact ≤ 1.5×, pd ≤ 1.2×; scaling ≥ 1.7×")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

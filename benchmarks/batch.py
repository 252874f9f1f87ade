"""Cost of batched rollouts (simulate_batch, native engine) against a bare mujoco.batch step, in one run.

The rows "pd" and "exact" are the native engine in PD mode (the gait plugin's servo law, implicitfast
0.1 ms) and with the exact constraint (RK4 0.2 ms), each against "bare": ``Batch.step`` of the same
flight model (both plugins) with no recording and no checks.

    python benchmarks/batch.py --quick          # 2-3 minutes
    python benchmarks/batch.py                  # longer runs, more repeats, nsim up to 512
    python benchmarks/batch.py --optim          # also: a gait-optimisation proxy (500 × 2-s evaluations)

Every number is measured in this run on this machine; timings are medians over
repeats, interleaved so that a change in machine load affects all of them alike.

* per-simulation-step cost: wall time of one step of one member.  "bare" is
  ``Batch.step()`` (mj_step, no aero, no Python work between steps) of the same
  prepared model; simulate_batch is timed over its stepping loop
  (``BatchResult.wall_time_s``) in costs mode.  Target: ≤ 1.5× bare.
* throughput: simulated seconds per wall second over all members, including
  set-up, for 1, 16 and 128 members (and simulate() for comparison).
* peak memory: tracemalloc peak of Python/numpy allocations, and the growth of
  the process's peak RSS (MuJoCo's own buffers are not traced by tracemalloc).
"""

from __future__ import annotations

import argparse
import gc
import os
import resource
import statistics
import time
import tracemalloc

import mujoco
import mujoco.batch
import numpy as np
from _common import Rows, add_jsonl_arg

from aerobat_mj.batch import simulate_batch
from aerobat_mj.engine import SimConfig, native_initial_states, native_variant
from aerobat_mj.gait import FlappingGait
from aerobat_mj.sim import simulate

G = FlappingGait.paper()


def _bare(m, x0, nsim: int, nsteps: int, nthread: int) -> float:
    """Seconds per member-step of Batch.step() alone, from the full physics state x0."""
    b = mujoco.batch.Batch(m, nsim, nthread)
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, x0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    for name in ("qpos", "qvel", "plugin_state"):
        b.bind(name)[:] = getattr(d, name)
    b.forward()
    b.step(nstep=1)  # warm-up
    t = time.perf_counter()
    b.step(nstep=nsteps)
    return (time.perf_counter() - t) / (nsteps * nsim)


def _kw(kernel: str) -> dict:
    """simulate_batch's arguments for a row: the constraint ("pd" or "exact")."""
    return {"constraint": kernel}


def _batched(nsim: int, duration: float, nthread: int, kernel: str, returns: str = "costs"):
    """(seconds per member-step of the call, total wall s of the call)."""
    t = time.perf_counter()
    r = simulate_batch([G] * nsim, duration, nthread=nthread, returns=returns, **_kw(kernel))
    total = time.perf_counter() - t
    return r.wall_time_s / (r.n_steps * nsim), total


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _memory_probe(nsim: int, duration: float, nthread: int, returns: str, kernel: str) -> None:
    """Run in a fresh process: print the tracemalloc peak and the peak RSS, MB."""
    import json

    if nsim > 0:
        simulate_batch([G], 0.002, **_kw(kernel))  # imports and compilation, before tracing
    gc.collect()
    rss0 = _rss_mb()
    tracemalloc.start()
    if nsim > 0:
        simulate_batch([G] * nsim, duration, nthread=nthread, returns=returns, **_kw(kernel))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(json.dumps({"traced_mb": peak / 2**20, "rss0_mb": rss0, "rss_mb": _rss_mb()}))


def _memory(nsim: int, duration: float, nthread: int, returns: str, kernel: str) -> dict:
    """_memory_probe in a subprocess (the peak RSS of this process is a high-water mark of all runs)."""
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, __file__, "--memory-probe", str(nsim), str(duration), str(nthread),
                          returns, kernel], capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def _optim_proxy(n_eval: int, pop: int, nthread: int, kernel: str, seed: int = 0) -> tuple[float, float]:
    """Wall s of n_eval 2-s evaluations of perturbed paper gaits in batches of pop; and the best cost."""
    rng = np.random.default_rng(seed)
    k1 = G.k1_degrees
    best = np.inf
    t = time.perf_counter()
    for start in range(0, n_eval, pop):
        n = min(pop, n_eval - start)
        gaits = [FlappingGait.from_k1(k1 * (1 + 0.02 * rng.standard_normal(11))) for _ in range(n)]
        r = simulate_batch(gaits, 2.0, nthread=nthread, returns="costs", **_kw(kernel))
        best = min(best, float(np.nanmin(r.costs)))
    return time.perf_counter() - t, best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short runs, 3 repeats (2-3 minutes)")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--nthread", type=int, default=None, help="batch threads (default: CPUs)")
    ap.add_argument("--optim", action="store_true", help="also time 500 2-s evaluations (minutes)")
    ap.add_argument("--n-eval", type=int, default=500)
    ap.add_argument("--pop", type=int, default=50)
    add_jsonl_arg(ap)
    ap.add_argument("--memory-probe", nargs=5, metavar=("NSIM", "DURATION", "NTHREAD", "RETURNS", "KERNEL"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_probe:
        n, dur, nth, returns, kernel = args.memory_probe
        _memory_probe(int(n), float(dur), int(nth), returns, kernel)
        return
    out = Rows("batch", args.jsonl)
    nthread = args.nthread if args.nthread is not None else (os.cpu_count() or 1)
    repeats = args.repeats or (3 if args.quick else 5)
    duration = 0.1 if args.quick else 0.4
    sizes = (1, 16, 128) if args.quick else (1, 16, 128, 512)
    models, x0s, steps = {}, {}, {}
    for kernel in ("pd", "exact"):
        cfg = SimConfig.make(duration, kernel)
        m = models[kernel] = native_variant(cfg)
        x0s[kernel] = native_initial_states([m], [G], np.array([cfg.wind]), [None], aero=True)[0]
        steps[kernel] = cfg.n_steps
    print(f"MuJoCo {mujoco.__version__}, {os.cpu_count()} CPUs, nthread = {nthread}, {duration:g} s per run "
          f"(pd: {steps['pd']} steps, exact: {steps['exact']}), {repeats} repeats (medians)")
    for kernel in ("pd", "exact"):
        simulate_batch([G], 0.002, **_kw(kernel))  # compile the variants once, outside the timings
    configs = {}
    for kernel in ("pd", "exact"):
        configs[f"bare Batch.step ({kernel} model)"] = \
            lambda n, k=kernel: _bare(models[k], x0s[k], n, steps[k], nthread)
        configs[f"simulate_batch {kernel}"] = lambda n, k=kernel: _batched(n, duration, nthread, k)[0]
    print("\nper-member-step cost, µs (ratio to the bare Batch.step of the same model)")
    print(f"{'':42s}" + "".join(f"{'nsim=' + str(n):>18s}" for n in sizes))
    table = {}
    for n in sizes:
        samples = {k: [] for k in configs}
        for _ in range(repeats):
            for k, f in configs.items():
                samples[k].append(f(n))
        table[n] = {k: statistics.median(v) for k, v in samples.items()}
    for k in configs:
        base = f"bare Batch.step ({'pd' if ' pd' in k or '(pd' in k else 'exact'} model)"
        cells = []
        for n in sizes:
            us, ratio = table[n][k] * 1e6, table[n][k] / table[n][base]
            cells.append(f"{us:8.2f} ({ratio:4.2f}×)")
            if k != base:
                out.add(f"{k}, nsim {n}, per member-step", base, us, table[n][base] * 1e6, unit="µs", ratio=ratio,
                        target_max=1.5)
        print(f"{k:42s}" + "".join(f"{c:>18s}" for c in cells))

    print("\nthroughput, simulated s per wall s (all members, set-up included; costs mode)")
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        simulate(G, duration, constraint="pd")
        walls.append(time.perf_counter() - t)
    single = duration / statistics.median(walls)
    print(f"  simulate(constraint='pd'), one run: {single:8.2f}")
    out.add("simulate(constraint='pd'), one run, throughput", None, single, unit="sim-s/s")
    for n in (1, 16, 128):
        for kernel in ("pd", "exact"):
            walls = [_batched(n, duration, nthread, kernel)[1] for _ in range(repeats)]
            thr = n * duration / statistics.median(walls)
            print(f"  simulate_batch nsim={n:<4d} {kernel:6s}: {thr:8.2f}  ({thr / single:5.1f}× simulate pd)")
            out.add(f"simulate_batch {kernel} nsim {n}, throughput", "simulate(constraint='pd'), one run", thr,
                    single, unit="sim-s/s")

    mem_dur = 0.5 if args.quick else 2.0
    print(f"\npeak memory of one {mem_dur:g}-s call, each in a fresh process (tracemalloc peak of Python/numpy;"
          " peak RSS growth over the imported, compiled process)")
    cases = ((128, "costs"), (16, "trajectories")) if args.quick else \
        ((128, "costs"), (16, "trajectories"), (128, "trajectories"))
    for n, returns in cases:
        for kernel in ("pd", "exact"):
            r = _memory(n, mem_dur, nthread, returns, kernel)
            print(f"  {kernel:6s} nsim={n:<4d} returns={returns!r:15s}: {r['traced_mb']:8.1f} MB traced, "
                  f"peak RSS {r['rss_mb']:7.1f} MB (+{r['rss_mb'] - r['rss0_mb']:7.1f} MB)")
            out.add(f"simulate_batch {kernel} nsim {n} returns={returns}, {mem_dur:g} s: peak traced memory", None,
                    r["traced_mb"], unit="MB", rss_growth_mb=r["rss_mb"] - r["rss0_mb"])

    if args.optim:
        print(f"\ngait-optimisation proxy: {args.n_eval} evaluations of 2 s, batches of {args.pop}")
        t = time.perf_counter()
        simulate(G, 0.2)
        serial = (time.perf_counter() - t) * 10 * args.n_eval
        for kernel in ("pd", "exact"):
            wall, best = _optim_proxy(args.n_eval, args.pop, nthread, kernel)
            out.add(f"gait-optimisation proxy, {args.n_eval} × 2 s, simulate_batch {kernel}",
                    "serial simulate() estimate", wall, serial, unit="s")
            print(f"  simulate_batch ({kernel}): {wall:7.1f} s  ({args.n_eval / wall:5.2f} evaluations/s,"
                  f" best cost {best:.4f}); serial simulate() estimate {serial:7.1f} s "
                  f"({serial / wall:4.1f}×)")


if __name__ == "__main__":
    main()

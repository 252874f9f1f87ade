"""Env steps per second of aerobat_mj/Perch-v0 against bare ``mujoco.rollout`` stepping of the same model.

    .venv/bin/python benchmarks/env.py [--steps 200] [--num-envs 32] [--nthread 2] [--quick]

Both sides are measured in this run, interleaved, on the same machine state (the load average is
printed before and after; ratios measured in one run are what to compare, not absolute rates):

* the vector env at N members with resets: randomised cases from a bank of warm starts (built
  before timing), zero-offset actions, so every episode fails at t0 + 0.4 s and its member resets
  (about every 91 steps) — autoresets, warm-start copies, observations, reward and criterion
  included;
* bare stepping: the same N member models stepped by one ``mujoco.rollout`` call per control
  period (nsub physics steps, the env's calls without the Python around them), the same number of
  calls; and the same physics steps in one long call (the rollout's own best case);
* the single env (one member) against bare single stepping the same way.

Printed: the medians over ``--repeat`` alternating repetitions (rates and per-repetition ratios).
Target (issue 23): vector env ≥ 0.6 of bare at N = 32, single env ≥ 0.5 of bare single stepping.
"""

from __future__ import annotations

import argparse
import os
import time

import mujoco
import mujoco.rollout
import numpy as np
from _common import Rows, add_jsonl_arg

from aerobat_mj.envs import PerchEnv, PerchVectorEnv


def _bare(models, x0, nsub: int, calls: int, nthread: int) -> tuple[float, float]:
    """Wall s of ``calls`` rollout calls of nsub steps, and of one call of calls·nsub steps."""
    n = len(models)
    roll = mujoco.rollout.Rollout(nthread=0 if nthread <= 1 else nthread)
    datas = [mujoco.MjData(models[0]) for _ in range(max(1, nthread))]
    x = np.array(x0)
    out = np.empty((n, nsub, x.shape[1]))
    sens = np.empty((n, nsub, 0))
    tic = time.perf_counter()
    for _ in range(calls):
        roll.rollout(models, datas, x, nstep=nsub, state=out, sensordata=sens, skip_checks=True)
        x[:] = out[:, -1]
    per_call = time.perf_counter() - tic
    x = np.array(x0)
    tic = time.perf_counter()
    roll.rollout(models, datas, x, nstep=calls * nsub)
    long = time.perf_counter() - tic
    roll.close()
    return per_call, long


def bench_vector(n: int, steps: int, nthread: int, bank: int) -> dict:
    venv = PerchVectorEnv(n, nthread=nthread, warm_starts=bank, warm_start_seed=1)
    venv.reset(seed=0)
    eng = venv.engine
    act = np.zeros((n, 8))
    x0, models = eng.x.copy(), list(eng.models)
    tic = time.perf_counter()
    resets = 0
    for _ in range(steps):
        _, _, te, tr, _ = venv.step(act)
        resets += int((te | tr).sum())
    wall = time.perf_counter() - tic
    per_call, long = _bare(models, x0, venv.config.nsub, steps, nthread)
    venv.close()
    return {"env": n * steps / wall, "bare": n * steps / per_call, "bare_long": n * steps / long, "resets": resets}


def bench_single(steps: int, bank: int) -> dict:
    env = PerchEnv(record=False, warm_starts=bank, warm_start_seed=1)
    env.reset(seed=0)
    x0, models = env.engine.x.copy(), list(env.engine.models)
    act = np.zeros(8)
    tic = time.perf_counter()
    resets = 0
    for _ in range(steps):
        _, _, te, tr, _ = env.step(act)
        if te or tr:
            env.reset()
            resets += 1
    wall = time.perf_counter() - tic
    per_call, long = _bare(models, x0, env.config.nsub, steps, 1)
    env.close()
    return {"env": steps / wall, "bare": steps / per_call, "bare_long": steps / long, "resets": resets}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=200, help="control steps timed (per member)")
    ap.add_argument("--num-envs", type=int, default=32)
    ap.add_argument("--nthread", type=int, default=min(32, os.cpu_count() or 1))
    ap.add_argument("--bank", type=int, default=32, help="warm starts in the bank")
    ap.add_argument("--repeat", type=int, default=3, help="alternating repetitions; the medians are printed")
    ap.add_argument("--quick", action="store_true", help="30 steps, N = 8, once (a smoke test, not figures)")
    add_jsonl_arg(ap)
    args = ap.parse_args()
    if args.quick:
        args.steps, args.num_envs, args.bank, args.repeat = 30, 8, 8, 1
    if min(args.steps, args.num_envs, args.nthread, args.bank, args.repeat) < 1:
        raise SystemExit("--steps, --num-envs, --nthread, --bank and --repeat must be positive")
    out = Rows("env", args.jsonl)
    load0 = os.getloadavg()
    vec, single = [], []
    for _ in range(args.repeat):
        vec.append(bench_vector(args.num_envs, args.steps, args.nthread, args.bank))
        single.append(bench_single(args.steps, args.bank))
    load1 = os.getloadavg()
    print(f"load average before {load0[0]:.2f}, after {load1[0]:.2f} (on {os.cpu_count()} cores)")
    print(f"{'case':<34} {'env steps/s':>12} {'bare steps/s':>13} {'ratio':>6} {'bare long':>10} {'ratio':>6} {'resets':>7}")
    for name, rows in ((f"vector env, N = {args.num_envs}, {args.nthread} threads", vec), ("single env", single)):
        env, bare, long = (float(np.median([r[k] for r in rows])) for k in ("env", "bare", "bare_long"))
        ratio = float(np.median([r["env"] / r["bare"] for r in rows]))
        ratio_long = float(np.median([r["env"] / r["bare_long"] for r in rows]))
        resets = int(np.median([r["resets"] for r in rows]))
        print(f"{name:<34} {env:12.0f} {bare:13.0f} {ratio:6.2f} {long:10.0f} {ratio_long:6.2f} {resets:7d}", flush=True)
        target = 0.6 if "vector" in name else 0.5
        out.add(name + " (with resets)", "bare mujoco.rollout, one call per control period", env, bare, ratio=ratio,
                unit="member-steps/s", target_min=target, bare_long=long, ratio_long=ratio_long, resets=resets,
                load_before=load0[0], load_after=load1[0])


if __name__ == "__main__":
    main()

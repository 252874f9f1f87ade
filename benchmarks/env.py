"""Env steps per second of aerobat_mj/Perch-v0: the vector env against N sequential single envs.

    .venv/bin/python benchmarks/env.py [--steps 20] [--sizes 1 16 128] [--nthread 2]

Both sides are measured in this run, on the same machine state: for each N,
the vector env (one ``Batch.rollout`` per step for all N members) and N single
envs stepped one after the other, each for ``--steps`` control steps (5 ms,
50 physics steps each) after a reset that is not timed.  Zero-offset actions,
nominal case (no episode ends within the measured steps).  Prints env steps
per second (member-steps per wall second) and the ratio, plus where the vector
env's time goes (the native rollout vs the numpy around it).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from _common import Rows, add_jsonl_arg

import aerobat_mj.envs  # noqa: F401
from aerobat_mj.envs import ENV_ID, PerchEnv


def bench_vector(n: int, steps: int, nthread: int | None) -> tuple[float, float]:
    venv = gym.make_vec(ENV_ID, num_envs=n, randomize=False, nthread=nthread)
    venv.reset(seed=0)
    eng = venv.unwrapped.engine
    rollout_time = [0.0]
    orig = eng.batch.rollout

    def timed(*a, **k):
        tic = time.perf_counter()
        try:
            return orig(*a, **k)
        finally:
            rollout_time[0] += time.perf_counter() - tic

    eng.batch.rollout = timed
    act = np.zeros((n, 8), np.float32)
    tic = time.perf_counter()
    for _ in range(steps):
        venv.step(act)
    wall = time.perf_counter() - tic
    venv.close()
    return n * steps / wall, rollout_time[0] / wall


def bench_singles(n: int, steps: int) -> float:
    envs = [PerchEnv(randomize=False, record=False) for _ in range(n)]
    for e in envs:
        e.reset(seed=0)
    act = np.zeros(8, np.float32)
    tic = time.perf_counter()
    for e in envs:
        for _ in range(steps):
            e.step(act)
    return n * steps / (time.perf_counter() - tic)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 16, 128])
    ap.add_argument("--nthread", type=int, default=None, help="batch threads (default min(N, CPUs))")
    ap.add_argument("--quick", action="store_true", help="5 steps at N = 1 and 16 (a smoke test, not figures)")
    add_jsonl_arg(ap)
    args = ap.parse_args()
    if args.quick:
        args.steps, args.sizes = 5, [1, 16]
    out = Rows("env", args.jsonl)
    if args.steps < 1 or any(n < 1 for n in args.sizes):
        raise SystemExit("--steps and --sizes must be positive")
    print(f"{'N':>5} {'vector steps/s':>15} {'singles steps/s':>16} {'ratio':>7} {'rollout share':>14}")
    for n in args.sizes:
        v, share = bench_vector(n, args.steps, args.nthread)
        s = bench_singles(n, args.steps)
        print(f"{n:5d} {v:15.0f} {s:16.0f} {v / s:7.2f} {share:14.0%}", flush=True)
        out.add(f"vector env, N = {n}", f"{n} single envs, one after the other", v, s, unit="env steps/s",
                target_min=10.0 if n >= 128 else None, rollout_share=share)


if __name__ == "__main__":
    main()

"""Throughput of a control study: the local executor against Ray on this machine, in one run.

    python benchmarks/studies.py --quick      # ~10 minutes on 2 loaded cores: 16 short cases (0.3 s after t0), 3 repeats
    python benchmarks/studies.py              # full cases (t0 + 1.45 s), 3 repeats: ~30 minutes on 2 cores
    python benchmarks/studies.py --json out/bench_studies.json

Every number is measured in this run.  The same study (same seed, cases, chunk size, workers) runs on
``executor="local"`` (a process pool) and ``executor="ray"`` (a local Ray instance started once,
before the timings: its start-up is reported separately, as a cluster's is paid once), interleaved
so that a change of machine load affects both alike; medians over the repeats.

* throughput: simulated seconds (all cases) per wall second of the whole ``control_study`` call,
  including the pool's start-up and the results file;
* Ray overhead: median over repeats of wall(ray) / wall(local) − 1 at each chunk size
  (target ≤ 10 % at :data:`aerobat_mj.studies.DEFAULT_CHUNK_SIZE`);
* Ray's per-task round trip: an empty task, submitted and fetched (the cost a chunk pays once).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import ratio  # noqa: E402

from aerobat_mj import studies as st  # noqa: E402


def _study(executor: str, n: int, chunk: int, workers: int, horizon: float, hold: float, tmp: Path) -> float:
    """Wall seconds of one study; returns them after checking the file holds every case once."""
    out = tmp / f"{executor}_{chunk}_{time.perf_counter_ns()}.jsonl"
    t = time.perf_counter()
    st.control_study(n, executor=executor, workers=workers, chunk_size=chunk, horizon=horizon, hold=hold,
                     out=out)
    wall = time.perf_counter() - t
    _, rows = st.read_results(out)
    assert [r["case"] for r in rows] == list(range(n))
    _study.sim_s = sum(r["sim_s"] for r in rows)
    out.unlink()
    return wall


def _task_round_trip(ray, n: int = 200) -> float:
    @ray.remote(num_cpus=1)
    def noop(x):
        return x

    ray.get([noop.remote(i) for i in range(10)])  # warm workers
    times = []
    for i in range(n):
        t = time.perf_counter()
        ray.get(noop.remote(i))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short cases (0.3 s after t0) instead of full ones")
    ap.add_argument("--cases", type=int, default=16)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chunks", type=int, nargs="+", default=[1, st.DEFAULT_CHUNK_SIZE, 4])
    ap.add_argument("--json", default=None, help="also write the numbers here")
    args = ap.parse_args()
    horizon, hold = (0.3, 0.2) if args.quick else (1.45, 1.0)
    import ray

    t = time.perf_counter()
    ray.init(address="local", num_cpus=args.workers, object_store_memory=st.RAY_OBJECT_STORE_BYTES,
             include_dashboard=False, log_to_driver=False)
    ray_start = time.perf_counter() - t
    rtt = _task_round_trip(ray)
    print(f"machine: {os.cpu_count()} CPUs; workers {args.workers}; {args.cases} cases of t0 + {horizon} s; "
          f"{args.repeats} repeats")
    print(f"ray.init (local, once): {ray_start:.1f} s; empty-task round trip: {1e3 * rtt:.2f} ms")
    report = {"cpus": os.cpu_count(), "workers": args.workers, "cases": args.cases, "horizon": horizon,
              "repeats": args.repeats, "ray_init_s": ray_start, "task_round_trip_s": rtt, "chunks": {}}
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        # warm-up: Ray's workers import the package and compile the models on their first task
        _study("ray", args.workers, 1, args.workers, horizon, hold, tmp)
        for chunk in args.chunks:
            def run_ray(chunk=chunk) -> float:
                return _study("ray", args.cases, chunk, args.workers, horizon, hold, tmp)

            def run_local(chunk=chunk) -> float:
                return _study("local", args.cases, chunk, args.workers, horizon, hold, tmp)

            w_ray, w_local, r = ratio(run_ray, run_local, args.repeats)
            sim_s = _study.sim_s
            row = {"local_wall_s": w_local, "ray_wall_s": w_ray, "local_sim_s_per_s": sim_s / w_local,
                   "ray_sim_s_per_s": sim_s / w_ray, "ray_overhead": r - 1.0}
            report["chunks"][chunk] = row
            print(f"chunk {chunk:2d}: local {sim_s / w_local:6.3f} sim-s/s ({w_local:6.1f} s), "
                  f"ray {sim_s / w_ray:6.3f} sim-s/s ({w_ray:6.1f} s): Ray overhead {100 * (r - 1):+5.1f} %")
    per_case = report["chunks"][args.chunks[0]]["local_wall_s"] * args.workers / args.cases
    report["wall_s_per_case_per_worker"] = per_case
    print(f"per case: {per_case:.2f} s of one worker; Ray's per-task cost is {100 * rtt / per_case:.3f} % of it")
    ray.shutdown()
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

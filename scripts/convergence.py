"""Convergence studies behind the defaults: strip count and timestep.

    python scripts/convergence.py [--out docs/convergence.json]

Prints tables and writes JSON.  Uses the paper gait, exact constraint,
quasi-steady aero, v_air = [−2, 0, 0] m/s.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile

import numpy as np

from aerobat_mj.gait import FlappingGait
from aerobat_mj.sim import simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="docs/convergence.json")
    ap.add_argument("--duration", type=float, default=0.5)
    args = ap.parse_args()
    g = FlappingGait.paper()
    T = args.duration
    res: dict = {"duration_s": T, "strips": [], "timestep": []}
    ref = simulate(g, T, n_strips=256)
    print(f"strip count (reference N=256), {T} s, RK4 2e-4 s")
    for n in (2, 4, 8, 12, 16, 24, 32, 64):
        tr = simulate(g, T, n_strips=n)
        dF = np.abs(tr.aero_force - ref.aero_force).max() / np.abs(ref.aero_force).max()
        dp = np.abs(tr.body_pos - ref.body_pos).max()
        dc = tr.gait_cost() / ref.gait_cost() - 1
        res["strips"].append({"n": n, "force_rel_err": dF, "pos_err_m": dp, "cost_rel_err": dc})
        print(f"  N={n:3d}  max force err {dF:.2e}  pos err {dp:.2e} m  cost err {dc:+.2e}")
    ref = simulate(g, T, timestep=2.5e-5)
    print(f"timestep (reference 2.5e-5 s), {T} s, RK4")
    for ts in (1e-3, 5e-4, 4e-4, 2e-4, 1e-4, 5e-5):
        tr = simulate(g, T, timestep=ts)
        k = int(round(ts / 2.5e-5))
        dp = np.abs(tr.body_pos - ref.body_pos[::k]).max()
        dq = np.abs(tr.qpos[:, 3:7] - ref.qpos[::k, 3:7]).max()
        dc = tr.gait_cost(dt_ref=ts) / ref.gait_cost(dt_ref=2.5e-5) - 1 if False else None
        c = tr.gait_cost() * ts
        cr = ref.gait_cost() * 2.5e-5
        res["timestep"].append({"dt": ts, "pos_err_m": dp, "quat_err": dq, "cost_integral_rel_err": c / cr - 1})
        print(f"  dt={ts:.1e}  pos err {dp:.2e} m  quat err {dq:.2e}  ∫cost err {c / cr - 1:+.2e}")
        _ = dc
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(args.out) or ".", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(res, fh, indent=1)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

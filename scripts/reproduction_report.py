"""Numbers for docs/REPRODUCTION.md: the paper's claims about a gait and a perching run.

    python scripts/reproduction_report.py [--gait results/gait_cmaes_exact.json]
        [--perch results/perch_cmaes.json] [--out results/reproduction.json]

For each gait (the paper's k1 and, if given, an optimised one) and each aero
reading: the gait cost, mean Π, the vertical velocity, the mean pitch, and
whether the motion settles into a limit cycle (states sampled once per
wingbeat: the spread of the last second against the first).  For perching:
the roll change and how long a 180° turn takes.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from aerobat_mj._atomic import atomic_output, json_default
from aerobat_mj.constraint import ClosedLoopTarget
from aerobat_mj.gait import FlappingGait, PerchingGait, PerchingOffset, RollTarget
from aerobat_mj.gaitfile import load_k1_deg, load_perching, read_json
from aerobat_mj.sim import SimulationDiverged, simulate


def gait_claims(k1_deg, aero: str, duration: float = 2.0) -> dict:
    g = FlappingGait.from_k1(k1_deg)
    try:
        tr = simulate(g, duration, aero=aero)
    except SimulationDiverged as err:
        return {"diverged_at": err.time}
    per = int(round(g.period / tr.meta["timestep"]))
    idx = np.arange(0, len(tr.time), per)
    omega = tr.omega_body[idx]
    vel = tr.body_vel[idx]
    half = len(idx) // 2
    pitch = np.rad2deg(tr.euler[:, 1])
    return {
        "cost": tr.gait_cost(),
        "mean_Pi": tr.angular_momentum.mean(0).tolist(),
        "mean_abs_Pi": float(np.abs(tr.angular_momentum).mean()),
        "mean_vz": float(tr.body_vel[:, 2].mean()),
        "vz_std": float(tr.body_vel[:, 2].std()),
        "mean_vx": float(tr.body_vel[:, 0].mean()),
        "mean_pitch_deg": float(pitch.mean()),
        "pitch_range_deg": [float(pitch.min()), float(pitch.max())],
        "net_pitch_rotation_deg": float(pitch[-1] - pitch[0]),
        "height_change_m": float(tr.body_pos[-1, 2] - tr.body_pos[0, 2]),
        # limit cycle: once-per-wingbeat samples settle (late spread ≪ early spread)
        "wingbeat_spread_early": float(np.std(np.c_[omega[:half], vel[:half]], axis=0).max()),
        "wingbeat_spread_late": float(np.std(np.c_[omega[half:], vel[half:]], axis=0).max()),
    }


def perch_claims(k1_deg, t0: float, d_deg, *, feedforward: bool, aero: str, sign: float = -1.0) -> dict:
    off = PerchingOffset(d=np.deg2rad(d_deg), t0=t0)
    gait = ClosedLoopTarget(PerchingGait(FlappingGait.from_k1(k1_deg), off), feedforward=feedforward)
    rt = RollTarget(t0=t0, sign=sign)
    try:
        tr = simulate(gait, t0 + 0.6, aero=aero)
    except SimulationDiverged as err:
        return {"diverged_at": err.time}
    w = rt.window(tr.time)
    roll = np.unwrap(tr.euler[:, 0])
    i0 = int(np.searchsorted(tr.time, t0))
    rel = np.rad2deg(roll - roll[i0])
    hit = np.flatnonzero((tr.time >= t0) & (np.abs(np.abs(rel) - 180.0) <= 10.0))
    return {
        "cost": float(np.sum((tr.omega_body[w, 0] - rt.rate(tr.time[w])) ** 2)),
        "roll_change_in_window_deg": float(rel[w][-1]),
        "max_abs_roll_change_deg": float(np.abs(rel[i0:]).max()),
        "time_to_180_s": float(tr.time[hit[0]] - t0) if hit.size else None,
    }


def _feedforward(path: str) -> bool:
    """The ``feedforward`` setting of an ``aerobat optimize perch`` result or checkpoint (default True)."""
    res = read_json(path, "perching file")
    settings = res.get("settings") if isinstance(res, dict) else None
    prob = settings.get("problem") if isinstance(settings, dict) else None
    return bool(prob.get("feedforward", True)) if isinstance(prob, dict) else True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gait", default=None)
    ap.add_argument("--perch", default=None)
    ap.add_argument("--out", default="results/reproduction.json")
    args = ap.parse_args()
    gaits = {"paper": load_k1_deg("paper")}
    if args.gait:
        gaits["optimised"] = load_k1_deg(args.gait)
    out: dict = {"gait": {}, "perch": {}}
    for name, k1 in gaits.items():
        for aero in ("quasi-steady", "paper"):
            out["gait"][f"{name}/{aero}"] = r = gait_claims(k1, aero)
            print(name, aero, json.dumps(r, default=json_default))
    paper_t0, paper_d = load_perching("paper")
    cases = {"paper k2, literal constraint": (paper_t0, paper_d, False),
             "paper k2, feed-forward": (paper_t0, paper_d, True)}
    if args.perch:
        t0, d = load_perching(args.perch)
        cases["optimised k2"] = (t0, d, _feedforward(args.perch))
    for name, (t0, d, ff) in cases.items():
        out["perch"][name] = r = perch_claims(gaits["paper"], t0, d, feedforward=ff, aero="quasi-steady")
        print(name, json.dumps(r, default=json_default))
    with atomic_output(args.out) as tmp:
        tmp.write_text(json.dumps(out, indent=1, default=json_default) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

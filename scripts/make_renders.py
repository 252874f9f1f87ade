"""Regenerate the committed videos and figures in renders/.

    python scripts/make_renders.py [--only gait|perch|figures] [--k2 results/perch.json]

Everything is simulated on defaults (exact constraint, quasi-steady aero,
v_air = [−2, 0, 0] m/s) unless stated in the output's name.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from aerobat_mj import plots, render
from aerobat_mj.constraint import ClosedLoopTarget
from aerobat_mj.gait import FlappingGait, PerchingGait, PerchingOffset, RollTarget
from aerobat_mj.gaitfile import load_gait, load_perching, read_json
from aerobat_mj.sim import simulate

OUT = Path(__file__).resolve().parent.parent / "renders"


def perching_case(k2_path: str | None):
    """(gait, roll target, label): the optimised k2 if given, else the paper's."""
    if k2_path:
        t0, d_deg = load_perching(k2_path)
        res = read_json(k2_path, "perching file")  # the optimiser's settings, if it is a result/checkpoint
        settings = res.get("settings") if isinstance(res, dict) else None
        prob = settings.get("problem") if isinstance(settings, dict) else None
        prob = prob if isinstance(prob, dict) else {}
        feedforward = prob.get("feedforward", True)
        sign = prob.get("roll_sign", -1.0)
        label = "optimised"
    else:
        t0, d_deg = load_perching("paper")
        feedforward, sign, label = False, -1.0, "paper_k2"
    off = PerchingOffset(d=np.deg2rad(d_deg), t0=t0)
    gait = ClosedLoopTarget(PerchingGait(FlappingGait.paper(), off), feedforward=feedforward)
    return gait, RollTarget(t0=t0, sign=sign), label


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--only", choices=["gait", "perch", "figures"], default=None)
    ap.add_argument("--k2", default=None, help="perching file: an `aerobat optimize perch` result "
                                               "(or any form aerobat_mj.gaitfile.load_perching reads)")
    ap.add_argument("--k1", default=None, help="gait file: an `aerobat optimize gait` result "
                                               "(or any form aerobat_mj.gaitfile.load_gait reads)")
    args = ap.parse_args()
    OUT.mkdir(exist_ok=True)
    gaits = {"paper": FlappingGait.paper()}
    if args.k1:
        gaits = {"optimised": load_gait(args.k1)}
    for name, g in gaits.items():
        if args.only in (None, "gait", "figures"):
            tr = simulate(g, 2.0)
            if args.only in (None, "figures"):
                plots.plot_gait(tr, OUT / f"fig5_gait_{name}.png")
            if args.only in (None, "gait"):
                short = simulate(g, 0.4)
                frames = render.render_frames(short, fps=30, speed=0.2, width=480, height=360)
                render.write_video(frames, OUT / f"gait_{name}.mp4", fps=30)
                render.write_filmstrip(frames, OUT / f"gait_{name}_filmstrip.png", n=8)
    if args.only in (None, "perch", "figures"):
        gait, target, label = perching_case(args.k2)
        tr = simulate(gait, 1.7)
        tr.meta["roll_target"] = {"t0": target.t0, "T": target.T, "sign": target.sign}
        if args.only in (None, "figures"):
            plots.plot_perching(tr, OUT / f"fig6_perching_{label}.png", roll_target=target)
        if args.only in (None, "perch"):
            i0 = int(np.searchsorted(tr.time, target.t0 - 0.1))
            clip = tr.time >= tr.time[i0]
            frames = render.render_frames(tr.qpos[clip], times=tr.time[clip] - tr.time[i0], fps=30, speed=0.25,
                                          width=480, height=360)
            render.write_video(frames, OUT / f"perch_{label}.mp4", fps=30)
            render.write_filmstrip(frames, OUT / f"perch_{label}_filmstrip.png", n=8)
    print(f"renders in {OUT}")


if __name__ == "__main__":
    main()

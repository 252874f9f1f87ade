"""Perturbation study of the perching controllers (docs/CONTROL.md).

    python scripts/control_study.py                       # all 100 cases, attitude controller
    python scripts/control_study.py --cases 20            # the first 20 cases only
    python scripts/control_study.py --controllers attitude pid --cases 10
    python scripts/control_study.py --budget 900          # stop starting new cases after 900 s
    python scripts/control_study.py --calibrate           # recompute aerobat_mj.control.PHASE_TABLE
    MUJOCO_GL=egl python scripts/control_study.py --render  # renders/perch_controlled.mp4, perch_pid.mp4

Case 0 is the nominal scenario of the paper (paper k1 gait, t0 = 1.0724 s,
quasi-steady aero, v_air = [−2, 0, 0] m/s, no noise).  Case k is
:meth:`aerobat_mj.perturbation.Distribution.draw` (``Distribution(seed=--seed,
noise_attitude_deg=--noise-attitude, noise_rate=--noise-rate)``, the distribution of
``aerobat study control`` and of the Gymnasium env), drawn from
``numpy.random.default_rng([seed, k])``, independently per case:

* masses: each of the five bodies' mass and inertia × U(0.9, 1.1);
* wind: [−2, 0, 0] + U(−1, 1)³ m/s;
* initial wingbeat phase: the gait is shifted in time by U(0, 1) wingbeats, so
  the manoeuvre starts at t0 in an arbitrary phase of the beat;
* sensor noise: the controller reads the torso attitude with a random rotation
  of σ = ``--noise-attitude`` deg per axis and the body rate with σ =
  ``--noise-rate`` rad/s per axis, white, at every control update.

``aerobat study control`` is the package's form of this study (process pool or Ray,
JSON-lines results); this script keeps its own JSON file, the PHASE_TABLE
calibration and the videos.

A case changes the run through :mod:`aerobat_mj.perturbation` (the perturbed
model, the shifted gait, the wind, the sensor noise), as in the study and the env.
The controller is built on the *nominal* model (it does not know the
perturbed masses).  Every run simulates from t = 0 to t0 + 1.45 s and is
judged by :func:`aerobat_mj.control.perching_outcome` with
``RollTarget(t0, sign=-1)``.  Results are written after every case to the
JSON file (``--out``), which a rerun resumes (finished cases are skipped).
Run one study at a time: it is a single process (the machine's other cores
are left alone).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from aerobat_mj import perturbation
from aerobat_mj.control import (
    PHASE_TABLE,
    PID_PAPER_GAINS,
    AttitudeParams,
    JointPID,
    PerchingAttitudeController,
    PhaseShiftedGait,
    perching_outcome,
    relative_attitude,
    simulate_controlled,
)
from aerobat_mj.control.controllers import _gait_phase
from aerobat_mj.gait import FlappingGait, PerchingGait, PerchingOffset, RollTarget
from aerobat_mj.model import load_model
from aerobat_mj.params import PAPER_K2
from aerobat_mj.perturbation import Distribution

T0 = PAPER_K2[0]
WIND = np.array(Distribution().wind)
DURATION = T0 + 1.45
OUT = Path(__file__).resolve().parent.parent / "results" / "control_study.json"


def draw_case(k: int, seed: int, noise_attitude_deg: float, noise_rate: float) -> dict:
    """The perturbation of case k (case 0: nominal), JSON-serialisable: ``Distribution.draw(k)``.

    The row has no ``t0`` (always :data:`T0` here), as this script's results always had.
    """
    case = Distribution(seed=seed, noise_attitude_deg=noise_attitude_deg, noise_rate=noise_rate, t0=T0).draw(k)
    del case["t0"]
    return case


def make_controller(name: str, case: dict, nominal_model):
    gait = perturbation.shifted_gait(case)
    if name == "attitude":
        return PerchingAttitudeController(gait, T0, model=nominal_model, **perturbation.sensor_noise(case))
    if name == "pid":
        return JointPID(PerchingGait(gait, PerchingOffset.paper()), **PID_PAPER_GAINS)
    raise ValueError(f"unknown controller {name!r}; choose 'attitude' or 'pid'")


def run_case(name: str, case: dict, nominal_model) -> dict:
    ctrl = make_controller(name, case, nominal_model)
    model = perturbation.perturbed_model(load_model(), case)
    wall = time.perf_counter()
    tr = simulate_controlled(ctrl, DURATION, wind=perturbation.wind(case), model=model, stop_on_divergence=False)
    wall = time.perf_counter() - wall
    out = perching_outcome(tr, RollTarget(t0=T0, sign=-1.0))
    row = {"controller": name, **case, "success": out.success, "reached": out.reached,
           "t_reached_after_t0": out.t_reached - T0 if out.reached else None, "held": out.held,
           "max_rate_after": out.max_rate_after if out.reached else None,
           "max_tilt_after_deg": out.max_tilt_after if out.reached else None,
           "tracking_rms": out.tracking_rms, "diverged_at": tr.meta.get("diverged_at"), "wall_s": wall}
    if hasattr(ctrl, "timing"):
        row["control_update_us"] = ctrl.timing()["update_us"]
        row["command_us"] = ctrl.timing()["command_us"]
    return row


def summarise(rows: list[dict]) -> dict:
    out = {}
    for name in sorted({r["controller"] for r in rows}):
        rs = [r for r in rows if r["controller"] == name]
        pert = [r for r in rs if r["case"] != 0]
        nom = [r for r in rs if r["case"] == 0]
        s = {"cases": len(rs), "perturbed_cases": len(pert),
             "perturbed_successes": int(sum(r["success"] for r in pert)),
             "nominal_success": nom[0]["success"] if nom else None}
        if pert:
            s["perturbed_success_rate"] = s["perturbed_successes"] / len(pert)
        if rs and "control_update_us" in rs[0]:
            s["control_update_us_mean"] = float(np.mean([r["control_update_us"] for r in rs]))
            s["command_us_mean"] = float(np.mean([r["command_us"] for r in rs]))
        s["failures"] = [r["case"] for r in rs if not r["success"]]
        out[name] = s
    return out


def _landing(base, shift: float, state: dict, trim: float, dt: float = 0.15) -> float:
    """Roll (deg, in (−360, 0]) relative to t0 at t0 + dt of the uncontrolled flip with feed-forward ``trim``."""
    params = AttitudeParams(t_fb=10.0, phase_table=((0.0, trim), (0.5, trim)))
    ctrl = PerchingAttitudeController(PhaseShiftedGait(base, shift), T0, params)
    tr = simulate_controlled(ctrl, T0 + dt - 1.0 + 1e-9, initial=state, t_start=1.0)
    roll = float(np.rad2deg(relative_attitude(tr, T0)[0][-1]))
    return roll - 360.0 if roll > 0 else roll


def calibrate(phases=None, target: float = -163.0) -> tuple:
    """Recompute :data:`aerobat_mj.control.PHASE_TABLE` (nominal scenario, secant search per phase).

    For each wingbeat phase at t0 (fraction of a beat), the symmetric-feathering
    feed-forward (rad) at which the flip without feedback lands at ``target``
    deg of roll 0.15 s after t0.  Takes a few minutes.
    """
    base = FlappingGait.paper()
    phases = [ph for ph, _ in PHASE_TABLE] if phases is None else phases
    nominal = _gait_phase(base, T0)
    rows = []
    for ph in phases:
        shift = ((ph - nominal) % 1.0) * base.period
        pre = simulate_controlled(PerchingAttitudeController(PhaseShiftedGait(base, shift), T0), 1.0)
        state = {"qpos": pre.qpos[-1], "qvel": pre.qvel[-1]}
        hist = [(0.0, _landing(base, shift, state, 0.0)), (-0.5, _landing(base, shift, state, -0.5))]
        for _ in range(4):
            (a, la), (b, lb) = hist[-2], hist[-1]
            if abs(lb - target) < 2.0 or lb == la:
                break
            c = float(np.clip(b + (target - lb) * (b - a) / (lb - la), b - 1.0, b + 1.0))
            hist.append((c, _landing(base, shift, state, c)))
        best = min(hist, key=lambda h: abs(h[1] - target))
        rows.append((round(float(ph), 6), round(best[0], 4)))
        print(f"phase {ph:.4f}: trim {best[0]:+.4f} rad lands at {best[1]:.1f} deg", flush=True)
    print("PHASE_TABLE = " + repr(tuple(rows)))
    return tuple(rows)


def render_videos(out_dir: Path | None = None, speed: float = 0.25, fps: float = 30.0) -> list[Path]:
    """Videos of the nominal case, t0 − 0.1 … t0 + 1.4 s at ``speed`` (0.25: 4× slow motion), 480×360."""
    from aerobat_mj import render  # lazy: EGL and mediapy load only when videos are made

    out_dir = out_dir or Path(__file__).resolve().parent.parent / "renders"
    if not out_dir.exists():
        raise SystemExit(f"output directory {out_dir} does not exist; create it first")
    case = draw_case(0, 0, 0.0, 0.0)
    nominal = load_model()
    written = []
    for name, fname in (("attitude", "perch_controlled.mp4"), ("pid", "perch_pid.mp4")):
        ctrl = make_controller(name, case, nominal)
        tr = simulate_controlled(ctrl, T0 + 1.4, stop_on_divergence=False)
        clip = tr.time >= T0 - 0.1
        frames = render.render_frames(tr.qpos[clip], times=tr.time[clip] - tr.time[clip][0], fps=fps,
                                      speed=speed, width=480, height=360, progress=False)
        written.append(render.write_video(frames, out_dir / fname, fps=fps))
        print(f"wrote {written[-1]} ({written[-1].stat().st_size / 1e6:.2f} MB, {len(frames)} frames)")
    return written


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=100, help="number of cases including the nominal one")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--controllers", nargs="+", default=["attitude"], choices=["attitude", "pid"])
    ap.add_argument("--noise-attitude", type=float, default=1.0, help="attitude noise σ per axis, deg")
    ap.add_argument("--noise-rate", type=float, default=0.1, help="rate noise σ per axis, rad/s")
    ap.add_argument("--budget", type=float, default=None, help="wall-clock budget, s: no new case after it")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--calibrate", action="store_true", help="recompute the phase feed-forward table and exit")
    ap.add_argument("--render", action="store_true", help="render the nominal videos into renders/ and exit")
    args = ap.parse_args()
    if args.calibrate:
        calibrate()
        return
    if args.render:
        render_videos()
        return
    if args.cases < 1:
        raise SystemExit("--cases must be at least 1")
    out = Path(args.out)
    if not out.parent.exists():
        raise SystemExit(f"output directory {out.parent} does not exist; create it first")
    data = json.loads(out.read_text()) if out.exists() else {"rows": []}
    settings = {"seed": args.seed, "noise_attitude_deg": args.noise_attitude, "noise_rate": args.noise_rate,
                "t0": T0, "duration": DURATION}
    if data.get("settings", settings) != settings:
        raise SystemExit(f"{out} was written with other settings {data['settings']}; use another --out")
    data["settings"] = settings
    done = {(r["controller"], r["case"]) for r in data["rows"]}
    nominal_model = load_model()
    start = time.perf_counter()
    for k in range(args.cases):
        case = draw_case(k, args.seed, args.noise_attitude, args.noise_rate)
        for name in args.controllers:
            if (name, k) in done:
                continue
            if args.budget is not None and time.perf_counter() - start > args.budget:
                print(f"budget of {args.budget:.0f} s used up; rerun to continue")
                break
            row = run_case(name, case, nominal_model)
            data["rows"].append(row)
            data["summary"] = summarise(data["rows"])
            tmp = out.with_suffix(".tmp")
            tmp.write_text(json.dumps(data, indent=1))
            os.replace(tmp, out)
            print(f"case {k:3d} {name:8s} success={row['success']!s:5s} reached={row['reached']!s:5s} "
                  f"t={row['t_reached_after_t0'] if row['reached'] else float('nan'):.3f} "
                  f"rate={row['max_rate_after'] or float('nan'):.2f} tilt={row['max_tilt_after_deg'] or float('nan'):.1f} "
                  f"({row['wall_s']:.1f} s)", flush=True)
    print(json.dumps(summarise(data["rows"]), indent=1))


if __name__ == "__main__":
    main()

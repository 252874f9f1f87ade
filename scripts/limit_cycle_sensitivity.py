"""How the paper's k1 limit cycle depends on Table I's wing inertia and wing mass.

    python scripts/limit_cycle_sensitivity.py [--engine batch|python] [--duration 4]
        [--cases all|LABEL,...] [--aero quasi-steady,paper]
        [--out results/limit_cycle_sensitivity.json] [--figure renders/limit_cycle_sensitivity.png]

Table I gives each wing 5.6 g and principal inertias (1.05, 2.11, 2.11) g·cm²; a uniform 5.6 g
plate of w_c × w_r = 150 × 150 mm has about 100 times that, in another pattern (its normal y_W
carries the sum of the other two).  This study scales, for both wings, either the inertia
(``I×f``, the mass kept) or the mass (``m×f``, the inertia kept), and runs the paper's k1 for
4 s with each aero reading (exact constraint, RK4 0.2 ms, 16 strips, momentum-consistent start,
wind (−2, 0, 0) m/s), analysed by :func:`aerobat_mj.limit_cycle` over the last second (and the
one before).  The two cases whose cycle comes nearest the paper's 55° are rerun at 0.1 and
0.05 ms (:data:`REFINE`).  These are findings about the model's sensitivity, not new defaults.

``--engine batch`` (default) runs each aero reading as one native batch,
``simulate_batch(gaits, duration, constraint="exact", aero=..., models=[...])``, one model per
member: the bundled plain robot (``aerobat_mj.model.load_model()``) with the wing bodies'
``body_mass`` / ``body_inertia`` scaled.  ``--engine python`` runs each member through
``simulate(gait, duration, model=m, backend="python")`` instead: the readable reference, the same
numbers to round-off, about 50 times slower.  Writes the JSON atomically and a figure.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

import aerobat_mj
from aerobat_mj._atomic import atomic_output, check_output_path, json_default
from aerobat_mj.batch import simulate_batch
from aerobat_mj.gait import FlappingGait
from aerobat_mj.limit_cycle import limit_cycle, wrap_deg
from aerobat_mj.model import load_model
from aerobat_mj.params import PAPER
from aerobat_mj.sim import SimulationDiverged, simulate

INERTIA_FACTORS = (1.0, 3.0, 10.0, 30.0, 100.0)
"""Wing inertia × these (mass kept at Table I's 5.6 g)."""
MASS_FACTORS = (0.08, 0.1, 0.125, 1.0)
"""Wing mass × these (0.45, 0.56, 0.7 and 5.6 g; inertia kept at Table I's)."""
AERO_READINGS = ("quasi-steady", "paper")
REFINE = (("I×100", "quasi-steady"), ("m×0.1", "paper"))
"""The cases near the paper's 55°, rerun at smaller steps: how well 0.2 ms resolves their cycle."""
REFINE_STEPS = (1e-4, 5e-5)
"""s: the steps of the refinement runs (both divide the 0.1-s wingbeat)."""
WING_BODIES = ("wing_left", "wing_right")
KG_M2_TO_G_CM2 = 1e7


def cases() -> list[dict]:
    """The study's wing variants: the inertia sweep, then the mass sweep (the unscaled robot once)."""
    out = [{"label": f"I×{f:g}", "inertia_factor": f, "mass_factor": 1.0} for f in INERTIA_FACTORS]
    out += [{"label": f"m×{f:g}", "inertia_factor": 1.0, "mass_factor": f} for f in MASS_FACTORS if f != 1.0]
    return out


def wing_model(inertia_factor: float, mass_factor: float) -> mujoco.MjModel:
    """The bundled plain robot with both wings' body_inertia × inertia_factor and body_mass ×
    mass_factor (a copy; the bundled model is not touched)."""
    m = copy.copy(load_model())
    for name in WING_BODIES:
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
        m.body_inertia[b] *= inertia_factor
        m.body_mass[b] *= mass_factor
    return m


def uniform_plate_inertia_g_cm2() -> list[float]:
    """Principal inertias (x, y, z) of a uniform plate of Table I's wing mass, chord w_c along x_W
    and span w_r along z_W (normal y_W), about its centre, g·cm²."""
    m, c, s = PAPER.m_wing, PAPER.wing_chord, PAPER.wing_span
    return [m * s * s / 12 * KG_M2_TO_G_CM2, m * (c * c + s * s) / 12 * KG_M2_TO_G_CM2,
            m * c * c / 12 * KG_M2_TO_G_CM2]


def _row(case: dict, aero: str, tr, model: mujoco.MjModel, failure: str | None) -> dict:
    b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, WING_BODIES[0])
    row = dict(case, aero=aero, wing_mass_g=float(model.body_mass[b] * 1e3),
               wing_inertia_g_cm2=(model.body_inertia[b] * KG_M2_TO_G_CM2).tolist())
    if failure is not None:
        row["failure"] = failure
        return row
    last = limit_cycle(tr)
    before = limit_cycle(tr, last.start_s - 1.0, end=last.start_s)
    keys = ("settled", "spread", "tolerance", "settling_time_s", "contraction_per_wingbeat", "pitch_spread_deg",
            "mean_pitch_deg", "mean_pitch_other_branch_deg", "mean_principal_pitch_deg", "pitch_range_deg",
            "mean_com_velocity_m_s", "mean_angular_momentum", "planar", "out_of_plane_deg")
    row["last_second"] = {k: getattr(last, k) for k in (*keys, "start_s", "end_s")}
    row["second_before"] = {k: getattr(before, k) for k in (*keys, "start_s", "end_s")}
    row["mean_pitch_wrapped_deg"] = wrap_deg(last.mean_pitch_deg)
    return row


def _progress(label: str, duration: float):
    state = {"next": 0.0, "t0": time.perf_counter()}

    def report(t: float) -> None:
        if t >= state["next"] - 1e-9 or t >= duration - 1e-9:
            print(f"  {label}: {t:.1f} / {duration:g} sim-s, wall {time.perf_counter() - state['t0']:.0f} s",
                  flush=True)
            state["next"] = t + 0.5
    return report


def _simulate(members: list[dict], aero: str, duration: float, engine: str, timestep: float | None = None):
    """(trajectory or None, model, failure or None) per member."""
    gait = FlappingGait.paper()
    models = [wing_model(c["inertia_factor"], c["mass_factor"]) for c in members]
    step = "" if timestep is None else f", step {timestep * 1e3:g} ms"
    print(f"aero {aero}{step}: {len(members)} member(s) ({', '.join(c['label'] for c in members)}), engine {engine}",
          flush=True)
    out = []
    if engine == "batch":
        res = simulate_batch([gait] * len(members), duration, constraint="exact", aero=aero, models=models,
                             timestep=timestep, progress=_progress(f"batch of {len(members)}", duration))
        for k, m in enumerate(models):
            fail = res.messages.get(k) if k in res.failed else None
            out.append((None if fail else res.trajectories[k], m, fail))
        return out
    for c, m in zip(members, models, strict=True):
        try:
            out.append((simulate(gait, duration, model=m, aero=aero, backend="python", timestep=timestep,
                                 progress=_progress(c["label"], duration)), m, None))
        except SimulationDiverged as err:
            out.append((None, m, str(err)))
    return out


def _print_row(r: dict) -> None:
    ls = r.get("last_second")
    print(f"  {r['label']:>8s} {r['aero']:12s} " + (f"failed: {r['failure']}" if ls is None else
          f"settled={ls['settled']!s:5s} spread {ls['spread']:.2e} (tol {ls['tolerance']:.1e}), mean pitch "
          f"{ls['mean_pitch_deg']:+.2f}° = {ls['mean_pitch_other_branch_deg']:+.2f}° other branch, "
          f"pitch spread {ls['pitch_spread_deg']:.3g}°"), flush=True)


def run(selected: list[dict], readings: tuple[str, ...], duration: float, engine: str) -> list[dict]:
    """The study's rows, one per (case, aero reading)."""
    rows = []
    for aero in readings:
        for c, (tr, m, fail) in zip(selected, _simulate(selected, aero, duration, engine), strict=True):
            rows.append(_row(c, aero, tr, m, fail))
            _print_row(rows[-1])
    return rows


def refine(selected: list[dict], readings: tuple[str, ...], duration: float, engine: str) -> list[dict]:
    """The :data:`REFINE` cases among those selected, at each of :data:`REFINE_STEPS`."""
    rows = []
    for label, aero in REFINE:
        case = next((c for c in selected if c["label"] == label), None)
        if case is None or aero not in readings:
            continue
        for h in REFINE_STEPS:
            (tr, m, fail), = _simulate([case], aero, duration, engine, timestep=h)
            rows.append(dict(_row(case, aero, tr, m, fail), timestep_s=h))
            _print_row(rows[-1])
    return rows


def figure(rows: list[dict], path: Path) -> Path:
    """Mean pitch (both branches) and the per-wingbeat pitch spread against the scale factor."""
    fig = Figure(figsize=(10.0, 7.8), layout="constrained")
    ax = fig.subplots(2, 2, sharex="col")
    fig.suptitle("Paper's k1 over [3, 4) s against Table I's wing inertia and mass "
                 "(filled: settled, hollow: not settled)")
    colors = {"quasi-steady": "tab:orange", "paper": "tab:purple"}
    for col, (kind, key, xlabel) in enumerate((("I", "inertia_factor", "wing inertia ÷ Table I's (mass 5.6 g)"),
                                               ("m", "mass_factor", "wing mass ÷ Table I's 5.6 g (inertia kept)"))):
        for aero, color in colors.items():
            sel = [r for r in rows if r["aero"] == aero and "last_second" in r
                   and (r["label"].startswith(kind) or (r["inertia_factor"] == 1.0 and r["mass_factor"] == 1.0))]
            sel.sort(key=lambda r: r[key])
            if not sel:
                continue
            x = np.array([r[key] for r in sel])
            ls = [r["last_second"] for r in sel]
            settled = np.array([s["settled"] for s in ls])
            cont = np.array([wrap_deg(s["mean_pitch_deg"]) for s in ls])
            other = np.array([s["mean_pitch_other_branch_deg"] for s in ls])
            spread = np.array([max(s["pitch_spread_deg"], 1e-6) for s in ls])
            for y, marker, name in ((cont, "o", "mean θ (wrapped)"), (other, "s", "mean 180° − θ (other branch)")):
                ax[0, col].scatter(x[settled], y[settled], color=color, marker=marker,
                                   label=f"{aero}: {name}" if col == 0 else None)
                ax[0, col].scatter(x[~settled], y[~settled], facecolors="none", edgecolors=color, marker=marker)
            ax[1, col].loglog(x, spread, color=color, lw=0.8, alpha=0.5)
            ax[1, col].scatter(x[settled], spread[settled], color=color)
            ax[1, col].scatter(x[~settled], spread[~settled], facecolors="none", edgecolors=color)
        ax[0, col].axhline(55.0, color="k", ls=":", lw=1)
        ax[0, col].axhline(-55.0, color="k", ls=":", lw=1, label="±55°: the paper's mean pitch" if col == 0 else None)
        ax[0, col].set_xscale("log")
        ax[0, col].set_ylim(-185, 185)
        ax[0, col].set_yticks(range(-180, 181, 45))
        ax[0, col].set_ylabel("mean pitch over [3, 4) s [deg]")
        ax[1, col].set_ylabel("per-wingbeat pitch spread [deg]")
        ax[1, col].set_xlabel(xlabel)
        for a in ax[:, col]:
            a.grid(True, which="both", alpha=0.3)
    fig.legend(loc="outside lower center", ncol=2, fontsize="small")
    FigureCanvasAgg(fig)
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--engine", choices=["batch", "python"], default="batch",
                    help="one native batch per aero reading, or the Python reference per member")
    ap.add_argument("--duration", type=float, default=4.0, help="simulated time, s (at least 2)")
    ap.add_argument("--cases", default="all", help="'all' or labels such as 'I×100,m×0.1'")
    ap.add_argument("--aero", default=",".join(AERO_READINGS), help="aero readings, comma-separated")
    ap.add_argument("--out", default="results/limit_cycle_sensitivity.json")
    ap.add_argument("--figure", default="renders/limit_cycle_sensitivity.png")
    args = ap.parse_args(argv)
    try:
        out = check_output_path(args.out, (".json",))
        fig_path = check_output_path(args.figure, (".png",))
        if not (args.duration >= 2.0):
            raise ValueError(f"--duration {args.duration:g}: give at least 2 s (the analysis uses the last two)")
        every = cases()
        if args.cases == "all":
            selected = every
        else:
            want = [s.strip() for s in args.cases.split(",")]
            known = {c["label"]: c for c in every}
            bad = [w for w in want if w not in known]
            if bad:
                raise ValueError(f"--cases {','.join(bad)}: unknown; use 'all' or some of {', '.join(known)}")
            selected = [known[w] for w in want]
        readings = tuple(s.strip() for s in args.aero.split(","))
        bad = [r for r in readings if r not in AERO_READINGS]
        if bad:
            raise ValueError(f"--aero {','.join(bad)}: unknown; use some of {', '.join(AERO_READINGS)}")
    except (ValueError, FileNotFoundError, IsADirectoryError) as err:
        print(f"limit_cycle_sensitivity: {err}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    rows = run(selected, readings, args.duration, args.engine)
    refined = refine(selected, readings, args.duration, args.engine)
    res = {
        "settings": {"gait": "paper k1", "duration_s": args.duration, "constraint": "exact", "integrator": "RK4",
                     "timestep_s": 2e-4, "n_strips": 16, "initial": "momentum", "wind_m_s": list(PAPER.wind),
                     "engine": args.engine, "wall_time_s": time.perf_counter() - t0,
                     "aerobat_mj": aerobat_mj.__version__, "mujoco": mujoco.__version__},
        "table_i_wing": {"mass_g": PAPER.m_wing * 1e3,
                         "inertia_g_cm2": (np.asarray(PAPER.I_wing) * KG_M2_TO_G_CM2).tolist(),
                         "uniform_plate_inertia_g_cm2": uniform_plate_inertia_g_cm2()},
        "cases": rows,
        "refinement": refined,
    }
    with atomic_output(out) as tmp:
        tmp.write_text(json.dumps(res, indent=1, default=json_default) + "\n")
    print(f"wrote {out}")
    print(f"wrote {figure(rows, fig_path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

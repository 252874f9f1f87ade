"""The paper's gait claims re-examined: its k1's settled limit cycle, for docs/REPRODUCTION.md.

    python scripts/limit_cycle_paper.py [--out results/limit_cycle.json] [--renders renders]

Runs (exact constraint, RK4 0.2 ms, 16 strips, momentum-consistent start unless stated; each a
few seconds on the native engine), analysed with :func:`aerobat_mj.limit_cycle`:

* the paper's k1, quasi-steady air, wind (−2, 0, 0) m/s, 4 s: the cycle over [3, 4) s, [2, 3) s
  and [2, 4) s, the first and the second second and the first two (the transient; the old 2-s
  mean), and the wingbeat samples (Poincaré section at the gait's phase 0);
* the same with constant winds of −4, 0 and +2 m/s along x;
* the literal aero reading (``aero="paper"``), 4 s, its windows [1, 2), [2, 3), [3, 4) s;
* the optimised gait of results/gait_cmaes_native.json, quasi-steady, 4 s, and 16 s to see where
  its slowly contracting cycle settles;
* the paper's k1 at other steps (0.05, 0.1, 0.15, 0.3 ms; 0.15 and 0.3 ms do not divide the
  0.1-s period): the error model of the settling tolerance against what the grid does;
* the 2-s table of REPRODUCTION.md §3 (both aero readings × both initial states, and no air).

Writes the JSON atomically, and two figures: ``fig5_gait_paper_4s.png`` (the Fig. 5 equivalent
over 4 s, the settled second's mean pitch marked on both ZYX branches) and
``poincare_gait.png`` (the wingbeat samples: the settling).  Units: s, deg, kg·m²/s, m/s.
"""

from __future__ import annotations

import argparse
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
from aerobat_mj.gait import FlappingGait
from aerobat_mj.gaitfile import load_gait, load_k1_deg
from aerobat_mj.limit_cycle import limit_cycle, wingbeat_distances, wingbeat_samples, wrap_deg
from aerobat_mj.params import PAPER
from aerobat_mj.sim import simulate
from aerobat_mj.so3 import euler_zyx
from aerobat_mj.trajectory import Trajectory

DURATION = 4.0
"""s: long enough for the paper's k1 to settle (about 2 s) and leave two settled seconds."""
WINDS_X = (-4.0, -2.0, 0.0, 2.0)
"""Constant wind along x, m/s (the paper's −2 among them)."""
STEPS = (5e-5, 1e-4, 1.5e-4, 2e-4, 3e-4)
"""Steps for the error-model check, s (0.15 and 0.3 ms are not divisors of the 0.1-s period)."""
OPTIMISED = "results/gait_cmaes_native.json"
OPTIMISED_LONG = 16.0
"""s: the optimised gait's cycle contracts slowly (about 0.94 per wingbeat); this long a run shows
where it settles."""


def _log(msg: str) -> None:
    print(msg, flush=True)


class _Runs:
    """simulate() with a progress line per run."""

    def __init__(self, total: int) -> None:
        self.total, self.done = total, 0

    def __call__(self, label: str, gait, duration: float = DURATION, **kw) -> Trajectory:
        self.done += 1
        t0 = time.perf_counter()
        tr = simulate(gait, duration, **kw)
        _log(f"[{self.done}/{self.total}] {label}: {duration:g} s simulated in {time.perf_counter() - t0:.1f} s")
        return tr


def _wingbeats(tr: Trajectory, start: float | None = None) -> dict:
    """The run's wingbeat samples (phase of the run's start): time, continuous pitch, the distance
    to the last sample of the limit_cycle window and the change since the previous wingbeat
    (both relative to the window's group scales)."""
    t, x = wingbeat_samples(tr)
    td, dist = wingbeat_distances(tr, start)
    tc, change = wingbeat_distances(tr, start, relative_to="previous")
    return {"time_s": t.tolist(), "pitch_deg": np.rad2deg(x[:, 1]).tolist(),
            "distance_time_s": td.tolist(), "distance_to_last": dist.tolist(),
            "change_time_s": tc.tolist(), "change_since_previous": change.tolist()}


def _two_second_row(tr: Trajectory, aero, initial: str) -> dict:
    pitch = np.rad2deg(tr.euler[:, 1])
    principal = np.rad2deg(euler_zyx(tr.rotation)[:, 1])
    return {
        "aero": aero, "initial": initial,
        "gait_cost": tr.gait_cost(),
        "mean_Pi": tr.angular_momentum.mean(axis=0).tolist(),
        "mean_vz_body_m_s": float(tr.body_vel[:, 2].mean()),
        "mean_pitch_deg": float(pitch.mean()),
        "mean_principal_pitch_deg": float(principal.mean()),
        "final_height_m": float(tr.body_pos[-1, 2]),
    }


def compute() -> tuple[dict, dict]:
    """(results, trajectories kept for the figures)."""
    runs = _Runs(1 + (len(WINDS_X) - 1) + 1 + 2 + (len(STEPS) - 1) + 5)
    paper = FlappingGait.paper()
    out: dict = {
        "settings": {"duration_s": DURATION, "constraint": "exact", "integrator": "RK4", "timestep_s": 2e-4,
                     "n_strips": 16, "initial": "momentum", "wind_m_s": list(PAPER.wind),
                     "aerobat_mj": aerobat_mj.__version__, "mujoco": mujoco.__version__},
    }
    keep: dict = {}

    tr = runs("paper k1, quasi-steady", paper)
    keep["paper"] = tr
    out["paper_k1"] = {
        "last_second": limit_cycle(tr).to_dict(),
        "third_second": limit_cycle(tr, 2.0, end=3.0).to_dict(),
        "from_2_s": limit_cycle(tr, 2.0).to_dict(),
        "first_second": limit_cycle(tr, 0.0, end=1.0).to_dict(),
        "second_second": limit_cycle(tr, 1.0, end=2.0).to_dict(),
        "first_two_seconds": limit_cycle(tr, 0.0, end=2.0).to_dict(),
        "wingbeats": _wingbeats(tr),
    }

    sweep = []
    for wx in WINDS_X:
        w = (wx, 0.0, 0.0)
        t_w = tr if w == tuple(PAPER.wind) else runs(f"paper k1, wind {wx:+g} m/s", paper, wind=w)
        lc = limit_cycle(t_w)
        sweep.append({"wind_m_s": list(w), "settled": lc.settled, "spread": lc.spread, "tolerance": lc.tolerance,
                      "settling_time_s": lc.settling_time_s, "mean_pitch_deg": lc.mean_pitch_deg,
                      "mean_pitch_other_branch_deg": lc.mean_pitch_other_branch_deg,
                      "pitch_range_deg": lc.pitch_range_deg, "mean_com_velocity_m_s": lc.mean_com_velocity_m_s,
                      "mean_angular_momentum": lc.mean_angular_momentum})
    out["wind_sweep"] = sweep

    lit = runs("paper k1, literal aero reading", paper, aero="paper")
    keep["literal"] = lit
    out["literal_reading"] = {
        "windows": {f"[{a:g},{a + 1:g})": limit_cycle(lit, float(a), end=float(a + 1)).to_dict() for a in (1, 2, 3)},
        "wingbeats": _wingbeats(lit),
    }

    opt = runs("optimised gait, quasi-steady", load_gait(OPTIMISED))
    keep["optimised"] = opt
    out["optimised"] = {
        "gait_file": OPTIMISED, "k1_deg": load_k1_deg(OPTIMISED).tolist(),
        "windows": {f"[{a:g},{a + 1:g})": limit_cycle(opt, float(a), end=float(a + 1)).to_dict() for a in (1, 2, 3)},
        "wingbeats": _wingbeats(opt),
    }
    long = runs("optimised gait, quasi-steady", load_gait(OPTIMISED), OPTIMISED_LONG)
    out["optimised"]["long_run"] = {
        "duration_s": OPTIMISED_LONG,
        "last_second": limit_cycle(long).to_dict(),
        "windows": {f"[{a:g},{a + 1:g})": limit_cycle(long, float(a), end=float(a + 1)).to_dict()
                    for a in range(4, int(OPTIMISED_LONG), 2)},
    }

    rows = []
    for h in STEPS:
        t_h = tr if h == 2e-4 else runs(f"paper k1, step {h * 1e3:g} ms", paper, timestep=h)
        lc = limit_cycle(t_h)
        rows.append({"timestep_s": h, "steps_per_wingbeat": lc.steps_per_wingbeat, "grid_aligned": lc.grid_aligned,
                     "settled": lc.settled, "spread": lc.spread, "tolerance": lc.tolerance,
                     "truncation_term": lc.truncation_term, "grid_term": lc.grid_term,
                     "contraction_per_wingbeat": lc.contraction_per_wingbeat,
                     "settling_time_s": lc.settling_time_s, "mean_pitch_deg": lc.mean_pitch_deg,
                     "pitch_spread_deg": lc.pitch_spread_deg})
    ref = rows[0]["mean_pitch_deg"]
    for r in rows:
        r["mean_pitch_minus_finest_deg"] = r["mean_pitch_deg"] - ref
    out["timestep_check"] = rows

    table = []
    for aero, initial in (("quasi-steady", "momentum"), ("quasi-steady", "rest"), ("paper", "momentum"),
                          ("paper", "rest"), (None, "momentum")):
        t2 = runs(f"2-s table: aero {aero}, initial {initial}", paper, 2.0, aero=aero, initial=initial)
        table.append(_two_second_row(t2, aero, initial))
    out["two_second_table"] = table
    return out, keep


# -- figures ------------------------------------------------------------------------------------

def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    return path


def _branch_shift(mean_other_deg: float, mean_continuous_deg: float) -> float:
    """The multiple of 360° that puts π − θ's mean at ``mean_other_deg`` (in (−180°, 180°])."""
    return mean_other_deg - (180.0 - mean_continuous_deg)


def fig5(tr: Trajectory, lc: dict, path: Path) -> Path:
    """Fig. 5 over 4 s: Euler angles with the settled second's mean pitch on both branches, Π and
    the torso's linear velocity, with the window's means."""
    t = tr.time
    e = np.rad2deg(tr.euler)
    fig = Figure(figsize=(11.0, 8.0), layout="constrained")
    ax = fig.subplots(3, 1, sharex=True)
    fig.suptitle("Paper's k1, 4 s: quasi-steady air, exact constraint, RK4 0.2 ms, wind (−2, 0, 0) m/s")
    a, b = lc["start_s"], lc["end_s"]
    win = f"[{a:g}, {b:g}) s"
    for axis in ax:
        axis.grid(True, alpha=0.3)
        axis.axvspan(a, b, color="0.9", lw=0, zorder=0)
    ax[0].plot(t, e[:, 0], color="tab:blue", lw=0.8, label="roll φ (continuous)")
    ax[0].plot(t, e[:, 1], color="tab:orange", lw=0.8, label="pitch θ (continuous)")
    ax[0].plot(t, e[:, 2], color="tab:green", lw=0.8, ls=":", label="yaw ψ (continuous)")
    shift = _branch_shift(lc["mean_pitch_other_branch_deg"], lc["mean_pitch_deg"])
    ax[0].plot(t, 180.0 - e[:, 1] + shift, color="tab:red", lw=0.8, ls="--",
               label="the same attitude on the other\nZYX branch: pitch 180° − θ\n(roll and yaw + 180°)")
    ax[0].hlines(lc["mean_pitch_deg"], a, b, color="tab:orange", lw=2.5,
                 label=f"mean θ over {win}: {lc['mean_pitch_deg']:+.1f}°")
    ax[0].hlines(lc["mean_pitch_other_branch_deg"], a, b, color="tab:red", lw=2.5,
                 label=f"mean 180° − θ over {win}: {lc['mean_pitch_other_branch_deg']:+.1f}°")
    ax[0].set_ylabel("Euler angle [deg]")
    for j, c in enumerate(("tab:blue", "tab:orange", "tab:green")):
        ax[1].plot(t, tr.angular_momentum[:, j], color=c, lw=0.6, label=f"Π_{'xyz'[j]}")
    ax[1].hlines(lc["mean_angular_momentum"][1], a, b, color="k", lw=2.0,
                 label=f"mean Π_y over {win}:\n{lc['mean_angular_momentum'][1]:.2e}")
    ax[1].set_ylabel("Π about the CoM [kg·m²/s]")
    ax[1].ticklabel_format(axis="y", style="sci", scilimits=(-3, 3))
    for j, c in enumerate(("tab:blue", "tab:orange", "tab:green")):
        ax[2].plot(t, tr.body_vel[:, j], color=c, lw=0.6, label=f"torso ṗ_B,{'xyz'[j]}")
    v = lc["mean_com_velocity_m_s"]
    for j, c in ((0, "navy"), (2, "darkgreen")):
        ax[2].hlines(v[j], a, b, color=c, lw=2.5, label=f"mean CoM velocity {'xyz'[j]} over {win}: {v[j]:+.2f} m/s")
    ax[2].set_ylabel("velocity [m/s]")
    ax[2].set_xlabel("time t [s]  (shaded: the settled second, whole wingbeats)")
    for axis in ax:
        axis.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", borderaxespad=0.0)
    return _save(fig, path)


def poincare(res: dict, path: Path) -> Path:
    """The wingbeat samples: the paper's k1 pitch per wingbeat, and each run's distance of its
    wingbeat samples to the last, against its tolerance."""
    fig = Figure(figsize=(8.5, 7.0), layout="constrained")
    ax = fig.subplots(2, 1, sharex=True)
    fig.suptitle("Once per wingbeat (gait phase 0): settling into the limit cycle")
    wb = res["paper_k1"]["wingbeats"]
    lc = res["paper_k1"]["last_second"]
    ax[0].plot(wb["time_s"], wb["pitch_deg"], "o-", ms=3, color="tab:orange",
               label="paper's k1, quasi-steady: continuous pitch at each wingbeat")
    ax[0].set_ylabel("pitch θ at phase 0 [deg]")
    ax[0].grid(True, alpha=0.3)
    ax[0].legend(loc="lower right", fontsize="small")
    if lc["settling_time_s"] is not None:
        ax[0].axvline(lc["settling_time_s"], color="k", ls=":", lw=1)
        ax[0].annotate(f"settled from {lc['settling_time_s']:.1f} s", (lc["settling_time_s"], 150),
                       xytext=(4, 0), textcoords="offset points", fontsize="small")
    cases = (("paper's k1, quasi-steady", res["paper_k1"]["wingbeats"], lc, "tab:orange"),
             ("paper's k1, literal reading", res["literal_reading"]["wingbeats"],
              res["literal_reading"]["windows"]["[3,4)"], "tab:purple"),
             ("optimised k1, quasi-steady", res["optimised"]["wingbeats"], res["optimised"]["windows"]["[3,4)"],
              "tab:blue"))
    for label, w, c, color in cases:
        rho = c["contraction_per_wingbeat"]
        label += f" (×{rho:.3f} per wingbeat)" if rho is not None else ""
        ax[1].semilogy(w["change_time_s"], w["change_since_previous"], "o-", ms=3, color=color, label=label)
        ax[1].axhline(c["tolerance"], color=color, ls="--", lw=1)
    ax[1].plot([], [], color="0.4", ls="--", label="each run's settling tolerance over [3, 4) s (error model)")
    ax[1].set_ylabel("change since the previous wingbeat\n(largest component / its group's range)")
    ax[1].set_xlabel("time of the wingbeat sample [s]")
    ax[1].grid(True, which="both", alpha=0.3)
    ax[1].legend(loc="lower left", fontsize="small")
    return _save(fig, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/limit_cycle.json", help="results file (.json)")
    ap.add_argument("--renders", default="renders", help="folder for the two figures")
    args = ap.parse_args(argv)
    try:
        out = check_output_path(args.out, (".json",))
        renders = Path(args.renders)
        if not renders.is_dir():
            raise ValueError(f"--renders {renders} is not a folder; create it first")
    except (ValueError, FileNotFoundError, IsADirectoryError) as err:
        print(f"limit_cycle_paper: {err}", file=sys.stderr)
        return 2
    res, keep = compute()
    with atomic_output(out) as tmp:
        tmp.write_text(json.dumps(res, indent=1, default=json_default) + "\n")
    _log(f"wrote {out}")
    _log(f"wrote {fig5(keep['paper'], res['paper_k1']['last_second'], renders / 'fig5_gait_paper_4s.png')}")
    _log(f"wrote {poincare(res, renders / 'poincare_gait.png')}")
    lc = res["paper_k1"]["last_second"]
    _log(f"paper k1 over [{lc['start_s']:g}, {lc['end_s']:g}) s: settled={lc['settled']} (since "
         f"{lc['settling_time_s']} s), mean pitch {lc['mean_pitch_deg']:.2f} deg = "
         f"{wrap_deg(180 - lc['mean_pitch_deg']):+.2f} deg on the other branch; principal-branch mean "
         f"{lc['mean_principal_pitch_deg']:+.2f} deg; mean CoM velocity "
         f"{[round(v, 3) for v in lc['mean_com_velocity_m_s']]} m/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The zero-order-hold aero study of docs/BATCH.md: stage vs step aero, timesteps, integrators, chaos.

    python scripts/zoh_study.py [--out docs/batch_zoh.json] [--members 16] [--exact-members 4]

Takes about 10–15 minutes on 2 CPUs (sections can be run alone: --sections 5,6).  Prints every number and writes them to a JSON file.

1. PD, aero_update="stage" vs "step", for each integrator and timestep (2-s runs).
2. The exact path (RK4, Lagrange multiplier), aero "stage" vs "step": the ZOH
   error with everything else equal.
3. Timestep convergence of PD/implicitfast against a fine-step reference.
   Sensitivity: ensembles whose initial velocities differ by 1e-9 (random
   directions, norm 1e-9), which measure how far chaos alone moves the 2-s cost.
4. Agreement over the first 0.3 s.
5. Sensitivity sweep: the same at perturbations 1e-9 … 1e-3.
6. Ranking: do PD costs order perturbed gaits as the exact path does?
7. The same for PD with integrator="implicit".
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np

from aerobat_mj.batch import simulate_batch
from aerobat_mj.gait import FlappingGait
from aerobat_mj.sim import SimConfig, SimulationDiverged, initial_state, prepare_model, simulate

G = FlappingGait.paper()
T_SHORT = 0.3
DT_REF = 2e-4
"""Costs are sums over samples, so runs at another step are reported as cost·dt/DT_REF (per 0.2 ms)."""


def _ncost(tr) -> float:
    """The gait cost normalised to 0.2-ms sampling."""
    return tr.gait_cost() * tr.meta["timestep"] / DT_REF


def _run(label: str, **kw):
    t = time.perf_counter()
    try:
        tr = simulate(G, allow_unvalidated_timestep=True, **kw)  # the study runs steps beyond the table
    except SimulationDiverged as err:
        print(f"  {label:52s} diverged at t = {err.time:.4f} s")
        return None
    print(f"  {label:52s} cost {_ncost(tr):.6f}   ({time.perf_counter() - t:5.1f} s wall)")
    return tr


def _short_metrics(a, b) -> dict:
    """Agreement of two trajectories over [0, T_SHORT] (sampled on a common time grid)."""
    ta, tb = a.time, b.time
    grid = np.round(np.arange(0.0, T_SHORT + 1e-12, 1e-3), 6)
    ia = np.searchsorted(np.round(ta, 9), grid)
    ib = np.searchsorted(np.round(tb, 9), grid)
    ca, cb = _ncost(a), _ncost(b)
    pi_scale = np.abs(b.angular_momentum[ib]).max()
    return {
        "cost_a": ca, "cost_b": cb, "cost_rel_diff": abs(ca - cb) / cb,
        "max_dpos_mm": float(np.abs(a.qpos[ia, 0:3] - b.qpos[ib, 0:3]).max() * 1e3),
        "max_dquat": float(np.abs(a.qpos[ia, 3:7] - b.qpos[ib, 3:7]).max()),
        "max_dPi_rel": float(np.abs(a.angular_momentum[ia] - b.angular_momentum[ib]).max() / pi_scale),
        "max_djoint_deg": float(np.rad2deg(np.abs(a.joints[ia] - b.joints[ib]).max())),
    }


def _perturbed_initials(n: int, seed: int = 1, eps: float = 1e-9) -> list:
    cfg = SimConfig.make(1.0, "pd", "quasi-steady", (-2, 0, 0), None, None, None, "step", 320.0)
    m, *_ = prepare_model(None, cfg)
    q0, v0 = initial_state(m, G)
    rng = np.random.default_rng(seed)
    out = [{"qpos": q0, "qvel": v0}]
    for _ in range(n - 1):
        u = rng.standard_normal(v0.shape)
        out.append({"qpos": q0, "qvel": v0 + eps * u / np.linalg.norm(u)})
    return out


def _stats(costs: np.ndarray) -> dict:
    c = np.asarray(costs, dtype=float)
    c = c[np.isfinite(c)]
    return {"n": int(c.size), "mean": float(c.mean()), "std": float(c.std(ddof=1)) if c.size > 1 else 0.0,
            "min": float(c.min()), "max": float(c.max()), "first": float(c[0]),
            "rel_spread": float((c.max() - c.min()) / c.mean())}


def _section_pd_stage_vs_step(res: dict, D: float, timesteps) -> None:
    print("1. PD mode, aero_update stage vs step")
    res["pd_stage_vs_step"] = []
    for integ in ("implicitfast", "implicit", "euler", "RK4"):
        for ts in timesteps:
            a = _run(f"pd {integ} dt={ts:g} stage", duration=D, constraint="pd", aero_update="stage",
                     integrator=integ, timestep=ts)
            b = _run(f"pd {integ} dt={ts:g} step", duration=D, constraint="pd", aero_update="step",
                     integrator=integ, timestep=ts)
            row = {"integrator": integ, "timestep": ts, "cost_stage": _ncost(a) if a else None,
                   "cost_step": _ncost(b) if b else None}
            if a is not None and b is not None:
                row["max_dqpos"] = float(np.abs(a.qpos - b.qpos).max())
                row["max_dqvel"] = float(np.abs(a.qvel - b.qvel).max())
            res["pd_stage_vs_step"].append(row)
            print(f"    -> {row}")


def _exact_ref():
    return _run("exact RK4 dt=1e-4 stage (reference, 0.3 s)", duration=T_SHORT, timestep=1e-4)


def _section_exact_stage_vs_step(res: dict, D: float, timesteps) -> None:
    print("2. exact path (RK4), aero_update stage vs step")
    res["exact_stage_vs_step"] = []
    exact_ref = _exact_ref()
    for ts in timesteps:
        a = _run(f"exact RK4 dt={ts:g} stage", duration=D, timestep=ts)
        b = _run(f"exact RK4 dt={ts:g} step", duration=D, timestep=ts, aero_update="step")
        row = {"timestep": ts, "cost_stage": _ncost(a) if a else None, "cost_step": _ncost(b) if b else None}
        if a is not None and b is not None:
            n = int(round(T_SHORT / ts)) + 1
            sa, sb = _trunc(a, n), _trunc(b, n)
            row["short_step_vs_stage"] = _short_metrics(sb, sa)
            row["short_stage_vs_ref"] = _short_metrics(sa, exact_ref)
            row["short_step_vs_ref"] = _short_metrics(sb, exact_ref)
            row["cost_rel_diff"] = abs(row["cost_step"] - row["cost_stage"]) / row["cost_stage"]
        res["exact_stage_vs_step"].append(row)
        print(f"    -> {json.dumps(row, default=float)}")


def _section_ensembles(res: dict, D: float, timesteps, members: int, exact_members: int) -> None:
    print("3. PD implicitfast: timestep convergence and 1e-9 sensitivity ensembles (simulate_batch)")
    inits = _perturbed_initials(members)
    res["pd_ensembles"] = []
    pd_ref_short = simulate_batch([G], T_SHORT, timestep=2.5e-5, constraint="pd", aero_update="step")[0]
    for ts in (2.5e-5, 5e-5, 1e-4, *timesteps):
        t = time.perf_counter()
        r = simulate_batch([G] * len(inits), D, timestep=ts, initial=inits, returns="costs", constraint="pd", aero_update="step",
                           allow_unvalidated_timestep=True)
        short = simulate_batch([G], T_SHORT, timestep=ts, constraint="pd", aero_update="step", allow_unvalidated_timestep=True)[0]
        nc = r.costs * ts / DT_REF
        row = {"timestep": ts, "costs": nc.tolist(), "stats": _stats(nc), "failed": r.failed,
               "short_vs_ref": _short_metrics(short, pd_ref_short)}
        res["pd_ensembles"].append(row)
        print(f"  dt={ts:g}: {row['stats']}  failed={r.failed}  short={row['short_vs_ref']}"
              f"  ({time.perf_counter() - t:.1f} s)")

    print("   separation growth of 1e-9-perturbed PD members (dt = 2e-4)")
    n_sep = min(8, len(inits))
    r = simulate_batch([G] * n_sep, D, initial=inits[:n_sep], constraint="pd", aero_update="step")
    base = r[0]
    sep = np.max([np.abs(tr.qpos[:, :7] - base.qpos[:, :7]).max(axis=1) for tr in r[1:]], axis=0)
    checkpoints = {f"{t:.1f}": float(sep[int(round(t / 2e-4))]) for t in np.arange(0.1, D + 1e-9, 0.1)}
    ok = (sep > 1e-12) & (sep < 1e-3)
    tt = base.time[ok]
    lam = float(np.polyfit(tt, np.log(sep[ok]), 1)[0]) if ok.sum() > 10 else None
    res["pd_separation"] = {"max_dqpos_at": checkpoints, "lyapunov_per_s": lam}
    print(f"    max |Δqpos| at t: {checkpoints}\n    growth rate ≈ {lam} /s")

    print("   exact path: 1e-9 sensitivity (single runs)")
    ex_costs = []
    for k, ini in enumerate(inits[:exact_members]):
        tr = _run(f"exact RK4 dt=2e-4 stage, member {k}", duration=D, initial=ini)
        ex_costs.append(_ncost(tr) if tr else np.nan)
    res["exact_ensemble"] = {"costs": ex_costs, "stats": _stats(np.array(ex_costs))}
    print(f"    {res['exact_ensemble']['stats']}")


def _section_short(res: dict) -> None:
    print("4. first 0.3 s: PD (dt = 2e-4, step) vs the exact path")
    pd_short = simulate_batch([G], T_SHORT, constraint="pd", aero_update="step")[0]
    ex_short = _run("exact RK4 dt=2e-4 stage (0.3 s)", duration=T_SHORT)
    res["short_pd_vs_exact"] = _short_metrics(pd_short, ex_short)
    res["short_pd_vs_exact_ref"] = _short_metrics(pd_short, _exact_ref())
    print(f"    {res['short_pd_vs_exact']}")


def _section_sweep(res: dict, D: float, members: int) -> None:
    print("5. sensitivity sweep: 2-s PD cost (dt = 2e-4) under initial-velocity perturbations of norm eps")
    res["sensitivity_sweep"] = []
    for eps in (1e-9, 1e-7, 1e-5, 1e-3):
        inits = _perturbed_initials(members, seed=2, eps=eps)
        r = simulate_batch([G] * members, D, initial=inits, returns="costs", constraint="pd", aero_update="step")
        row = {"eps": eps, "stats": _stats(r.costs), "failed": r.failed}
        res["sensitivity_sweep"].append(row)
        print(f"  eps={eps:g}: {row['stats']}")


def _section_ranking(res: dict, D: float, n_gaits: int, rel: float = 0.03) -> None:
    """Do the cheap PD costs rank gaits as the exact path does?  (The optimisers need the ranking.)"""
    from scipy.stats import spearmanr

    print(f"6. ranking of {n_gaits} perturbed gaits (k1·(1 + {rel:g}·N(0,1))): PD costs vs the exact path")
    gaits = _ranking_gaits(n_gaits, rel)
    exact = []
    for k, g in enumerate(gaits):
        t = time.perf_counter()
        try:
            exact.append(simulate(g, D).gait_cost())
        except SimulationDiverged:
            exact.append(np.nan)
        print(f"  exact gait {k}: {exact[-1]:.5f} ({time.perf_counter() - t:.1f} s)")
    exact = np.array(exact)
    out = {"exact": exact.tolist(), "pd": {}}
    pd_fine = None
    for ts in (2.5e-5, 5e-5, 1e-4, 2e-4, 5e-4):
        r = simulate_batch(gaits, D, timestep=ts, returns="costs", constraint="pd", aero_update="step",
                           allow_unvalidated_timestep=True)
        c = r.costs * ts / DT_REF
        if pd_fine is None:
            pd_fine = c
        ok = np.isfinite(c) & np.isfinite(exact)
        row = {"costs": c.tolist(), "failed": r.failed,
               "spearman_vs_exact": float(spearmanr(c[ok], exact[ok]).statistic),
               "spearman_vs_pd_2.5e-5": float(spearmanr(c[ok], pd_fine[ok]).statistic),
               "median_rel_err_vs_exact": float(np.median(np.abs(c[ok] / exact[ok] - 1))),
               "argmin_matches_exact": bool(np.nanargmin(c) == np.nanargmin(exact))}
        out["pd"][f"{ts:g}"] = row
        print(f"  pd dt={ts:g}: spearman vs exact {row['spearman_vs_exact']:.3f}, vs pd(2.5e-5) "
              f"{row['spearman_vs_pd_2.5e-5']:.3f}, median |rel err| vs exact "
              f"{row['median_rel_err_vs_exact']:.3f}, same best gait: {row['argmin_matches_exact']}")
    res["ranking"] = out


def _ranking_gaits(n_gaits: int, rel: float = 0.03) -> list:
    rng = np.random.default_rng(7)
    return [G] + [FlappingGait.from_k1(G.k1_degrees * (1 + rel * rng.standard_normal(11)))
                  for _ in range(n_gaits - 1)]


def _section_implicit(res: dict, D: float, n_gaits: int) -> None:
    """PD with the full implicit integrator: convergence of the 2-s cost and the ranking of section 6."""
    from scipy.stats import spearmanr

    print("7. PD with integrator='implicit': timestep convergence and ranking")
    exact = np.array(res["ranking"]["exact"]) if "ranking" in res else None
    gaits = _ranking_gaits(n_gaits)
    out = {}
    for ts in (2.5e-5, 5e-5, 1e-4, 2e-4, 5e-4):
        r = simulate_batch(gaits, D, timestep=ts, integrator="implicit", returns="costs", constraint="pd", aero_update="step",
                           allow_unvalidated_timestep=True)
        c = r.costs * ts / DT_REF
        row = {"paper_gait_cost": float(c[0]), "costs": c.tolist(), "failed": r.failed}
        if exact is not None and len(exact) == len(c):
            ok = np.isfinite(c) & np.isfinite(exact)
            row["spearman_vs_exact"] = float(spearmanr(c[ok], exact[ok]).statistic)
            row["median_rel_err_vs_exact"] = float(np.median(np.abs(c[ok] / exact[ok] - 1)))
            row["argmin_matches_exact"] = bool(np.nanargmin(c) == np.nanargmin(exact))
        out[f"{ts:g}"] = row
        print(f"  implicit dt={ts:g}: paper-gait cost {c[0]:.5f}  "
              + {k: v for k, v in row.items() if k not in ("costs", "failed")}.__repr__())
    res["pd_implicit"] = out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/batch_zoh.json")
    ap.add_argument("--members", type=int, default=16, help="PD ensemble size")
    ap.add_argument("--exact-members", type=int, default=4, help="exact-path ensemble size (slow)")
    ap.add_argument("--ranking-gaits", type=int, default=12, help="gaits of the ranking check (slow)")
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--sections", default="1,2,3,4,5,6,7", help="which sections to run (merged into --out)")
    args = ap.parse_args()
    D = args.duration
    res: dict = {}
    if os.path.exists(args.out):
        with open(args.out) as fh:
            res = json.load(fh)
    res.update({"duration": D, "short": T_SHORT})
    timesteps = (2e-4, 5e-4, 1e-3)
    todo = {int(x) for x in args.sections.split(",")}
    if 1 in todo:
        _section_pd_stage_vs_step(res, D, timesteps)
    if 2 in todo:
        _section_exact_stage_vs_step(res, D, timesteps)
    if 3 in todo:
        _section_ensembles(res, D, timesteps, args.members, args.exact_members)
    if 4 in todo:
        _section_short(res)
    if 5 in todo:
        _section_sweep(res, D, args.members)
    if 6 in todo:
        _section_ranking(res, D, args.ranking_gaits)
    if 7 in todo:
        _section_implicit(res, D, args.ranking_gaits)

    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(args.out) or ".", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(res, fh, indent=1, default=lambda o: o.item() if hasattr(o, "item") else str(o))
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")


def _trunc(tr, n: int):
    """The first n samples of a trajectory (a shallow copy with sliced arrays)."""
    import dataclasses

    kw = {f.name: getattr(tr, f.name)[:n] for f in dataclasses.fields(tr) if f.name != "meta"}
    return type(tr)(meta=tr.meta, **kw)


if __name__ == "__main__":
    main()

"""How much exploration noise the perching manoeuvre tolerates: the hand-designed controller through the env
with noise added to its actions (docs/LEARNING.md §4).

    .venv/bin/python scripts/perch_exploration_tolerance.py [--cases 32] [--seed 1] [--out results/env_exploration_tolerance.json]

Every condition flies the same ``--cases`` randomised episodes (``PerchVectorEnv.reset(seed=--seed)``, fresh
warm-ups: the control study's distribution, sensor noise included) with
:class:`~aerobat_mj.envs.policies.AttitudeControllerPolicy` at 200 Hz (with its feedback, or open loop:
``AttitudeParams(t_fb=100)``) and adds to its actions (action units, clipped to ±1):

* ``white``: independent N(0, σ²) on every action of every step, over a time window after t0
  (``all``: from t0 on; ``hold``: from t0 + 0.15 s on; ``flip``: t0 to t0 + 0.15 s);
* ``smooth``: a random smooth function of time per episode, Σ_j E_j·φ_j(τ) over the 16 bumps
  φ_j(τ) = exp(−½((τ − c_j)/0.1 s)²), c_j from −0.05 to 1.45 s
  (:func:`aerobat_mj.envs.observation.clock_features`), E_j ~ N(0, σ²) per joint (the
  ``--exploration clock-sde`` noise of scripts/train_perch_ppo.py);
* ``none``: the controller alone.

Written (atomically): per condition the success rate, the reached fraction and every episode's outcome,
and the settings.  Member i flies episode ``reset(seed=--seed + i)`` and draws its noise from its own
generator, ``numpy.random.default_rng([--noise-seed, condition, i])``, so the first k cases of a run with
``--cases k`` are the first k of any larger run, bit for bit (tests/test_sb3.py reruns a few).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

WINDOWS = {"all": (0.0, np.inf), "hold": (0.15, np.inf), "flip": (0.0, 0.15)}
"""Time windows of the white noise, s after t0: [start, end)."""

CONDITIONS = (
    ("none", "feedback", 0.0, "all"),
    ("none", "open-loop", 0.0, "all"),
    ("white", "feedback", 1e-4, "hold"),
    ("white", "feedback", 3e-4, "hold"),
    ("white", "feedback", 1e-3, "hold"),
    ("white", "feedback", 3e-3, "flip"),
    ("white", "feedback", 1e-2, "flip"),
    ("white", "feedback", 5e-2, "flip"),
    ("smooth", "feedback", 3e-3, "all"),
    ("smooth", "feedback", 1e-2, "all"),
    ("smooth", "feedback", 3e-2, "all"),
)
"""(noise kind, controller, σ in action units, window) of every condition flown."""


def fly(venv, controller: str, kind: str, sigma: float, window: str, seed: int,
        rngs: list) -> tuple[np.ndarray, np.ndarray]:
    """Success and reached (bool per member) of one condition, one episode per member; member i's noise
    from ``rngs[i]``."""
    from aerobat_mj.control import AttitudeParams
    from aerobat_mj.envs.observation import CLOCK_CENTRES, OBS_LAYOUT, clock_features
    from aerobat_mj.envs.policies import AttitudeControllerPolicy

    n = venv.num_envs
    params = AttitudeParams() if controller == "feedback" else AttitudeParams(t_fb=100.0)
    pols = [AttitudeControllerPolicy(venv.config, params) for _ in range(n)]
    obs, _ = venv.reset(seed=seed)
    coef = np.stack([g.normal(0.0, sigma, (len(CLOCK_CENTRES), 8)) for g in rngs])
    lo, hi = WINDOWS[window]
    done = np.zeros(n, bool)
    succ = np.zeros(n, bool)
    reach = np.zeros(n, bool)
    while not done.all():
        act = np.stack([p(o) for p, o in zip(pols, obs, strict=True)])
        tau = obs[:, OBS_LAYOUT["time_since_t0"]][:, 0]
        if kind == "white":
            on = (tau >= lo) & (tau < hi)
            act = act + np.stack([g.normal(0.0, sigma, 8) for g in rngs]) * on[:, None]
        elif kind == "smooth":
            act = act + np.einsum("nk,nka->na", clock_features(tau), coef)
        obs, _, te, tr, info = venv.step(np.clip(act, -1.0, 1.0))
        end = (te | tr) & ~done
        succ |= end & info["success"]
        reach |= end & info["reached"]
        done |= te | tr
    return succ, reach


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=32, help="randomised episodes per condition")
    ap.add_argument("--seed", type=int, default=1, help="the episodes' reset seed")
    ap.add_argument("--noise-seed", type=int, default=0)
    ap.add_argument("--nthread", type=int, default=None)
    ap.add_argument("--out", default="results/env_exploration_tolerance.json")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.cases < 1:
        print(f"perch_exploration_tolerance: --cases must be >= 1, got {args.cases}", file=sys.stderr)
        return 2
    if not out.parent.is_dir():
        print(f"perch_exploration_tolerance: --out {out}: the folder {out.parent} does not exist", file=sys.stderr)
        return 2
    from aerobat_mj.envs import PerchVectorEnv
    from aerobat_mj.envs.observation import CLOCK_CENTRES, CLOCK_WIDTH

    try:
        venv = PerchVectorEnv(args.cases, nthread=args.nthread)
    except ValueError as e:  # e.g. a negative --nthread
        print(f"perch_exploration_tolerance: {e}", file=sys.stderr)
        return 2
    rows = []
    tic = time.perf_counter()
    for k, (kind, controller, sigma, window) in enumerate(CONDITIONS):
        rngs = [np.random.default_rng([args.noise_seed, k, i]) for i in range(args.cases)]
        succ, reach = fly(venv, controller, kind, sigma, window, args.seed, rngs)
        s, r = float(succ.mean()), float(reach.mean())
        rows.append({"noise": kind, "controller": controller, "sigma": sigma, "window": window,
                     "success_rate": s, "reached": r, "success": succ.tolist(), "reached_each": reach.tolist()})
        print(f"[{k + 1}/{len(CONDITIONS)}] {kind:6s} {controller:9s} σ={sigma:g} ({window}): "
              f"success {s:.3f}, reached {r:.3f}  ({time.perf_counter() - tic:.0f} s)", flush=True)
    venv.close()
    res = {"cases": args.cases, "seed": args.seed, "noise_seed": args.noise_seed, "control_hz": 200.0,
           "windows_s_after_t0": {k: [lo, None if np.isinf(hi) else hi] for k, (lo, hi) in WINDOWS.items()},
           "smooth_centres_s": CLOCK_CENTRES.tolist(), "smooth_width_s": CLOCK_WIDTH, "conditions": rows}
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(res, indent=1) + "\n")
    tmp.replace(out)
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Train a linear perching policy with CMA-ES through the vector env (docs/LEARNING.md).

    .venv/bin/python scripts/train_perch_cmaes.py --generations 30 --popsize 16 --out out/perch_linear.json
    .venv/bin/python scripts/train_perch_cmaes.py --evaluate out/perch_linear.json

The policy is :class:`aerobat_mj.envs.policies.LinearPolicy` (48 weights: four
time bumps after t0 and the two attitude-error features, per joint).  One
generation is one episode of ``gymnasium.make_vec("aerobat_mj/Perch-v0",
num_envs=popsize)`` with candidate k in member k; its fitness is minus the
episode return.  ``--randomize`` trains on the control study's distribution
(every member draws its own case), otherwise on the nominal case.  The result
(weights, fitness history, the evaluation) is written atomically to ``--out``
after every generation.  Evaluation reports the success rate and mean return of
the policy, the hand-designed attitude controller (through the env, 200 Hz)
and the zero-offset policy on ``--eval-episodes`` episodes.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cma
import gymnasium as gym
import numpy as np

import aerobat_mj.envs  # noqa: F401
from aerobat_mj._atomic import atomic_output
from aerobat_mj.envs import ENV_ID
from aerobat_mj.envs.policies import N_FEATURES, AttitudeControllerPolicy, LinearPolicy, zero_policy


def rollout_population(venv, weights: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """One episode per member with policy k in member k: (returns (P,), successes (P,))."""
    P = weights.shape[0]
    pols = [LinearPolicy(w, venv.unwrapped.config.action_bound) for w in weights]
    obs, _ = venv.reset(seed=seed)
    ret = np.zeros(P)
    live = np.ones(P, dtype=bool)
    succ = np.zeros(P, dtype=bool)
    while live.any():
        act = np.stack([p(o) for p, o in zip(pols, obs, strict=True)])
        obs, r, te, tr, info = venv.step(act)
        ret += np.where(live, r, 0.0)
        succ |= live & info["success"]
        live &= ~(te | tr)
    return ret, succ


def evaluate(policy_factory, episodes: int, randomize: bool, control_hz: float = 200.0) -> dict:
    env = gym.make(ENV_ID, randomize=randomize, control_hz=control_hz)
    rets, wins = [], 0
    for k in range(episodes):
        pol = policy_factory(env)
        obs, _ = env.reset(seed=1000 + k)
        ret = 0.0
        while True:
            obs, r, te, tr, info = env.step(pol(obs))
            ret += r
            if te or tr:
                break
        rets.append(ret)
        wins += bool(info["success"])
    env.close()
    return {"episodes": episodes, "successes": wins, "mean_return": float(np.mean(rets))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--generations", type=int, default=30)
    ap.add_argument("--popsize", type=int, default=16)
    ap.add_argument("--sigma", type=float, default=0.3, help="initial CMA-ES step, rad per feature unit")
    ap.add_argument("--randomize", action="store_true", help="train on the control study's distribution")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-episodes", type=int, default=3)
    ap.add_argument("--out", default="out/perch_linear.json")
    ap.add_argument("--evaluate", default=None, help="only evaluate the weights of this result file")
    args = ap.parse_args()
    if args.generations < 1 or args.popsize < 2 or args.eval_episodes < 0:
        raise SystemExit("--generations >= 1, --popsize >= 2 and --eval-episodes >= 0 are required")
    if args.evaluate:
        try:
            best = np.array(json.loads(Path(args.evaluate).read_text())["weights"])
        except (OSError, ValueError, KeyError) as err:
            raise SystemExit(f"cannot read weights from {args.evaluate}: {err}") from None
        print(json.dumps(evaluate(lambda e: LinearPolicy(best, e.unwrapped.config.action_bound),
                                  max(args.eval_episodes, 1), args.randomize), indent=1))
        return
    out = Path(args.out)
    if not out.parent.exists():
        raise SystemExit(f"output directory {out.parent} does not exist; create it first")
    venv = gym.make_vec(ENV_ID, num_envs=args.popsize, randomize=args.randomize)
    es = cma.CMAEvolutionStrategy(np.zeros(8 * N_FEATURES), args.sigma,
                                  {"popsize": args.popsize, "seed": args.seed + 1, "verbose": -9})
    history = []
    best_w, best_f = np.zeros(8 * N_FEATURES), np.inf
    t_start = time.perf_counter()
    for g in range(args.generations):
        xs = np.array(es.ask())
        ret, succ = rollout_population(venv, xs, seed=args.seed + (g if args.randomize else 0) * args.popsize)
        f = -ret
        es.tell(list(xs), f.tolist())
        k = int(np.argmin(f))
        if f[k] < best_f:
            best_f, best_w = float(f[k]), xs[k].copy()
        history.append({"generation": g, "best_return": float(-f.min()), "mean_return": float(-f.mean()),
                        "successes": int(succ.sum()), "wall_s": time.perf_counter() - t_start})
        print(f"gen {g:3d}  best return {-f.min():8.3f}  mean {-f.mean():8.3f}  successes {succ.sum():2d}/"
              f"{args.popsize}  ({time.perf_counter() - t_start:.0f} s)", flush=True)
        with atomic_output(out) as tmp:
            Path(tmp).write_text(json.dumps({"weights": best_w.tolist(), "best_return": -best_f,
                                             "randomize": args.randomize, "history": history}, indent=1))
    venv.close()
    res = {"weights": best_w.tolist(), "best_return": -best_f, "randomize": args.randomize, "history": history}
    if args.eval_episodes:
        res["evaluation"] = {
            "linear_cmaes": evaluate(lambda e: LinearPolicy(best_w, e.unwrapped.config.action_bound),
                                     args.eval_episodes, args.randomize),
            "attitude_controller": evaluate(lambda e: AttitudeControllerPolicy(e.unwrapped.config),
                                            args.eval_episodes, args.randomize),
            "zero_offset": evaluate(lambda e: zero_policy, args.eval_episodes, args.randomize),
        }
        print(json.dumps(res["evaluation"], indent=1))
    with atomic_output(out) as tmp:
        Path(tmp).write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

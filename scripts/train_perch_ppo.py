"""Train PPO (Stable-Baselines3) from scratch on aerobat_mj/Perch-v0, and evaluate a trained policy.

    .venv/bin/python scripts/train_perch_ppo.py train [--minutes 60] [--timesteps N] [--num-envs 32]
        [--seed 0] [--out results/perch_ppo.zip] [--log out/perch_ppo_log.csv]
    .venv/bin/python scripts/train_perch_ppo.py evaluate --policy results/perch_ppo.zip --seed S
        --episodes N --out FILE.json

Needs the optional extra: ``pip install -e '.[rl]'`` (docs/LEARNING.md).  The policy is a plain
``MlpPolicy`` (no hand-designed controller inside); observations are normalised by ``VecNormalize``,
whose statistics are saved beside the policy (``<out stem>_vecnormalize.pkl``).  Training episodes
start from a bank of warm starts (``--warm-starts`` cases drawn from the env's distribution with seed
``--bank-seed``, docs/LEARNING.md); evaluation episodes fly their own warm-ups from t = 0 on cases
drawn from ``reset(seed=S + k)``, which no training episode used.

``train`` stops at ``--timesteps`` or ``--minutes`` of wall time, whichever comes first, saving the
policy with the best held-in success rate (over the last 200 training episodes) and the learning
curve (CSV: timesteps, wall s, success rate, mean return, mean length).  Settings and reward design:
docs/LEARNING.md, section 5.
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ENV_SETTINGS: dict = {}
"""The env's keyword arguments for evaluation: the registered defaults."""

TRAIN_ENV_SETTINGS: dict = {"terminate_on_failure": False, "reward": {"still_tilt_deg": 90.0}}
"""Training's: the defaults but an episode whose criterion failed runs on to its time limit (it still
earns the stillness reward for stopping the rotation; success is the same either way), and the
stillness term's tilt range widened to 90° (a gradient towards inverted from half-way: the run with
30° settled at half a turn, return 0.22 for 20 minutes)."""

PPO_SETTINGS = dict(n_steps=256, batch_size=2048, n_epochs=10, gamma=0.995, gae_lambda=0.95, learning_rate=3e-4,
                    clip_range=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5)
POLICY_KWARGS = dict(net_arch=dict(pi=[128, 128], vf=[128, 128]), log_std_init=-3.0)
SDE = dict(use_sde=True, sde_sample_freq=-1)
"""gSDE (state-dependent exploration, its noise matrix drawn once per rollout of n_steps, so within an
episode the exploration is a fixed smooth function of the state, a perturbed policy rather than
noise on each action): a single flip-and-hold breaks when a
mediolateral offset changes by 0.005 rad within a 5-ms step during the hold (the arms' reaction spins the
torso past 2 rad/s; measured), so white per-step Gaussian noise of any useful size never lets a
training episode succeed; gSDE's noise is a function of the state, smooth in time and able to shrink
where the state calls for stillness."""
EVAL_EPISODES = 16
"""Deterministic episodes of each periodic evaluation (model selection), on bank cases of their own seed."""


def open_loop_features(obs: np.ndarray) -> np.ndarray:
    """The manoeuvre features of observations (…, OBS_DIM), float32 (…, 3): (t − t0)/0.5 s and the sine
    and cosine of the wingbeat phase at t0, φ0 = φ − ω·(t − t0) (φ, t − t0 from the observation; ω the
    gait's angular frequency).  Both are exact (no sensor noise): a policy of these is a function of time
    within the episode and of the episode's phase, i.e. an open-loop manoeuvre; whatever the masses and
    wind, it cannot react to them.  Why offered (docs/LEARNING.md): the hold breaks on a 0.005-rad arm
    step, and the attitude's sensor noise (1°, 0.1 rad/s) passed through a learnt feedback gain jitters
    the arms; the hand-designed controller without its feedback still succeeds in 11 of 20 episodes."""
    from aerobat_mj.envs.observation import OBS_LAYOUT

    x = np.asarray(obs, dtype=float)
    tau = x[..., OBS_LAYOUT["time_since_t0"]][..., 0]
    s, c = x[..., OBS_LAYOUT["phase_sin_cos"]][..., 0], x[..., OBS_LAYOUT["phase_sin_cos"]][..., 1]
    phi0 = np.arctan2(s, c) - _wingbeat_omega() * tau
    return np.stack([tau / 0.5, np.sin(phi0), np.cos(phi0)], axis=-1).astype(np.float32)


@functools.cache
def _wingbeat_omega() -> float:
    """The paper gait's angular frequency, rad/s (built once, not at every step)."""
    from aerobat_mj.gait import FlappingGait

    return FlappingGait.paper().omega


FEATURES = ("full", "open-loop")
"""``--features``: the whole observation through ``learner_features``, or :func:`open_loop_features`."""


def feature_function(name: str):
    """The observation → policy input map of ``--features`` ``name``."""
    from aerobat_mj.envs.observation import learner_features

    return learner_features if name == "full" else open_loop_features


def _learner_features_wrapper(features: str = "full"):
    import gymnasium as gym
    from stable_baselines3.common.vec_env import VecEnvWrapper

    learner_features = feature_function(features)

    class LearnerFeatures(VecEnvWrapper):
        """The observations through the ``--features`` map (terminal ones too); with the open-loop
        features, an unbounded Box of their size."""

        def __init__(self, venv):
            space = None
            if features == "open-loop":
                shape = learner_features(np.zeros(venv.observation_space.shape, np.float32)).shape
                space = gym.spaces.Box(-np.inf, np.inf, shape, np.float32)
            super().__init__(venv, observation_space=space)

        def reset(self):
            return learner_features(self.venv.reset())

        def step_wait(self):
            obs, rew, done, infos = self.venv.step_wait()
            for info in infos:
                if "terminal_observation" in info:
                    info["terminal_observation"] = learner_features(info["terminal_observation"])
            return learner_features(obs), rew, done, infos

    return LearnerFeatures


CURRICULA = ("hold", "wide")
"""``--curriculum``: which thresholds start relaxed (:func:`curriculum`)."""


def curriculum(frac: float, kind: str = "hold"):
    """The training criterion at fraction ``frac`` of the curriculum (0 → 1, then the real one), linearly.

    ``"hold"``: the hold's rate limit 10 → 2 rad/s and its tilt 30° → 15°; the roll band, the reach
    window and the hold's length are the real ones throughout.  ``"wide"``: besides those (tilt from
    40°), the reach window 1.0 → 0.4 s, the roll band 150° → 170° with |pitch| 30° → 10° (from within
    30° of inverted to within 10°) and the hold 0.5 → 1 s, so that a policy that turns over too slowly
    or arrives a little off still meets a criterion and earns its reach, hold and success rewards.
    """
    from dataclasses import replace

    from aerobat_mj.control import FLIP_AND_HOLD as C

    r = max(0.0, 1.0 - float(frac))
    if r == 0.0:
        return C
    if kind == "hold":
        return replace(C, hold_rate=C.hold_rate + 8.0 * r, hold_tilt_deg=C.hold_tilt_deg + 15.0 * r)
    return replace(C, reach_window=C.reach_window + 0.6 * r, roll_band_deg=C.roll_band_deg - 20.0 * r,
                   pitch_band_deg=C.pitch_band_deg + 20.0 * r, hold=C.hold - 0.5 * r,
                   hold_rate=C.hold_rate + 8.0 * r, hold_tilt_deg=C.hold_tilt_deg + 25.0 * r)


RESIDUAL_SCALE = 0.2
"""``--residual``: the policy's action times this is added to the attitude controller's (action units)."""


def _residual_wrapper():
    from stable_baselines3.common.vec_env import VecEnvWrapper

    from aerobat_mj.envs.policies import AttitudeControllerPolicy

    class ResidualOnController(VecEnvWrapper):
        """NOT from scratch: the env's action is the hand-designed attitude controller's
        (:class:`~aerobat_mj.envs.policies.AttitudeControllerPolicy`, per member) plus RESIDUAL_SCALE times
        the policy's, clipped to [−1, 1]."""

        def __init__(self, venv):
            super().__init__(venv)
            cfg = venv.get_attr("config")[0]
            self.pols = [AttitudeControllerPolicy(cfg) for _ in range(venv.num_envs)]
            self.obs = None

        def reset(self):
            for p in self.pols:
                p.reset()
            self.obs = self.venv.reset()
            return self.obs

        def step_async(self, actions):
            base = np.stack([p(o) for p, o in zip(self.pols, self.obs, strict=True)])
            self.venv.step_async(np.clip(base + RESIDUAL_SCALE * np.asarray(actions), -1.0, 1.0))

        def step_wait(self):
            obs, rew, done, infos = self.venv.step_wait()
            for i in np.flatnonzero(done):
                self.pols[i].reset()
            self.obs = obs
            return obs, rew, done, infos

    return ResidualOnController


def _vecnormalize_path(policy: Path) -> Path:
    return policy.with_name(policy.stem + "_vecnormalize.pkl")


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def train(args) -> None:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    from aerobat_mj.control import FLIP_AND_HOLD
    from aerobat_mj.envs import make_sb3_vec_env

    LearnerFeatures = _learner_features_wrapper(args.features)
    learner_features = feature_function(args.features)
    env_settings = {**ENV_SETTINGS, "control_hz": args.control_hz}
    torch.manual_seed(args.seed)
    venv = make_sb3_vec_env(args.num_envs, seed=args.seed, nthread=args.nthread, warm_starts=args.warm_starts,
                            warm_start_seed=args.bank_seed, torch_threads=1, control_hz=args.control_hz,
                            **TRAIN_ENV_SETTINGS)
    if args.residual:
        venv = _residual_wrapper()(venv)
    venv = LearnerFeatures(venv)
    ppo = {**PPO_SETTINGS, **{k: v for k, v in (("n_steps", args.n_steps), ("batch_size", args.batch_size),
                                                ("gamma", args.gamma)) if v is not None}}
    if args.init_policy is not None:  # its reward statistics continue with it
        venv = VecNormalize.load(str(_vecnormalize_path(Path(args.init_policy))), venv)
    else:
        venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=ppo["gamma"])
    sde = SDE if args.exploration == "gsde" else {"use_sde": False}
    if args.sde_sample_freq is not None and args.exploration == "gsde":
        sde = {**sde, "sde_sample_freq": args.sde_sample_freq}
    pk = POLICY_KWARGS if args.log_std_init is None else {**POLICY_KWARGS, "log_std_init": args.log_std_init}
    if args.net is not None:
        pk = {**pk, "net_arch": dict(pi=list(args.net), vf=list(args.net))}
    if args.init_policy is not None:
        model = PPO.load(args.init_policy, env=venv, device="cpu", seed=args.seed)
    else:
        model = PPO("MlpPolicy", venv, seed=args.seed, verbose=0, policy_kwargs=pk, device="cpu", **sde, **ppo)
    from aerobat_mj.envs import PerchVectorEnv

    ev = PerchVectorEnv(EVAL_EPISODES, nthread=args.nthread, warm_starts=args.warm_starts,
                        warm_start_seed=args.bank_seed + 1, **env_settings)

    def det_success(seed: int) -> float:
        """Deterministic success rate of the current policy on EVAL_EPISODES episodes (the real criterion)."""
        obs, _ = ev.reset(seed=seed)
        done = np.zeros(EVAL_EPISODES, bool)
        succ = np.zeros(EVAL_EPISODES, bool)
        while not done.all():
            act, _ = model.predict(learner_features(obs), deterministic=True)
            obs, _, te, tr, info = ev.step(act)
            end = (te | tr) & ~done
            succ |= end & info["success"]
            done |= te | tr
        return float(succ.mean())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    log = Path(args.log)
    log.parent.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    deadline = wall0 + 60.0 * args.minutes

    class Log(BaseCallback):
        def __init__(self):
            super().__init__()
            self.rows, self.best = [], -1.0
            self.crit = FLIP_AND_HOLD
            self.succ: list[float] = []
            self.rets: list[float] = []
            self.lens: list[int] = []
            self.reach: list[float] = []
            self.div: list[float] = []

        def _on_step(self) -> bool:
            for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
                if done:
                    self.succ.append(float(info["is_success"]))
                    self.rets.append(info["episode"]["r"])
                    self.lens.append(info["episode"]["l"])
                    self.reach.append(float(info["reached"]))
                    self.div.append(float(info.get("diverged", False)))
            return time.perf_counter() < deadline

        def _write_log(self) -> None:
            keys = list(dict.fromkeys(k for r in self.rows for k in r))
            with log.open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=keys)
                w.writeheader()
                w.writerows(self.rows)

        def _on_rollout_end(self) -> None:
            frac = (time.perf_counter() - wall0) / max(1e-9, 60.0 * args.curriculum_minutes)
            self.crit = curriculum(frac, args.curriculum) if args.curriculum_minutes > 0 else FLIP_AND_HOLD
            venv.env_method("set_criterion", self.crit)
            if not self.succ:
                return
            k = 200
            sr, ret, ln = np.mean(self.succ[-k:]), np.mean(self.rets[-k:]), np.mean(self.lens[-k:])
            row = {"timesteps": self.num_timesteps, "wall_s": round(time.perf_counter() - wall0, 1),
                   "episodes": len(self.succ), "success_rate": round(float(sr), 4), "mean_return": round(float(ret), 4),
                   "mean_length": round(float(ln), 1), "reached": round(float(np.mean(self.reach[-k:])), 4),
                   "diverged": round(float(np.mean(self.div[-k:])), 4), "hold_rate": self.crit.hold_rate,
                   "hold_tilt_deg": self.crit.hold_tilt_deg, "reach_window": self.crit.reach_window,
                   "roll_band_deg": self.crit.roll_band_deg, "hold_s": self.crit.hold, "load1": round(os.getloadavg()[0], 2)}
            self.rows.append(row)
            print(json.dumps(row), flush=True)
            if len(self.rows) % args.eval_every == 0:
                ds = det_success(10_000 + len(self.rows))
                row["deterministic_success"] = ds
                print(json.dumps({"timesteps": self.num_timesteps, "deterministic_success": ds}), flush=True)
                if ds >= self.best:
                    self.best = ds
                    self.model.save(out)
                    venv.save(str(_vecnormalize_path(out)))
            self._write_log()

    cb = Log()
    model.learn(total_timesteps=args.timesteps, callback=cb, progress_bar=False)
    if cb.best < 0:  # never had a full window: keep the last
        model.save(out)
        venv.save(str(_vecnormalize_path(out)))
    meta = {"settings": {"ppo": ppo, "policy_kwargs": pk, "num_envs": args.num_envs,
                         "curriculum_minutes": args.curriculum_minutes,
                         "curriculum": args.curriculum, "init_policy": args.init_policy, "residual": bool(args.residual),
                         "warm_starts": args.warm_starts, "bank_seed": args.bank_seed, "seed": args.seed,
                         "features": args.features, "train_env": {**TRAIN_ENV_SETTINGS, "control_hz": args.control_hz},
                         "eval_env": env_settings},
            "wall_s": round(time.perf_counter() - wall0, 1), "timesteps": model.num_timesteps,
            "best_deterministic_success": cb.best, "sde": sde, "log_std_init": pk["log_std_init"],
            "eval_episodes": EVAL_EPISODES, "curve": cb.rows}
    _write_json(out.with_name(out.stem + "_training.json"), meta)
    venv.close()


def policy_settings(policy: Path) -> dict:
    """The features and evaluation env of a trained policy, from its ``<stem>_training.json`` (the
    defaults, full features at 200 Hz, for a policy without one)."""
    meta = policy.with_name(policy.stem + "_training.json")
    st = json.loads(meta.read_text()).get("settings", {}) if meta.exists() else {}
    return {"features": st.get("features", "full"), "eval_env": st.get("eval_env", ENV_SETTINGS)}


def evaluate_policy_file(policy: Path, seed: int, episodes: int, deterministic: bool = True,
                         residual: bool = False) -> dict:
    """{"success_rate", "episodes": [{"seed", "success", "return", "steps", "t_reached"}]} of the policy on
    ``episodes`` randomised episodes ``reset(seed=seed + k)`` (fresh warm-ups)."""
    import pickle

    from stable_baselines3 import PPO

    from aerobat_mj.envs import PerchEnv

    model = PPO.load(policy, device="cpu")
    settings = policy_settings(policy)
    learner_features = feature_function(settings["features"])
    norm_path = _vecnormalize_path(policy)
    norm = None
    if norm_path.exists():
        with norm_path.open("rb") as f:
            norm = pickle.load(f)
    env = PerchEnv(record=False, **settings["eval_env"])
    base = None
    if residual:
        from aerobat_mj.envs.policies import AttitudeControllerPolicy

        base = AttitudeControllerPolicy(env.config)
    rows = []
    for k in range(episodes):
        s = seed + k
        obs, _ = env.reset(seed=s)
        if base is not None:
            base.reset()
        ret, n = 0.0, 0
        while True:
            o = learner_features(obs)
            if norm is not None and norm.norm_obs:
                o = norm.normalize_obs(o[None])[0]
            act, _ = model.predict(o, deterministic=deterministic)
            if base is not None:
                act = np.clip(base(obs) + RESIDUAL_SCALE * act, -1.0, 1.0)
            obs, r, te, tr, info = env.step(act)
            ret, n = ret + r, n + 1
            if te or tr:
                break
        rows.append({"seed": s, "success": bool(info["is_success"]), "return": round(float(ret), 6), "steps": n,
                     "t_reached": None if not info["reached"] else round(float(info["t_reached"]) - env.config.t0, 4),
                     "diverged": bool(info["diverged"])})
        print(json.dumps(rows[-1]), flush=True)
    env.close()
    return {"policy": str(policy), "seed": seed, "episodes": rows,
            "success_rate": sum(r["success"] for r in rows) / max(1, len(rows))}


def plot_curve(log: Path, out: Path, title: str) -> None:
    """The learning curve of a training log (CSV): success rate, reached fraction and mean return against
    environment steps and wall time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with log.open() as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(r["timesteps"]) for r in rows]) / 1e6
    wall = np.array([float(r["wall_s"]) for r in rows]) / 60
    fig, ax = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    ax[0].plot(t, [float(r["success_rate"]) for r in rows], label="success (criterion of the moment)")
    ax[0].plot(t, [float(r["reached"]) for r in rows], label="roll band reached", alpha=0.7)
    ax[0].plot(t, [float(r["diverged"]) for r in rows], label="diverged", alpha=0.7)
    if "hold_rate" in rows[0]:
        ax0b = ax[0].twinx()
        ax0b.plot(t, [float(r["hold_rate"]) for r in rows], "k:", label="curriculum: hold rate limit")
        ax0b.set_ylabel("hold rate limit, rad/s")
        ax0b.legend(loc="center right", fontsize=8)
    ax[0].set_ylabel("fraction of the last 200 episodes")
    ax[0].legend(loc="upper left", fontsize=8)
    ax[0].set_title(title, fontsize=10)
    ax[1].plot(t, [float(r["mean_return"]) for r in rows])
    ax[1].set_ylabel("mean return")
    ax[1].set_xlabel("environment steps, millions")
    top = ax[1].secondary_xaxis("top", functions=(lambda x: np.interp(x, t, wall), lambda m: np.interp(m, wall, t)))
    top.set_xlabel("wall time, min")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def _train_input_problem(args) -> str | None:
    """One line naming a bad ``train`` option and its fix, or None (checked before anything is built)."""
    from aerobat_mj.envs import PerchConfig

    try:
        PerchConfig.make(control_hz=args.control_hz)
    except ValueError as e:
        return f"--control-hz: {e}"
    if args.init_policy is not None:
        init = Path(args.init_policy)
        for f in (init, _vecnormalize_path(init)):
            if not f.is_file():
                return f"--init-policy {init}: {f} does not exist (a policy saved by train, with its VecNormalize beside it)"
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train PPO from scratch")
    t.add_argument("--timesteps", type=int, default=50_000_000)
    t.add_argument("--minutes", type=float, default=60.0, help="wall-time budget")
    t.add_argument("--num-envs", type=int, default=32)
    t.add_argument("--nthread", type=int, default=None, help="rollout threads (default min(N, CPUs))")
    t.add_argument("--warm-starts", type=int, default=256, help="size of the bank of warm starts")
    t.add_argument("--bank-seed", type=int, default=12345)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--eval-every", type=int, default=20, help="rollouts between deterministic evaluations")
    t.add_argument("--exploration", choices=("gsde", "gaussian"), default="gsde",
                   help="gSDE (SDE settings) or white Gaussian noise on each action")
    t.add_argument("--log-std-init", type=float, default=None, help="instead of POLICY_KWARGS' log_std_init")
    t.add_argument("--curriculum", choices=CURRICULA, default="hold", help="which thresholds start relaxed")
    t.add_argument("--curriculum-minutes", type=float, default=15.0,
                   help="wall minutes over which the hold's thresholds tighten to the real ones (0: none)")
    t.add_argument("--features", choices=FEATURES, default="full",
                   help="policy input: the observation (learner_features) or the open-loop manoeuvre features")
    t.add_argument("--control-hz", type=float, default=200.0, help="the env's control rate, Hz (training and evaluation)")
    t.add_argument("--sde-sample-freq", type=int, default=None, help="gSDE: steps between noise draws (-1: per rollout)")
    t.add_argument("--net", type=int, nargs="+", default=None, help="hidden layer sizes of both networks")
    t.add_argument("--n-steps", type=int, default=None, help="PPO n_steps (per member and update)")
    t.add_argument("--batch-size", type=int, default=None)
    t.add_argument("--gamma", type=float, default=None)
    t.add_argument("--init-policy", default=None,
                   help="continue training this saved policy (its VecNormalize beside it) instead of a fresh one; "
                        "its PPO settings are its own, and its earlier training time counts towards any budget")
    t.add_argument("--out", default="results/perch_ppo.zip")
    t.add_argument("--residual", action="store_true",
                   help="NOT from scratch: learn a residual on top of the attitude controller")
    t.add_argument("--log", default="out/perch_ppo_log.csv")
    e = sub.add_parser("evaluate", help="evaluate a trained policy on randomised episodes")
    e.add_argument("--policy", required=True)
    e.add_argument("--seed", type=int, required=True)
    e.add_argument("--episodes", type=int, default=20)
    e.add_argument("--out", required=True)
    e.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean")
    e.add_argument("--residual", action="store_true", help="the policy is a residual on the attitude controller")
    pl = sub.add_parser("plot", help="plot a training log's learning curve")
    pl.add_argument("--log", required=True)
    pl.add_argument("--out", required=True)
    pl.add_argument("--title", default="PPO from scratch on aerobat_mj/Perch-v0")
    args = ap.parse_args(argv)
    if args.cmd == "plot":
        plot_curve(Path(args.log), Path(args.out), args.title)
        return 0
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print("train_perch_ppo: Stable-Baselines3 is not installed: pip install -e '.[rl]'", file=sys.stderr)
        return 2
    if args.cmd == "train":
        if args.num_envs < 1 or args.timesteps < 1 or not (math.isfinite(args.minutes) and args.minutes > 0):
            print("train_perch_ppo: --num-envs, --timesteps and --minutes must be positive", file=sys.stderr)
            return 2
        problem = _train_input_problem(args)
        if problem:
            print(f"train_perch_ppo: {problem}", file=sys.stderr)
            return 2
        train(args)
        return 0
    policy = Path(args.policy)
    if not policy.is_file():
        print(f"train_perch_ppo: --policy {policy}: no such file", file=sys.stderr)
        return 2
    if args.episodes < 1:
        print(f"train_perch_ppo: --episodes must be >= 1, got {args.episodes}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if not out.parent.is_dir():
        print(f"train_perch_ppo: --out {out}: the folder {out.parent} does not exist", file=sys.stderr)
        return 2
    res = evaluate_policy_file(policy, args.seed, args.episodes, deterministic=not args.stochastic,
                               residual=args.residual)
    res["residual_on_attitude_controller"] = bool(args.residual)
    _write_json(out, res)
    print(f"success rate {res['success_rate']:.2f} over {args.episodes} episodes -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

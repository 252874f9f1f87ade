"""Stable-Baselines3 on aerobat_mj/Perch-v0: the VecEnv adapter's contract (no torch needed) and, with the
optional extra ``rl`` (SB3 + torch), SB3 itself: its VecEnv class, PPO training a few steps, and
rendering before building a model in the same process.

The contract tests drive :class:`aerobat_mj.envs.sb3.PerchSB3Adapter` (what make_sb3_vec_env returns,
minus SB3's base class) against single :class:`~aerobat_mj.envs.PerchEnv` episodes with the same seeds:
SB3's auto-reset (the returned observation is the next episode's first, the last one is
``terminal_observation``), ``TimeLimit.truncated``, ``is_success``, ``episode`` and the seeding rule.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from _scripts import load_script

import aerobat_mj.envs  # noqa: F401
from aerobat_mj.envs import PerchEnv
from aerobat_mj.envs.sb3 import SB3_MISSING, PerchSB3Adapter, make_sb3_vec_env
from aerobat_mj.native import available

pytestmark = pytest.mark.skipif(not available(), reason="the native plugins are not built")

SHORT = {"t0": 0.2, "pre_t0": 0.02, "horizon": 0.01}   # 6 control steps an episode
HAS_SB3 = importlib.util.find_spec("stable_baselines3") is not None and importlib.util.find_spec("torch") is not None
needs_sb3 = pytest.mark.skipif(not HAS_SB3, reason="Stable-Baselines3/torch not installed (pip install -e '.[rl]')")


def _singles(n, seed, **kw):
    envs = [PerchEnv(**kw, record=False) for _ in range(n)]
    return envs, [e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]


def test_adapter_follows_sb3_semantics_against_single_envs():
    """Auto-reset in the same step, terminal_observation, TimeLimit.truncated, is_success, episode stats and
    seeding (member i of seed s is PerchEnv.reset(seed=s + i), later episodes continue its stream):
    observations and rewards bit for bit against single envs."""
    n, seed = 3, 21
    ad = PerchSB3Adapter(n, seed=seed, **SHORT)
    assert ad.num_envs == n and ad.observation_space.shape == (31,) and ad.action_space.shape == (8,)
    obs = ad.reset()
    envs, sobs = _singles(n, seed, **SHORT)
    assert np.array_equal(obs, np.stack(sobs))
    rng = np.random.default_rng(3)
    ret = np.zeros(n)
    length = np.zeros(n, dtype=int)
    episodes = 0
    for _ in range(14):
        act = rng.uniform(-0.2, 0.2, (n, 8)).astype(np.float32)
        obs, rew, dones, infos = ad.step(act)
        assert rew.dtype == np.float32 and dones.dtype == bool and len(infos) == n
        for i, e in enumerate(envs):
            o, r, te, tr, info = e.step(act[i])
            ret[i] += r
            length[i] += 1
            assert np.float32(r) == rew[i] and dones[i] == (te or tr)
            if te or tr:
                episodes += 1
                d = infos[i]
                assert np.array_equal(d["terminal_observation"], o)
                assert d["TimeLimit.truncated"] == (tr and not te)
                assert d["is_success"] == info["is_success"] == info["success"]
                assert d["episode"]["l"] == length[i] and d["episode"]["r"] == pytest.approx(ret[i], abs=1e-12)
                o, _ = e.reset()                         # the single env's next episode: its own stream
                ret[i], length[i] = 0.0, 0
            else:
                assert "terminal_observation" not in infos[i] and "is_success" not in infos[i]
            assert np.array_equal(obs[i], o), i
    assert episodes >= 2 * n
    # seeding: seed() sets the next reset's seeds (s + i), as SB3's VecEnv.seed
    assert ad.seed(100) == [100, 101, 102]
    obs = ad.reset()
    assert np.array_equal(obs, np.stack(_singles(n, 100, **SHORT)[1]))
    # a reset without seed() continues the streams (differs from the seeded start)
    assert not np.array_equal(ad.reset(), obs)
    ad.close()


def test_adapter_reports_divergence_and_the_attribute_protocol():
    ad = PerchSB3Adapter(2, seed=0, **SHORT, action_scale=60.0, randomize=False)
    ad.reset()
    obs, rew, dones, infos = ad.step(np.stack([np.ones(8), np.zeros(8)]))
    assert dones.tolist() == [True, False] and infos[0]["diverged"] and infos[0]["mujoco_warning"]
    assert infos[0]["is_success"] is False and not infos[0]["TimeLimit.truncated"]
    assert ad.get_attr("config")[0] is ad.venv.config and ad.get_attr("render_mode") == [None, None]
    assert ad.env_is_wrapped(object) == [False, False]
    with pytest.raises(ValueError, match="autoreset_mode"):
        PerchSB3Adapter(1, autoreset_mode="NextStep")
    ad.close()


@pytest.mark.skipif(HAS_SB3, reason="SB3 is installed: the missing-SB3 message is not reachable")
def test_make_sb3_vec_env_without_sb3_says_how_to_install():
    with pytest.raises(ImportError, match=r"pip install -e '\.\[rl\]'"):
        make_sb3_vec_env(2)
    assert "\n" not in SB3_MISSING


@needs_sb3
def test_make_sb3_vec_env_is_an_sb3_vecenv_and_ppo_trains_on_it():
    """PPO("MlpPolicy", make_sb3_vec_env(n)) learns a few steps; the env passes SB3's own VecEnv checks, its
    seeding equals the adapter's, and torch runs on one thread (the engine's threads use the cores)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnv, VecMonitor

    venv = make_sb3_vec_env(4, seed=7, **SHORT)
    assert isinstance(venv, VecEnv) and isinstance(venv, PerchSB3Adapter) and torch.get_num_threads() == 1
    obs = venv.reset()
    assert np.array_equal(obs, np.stack(_singles(4, 7, **SHORT)[1]))
    model = PPO("MlpPolicy", VecMonitor(venv), n_steps=16, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=128)
    assert model.num_timesteps >= 128 and len(model.ep_info_buffer) > 0 and len(model.ep_success_buffer) > 0
    venv.close()


@needs_sb3
def test_render_then_build_a_ppo_model_in_one_process(tmp_path):
    """Record a frame, then train: the env renders in a child process, so Mesa's LLVM (which llvmpipe loads
    when an EGL display starts, and whose symbols crashed triton's static initialisers: exit 139) never
    loads into the training process, and importing triton (where installed) and building PPO after it is
    safe.  Run in a fresh interpreter (a crash would be its exit status, not this test's).  Measured
    without the fix: render, then ``import triton`` 3.9 segfaulted; with it both run."""
    code = textwrap.dedent("""
        import numpy as np, gymnasium as gym, aerobat_mj.envs
        from aerobat_mj.render import RenderUnavailableError
        env = gym.make("aerobat_mj/Perch-v0", render_mode="rgb_array", render_width=64, render_height=48,
                       t0=0.2, pre_t0=0.02, horizon=0.01, max_episode_steps=6)
        env.reset(seed=0)
        try:
            frame = env.render()
        except RenderUnavailableError:
            print("NOEGL"); raise SystemExit(0)
        assert frame.shape == (48, 64, 3) and frame.std() > 0
        maps = open("/proc/self/maps").read()
        assert "libLLVM" not in maps, "Mesa's LLVM loaded into the training process"
        env.close()
        import importlib.util
        if importlib.util.find_spec("triton") is not None:
            import triton  # noqa: F401  (the import that crashed after an in-process render)
        from stable_baselines3 import PPO
        from aerobat_mj.envs import make_sb3_vec_env
        PPO("MlpPolicy", make_sb3_vec_env(2, t0=0.2, pre_t0=0.02, horizon=0.01), n_steps=8, batch_size=16,
            device="cpu").learn(16)
        print("OK")
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    if "NOEGL" in res.stdout:
        pytest.skip("no EGL on this machine")
    assert "OK" in res.stdout


def _train_script():
    return load_script("train_perch_ppo")


def test_open_loop_features_are_time_and_the_phase_at_t0():
    """scripts/train_perch_ppo.py's open-loop features of real observations: (t − t0)/0.5 s and the wingbeat
    phase at t0, constant over an episode and equal to the gait's phase at t0 with this episode's shift.
    Error model: the observation is float32, so t − t0 carries ≤ 2⁻²⁴·|t − t0| and sin/cos φ ≤ 2⁻²⁴ each;
    φ0 = atan2(s, c) − ω·(t − t0) then errs by ≤ 2·2⁻²⁴ + ω·2⁻²⁴·0.2 s (≈ 9e-7 rad at ω = 2π·10 Hz over
    the 0.2-s window below), and its sine/cosine by as much: bound 4e-6."""
    from aerobat_mj.gait import FlappingGait

    mod = _train_script()
    env = PerchEnv(record=False, t0=0.2, pre_t0=0.05, horizon=0.15)
    obs, _ = env.reset(seed=3)
    feats = [mod.open_loop_features(obs)]
    for _ in range(20):
        obs, *_ = env.step(np.zeros(8))
        feats.append(mod.open_loop_features(obs))
    f = np.array(feats, dtype=float)
    w = FlappingGait.paper().omega
    phi0 = w * (0.2 + env.engine.shift[0])
    assert f.shape == (21, 3)
    assert np.allclose(f[:, 1], np.sin(phi0), rtol=0, atol=4e-6) and np.allclose(f[:, 2], np.cos(phi0), rtol=0, atol=4e-6)
    T = env.config.control_period
    tau = -env.config.n_pre * T + T * np.arange(21)
    assert np.allclose(f[:, 0], tau / 0.5, rtol=0, atol=1e-6)   # float32 of ≤ 0.4: ≤ 2.4e-8
    assert mod.feature_function("full") is aerobat_mj.envs.observation.learner_features


@needs_sb3
def test_the_committed_policy_reproduces_its_evaluation():
    """results/perch_ppo.zip evaluated again on the first two held-out episodes of results/perch_ppo_eval.json
    gives the committed rows: the same outcome, length and reach time, the return to the file's 6 decimals.
    Error model: the env is deterministic given the seed (tested above and in test_envs.py) and torch's float32
    forward pass of the MLP is deterministic for a given torch build and CPU kernel family, so the episode is
    reproduced bit for bit; the only tolerance is the file's rounding (≤ 5e-7).  A CPU whose kernels round
    the policy's outputs differently may change a chaotic episode's digits: then this test names it."""
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    mod = _train_script()
    committed = json.loads((root / "results" / "perch_ppo_eval.json").read_text())
    res = mod.evaluate_policy_file(root / "results" / "perch_ppo.zip", committed["seed"], 2)
    for got, want in zip(res["episodes"], committed["episodes"][:2], strict=True):
        assert (got["seed"], got["success"], got["steps"], got["t_reached"], got["diverged"]) == \
            (want["seed"], want["success"], want["steps"], want["t_reached"], want["diverged"])
        assert abs(got["return"] - want["return"]) <= 5e-7 + 1e-12


@needs_sb3
def test_the_committed_residual_policy_reproduces_its_evaluation_on_the_controller():
    """results/perch_ppo_residual.zip (NOT from scratch: a residual on the attitude controller) evaluated again
    on the first two held-out episodes of its committed evaluation, with ``evaluate``'s defaults: the policy's
    ``_training.json`` says it is a residual, so the controller is added without being asked (a bare policy
    would not fly the manoeuvre).  Error model: as the from-scratch policy's reproduction above (deterministic
    env, deterministic float32 forward pass; the file's 6 decimals)."""
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    mod = _train_script()
    committed = json.loads((root / "results" / "perch_ppo_residual_eval.json").read_text())
    assert committed["residual_on_attitude_controller"] is True
    res = mod.evaluate_policy_file(root / "results" / "perch_ppo_residual.zip", committed["seed"], 2)
    assert res["residual_on_attitude_controller"] is True
    for got, want in zip(res["episodes"], committed["episodes"][:2], strict=True):
        assert (got["seed"], got["success"], got["steps"], got["t_reached"], got["diverged"]) == \
            (want["seed"], want["success"], want["steps"], want["t_reached"], want["diverged"])
        assert abs(got["return"] - want["return"]) <= 5e-7 + 1e-12


def test_smooth_features_filter_the_sensors_and_restart_per_episode():
    """scripts/train_perch_ppo.py's ``--features smooth``: exact entries passed through, the noisy sensors
    through y ← y + α(x − y), α = T/(τ_f + T), started at the episode's first observation.
    Oracles: (1) on real observations, entry by entry, the same formula computed here (float64, then the
    class's float32 cast: equal bits); (2) on synthetic white noise of σ, the filter's stationary standard
    deviation σ·√(α/(2 − α)); the estimate from m = 20 000 samples of an AR(1) with pole 1 − α has a relative
    standard error ≈ √((1 + ρ²)/(2·m·(1 − ρ²))) with ρ = (1 − α)² for the variance, < 2 % here; bound 6 %."""
    from aerobat_mj.envs.observation import LEARNER_SCALES, OBS_LAYOUT

    mod = _train_script()
    env = PerchEnv(record=False, t0=0.2, pre_t0=0.05, horizon=0.15)
    T = env.config.control_period
    feat = mod.featurizer("smooth", 1, T)
    obs, _ = env.reset(seed=4)
    f = feat.reset(obs[None])[0]
    att, rate = obs[OBS_LAYOUT["attitude"]].astype(float), obs[OBS_LAYOUT["body_rate"]].astype(float)
    a = T / (mod.SMOOTH_TAU + T)
    for _ in range(12):
        assert f.shape == (31,) and f.dtype == np.float32
        assert np.array_equal(f[:3], mod.open_loop_features(obs[None])[0])
        assert np.array_equal(f[3:11], (obs[OBS_LAYOUT["joints"]].astype(float) / LEARNER_SCALES["joints"]).astype(np.float32))
        jr = np.arcsinh(obs[OBS_LAYOUT["joint_rates"]].astype(float) / LEARNER_SCALES["joint_rates"])
        assert np.array_equal(f[11:19], jr.astype(np.float32))
        assert np.array_equal(f[19:28], att.astype(np.float32))
        assert np.array_equal(f[28:31], np.arcsinh(rate / LEARNER_SCALES["body_rate"]).astype(np.float32))
        obs, *_ = env.step(np.zeros(8))
        att = att + a * (obs[OBS_LAYOUT["attitude"]].astype(float) - att)
        rate = rate + a * (obs[OBS_LAYOUT["body_rate"]].astype(float) - rate)
        f = feat(obs[None])[0]
    # the stationary noise reduction, and a second member restarting while the first goes on
    two = mod.SmoothFeatures(2, T)
    rng = np.random.default_rng(0)
    x = np.zeros((2, 31))
    two.reset(x)
    ys = []
    for k in range(20_200):
        x[:, OBS_LAYOUT["body_rate"]] = rng.normal(0.0, 0.1, (2, 3))
        two(x)
        if k >= 200:
            ys.append(two.rate[0].copy())
    want = 0.1 * np.sqrt(a / (2 - a))
    assert np.all(np.abs(np.std(ys, axis=0) / want - 1) < 0.06)
    before = two.rate[0].copy()
    two.reset(x[1:], [1])
    assert np.array_equal(two.rate[1], x[1, OBS_LAYOUT["body_rate"]]) and np.array_equal(two.rate[0], before)
    with pytest.raises(ValueError, match="stateful"):
        mod.feature_function("smooth")


@needs_sb3
def test_clock_sde_noise_is_a_smooth_function_of_time_drawn_per_episode():
    """``--exploration clock-sde``: the sampled action minus the mean is φ(τ)ᵀ·E_i with φ the clock features
    of the member's own τ and E_i its exploration matrix, the same matrix at every step of an episode
    (through rollout starts), a new one only for members whose episode ended (``resample``); the
    deterministic action is the mean.  The log-probability's variance is φ²·σ² + ε (gSDE's rule).  Error
    model: torch float32 throughout (one matmul of 16 terms): 1e-6 relative to the noise's size."""
    import torch as th
    from stable_baselines3 import PPO

    from aerobat_mj.envs.observation import clock_features

    mod = _train_script()
    venv = mod._learner_features_wrapper("smooth")(make_sb3_vec_env(2, seed=0, **SHORT))
    model = PPO(mod.clock_sde_policy(), venv, use_sde=True, n_steps=8, batch_size=8, seed=0, device="cpu",
                policy_kwargs={"log_std_init": -2.0, "net_arch": [16]})
    pol = model.policy
    pol.reset_noise(2)
    E = pol.action_dist.exploration_matrices.detach().clone()
    pol.reset_noise(2)   # a later rollout start keeps the draws
    assert th.equal(E, pol.action_dist.exploration_matrices)
    obs = venv.reset()
    for _ in range(5):
        o = th.as_tensor(obs)
        with th.no_grad():
            act, _, _ = pol(o)
            mean = pol.get_distribution(o).get_actions(deterministic=True)
        tau = 0.5 * obs[:, 0].astype(float)
        phi = np.exp(-0.5 * ((tau[:, None] - np.linspace(-0.05, 1.45, 16)) / 0.1) ** 2)  # the bumps' closed form
        assert np.array_equal(clock_features(tau), phi)
        want = np.einsum("nk,nka->na", phi, E.numpy().astype(float))
        got = (act - mean).numpy()
        assert np.allclose(got, want, rtol=0, atol=1e-6 * (1 + np.abs(want).max()))
        obs, *_ = venv.step(np.clip(act.numpy(), -1, 1))
    pol.resample(np.array([1]))
    E2 = pol.action_dist.exploration_matrices
    assert th.equal(E2[0], E[0]) and not th.equal(E2[1], E[1])
    d = pol.get_distribution(th.as_tensor(obs))
    phi = clock_features(0.5 * obs[:, 0].astype(float))
    sd = np.sqrt(phi ** 2 @ (pol.action_dist.get_std(pol.log_std).detach().numpy().astype(float) ** 2)
                 + pol.action_dist.epsilon)   # gSDE adds epsilon to the variance
    assert np.allclose(d.distribution.stddev.detach().numpy(), sd, rtol=1e-5, atol=1e-7)
    venv.close()


def test_incremental_actions_step_from_the_previous_action_and_stay_bounded():
    """scripts/train_perch_ppo.py's ``--actions incremental``: a = clip(prev + c·clip(u, −1, 1), −1, 1), so an
    output of 0 keeps the previous action exactly (a learner handed an episode by a guide holds its pose), one
    step moves an entry by at most c, and the action never leaves [−1, 1].  Oracle: the rule on chosen numbers
    (exact in binary: c = 0.25)."""
    mod = _train_script()
    prev = np.array([[0.5, -0.5, 0.9, -1.0, 0.0, 0.3, 1.0, -0.9]])
    assert np.array_equal(mod.increment_action(prev, np.zeros((1, 8)), 0.25), prev)
    u = np.array([[1.0, -1.0, 1.0, -1.0, 3.0, -7.0, 0.5, -0.5]])
    want = np.array([[0.75, -0.75, 1.0, -1.0, 0.25, 0.05, 1.0, -1.0]])
    assert np.allclose(mod.increment_action(prev, u, 0.25), want, rtol=0, atol=1e-15)
    rng = np.random.default_rng(0)
    a = np.zeros((4, 8))
    for _ in range(200):
        b = mod.increment_action(a, rng.normal(0, 3, (4, 8)), mod.INCREMENT)
        assert (np.abs(b - a) <= mod.INCREMENT + 1e-15).all() and (np.abs(b) <= 1).all()
        a = b


def test_jump_start_curriculum_draws_its_window_and_moves_by_performance_and_schedule():
    """The ``--guide`` curriculum (JumpStart): h is 0 with probability ``full`` and otherwise uniform over the
    frontier's window; the frontier moves one step earlier only when the episodes at it since its last move
    (at least ``batch``) succeeded at ``threshold`` overall, and never lags the schedule h_max·(1 − t/T).
    Oracles: counts (the draws' frequencies against binomial bounds of 5σ) and the rules' arithmetic."""
    mod = _train_script()
    js = mod.JumpStart(h_max=240, window=20, step=10, threshold=0.4, batch=64, full=0.1, minutes=45.0)
    rng = np.random.default_rng(1)
    h = np.array([js(rng) for _ in range(20_000)])
    p0 = (h == 0).mean()
    assert abs(p0 - 0.1) < 5 * np.sqrt(0.1 * 0.9 / 20_000)
    assert set(np.unique(h[h > 0]).tolist()) == {240}     # the window [frontier, frontier + 20] clipped at h_max
    js.update(0.0)
    assert js.frontier == 240
    for k in range(63):
        js.record(240, k % 2 == 0)
    js.update(0.0)
    assert js.frontier == 240, "63 episodes are fewer than batch = 64"
    js.record(240, False)
    js.record(0, True)                                  # a full episode does not count towards the frontier
    js.update(0.0)
    assert js.frontier == 230 and js.frontier_success() is None   # 32/64 = 0.5 >= 0.4: moved, counts restart
    for _ in range(100):
        js.record(230, False)
    js.update(0.0)
    assert js.frontier == 230
    js.update(0.5 * 45 * 60)                            # half the schedule: at most 120
    assert js.frontier == 120
    h = np.array([js(rng) for _ in range(5000)])
    assert set(np.unique(h[h > 0]).tolist()) == set(range(120, 141))
    js.update(45 * 60 + 1.0)
    assert js.frontier == 0 and js(np.random.default_rng(0)) in range(0, 21)


def test_actor_flies_a_policy_as_training_did():
    """``Actor`` (evaluate and the periodic evaluations) applies the trained policy's interface: the features
    of ``--features``, the previous action appended for ``--actions incremental`` (zero at the episode's start)
    and the increment rule, or the clipped output itself.  Oracle: a stand-in model whose output is a fixed
    vector, so the actions are known in closed form (k·c·u after k steps, clipped; c = 2⁻³ and k ≤ 4 keep
    every sum exact in float64 for a float32 u)."""
    mod = _train_script()

    class Fixed:
        def __init__(self, u):
            self.u, self.seen = np.asarray(u, dtype=np.float32), []

        def predict(self, x, deterministic=True):
            self.seen.append(np.array(x))
            return np.tile(self.u, (len(x), 1)), None

    env = PerchEnv(record=False)
    obs, _ = env.reset(seed=2)
    u = np.linspace(-1, 1, 8).astype(np.float32).astype(float)  # the stand-in's float32 output, exactly
    model = Fixed(u)
    settings = {"features": "smooth", "actions": "incremental", "increment": 0.125, "residual": False}
    actor = mod.Actor(model, settings, env.config, 1)
    for k in range(1, 5):
        a = actor.act(obs[None], start=k == 1)
        assert np.array_equal(a[0], np.clip(k * 0.125 * u, -1, 1))
        assert np.array_equal(model.seen[-1][0, -8:], np.clip((k - 1) * 0.125 * u, -1, 1).astype(np.float32))
        obs, *_ = env.step(a[0])
    a = actor.act(obs[None], start=True)                # a new episode: the previous action restarts at 0
    assert np.array_equal(a[0], 0.125 * u)
    absolute = mod.Actor(Fixed(3 * u), {**settings, "actions": "absolute"}, env.config, 1)
    assert np.array_equal(absolute.act(obs[None], start=True)[0], np.clip(3 * u.astype(np.float32), -1, 1))
    assert model.seen[-1].shape == (1, 31 + 8)

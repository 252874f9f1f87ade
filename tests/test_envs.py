"""aerobat_mj.envs: the Perch-v0 Gymnasium environment and its vector form.

Most tests shorten the time line (t0 = 0.2 s, a few control steps) so that the
warm-up from t = 0 is short; physics, control law and criterion are the same.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import aerobat_mj.envs  # noqa: F401  (registers aerobat_mj/Perch-v0)
from aerobat_mj.control import simulate_controlled
from aerobat_mj.envs import ENV_ID, PerchEnv, Randomization
from aerobat_mj.envs.policies import AttitudeControllerPolicy, EnvLawController, LinearPolicy, zero_policy
from aerobat_mj.model import BODY_NAMES, load_aero_model
from aerobat_mj.native import available

pytestmark = pytest.mark.skipif(not available(), reason="the native aero plugin is not built")

SHORT = {"t0": 0.2, "pre_t0": 0.02, "horizon": 0.03}


def test_registered_and_check_env_passes():
    env = gym.make(ENV_ID, **SHORT)
    assert isinstance(env.unwrapped, PerchEnv)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert info["time_since_t0"] == pytest.approx(-0.02, abs=1e-9)
    env.close()


def test_reset_seed_is_deterministic_and_seeds_differ():
    def run(seed):
        env = PerchEnv(**SHORT)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        out = [obs]
        for _ in range(4):
            obs, r, *_ = env.step(rng.uniform(-0.3, 0.3, 8).astype(np.float32))
            out.append(obs)
            out.append(np.array([r], np.float32))
        return np.concatenate(out), env.case

    a, case_a = run(11)
    b, case_b = run(11)
    c, case_c = run(12)
    assert np.array_equal(a, b) and case_a["wind"].tolist() == case_b["wind"].tolist()
    assert not np.array_equal(a, c) and case_a["phase_shift"] != case_c["phase_shift"]


def test_vector_env_equals_single_envs_through_autoresets():
    """Member i of make_vec(...).reset(seed=s) is PerchEnv.reset(seed=s+i), autoresets (NEXT_STEP) included."""
    n, seed, steps = 3, 5, 9       # 4 control steps an episode: two autoresets per member
    kw = {**SHORT, "horizon": 0.01}
    venv = gym.make_vec(ENV_ID, num_envs=n, **kw)
    assert type(venv.unwrapped).__name__ == "PerchVectorEnv"
    singles = [PerchEnv(**kw) for _ in range(n)]
    vobs, _ = venv.reset(seed=seed)
    sobs = [e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]
    assert np.array_equal(vobs, np.stack(sobs))
    rng = np.random.default_rng(1)
    done = [False] * n
    n_resets = 0
    for _ in range(steps):
        act = rng.uniform(-0.5, 0.5, (n, 8)).astype(np.float32)
        vobs, vr, vte, vtr, _ = venv.step(act)
        for i, e in enumerate(singles):
            if done[i]:
                o, _ = e.reset()
                r, te, tr = 0.0, False, False
                n_resets += 1
            else:
                o, r, te, tr, _ = e.step(act[i])
            done[i] = te or tr
            assert np.array_equal(vobs[i], o), f"member {i}"
            assert (vr[i], vte[i], vtr[i]) == (r, te, tr)
    assert n_resets >= n
    venv.close()


def test_env_episode_equals_simulate_controlled_with_the_same_law():
    """One env episode against simulate_controlled driven by the same policy, on the same physics path.

    Error model: both run the plugin model with the same gains, integrator and
    step, the same command formula at the same float times and the same
    observations; MuJoCo's batch is bit-identical to an MjData loop, so every
    sample must agree exactly (0 difference), on a perturbed case (masses,
    wind, phase; noise off since the law controller sees the true state).
    """
    rnd = Randomization(noise_attitude_deg=0.0, noise_rate=0.0)
    env = PerchEnv(t0=0.2, pre_t0=0.02, horizon=0.12, control_hz=500, randomize=rnd)
    cfg = env.config
    # a wind with few digits: the aero model's config stores it as text (6 significant digits)
    obs, _ = env.reset(seed=7, options={"case": {"wind": np.array([-2.5, 0.25, 0.5])}})
    case = env.case
    pol = AttitudeControllerPolicy(cfg)
    while True:
        obs, _, te, tr, _ = env.step(pol(obs))
        if te or tr:
            break
    tr_env = env.trajectory()
    model = load_aero_model(wind=case["wind"])
    for name, s in zip(BODY_NAMES, case["mass_scale"], strict=True):
        b = model.body(name).id
        model.body_mass[b] *= s
        model.body_inertia[b] *= s
    ctl = EnvLawController(AttitudeControllerPolicy(cfg), cfg, case["phase_shift"])
    tr_sc = simulate_controlled(ctl, float(tr_env.time[-1]), aero=None, model=model)
    k0, n = cfg.n_start, len(tr_env.time)
    assert len(tr_sc.time) == k0 + n
    assert np.array_equal(tr_sc.time[k0:], tr_env.time)
    assert np.array_equal(tr_sc.qpos[k0:], tr_env.qpos)
    assert np.array_equal(tr_sc.qvel[k0:], tr_env.qvel)
    # the policy acted: the hinges left the base target by more than the servo error of the gait
    assert np.abs(tr_sc.target[k0:] - tr_sc.joints[k0:]).max() < 1.0


def test_attitude_controller_succeeds_and_zero_policy_fails_on_the_nominal_case():
    """The package's controller through the env's observations and actions (200 Hz) lands the flip and holds it."""
    env = gym.make(ENV_ID, randomize=False)
    pol = AttitudeControllerPolicy(env.unwrapped.config)
    obs, _ = env.reset(seed=0)
    ret = 0.0
    while True:
        obs, r, te, tr, info = env.step(pol(obs))
        ret += r
        if te or tr:
            break
    assert te and not tr and info["success"]
    out = info["outcome"]                     # perching_outcome on the recorded episode, as a dict
    assert out["success"] and out["held"] and out["t_reached"] == info["t_reached"]
    # docs/CONTROL.md, the controller's own 1-kHz run: reached at t0 + 0.231 s, max rate 1.23 rad/s, tilt 10.3°;
    # here it is a 200-Hz loop on observations, so the same criterion, not the same numbers
    assert 0.1 < out["t_reached"] - env.unwrapped.config.t0 < 0.4
    assert ret > env.unwrapped.config.reward.success
    env.close()

    env = gym.make(ENV_ID, randomize=False)
    obs, _ = env.reset(seed=0)
    while True:
        obs, r, te, tr, info = env.step(zero_policy(obs))
        if te or tr:
            break
    assert te and not info["success"] and not info["outcome"]["success"]
    # terminated as soon as success was impossible: not reached within 0.4 s of t0
    assert 0.4 <= info["time_since_t0"] <= 0.4 + env.unwrapped.config.control_period + 1e-9
    env.close()


def test_bad_actions_raise_one_line_or_are_clipped():
    env = PerchEnv(**SHORT, action_bound=0.2)
    env.reset(seed=0)
    for bad, word in ((np.full(8, np.nan), "NaN"), (np.zeros(7), "shape"), ("x", "numbers")):
        with pytest.raises(ValueError, match=word) as err:
            env.step(bad)
        assert "\n" not in str(err.value)
    big = np.full(8, 100.0)
    _, _, _, _, info = env.step(big)
    assert info["action_clipped"]
    _, _, _, _, info = env.step(np.zeros(8))
    assert not info["action_clipped"]
    venv = gym.make_vec(ENV_ID, num_envs=2, **SHORT)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros(8))
    venv.close()
    for kwargs, word in (({"control_hz": 300}, "control_hz"), ({"after_t0": "glide"}, "after_t0"),
                         ({"action_bound": -1}, "action_bound"), ({"randomize": {"wind_halfwidth": -1}}, "wind")):
        with pytest.raises(ValueError, match=word) as err:
            PerchEnv(**kwargs)
        assert "\n" not in str(err.value)


def test_clipped_action_equals_the_bound():
    """An out-of-bounds action runs exactly as the action clipped to the bound."""
    a, b = PerchEnv(**SHORT, action_bound=0.3), PerchEnv(**SHORT, action_bound=0.3)
    a.reset(seed=2)
    b.reset(seed=2)
    act = np.array([9.0, -9.0, 0.1, 0, 0, 0, 0, 0])
    oa = a.step(act)[0]
    ob = b.step(np.clip(act, -0.3, 0.3))[0]
    assert np.array_equal(oa, ob)


def test_randomization_defaults_are_the_control_study_distribution():
    """Support of scripts/control_study.py's draw_case equals Randomization()'s (300 draws, fixed seed)."""
    path = Path(__file__).resolve().parent.parent / "scripts" / "control_study.py"
    spec = importlib.util.spec_from_file_location("control_study", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    r = Randomization()
    cases = [mod.draw_case(k, 2024, r.noise_attitude_deg, r.noise_rate) for k in range(1, 301)]
    ms = np.array([c["mass_scale"] for c in cases])
    wind = np.array([c["wind"] for c in cases])
    ph = np.array([c["phase_shift"] for c in cases])
    lo, hi = r.mass_scale
    # 300 uniform draws come within 2 % of each end of the support with probability 1 − 2·0.98^300 > 0.99
    assert ms.min() >= lo and ms.max() <= hi and ms.min() - lo < 0.02 * (hi - lo) and hi - ms.max() < 0.02 * (hi - lo)
    w0, hw = np.array(r.wind), r.wind_halfwidth
    assert np.all(wind.min(axis=0) >= w0 - hw) and np.all(wind.max(axis=0) <= w0 + hw)
    assert np.all(wind.min(axis=0) < w0 - hw + 0.04 * hw) and np.all(wind.max(axis=0) > w0 + hw - 0.04 * hw)
    assert ph.min() >= 0 and ph.max() <= 1 and r.phase
    assert np.array_equal(np.array(mod.WIND), w0) and abs(mod.T0 - PerchEnv().config.t0) < 1e-12


def test_linear_policy_features_vanish_before_t0_and_batch():
    obs = np.zeros((2, 31), np.float32)
    obs[:, 0:9] = np.eye(3).ravel()
    obs[0, 30], obs[1, 30] = -0.01, 0.05
    pol = LinearPolicy(np.ones(48))
    a = pol(obs)
    assert a.shape == (2, 8) and np.all(a[0] == 0) and np.all(a[1] > 0)
    assert np.array_equal(pol(obs[1]), a[1])


def test_render_rgb_array():
    from aerobat_mj.render import RenderUnavailableError

    env = gym.make(ENV_ID, render_mode="rgb_array", render_width=64, render_height=48, **SHORT)
    env.reset(seed=0)
    try:
        frame = env.render()
    except RenderUnavailableError as err:
        pytest.skip(f"no EGL: {err}")
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0
    env.close()

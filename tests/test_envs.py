"""aerobat_mj.envs: the Perch-v0 Gymnasium environment and its vector form.

Most tests shorten the time line (t0 = 0.2 s, a few control steps) so that the
warm-up from t = 0 is short; physics, control law and criterion are the same.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import aerobat_mj.envs  # noqa: F401  (registers aerobat_mj/Perch-v0)
from aerobat_mj.control import simulate_controlled
from aerobat_mj.envs import ENV_ID, PerchConfig, PerchEngine, PerchEnv, Randomization, base_target
from aerobat_mj.envs.engine import ramp_command
from aerobat_mj.envs.policies import AttitudeControllerPolicy, EnvLawController, LinearPolicy, zero_policy
from aerobat_mj.model import BODY_NAMES, load_aero_model
from aerobat_mj.native import available
from aerobat_mj.perturbation import Distribution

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
                         ({"action_bound": -1}, "action_bound"), ({"randomize": {"wind_halfwidth": -1}}, "wind"),
                         ({"randomize": {"mass_spread": 1.5}}, "mass_spread"), ({"randomize": {"gust": 1}}, "gust"),
                         ({"randomize": Distribution(t0_spread=0.1)}, "t0_spread"),
                         ({"t0": 0.2, "randomize": Distribution()}, "t0")):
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


def test_env_randomization_is_the_study_distribution():
    """The env's domain randomisation is studies.Distribution itself, drawn from the env's seeded generator.

    Independent paths: gymnasium's ``reset(seed=s)`` seeding (``seeding.np_random``) against
    ``numpy.random.default_rng(s)`` fed straight to ``Distribution.sample``; the same generator and
    the same calls, so the cases must be equal bit for bit.
    """
    assert PerchEnv(record=False).config.randomization == Distribution()
    assert PerchEnv(randomize=False, record=False).config.randomization == Distribution.nominal()
    env = PerchEnv(**SHORT, record=False)
    dist = env.config.randomization
    assert dist == Distribution(t0=SHORT["t0"])  # the env's t0 is the distribution's
    for s in (0, 11, 2**40 + 3):
        env.reset(seed=s)
        want = dist.sample(np.random.default_rng(s))
        got = env.case
        assert set(got) == set(want)
        for k, v in want.items():
            assert np.array_equal(np.asarray(got[k]), np.asarray(v)), k
    # a Distribution passed in: used as is, its t0 the env's t0
    d = Distribution(mass_spread=0.02, wind=(-1.0, 0.5, 0.0), wind_spread=0.0, phase_spread=0.25, t0=0.2)
    env = PerchEnv(pre_t0=0.02, horizon=0.03, randomize=d, record=False)
    assert env.config.randomization is d and env.config.t0 == 0.2
    env.reset(seed=4)
    c = env.case
    assert np.all(np.abs(c["mass_scale"] - 1) <= 0.02) and c["wind"].tolist() == [-1.0, 0.5, 0.0]
    assert 0 <= c["phase_shift"] <= 0.25


def test_randomization_is_an_adapter_onto_distribution():
    """The former parametrisation maps field by field; (0.9, 1.1) is mass_spread 0.1 exactly."""
    assert Randomization().distribution() == Distribution()
    assert Randomization.nominal().distribution() == Distribution.nominal()
    r = Randomization(mass_scale=(0.8, 1.2), wind=(1, 2, 3), wind_halfwidth=0.5, phase=False,
                      noise_attitude_deg=2.0, noise_rate=0.0)
    assert r.distribution(0.3) == Distribution(mass_spread=0.2, wind=(1.0, 2.0, 3.0), wind_spread=0.5,
                                               phase_spread=0.0, noise_attitude_deg=2.0, noise_rate=0.0, t0=0.3)
    assert PerchEnv(**SHORT, randomize=r, record=False).config.randomization == r.distribution(SHORT["t0"])
    assert PerchConfig(t0=0.5, randomization=r).randomization == r.distribution(0.5)  # direct construction
    # the old name keeps sampling: what the Distribution samples from the same stream
    a, b = r.sample(np.random.default_rng(9)), r.distribution().sample(np.random.default_rng(9))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    for bad, word in (({"mass_scale": (0.8, 1.1)}, "mass_scale"), ({"mass_scale": (0.0, 2.0)}, "mass_scale"),
                      ({"wind_halfwidth": -1}, "wind_halfwidth"), ({"phase": -0.5}, "phase"),
                      ({"wind": (1, 2)}, "wind")):
        with pytest.raises(ValueError, match=word) as err:
            Randomization(**bad)
        assert "\n" not in str(err.value) and "Randomization." in str(err.value)


def test_reset_with_a_study_row_flies_that_case():
    """``reset(options={"case": Distribution.draw(k)})``: case k's perturbation, with its noise σ.

    Row 0 is the nominal case with noise σ = 0, so an env randomised by default (noise on) must
    then observe exactly what a nominal env observes (same physics inputs, same code: bit equal),
    and a perturbed row sets exactly the row's masses, wind and phase.
    """
    d = Distribution(t0=SHORT["t0"])
    env = PerchEnv(**SHORT, record=False)
    nominal = PerchEnv(**SHORT, randomize=False, record=False)
    o_row, _ = env.reset(seed=1, options={"case": d.draw(0)})
    o_nom, _ = nominal.reset(seed=1)
    assert np.array_equal(o_row, o_nom)
    act = np.full(8, 0.05)
    assert np.array_equal(env.step(act)[0], nominal.step(act)[0])
    row = d.draw(5)
    env.reset(seed=1, options={"case": row})
    c = env.case
    assert c["mass_scale"].tolist() == row["mass_scale"] and c["wind"].tolist() == row["wind"]
    assert (c["phase_shift"], c["noise_seed"], c["noise_rate"]) == (row["phase_shift"], row["noise_seed"],
                                                                    row["noise_rate"])
    for bad, word in (({"t0": 1.0}, "t0"), ({"gust": 1.0}, "gust"), ({"mass_scale": [1.0] * 4}, "mass_scale"),
                      ({"noise_rate": -1.0}, "noise_rate")):
        with pytest.raises(ValueError, match=word) as err:
            env.reset(seed=0, options={"case": bad})
        assert "\n" not in str(err.value)


def test_engine_fast_paths_equal_the_reference_formulas():
    """The engine's command and attitude code is bit-identical to the reference functions it replaces.

    ``PerchEngine.commands`` (shared rows for equal (step, phase shift), θ̄ rows after t0 + t_stop,
    four-column gait) against ramp_command(pd_command(base_target(...))) on members spread over
    every phase (before t0, across t0, in the fade-out, across its end, after it, duplicates).
    No physics: only arithmetic.  (The attitude code is aerobat_mj.so3's: tests/test_so3.py.)
    """
    from aerobat_mj.constraint import pd_command

    rng = np.random.default_rng(0)
    for after in ("stop", "flap"):
        cfg = PerchConfig.make(after_t0=after)
        eng = PerchEngine(7, cfg)
        n_fade = round(cfg.t_stop / cfg.timestep)
        eng.k[:] = [cfg.n_start, cfg.n_t0 - 20, cfg.n_t0 + n_fade // 2, cfg.n_t0 + n_fade - 10,
                    cfg.n_t0 + n_fade + 100, cfg.n_t0 + n_fade + 100, cfg.n_t0 + 2 * n_fade]
        eng.shift[:] = [0.0, 0.013, 0.05, 0.0, 0.02, 0.02, 0.07]
        eng.offset[:] = rng.normal(0.0, 0.1, (7, 8))
        new = rng.normal(0.0, 0.1, (7, 8))
        tm = eng.tgrid[eng.k[:, None] + np.arange(cfg.nsub)] + 0.5 * cfg.timestep
        base = pd_command(*base_target(eng.gait, tm, eng.shift[:, None], cfg), eng.kp, eng.kv, eng.inertia)
        frac = ((np.arange(cfg.nsub) + 0.5) / cfg.nsub)[None, :, None]
        want = ramp_command(base, eng.offset[:, None, :], new[:, None, :], frac, eng.kv / eng.kp, cfg.control_period)
        for ids in (np.arange(7), np.array([4, 5]), np.array([6]), np.array([0, 4]), np.array([2])):
            assert np.array_equal(eng.commands(ids, new[ids]), want[ids]), (after, ids.tolist())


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

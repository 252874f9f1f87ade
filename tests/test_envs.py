"""aerobat_mj.envs: the Perch-v0 Gymnasium environment and its vector form.

Most tests shorten the time line (t0 = 0.2 s, a few control steps) so that the
warm-up from t = 0 is short; physics, control law and criterion are the same.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import aerobat_mj.envs  # noqa: F401  (registers aerobat_mj/Perch-v0)
from aerobat_mj.control import simulate_controlled
from aerobat_mj.envs import (
    ENV_ID,
    OBS_DIM,
    OBS_LAYOUT,
    PerchConfig,
    PerchEngine,
    PerchEnv,
    Randomization,
    RewardWeights,
    base_target,
    reward,
)
from aerobat_mj.envs.engine import ramp_command
from aerobat_mj.envs.observation import ENTRIES
from aerobat_mj.envs.policies import AttitudeControllerPolicy, EnvLawController, LinearPolicy, zero_policy
from aerobat_mj.gait import JOINT_ORDER
from aerobat_mj.model import BODY_NAMES, load_aero_model
from aerobat_mj.native import available
from aerobat_mj.perturbation import Distribution

pytestmark = pytest.mark.skipif(not available(), reason="the native aero plugin is not built")

SHORT = {"t0": 0.2, "pre_t0": 0.02, "horizon": 0.03}
EPS = float(np.finfo(float).eps)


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
    # the policy acted: the commanded target left the env's base target by radians (a policy without effect
    # gives exactly 0 there: target = base + 0), and the hinges followed it, far beyond the servos' own
    # tracking error of the base target (0.06 rad on this case with the zero policy)
    base = base_target(ctl.gait, tr_sc.time[k0:], ctl.shift, cfg)[0]
    assert np.abs(tr_sc.target[k0:] - base).max() > 1.0
    assert np.abs(tr_sc.joints[k0:] - base).max() > 1.0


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


# --------------------------------------------------------------------------
# the observation, entry by entry, and the reward, term by term
# --------------------------------------------------------------------------

F32 = float(np.finfo(np.float32).eps)


def _quat2mat(q):
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q / np.linalg.norm(q))
    return R.reshape(3, 3)


def test_observation_layout_is_the_entries_in_order():
    """OBS_LAYOUT: contiguous slices covering 0 … OBS_DIM − 1, one per entry, in the table's order; the
    observation space bounds exactly the bounded entries (attitude, sin/cos) to ±1."""
    assert [e.name for e in ENTRIES] == list(OBS_LAYOUT)
    ends = [0] + [sl.stop for sl in OBS_LAYOUT.values()]
    assert [sl.start for sl in OBS_LAYOUT.values()] == ends[:-1] and ends[-1] == OBS_DIM == 31
    assert [sl.stop - sl.start for sl in OBS_LAYOUT.values()] == [e.size for e in ENTRIES]
    space = PerchEnv(**SHORT, record=False).observation_space
    bounded = np.zeros(OBS_DIM, bool)
    bounded[OBS_LAYOUT["attitude"]] = bounded[OBS_LAYOUT["phase_sin_cos"]] = True
    assert np.all(space.high[bounded] == 1) and np.all(space.low[bounded] == -1)
    assert np.all(np.isinf(space.high[~bounded]))


def test_every_observation_entry_is_the_state_it_names():
    """Each OBS_LAYOUT slice against the state, computed independently of the env's code.

    Noise off (nominal env).  The references: the attitude R(t0)ᵀ·R(t) from MuJoCo's ``mju_quat2Mat``
    of the recorded quaternions, R(t0) at the first recorded sample with time ≥ t0 (the identity
    before); ω_B = qvel[3:6]; the hinges at their qpos/dof addresses looked up by name in paper order;
    the phase from 2π·f·(t + phase shift) with f from Table I; t − t0 from the env's clock.  Error
    model: the observation is float32 of a float64 value, and the float64 references differ from the
    env's by ≤ 10 roundings of unit-scale numbers (the attitude, sin/cos; the phase argument,
    2π·10·t ≈ 90 rad, by ≤ 4 roundings of 90), far below one float32 rounding: |obs − ref| ≤
    eps32·|ref| + 1e-13 (for the phase 1e-13 + 90·4·eps64 < 1e-12).
    """
    from aerobat_mj.params import PAPER

    env = PerchEnv(**SHORT, randomize=False)
    model = env.engine.model
    qadr = [model.jnt_qposadr[model.joint(n).id] for n in JOINT_ORDER]
    dadr = [model.jnt_dofadr[model.joint(n).id] for n in JOINT_ORDER]
    obs, _ = env.reset(seed=0, options={"case": {"phase_shift": 0.3}})
    shift = 0.3 / PAPER.flap_frequency_hz
    rng = np.random.default_rng(4)
    seen_after_t0 = 0
    for _ in range(env.config.n_steps):
        traj = env.trajectory()
        t, qpos, qvel = env.time, traj.qpos[-1], traj.qvel[-1]
        after = traj.time >= env.config.t0
        R0 = _quat2mat(traj.qpos[np.argmax(after), 3:7]) if after.any() else None
        rel = np.eye(3) if R0 is None else R0.T @ _quat2mat(qpos[3:7])
        phi = 2 * np.pi * PAPER.flap_frequency_hz * (t + shift)
        want = {"attitude": rel.ravel(), "body_rate": qvel[3:6], "joints": qpos[qadr], "joint_rates": qvel[dadr],
                "phase_sin_cos": np.array([np.sin(phi), np.cos(phi)]), "time_since_t0": np.array([t - env.config.t0])}
        assert set(want) == set(OBS_LAYOUT)
        for name, ref in want.items():
            got = obs[OBS_LAYOUT[name]].astype(float)
            assert np.all(np.abs(got - ref) <= F32 * np.abs(ref) + 1e-12), (name, t, got - ref)
        seen_after_t0 += R0 is not None
        obs, _, te, tr, _ = env.step(rng.uniform(-0.2, 0.2, 8))
        if te or tr:
            break
    assert seen_after_t0 >= 3  # the relative attitude was checked after t0, not only the identity before


def test_reward_terms_on_constructed_situations():
    """Each term of aerobat_mj.envs.reward on situations whose value is known in closed form."""
    w = RewardWeights(progress=2.0, rate=0.5, tilt=3.0, success=7.0, fail=4.0, diverge=9.0)
    # progress: the potential u = (1 − R_rel[2, 2])/2 is 0 upright, 1/2 on the side, 1 inverted
    assert reward.inversion(np.array([1.0, 0.0, -1.0])).tolist() == [0.0, 0.5, 1.0]
    assert reward.progress(np.array([1.0, 0.25]), np.array([0.0, 0.75]), w).tolist() == [2.0, -1.0]
    # hold penalty: at the criterion's limits (2 rad/s, 15 deg) a control period costs T·(w.rate + w.tilt);
    # half the rate and twice the tilt: T·(w.rate/4 + 4·w.tilt); nothing before the band is reached
    T = 0.005
    pen = reward.hold_penalty(np.array([True, True, False]), np.array([2.0, 1.0, 2.0]), np.array([15.0, 30.0, 15.0]),
                              T, w)
    assert pen == pytest.approx([T * 3.5, T * (0.125 + 12.0), 0.0], rel=4 * EPS)
    assert pen[2] == 0.0
    assert reward.success_bonus(np.array([True, False]), w).tolist() == [7.0, 0.0]
    # fail: only when it ends the episode and the run did not diverge (that is the diverge term's)
    failed, div = np.array([True, True, False]), np.array([False, True, False])
    assert reward.fail_penalty(failed, div, True, w).tolist() == [4.0, 0.0, 0.0]
    assert reward.fail_penalty(failed, div, False, w).tolist() == [0.0, 0.0, 0.0]
    assert reward.diverge_penalty(div, w).tolist() == [0.0, 9.0, 0.0]
    # the sum, in order; a NaN (a diverged state's attitude) counts as −w.diverge
    r = reward.step_reward(np.array([1.0, np.nan]), np.array([0.5, 0.0]), np.array([False, False]),
                           np.zeros(2), np.zeros(2), np.array([True, False]), np.array([False, True]),
                           np.array([False, True]), T, w, True)
    assert r.tolist() == [2.0 * 0.5 + 7.0, -9.0]


def test_engine_feeds_each_reward_term_its_quantity():
    """PerchEngine's reward from a constructed state: R0 = I, the torso rolled π − 0.1 rad about x (tilt
    0.1 rad from inverted, u = (1 + cos 0.1)/2), ω_B = (1.2, −0.5, 0.3) rad/s, the band reached, u_prev =
    0.3: reward = w.progress·(u − 0.3) − T·(w.rate·(|ω|/2)² + w.tilt·(5.73°/15°)²), computed here from
    the definitions (≤ 20 roundings of numbers ≤ 1: 20 eps)."""
    env = PerchEnv(**SHORT, randomize=False)
    env.reset(seed=0)
    eng, cfg, w = env.engine, env.config, env.config.reward
    ids = np.array([0])
    a = np.pi - 0.1
    R = np.array([[[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]]])
    eng.tracker.R0[0], eng.tracker.has_R0[0] = np.eye(3), True
    eng.qvel[0, 3:6] = [1.2, -0.5, 0.3]
    eng.u_prev[0] = 0.3
    out = {"reached": np.array([True]), "success": np.array([False]), "failed": np.array([False])}
    got = eng._reward(ids, R, out, np.array([False]))[0]
    u = (1.0 - np.cos(a)) / 2.0
    rate2 = 1.2 ** 2 + 0.5 ** 2 + 0.3 ** 2
    want = w.progress * (u - 0.3) - cfg.control_period * (w.rate * rate2 / 4.0 + w.tilt * (np.rad2deg(0.1) / 15.0) ** 2)
    assert got == pytest.approx(want, abs=20 * EPS)
    assert eng.u_prev[0] == u
    # diverged: no hold penalty, the diverge penalty instead
    eng.u_prev[0] = 0.3
    got = eng._reward(ids, R, out, np.array([True]))[0]
    assert got == pytest.approx(w.progress * (u - 0.3) - w.diverge, abs=20 * EPS)


def test_progress_rewards_sum_to_the_final_inversion():
    """Without success, failure penalty or hold (zero policy: the flip is never reached; no termination on
    failure), the return is Σ w.progress·(u_k − u_{k−1}) = u at the end, u from the recorded episode's
    R(t0)ᵀ·R(t_end) (MuJoCo's quat2Mat).  Error model: a telescoping sum of n ≤ 300 terms of size ≤ 1,
    each rounded, plus the references' 10 roundings: (n + 10)·eps."""
    env = PerchEnv(t0=0.2, pre_t0=0.02, horizon=0.5, randomize=False, terminate_on_failure=False)
    obs, _ = env.reset(seed=0)
    total, n = 0.0, 0
    while True:
        obs, r, te, tr, info = env.step(zero_policy(obs))
        total, n = total + r, n + 1
        if te or tr:
            break
    assert tr and not info["reached"]
    traj = env.trajectory()
    i0 = int(np.searchsorted(traj.time, env.config.t0))
    rel = _quat2mat(traj.qpos[i0, 3:7]).T @ _quat2mat(traj.qpos[-1, 3:7])
    u_end = (1.0 - rel[2, 2]) / 2.0
    assert u_end > 0.05  # the torso did turn: the test is not 0 = 0
    assert abs(total - env.config.reward.progress * u_end) <= (n + 10) * EPS


def test_env_members_fly_the_perturbed_model():
    """The env writes each member's case into its batch: the members' body masses and inertias are those of
    ``perturbation.perturbed_model`` (the study's model of the case), checked against an independent
    scaling by body name."""
    venv = gym.make_vec(ENV_ID, num_envs=3, **SHORT)
    venv.reset(seed=2)
    eng = venv.unwrapped.engine
    base = load_aero_model()
    for i in range(3):
        case = eng.case[i]
        for name, s in zip(BODY_NAMES, case["mass_scale"], strict=True):
            b = base.body(name).id
            assert eng.member_fields["body_mass"][i, b] == base.body_mass[b] * s
            assert np.array_equal(eng.member_fields["body_inertia"][i, b], base.body_inertia[b] * s)
    venv.close()

"""aerobat_mj.envs: the Perch-v0 Gymnasium environment and its vector form.

Most tests shorten the time line (t0 = 0.2 s, a few control steps) so that the
warm-up from t = 0 is short; physics, control law and criterion are the same.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from _scripts import load_script
from _states import roundoff
from gymnasium.utils.env_checker import check_env

import aerobat_mj.envs  # noqa: F401  (registers aerobat_mj/Perch-v0)
from aerobat_mj.constraint import gait_state
from aerobat_mj.control import simulate_controlled
from aerobat_mj.envs import (
    DEFAULT_ACTION_SCALE,
    ENV_ID,
    MAX_EPISODE_STEPS,
    OBS_DIM,
    OBS_LAYOUT,
    PerchConfig,
    PerchEngine,
    PerchEnv,
    PerchVectorEnv,
    Randomization,
    RewardWeights,
    base_target,
    reward,
)
from aerobat_mj.envs.engine import (
    env_model,
    initial_states,
    member_model,
    nominal_gains,
    reference_commands,
    time_grid,
    warm_up,
)
from aerobat_mj.envs.env import check_action
from aerobat_mj.envs.guide import GuidedStarts
from aerobat_mj.envs.observation import ENTRIES
from aerobat_mj.envs.policies import AttitudeControllerPolicy, EnvLawController, LinearPolicy, zero_policy
from aerobat_mj.gait import JOINT_ORDER, FlappingGait, PhaseShiftedGait
from aerobat_mj.model import BODY_NAMES, AerobatIndex, gait_instance, load_aero_model
from aerobat_mj.native import available, layout
from aerobat_mj.perturbation import Distribution
from aerobat_mj.so3 import quat_to_mat

pytestmark = pytest.mark.skipif(not available(), reason="the native aero plugin is not built")

SHORT = {"t0": 0.2, "pre_t0": 0.02, "horizon": 0.03}
EPS = float(np.finfo(float).eps)


def test_registered_and_check_env_passes():
    """The spec carries the default episode's length; actions in [−1, 1]; a finite observation space."""
    assert gym.spec(ENV_ID).max_episode_steps == MAX_EPISODE_STEPS == PerchConfig().n_steps == 300
    env = gym.make(ENV_ID, max_episode_steps=PerchConfig.make(**SHORT).n_steps, **SHORT)
    assert isinstance(env.unwrapped, PerchEnv)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert np.all(np.isfinite(env.observation_space.low)) and np.all(np.isfinite(env.observation_space.high))
    assert env.action_space.shape == (8,) and np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    assert info["time_since_t0"] == pytest.approx(-0.02, abs=1e-9)
    env.close()
    # other timing: gymnasium.make's TimeLimit given the env's own length truncates where the env does
    env = gym.make(ENV_ID, control_hz=1000, t0=0.2, pre_t0=0.02, horizon=0.005, randomize=False,
                   max_episode_steps=PerchConfig.make(control_hz=1000, t0=0.2, pre_t0=0.02, horizon=0.005).n_steps)
    env.reset(seed=0)
    trunc = [env.step(np.zeros(8))[3] for _ in range(25)]
    assert trunc == [False] * 24 + [True]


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


@pytest.mark.parametrize("bank", [0, 3])
def test_vector_env_equals_single_envs_through_autoresets(bank):
    """Member i of make_vec(...).reset(seed=s) is PerchEnv.reset(seed=s+i), autoresets (NEXT_STEP) included,
    with fresh warm-ups and with a bank of warm starts.  Bit for bit: each member is its own MjData in the
    rollout (the same model, state and steps as the single env's), and the numpy around it is row-wise."""
    n, seed, steps = 3, 5, 9       # 4 control steps an episode: two autoresets per member
    kw = {**SHORT, "horizon": 0.01, "warm_starts": bank}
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
    if bank:
        assert all("warm_start" in e.case for e in singles)
    venv.close()


def test_same_step_autoreset_keeps_the_final_observation():
    """AutoresetMode.SAME_STEP: an ending member's last observation and info are final_obs/final_info, the
    returned observation is its next episode's first (what a fresh single env of the next seed state gives)."""
    kw = {**SHORT, "horizon": 0.01}
    v = PerchVectorEnv(2, autoreset_mode="SameStep", **kw)
    ref = PerchVectorEnv(2, **kw)                            # NEXT_STEP: the same episodes, one step later
    o, _ = v.reset(seed=4)
    ro, _ = ref.reset(seed=4)
    assert np.array_equal(o, ro)
    act = np.full((2, 8), 0.05)
    ended = 0
    for _ in range(8):
        o, r, te, tr, info = v.step(act)
        ro, rr, rte, rtr, rinfo = ref.step(act)
        assert np.array_equal(r, rr) and np.array_equal(te, rte) and np.array_equal(tr, rtr)
        done = te | tr
        if done.any():
            ended += 1
            assert np.array_equal(info["final_obs"][done], ro[done]) and np.array_equal(info["_final_obs"], done)
            assert np.array_equal(info["final_info"]["is_success"][done], rinfo["success"][done])
            nxt = ref.step(act)[0]                           # NEXT_STEP resets now: its first observation
            assert np.array_equal(o[done], nxt[done])
            break
    assert ended
    v.close()
    ref.close()


# Error model of the env's physics (the gait plugin's servo law with the command shaping, one rollout
# call a control step) against simulate_controlled on the bundled servos (the former engine's physics
# path, with EnvLawController's numpy commands): the same physics with differently ordered round-offs,
# as tests/test_engine.py's native PD against the reference loop (the servo damping as joint damping
# instead of the actuator's bias, the ramp's fraction from times instead of (j + ½)/nsub).  Each step
# adds at most PD_STEP_OPS roundings of each quantity's magnitude, accumulated linearly over the
# steps (the servo-damped hinges and a 0.12-s manoeuvre do not amplify it: measured 9e-15 m in qpos
# and 8e-12 rad/s in qvel over 3200 steps, against the bounds 3e-11 and 9e-10).  The attitude
# controller's feedback sees the two states, so its actions differ by its gains times that, which
# the same bound covers.  A wrong gain, a ramp one step late or a missing fade is off by >= 1e-4.
PD_STEP_OPS = 16


def test_env_episode_equals_simulate_controlled_with_the_same_law():
    """One env episode against simulate_controlled driven by the same policy on the former physics path
    (the bundled servos and numpy commands), to round-off (the error model above), on a perturbed case
    (masses, wind, phase; noise off since the law controller sees the true state)."""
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
    steps = k0 + n
    assert np.abs(tr_sc.qpos[k0:] - tr_env.qpos).max() <= roundoff(steps * PD_STEP_OPS, np.abs(tr_env.qpos).max())
    assert np.abs(tr_sc.qvel[k0:] - tr_env.qvel).max() <= roundoff(steps * PD_STEP_OPS, np.abs(tr_env.qvel).max())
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
    w = env.unwrapped.config.reward
    assert ret > w.success + w.reach  # plus the kept hold's reward less its cost, and the shaping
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
    env = PerchEnv(**SHORT, action_scale=0.2)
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
                         ({"action_scale": -1}, "action_scale"), ({"action_scale": [1, 2]}, "action_scale"),
                         ({"warm_starts": -1}, "warm_starts"), ({"reward": {"spin_rate": 0.0}}, "spin_rate"),
                         ({"randomize": {"wind_halfwidth": -1}}, "wind"),
                         ({"randomize": {"mass_spread": 1.5}}, "mass_spread"), ({"randomize": {"gust": 1}}, "gust"),
                         ({"randomize": Distribution(t0_spread=0.1)}, "t0_spread"),
                         ({"t0": 0.2, "randomize": Distribution()}, "t0")):
        with pytest.raises(ValueError, match=word) as err:
            PerchEnv(**kwargs)
        assert "\n" not in str(err.value)


def test_clipped_action_equals_the_bound_and_scales_per_joint():
    """An out-of-bounds action runs exactly as the action clipped to [−1, 1]; the offset is a·action_scale, per
    joint: a scale of 4 numbers is both wings', and action a with scale s is action a·s/s' with scale s'."""
    a, b = PerchEnv(**SHORT, action_scale=0.3), PerchEnv(**SHORT, action_scale=0.3)
    a.reset(seed=2)
    b.reset(seed=2)
    act = np.array([9.0, -9.0, 0.1, 0, 0, 0, 0, 0])
    oa = a.step(act)[0]
    ob = b.step(np.clip(act, -1, 1))[0]
    assert np.array_equal(oa, ob)
    assert PerchConfig.make(action_scale=(1, 2, 3, 4)).action_scale == (1.0, 2.0, 3.0, 4.0) * 2
    assert PerchConfig.make().action_scale == DEFAULT_ACTION_SCALE
    c, d = PerchEnv(**SHORT, action_scale=0.5), PerchEnv(**SHORT, action_scale=0.25)
    c.reset(seed=2)
    d.reset(seed=2)
    assert np.array_equal(c.step(np.full(8, 0.25))[0], d.step(np.full(8, 0.5))[0])  # 0.125 rad both (exact)


def test_check_action_fast_path_is_the_clip():
    """One action within the bounds takes check_action's Python-float path: the numbers np.clip returns (a
    new array), not flagged; at or beyond a bound (and for batches) the clip itself."""
    rng = np.random.default_rng(0)
    for a in [rng.uniform(-1, 1, 8), np.array([1.0, -1.0, -0.0, 0, 0, 0, 0, 0]), rng.uniform(-3, 3, 8),
              np.array([1.0 + 1e-16, 0, 0, 0, 0, 0, 0, 2e-300]), np.array([0.5, 1.5, 0, 0, 0, 0, 0, 0]),
              np.array([0.5, -1.0 - 2e-16, 0, 0, 0, 0, 0, 0])]:
        got, flag = check_action(a, 1.0, (8,))
        assert np.array_equal(got, np.clip(a, -1.0, 1.0)) and got is not a
        assert np.signbit(got).tolist() == np.signbit(np.clip(a, -1.0, 1.0)).tolist()
        assert flag.tolist() == [bool((np.abs(a) > 1.0).any())]
    b = rng.uniform(-1.5, 1.5, (3, 8))
    got, flag = check_action(b, 1.0, (3, 8))
    assert np.array_equal(got, np.clip(b, -1, 1)) and flag.tolist() == (np.abs(b) > 1).any(axis=1).tolist()


def test_observation_fast_paths_give_the_same_bits():
    """observation's shortcuts: the relative attitude without np.where when every row (or none) has R0,
    and ``finite_state`` skipping the finite check: bit for bit the general path, with every, no and some
    rows having R0."""
    from aerobat_mj.envs import observation as obs_mod

    rng = np.random.default_rng(4)
    n = 5
    R0 = np.stack([_random_rotation(rng) for _ in range(n)])
    R = np.stack([_random_rotation(rng) for _ in range(n)])
    for has in (np.ones(n, bool), np.zeros(n, bool), np.array([True, False, True, True, False])):
        want = np.where(has[:, None, None], (R0[:, :, :, None] * R[:, :, None, :]).sum(axis=1), np.eye(3))
        got = obs_mod._relative_or_identity(R0, has, R)
        assert np.array_equal(got, want) and got.flags.writeable and not np.shares_memory(got, R0)
    env = PerchEnv(**SHORT)
    env.reset(seed=3)
    eng = env.engine
    args = (eng.qpos, eng.qvel, R0[:1], np.array([True]), eng.time(np.array([0])), eng.shift, eng.cfg, eng.gait,
            eng.ix)
    a = obs_mod.observation(*args, [np.random.default_rng(1)], eng.noise_sigma, finite_state=True)
    b = obs_mod.observation(*args, [np.random.default_rng(1)], eng.noise_sigma)
    assert np.array_equal(a, b)
    env.close()


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return quat_to_mat(q / np.linalg.norm(q))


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


def test_servo_law_command_shaping_equals_its_numpy_reference():
    """The gait plugin's servo law with the env's command shaping (the base target's fade-out and the
    action's ramp with its rate as feed-forward, in plugin state) against the numpy reference of the same
    formulas (:func:`aerobat_mj.envs.engine.reference_commands`): the torque kp·(u − θ) at every physics
    step of control periods before t0, across t0, in the fade, across its end and after it.

    Error model: the same operations in the same order on the same numbers, except cos and sin (libm in
    C, numpy here), each within 1 ulp of the true value, so |Δu| ≤ 2·eps·(|A| + (kv/kp)·|A|ω + (I/kp)·|A|ω²)·3
    (the fade multiplies by at most 1 + 2|s'| T + |s''| T² < 3 at these steps' T; measured 0 here: the two
    cos/sin agree on these arguments), times kp.  A command one step late, a wrong fade or ramp fraction
    differs by >= 1e-3 rad."""
    cfg = PerchConfig.make()
    m = env_model()
    d = mujoco.MjData(m)
    ix = AerobatIndex(m)
    kp, kv, inertia = nominal_gains()
    g = int(m.plugin_stateadr[gait_instance(m)])
    tg = time_grid(cfg.timestep, cfg.n_start + cfg.n_steps * cfg.nsub + 1)
    rng = np.random.default_rng(0)
    n_fade = round(cfg.t_stop / cfg.timestep)
    ks = np.array([cfg.n_start, cfg.n_t0 - 20, cfg.n_t0 + n_fade // 2, cfg.n_t0 + n_fade - 10, cfg.n_t0 + n_fade + 100])
    shift = rng.uniform(0.0, 0.1, len(ks))
    prev, new = rng.normal(0.0, 1.0, (len(ks), 8)), rng.normal(0.0, 1.0, (len(ks), 8))
    ref = reference_commands(cfg, ks, shift, prev, new, tg)
    gait = FlappingGait.paper()
    A = np.concatenate([gait.amplitude, gait.amplitude])
    tol = kp * 2 * EPS * 3 * (A + kv / kp * A * gait.omega + inertia / kp * A * gait.omega ** 2)
    off = layout.OFFSET
    for r, k in enumerate(ks):
        for j in range(0, cfg.nsub, 7):
            mujoco.mj_resetData(m, d)
            s = d.plugin_state[g:]
            s[:layout.GAIT_SIZE] = gait_state(PhaseShiftedGait(gait, shift[r]))
            s[off["fade_t0"]], s[off["fade_T"]] = cfg.t0, cfg.t_stop
            s[off["offset_prev"]:off["offset_prev"] + 8], s[off["offset_next"]:off["offset_next"] + 8] = prev[r], new[r]
            s[off["ramp_t"]], s[off["ramp_T"]] = tg[k], cfg.control_period
            d.time = tg[k + j]
            th = rng.uniform(-1.5, 1.5, 8)
            ix.set_joints(d.qpos, th)
            mujoco.mj_forward(m, d)
            want = kp * ref[r, j] + (-kp) * th
            assert np.all(np.abs(d.actuator_force - want) <= tol), (k, j)
    # the ramp's fraction and rate: at a period's middle step the offset is (prev + new)/2 plus (kv/kp)(new − prev)/T
    mid = reference_commands(cfg, ks[:1], shift[:1], prev[:1], new[:1], tg)[0, cfg.nsub // 2]
    base = reference_commands(cfg, ks[:1], shift[:1], 0 * prev[:1], 0 * new[:1], tg)[0, cfg.nsub // 2]
    frac = (cfg.nsub // 2 + 0.5) / cfg.nsub
    np.testing.assert_allclose(mid - base, prev[0] + (new[0] - prev[0]) * frac
                               + kv / kp * (new[0] - prev[0]) / cfg.control_period, rtol=0, atol=1e-12)
    # command shaping off (every field 0: the reset value) is the servo law of the gait alone, bit for bit
    mujoco.mj_resetData(m, d)
    s = d.plugin_state[g:]
    assert not s[layout.OFFSET["fade_t0"]:].any()


def test_a_bank_warm_start_is_the_fresh_warm_up_of_its_case():
    """WarmStarts: entry j's case is the bank generator's j-th Distribution.sample, and its state the one a
    fresh warm-up of that case reaches (bit for bit: the same model, initial state and rollout steps; a
    rollout member does not depend on the others), and a reset from it equals a reset flying that case."""
    cfg = PerchConfig.make(**SHORT)
    eng = PerchEngine(1, cfg, warm_starts=3, warm_start_seed=9)
    rng = np.random.default_rng(9)
    for j in range(3):
        want = cfg.randomization.sample(rng)
        got = eng.bank.cases[j]
        assert all(np.array_equal(np.asarray(got[k]), np.asarray(want[k])) for k in want)
    j = 2
    case = eng.bank.cases[j]
    m = member_model(env_model(), case)
    import mujoco.rollout

    with mujoco.rollout.Rollout(nthread=0) as roll:
        x = warm_up([m], initial_states([m], [case], cfg, FlappingGait.paper()), cfg.n_start, roll, [mujoco.MjData(m)])
    assert np.array_equal(x[0], eng.bank.states[j])
    assert np.array_equal(m.body_mass, eng.bank.models[j].body_mass)
    # a reset from the bank against one flying the same case afresh: the same observations
    a = PerchEnv(**SHORT, randomize=False, warm_starts=3, warm_start_seed=9, record=False)
    b = PerchEnv(**SHORT, randomize=False, record=False)
    oa, _ = a.reset(seed=0)
    assert a.case["warm_start"] in (0, 1, 2)
    ob, _ = b.reset(seed=0, options={"case": {k: a.case[k] for k in ("mass_scale", "wind", "phase_shift")}})
    assert np.array_equal(oa, ob)
    assert np.array_equal(a.step(np.full(8, 0.1))[0], b.step(np.full(8, 0.1))[0])


def test_a_diverged_step_reports_mujoco_warning_in_info_not_on_stderr(tmp_path, monkeypatch, capfd):
    """A blow-up (offsets of 60 rad in one 5-ms ramp): terminated, diverged, MuJoCo's message in
    info["mujoco_warning"]; nothing on stderr/stdout and no MUJOCO_LOG.TXT in the working directory; the
    previous warning handler is back afterwards."""
    monkeypatch.chdir(tmp_path)
    before = mujoco.get_mju_user_warning()
    env = PerchEnv(**SHORT, action_scale=60.0, randomize=False)
    env.reset(seed=0)
    for _ in range(3):
        _, r, te, tr, info = env.step(np.ones(8))
        if te:
            break
    assert te and info["diverged"] and info["is_success"] is False and r <= -env.config.reward.diverge
    assert "unstable" in info["mujoco_warning"] or "QACC" in info["mujoco_warning"]
    out, err = capfd.readouterr()
    assert "WARNING" not in out + err and not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert mujoco.get_mju_user_warning() is before
    venv = PerchVectorEnv(2, **SHORT, action_scale=60.0, randomize=False)
    venv.reset(seed=0)
    _, _, te, _, info = venv.step(np.stack([np.ones(8), np.zeros(8)]))
    assert te.tolist() == [True, False] and info["mujoco_warning"][0] and info["mujoco_warning"][1] == ""
    out, err = capfd.readouterr()
    assert "WARNING" not in out + err and not (tmp_path / "MUJOCO_LOG.TXT").exists()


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
    observation space is finite: the attitude and sin/cos ±1, the rates ±1e4 rad/s (the divergence
    limit), the hinges ±10π rad, t − t0 within the episode; observations are clipped into it."""
    assert [e.name for e in ENTRIES] == list(OBS_LAYOUT)
    ends = [0] + [sl.stop for sl in OBS_LAYOUT.values()]
    assert [sl.start for sl in OBS_LAYOUT.values()] == ends[:-1] and ends[-1] == OBS_DIM == 31
    assert [sl.stop - sl.start for sl in OBS_LAYOUT.values()] == [e.size for e in ENTRIES]
    env = PerchEnv(**SHORT, record=False)
    space = env.observation_space
    want = {"attitude": 1.0, "phase_sin_cos": 1.0, "body_rate": 1e4, "joint_rates": 1e4, "joints": np.float32(10 * np.pi)}
    for name, b in want.items():
        assert np.all(space.high[OBS_LAYOUT[name]] == b) and np.all(space.low[OBS_LAYOUT[name]] == -b), name
    T = env.config.control_period
    t = OBS_LAYOUT["time_since_t0"]
    assert space.low[t][0] == np.float32(-SHORT["pre_t0"] - T) and space.high[t][0] == np.float32(SHORT["horizon"] + T)
    eng = env.engine
    env.reset(seed=0)
    eng.qvel[0, 3:6] = [5e4, -5e4, 1.0]                       # beyond the bound: clipped
    obs = eng.observe(np.array([0]))[0]
    assert space.contains(obs) and obs[OBS_LAYOUT["body_rate"]][0] == 1e4 and obs[OBS_LAYOUT["body_rate"]][1] == -1e4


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
    w = RewardWeights(progress=2.0, spin=0.5, spin_rate=4.0, reach=3.0, hold=5.0, rate=0.5, tilt=3.0, success=7.0,
                      fail=4.0, diverge=9.0)
    # the potential: u = (1 − R_rel[2, 2])/2 is 0 upright, 1/2 on the side, 1 inverted; the spin part
    # −spin·u²·min((ω/spin_rate)², 1): inverted at ω = 2 (a quarter of the cap) and beyond the cap
    assert reward.inversion(np.array([1.0, 0.0, -1.0])).tolist() == [0.0, 0.5, 1.0]
    phi = reward.potential(np.array([1.0, 1.0, 0.5, 0.0]), np.array([2.0, 40.0, 4.0, 100.0]), w)
    assert phi.tolist() == [2.0 - 0.5 * 0.25, 2.0 - 0.5, 1.0 - 0.5 * 0.25, 0.0]
    assert reward.shaping(np.array([1.0, 0.25]), np.array([0.0, 0.75])).tolist() == [1.0, -0.5]
    assert reward.reach_bonus(np.array([True, False]), w).tolist() == [3.0, 0.0]
    # the hold: T/hold·w.hold for a kept step, less the smooth cost T·(w.rate·(ω/2)² + w.tilt·(tilt/15)²),
    # each part capped at the criterion's limit (2 rad/s, 15 deg): there T·(w.rate + w.tilt); half the rate
    # and twice the tilt: T·(w.rate/4 + w.tilt); nothing outside a kept hold
    T = 0.005
    pen = reward.hold_penalty(np.array([True, True, False]), np.array([2.0, 1.0, 2.0]), np.array([15.0, 30.0, 15.0]),
                              T, w)
    assert pen == pytest.approx([T * 3.5, T * (0.125 + 3.0), 0.0], rel=4 * EPS)
    assert pen[2] == 0.0
    hr = reward.hold_reward(np.array([True, False]), np.array([2.0, 2.0]), np.array([15.0, 15.0]), T, w)
    assert hr == pytest.approx([T * 5.0 - T * 3.5, 0.0], rel=8 * EPS)
    assert reward.success_bonus(np.array([True, False]), w).tolist() == [7.0, 0.0]
    # fail: only when it ends the episode and the run did not diverge (that is the diverge term's)
    failed, div = np.array([True, True, False]), np.array([False, True, False])
    assert reward.fail_penalty(failed, div, True, w).tolist() == [4.0, 0.0, 0.0]
    assert reward.fail_penalty(failed, div, False, w).tolist() == [0.0, 0.0, 0.0]
    assert reward.diverge_penalty(div, w).tolist() == [0.0, 9.0, 0.0]
    # stillness: T·w.still·(1 − (tilt/30°)²)·(1 − (ω/spin_rate)²): inverted at rest the full rate, 15° and
    # half spin_rate 3/4·3/4 of it, beyond 30° or spin_rate nothing; nothing before t0 (inactive)
    w2 = RewardWeights(still=2.0, still_tilt_deg=30.0, spin_rate=4.0)
    st = reward.stillness(np.array([True, True, True, True, False]), np.array([0.0, 15.0, 40.0, 0.0, 0.0]),
                          np.array([0.0, 2.0, 0.0, 5.0, 0.0]), T, w2)
    assert st == pytest.approx([2.0 * T, 2.0 * T * 0.75 * 0.75, 0.0, 0.0, 0.0], rel=8 * EPS)
    # the sum, in order; a NaN (a diverged state's attitude) counts as −w.diverge
    f, t = np.array([False, False]), np.array([True, False])
    w0 = RewardWeights(**{**w.__dict__, "still": 0.0})
    r = reward.step_reward(np.array([1.0, np.nan]), np.array([0.5, 0.0]), t, t, f, np.zeros(2), np.zeros(2),
                           t, np.array([False, True]), np.array([False, True]), T, w0, True)
    assert r.tolist() == [0.5 + 3.0 + 7.0, -9.0]
    r = reward.step_reward(np.array([1.0, 1.0]), np.array([0.5, 0.5]), t, f, f, np.zeros(2), np.zeros(2),
                           f, f, f, T, w, True)
    assert r.tolist() == [0.5 + T * w.still, 0.5]
    # the design's claim: a kept hold pays more than breaking it can save (w.hold + w.fail > w.rate + w.tilt)
    d = RewardWeights()
    assert d.hold + d.fail + d.success + d.reach > d.rate + d.tilt + d.still * PerchConfig().horizon


def test_engine_feeds_each_reward_term_its_quantity():
    """PerchEngine's reward from a constructed state: R0 = I, the torso rolled π − 0.1 rad about x (tilt
    0.1 rad from inverted, u = (1 + cos 0.1)/2), ω_B = (1.2, −0.5, 0.3) rad/s, the band reached in this
    step and the hold kept, Φ_prev = 0.3: reward = Φ − 0.3 + stillness + w.reach + T/1 s·w.hold −
    T·(w.rate·(|ω|/2)² + w.tilt·(5.73°/15°)²), Φ = w.progress·u − w.spin·u²·(|ω|/w.spin_rate)², stillness =
    w.still·T·(1 − (5.73°/30°)²)·(1 − |ω|²/spin_rate²), computed here from the definitions (≤ 40 roundings
    of numbers ≤ 10: 300 eps)."""
    env = PerchEnv(**SHORT, randomize=False)
    env.reset(seed=0)
    eng, cfg, w = env.engine, env.config, env.config.reward
    ids = np.array([0])
    a = np.pi - 0.1
    R = np.array([[[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]]])
    eng.tracker.R0[0], eng.tracker.has_R0[0] = np.eye(3), True
    eng.qvel[0, 3:6] = [1.2, -0.5, 0.3]
    eng.phi_prev[0] = 0.3
    out = {"reached": np.array([True]), "success": np.array([False]), "failed": np.array([False])}
    got = eng._reward(ids, R, out, np.array([False]), np.array([False]))[0]
    u = (1.0 - np.cos(a)) / 2.0
    rate2 = 1.2 ** 2 + 0.5 ** 2 + 0.3 ** 2
    phi = w.progress * u - w.spin * u * u * rate2 / w.spin_rate ** 2
    T = cfg.control_period
    tilt = np.rad2deg(0.1)
    still = w.still * T * (1 - (tilt / w.still_tilt_deg) ** 2) * (1 - rate2 / w.spin_rate ** 2)
    want = (phi - 0.3 + still + w.reach + T * w.hold
            - T * (w.rate * rate2 / 4.0 + w.tilt * (tilt / 15.0) ** 2))
    assert got == pytest.approx(want, abs=300 * EPS)
    assert eng.phi_prev[0] == pytest.approx(phi, abs=30 * EPS)
    # reached before this step: no reach bonus again
    eng.phi_prev[0] = 0.3
    assert eng._reward(ids, R, out, np.array([False]), np.array([True]))[0] == pytest.approx(want - w.reach,
                                                                                                abs=300 * EPS)
    # diverged: no hold or stillness reward, the diverge penalty instead
    eng.phi_prev[0] = 0.3
    got = eng._reward(ids, R, out, np.array([True]), np.array([False]))[0]
    assert got == pytest.approx(phi - 0.3 - w.diverge, abs=300 * EPS)


def test_step_reward_of_one_member_is_its_row_of_a_batch():
    """step_reward's one-member shortcuts (the flags read as Python bools, the NaN check before np.where):
    each member alone gets the bits of its row in a batch, through every term and a NaN (→ −w.diverge)."""
    rng = np.random.default_rng(5)
    w = RewardWeights()
    n = 2000
    flags = [rng.random(n) < p for p in (0.8, 0.2, 0.6, 0.1, 0.2, 0.1)]
    phi, phi_prev, rate, tilt = rng.normal(size=n), rng.normal(size=n), rng.uniform(0, 12, n), rng.uniform(0, 40, n)
    phi[7] = np.nan

    def args(sl: slice, terminate: bool, lazy: bool) -> tuple:
        tl = (lambda: tilt[sl]) if lazy else tilt[sl]
        return (phi[sl], phi_prev[sl], flags[0][sl], flags[1][sl], flags[2][sl], rate[sl], tl,
                flags[3][sl], flags[4][sl], flags[5][sl], 0.005, w, terminate)

    for terminate, lazy in ((True, False), (False, True)):
        batch = reward.step_reward(*args(slice(None), terminate, lazy))
        assert batch[7] == -w.diverge and len(set(batch.tolist())) > n // 2
        for i in range(n):
            one = reward.step_reward(*args(slice(i, i + 1), terminate, lazy))
            assert one.dtype == batch.dtype and one.tobytes() == batch[i:i + 1].tobytes(), (i, terminate)


def test_engine_reward_of_one_member_is_its_row_of_a_batch():
    """PerchEngine._reward's one-member path (Python floats) gives each member the bits of its row in a batch
    (all members, and a gathered subset), on constructed situations: attitudes around inverted relative to
    R0 or no R0 yet, rates across the stillness, hold and spin limits, every flag, diverged members with a
    non-finite rate."""
    cfg = PerchEnv(**SHORT).config
    m = 300
    rng = np.random.default_rng(8)
    big, one = PerchEngine(m, cfg), PerchEngine(1, cfg)
    R0 = np.stack([_random_rotation(rng) for _ in range(m)])
    axis = rng.normal(size=(m, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    turn = rng.uniform(np.pi - 0.8, np.pi, (m, 1)) * axis
    R = np.einsum("nij,njk->nik", R0, np.stack([quat_to_mat(np.r_[np.cos(a / 2), np.sin(a / 2) * v / a])
                                                for a, v in zip(np.linalg.norm(turn, axis=1), turn, strict=True)]))
    big.tracker.R0[:], big.tracker.has_R0[:] = R0, rng.random(m) < 0.8
    big.qvel[:, 3:6] = rng.normal(size=(m, 3)) * rng.uniform(0.0, 8.0, (m, 1))
    diverged = rng.random(m) < 0.1
    big.qvel[np.flatnonzero(diverged)[::2], 4] = np.nan
    big.phi_prev[:] = rng.normal(size=m)
    out = {k: rng.random(m) < p for k, p in (("reached", 0.6), ("success", 0.1), ("failed", 0.2))}
    was = rng.random(m) < 0.3
    prev = big.phi_prev.copy()
    for ids in (np.arange(m), rng.permutation(m)[: m // 2]):
        big.phi_prev[:] = prev
        batch = big._reward(ids, R[ids], {k: v[ids] for k, v in out.items()}, diverged[ids], was[ids])
        assert len(set(batch.tolist())) > len(ids) // 2
        for r, i in enumerate(ids):
            one.tracker.R0[0], one.tracker.has_R0[0] = R0[i], big.tracker.has_R0[i]
            one.qvel[0], one.phi_prev[0] = big.qvel[i], prev[i]
            got = one._reward(np.array([0]), R[i:i + 1], {k: v[i:i + 1] for k, v in out.items()}, diverged[i:i + 1],
                              was[i:i + 1])
            assert got.dtype == batch.dtype and got.tobytes() == batch[r:r + 1].tobytes(), (i, r)
            assert one.phi_prev[0].tobytes() == big.phi_prev[i].tobytes()


def test_potential_square_is_numpy_power_bit_for_bit():
    """reward.potential writes (rate/spin_rate)² as r·r: the bits of numpy's ``** 2`` of an array (its square),
    and of Python floats through it."""
    rng = np.random.default_rng(9)
    w = RewardWeights()
    u, rate = rng.uniform(0, 1, 100_000), rng.uniform(0, 30, 100_000) * rng.choice([1e-3, 1.0, 1e3], 100_000)
    want = w.progress * u - w.spin * (u * u) * np.minimum((rate / w.spin_rate) ** 2, 1.0)
    assert reward.potential(u, rate, w).tobytes() == want.tobytes()
    assert np.array([reward.potential(a, b, w) for a, b in zip(u[:2000].tolist(), rate[:2000].tolist(),
                                                                strict=True)]).tobytes() == want[:2000].tobytes()


def test_shaping_rewards_sum_to_the_final_potential():
    """Without stillness, reach, hold, success or failure terms (zero policy: the flip is never reached; no
    termination on failure; w.still = 0), the return is Σ (Φ_k − Φ_{k−1}) = Φ at the end, Φ from the
    recorded episode's R(t0)ᵀ·R(t_end) (MuJoCo's quat2Mat) and ω_B at the end.  Error model: a
    telescoping sum of n ≤ 300 terms of size ≤ 2, each rounded, plus the references' 20 roundings:
    2·(n + 20)·eps."""
    env = PerchEnv(t0=0.2, pre_t0=0.02, horizon=0.5, randomize=False, terminate_on_failure=False,
                   reward={"still": 0.0})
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
    w = env.config.reward
    rate = np.linalg.norm(traj.qvel[-1, 3:6])
    phi_end = w.progress * u_end - w.spin * u_end ** 2 * min((rate / w.spin_rate) ** 2, 1.0)
    assert u_end > 0.05  # the torso did turn: the test is not 0 = 0
    assert abs(total - phi_end) <= 2 * (n + 20) * EPS


def test_env_members_fly_the_perturbed_model():
    """Each member flies its own model: its case's body masses and inertias (those of
    ``perturbation.perturbed_model``, the study's model of the case), checked against an independent
    scaling by body name, its derived constants recomputed (the subtree mass of the torso is the sum of
    the scaled masses), and the nominal servo gains (the hinges' damping kv and the plugin's kp)."""
    venv = gym.make_vec(ENV_ID, num_envs=3, **SHORT)
    venv.reset(seed=2)
    eng = venv.unwrapped.engine
    base = load_aero_model()
    kp, kv, _ = nominal_gains()
    for i in range(3):
        case, m = eng.case[i], eng.models[i]
        total = 0.0
        for name, s in zip(BODY_NAMES, case["mass_scale"], strict=True):
            b = base.body(name).id
            assert m.body_mass[m.body(name).id] == base.body_mass[b] * s
            assert np.array_equal(m.body_inertia[m.body(name).id], base.body_inertia[b] * s)
            total += base.body_mass[b] * s
        assert m.body_subtreemass[m.body("torso").id] == pytest.approx(total, rel=10 * EPS)
        ix = AerobatIndex(m)
        assert np.array_equal(m.dof_damping[ix.dof_adr], kv)
        g = eng._g
        assert np.array_equal(eng.x[i, g + layout.OFFSET["servo_kp"]:g + layout.OFFSET["servo_kp"] + 8], kp)
    assert len({id(m) for m in eng.models}) == 3
    venv.close()


def test_the_committed_exploration_tolerance_reproduces_and_says_what_the_docs_quote():
    """results/env_exploration_tolerance.json (docs/LEARNING.md §4): (1) its claims — the controller alone
    succeeds in most episodes, white action noise of 3·10⁻⁴ over the hold in none, smooth noise of 10⁻²
    (the clock-sde exploration) keeps most — and (2) three of its conditions rerun on its first 3 cases
    give the committed outcomes.  Error model: the episodes are deterministic given their seeds (the
    env's tests) and every member draws its noise from its own seeded generator, so the outcomes
    reproduce exactly; a CPU whose libm rounds differently may flip an episode that ends at the
    criterion's threshold, and then this test names the condition."""
    import json
    from pathlib import Path

    mod = load_script("perch_exploration_tolerance")
    res = json.loads((Path(__file__).resolve().parents[1] / "results" / "env_exploration_tolerance.json").read_text())
    rows = {(r["noise"], r["controller"], r["sigma"], r["window"]): r for r in res["conditions"]}
    alone, white, smooth = rows[("none", "feedback", 0.0, "all")], rows[("white", "feedback", 3e-4, "hold")], \
        rows[("smooth", "feedback", 1e-2, "all")]
    assert alone["success_rate"] >= 0.6 and white["success_rate"] == 0.0 and smooth["success_rate"] >= 0.5
    assert all(len(r["success"]) == res["cases"] for r in res["conditions"])
    venv = PerchVectorEnv(3)
    try:
        for key in (("none", "feedback", 0.0, "all"), ("white", "feedback", 3e-4, "hold"),
                    ("smooth", "feedback", 1e-2, "all")):
            k = mod.CONDITIONS.index(key)
            rngs = [np.random.default_rng([res["noise_seed"], k, i]) for i in range(3)]
            succ, reach = mod.fly(venv, key[1], key[0], key[2], key[3], res["seed"], rngs)
            assert succ.tolist() == rows[key]["success"][:3], key
            assert reach.tolist() == rows[key]["reached_each"][:3], key
    finally:
        venv.close()


# ----------------------------------------------------------------------------
# Guided starts (aerobat_mj/envs/guide.py): another policy flies each episode's first steps
# ----------------------------------------------------------------------------

def _plain_guided_flight(seed_or_case, h: int):
    """A single env flown h steps by the attitude controller: the reference of a guided start."""
    env = PerchEnv()
    if isinstance(seed_or_case, dict):
        obs, _ = env.reset(options={"case": seed_or_case})
    else:
        obs, _ = env.reset(seed=seed_or_case)
    pol = AttitudeControllerPolicy(env.config)
    a = np.zeros(8)
    for _ in range(h):
        a = pol(obs)
        obs, *_ = env.step(a)
    return env, obs, np.clip(np.asarray(a, dtype=float), -1.0, 1.0)


def test_a_guided_start_is_the_guides_own_flight_bit_for_bit():
    # Without a bank each guided start flies the guide live, through the engine's own step and the
    # member's own sensor-noise stream: the learner's first observation, the physics state, the
    # criterion's tracker and the reward's potential are those of a plain env flown h steps by the
    # same policy from the same seed, to the bit (the same operations on the same numbers).
    hs = [0, 7, 60]
    draws = iter(hs)
    guide = GuidedStarts(AttitudeControllerPolicy, lambda rng: next(draws))
    venv = PerchVectorEnv(3, nthread=1, guide=guide)
    obs, info = venv.reset(seed=40)
    assert info["guided_steps"].tolist() == hs
    for i, h in enumerate(hs):
        env, o, a = _plain_guided_flight(40 + i, h)
        eng = env.unwrapped.engine
        assert np.array_equal(obs[i], o)
        assert np.array_equal(venv.engine.x[i], eng.x[0])
        assert venv.engine.phi_prev[i] == eng.phi_prev[0]
        assert venv.engine.tracker.reached[i] == eng.tracker.reached[0]
        assert np.array_equal(venv.last_action[i], a if h else np.zeros(8))
    assert venv.engine.tracker.reached[2], "60 steps (to t0 + 0.25 s) are past the controller's roll (≈ t0 + 0.23 s)"
    # the learner's first step continues the same episode
    step = np.full((3, 8), 0.1)
    obs2, r2, *_ = venv.step(step)
    env, o, _ = _plain_guided_flight(42, 60)
    o2, rr, *_ = env.step(step[2])
    assert np.array_equal(obs2[2], o2) and r2[2] == rr


def test_a_recorded_guide_on_a_bank_is_the_guides_flight_of_the_entry():
    # With a bank, the guide is flown once per entry j (its noise seeded guide.seed + j) and a guided
    # start copies the recorded state after h steps: it must be the state a plain env reaches when the
    # controller flies entry j's case with that noise seed for h steps (bit for bit), and the learner's
    # own noise stream then starts from the episode's draw.
    hs = [0, 5, 60, 200]
    draws = iter(hs)
    guide = GuidedStarts(AttitudeControllerPolicy, lambda rng: next(draws), seed=3)
    venv = PerchVectorEnv(4, nthread=1, warm_starts=6, guide=guide)
    venv.reset(seed=7)
    rec = guide.record_for(venv)
    assert rec.end.shape == (6,) and ((rec.end > 100) & (rec.end <= venv.config.n_steps)).all()
    for i, h in enumerate(hs):
        j = int(venv.engine.case[i]["warm_start"])
        h = min(h, int(rec.end[j]) - 1)             # (an entry's episode that ended earlier: before its end)
        assert venv.guided_steps[i] == h
        case = {k: v for k, v in venv.engine.bank.cases[j].items() if k != "warm_start"} | {"noise_seed": 3 + j}
        env, _, a = _plain_guided_flight(case, h)
        eng = env.unwrapped.engine
        assert np.array_equal(venv.engine.x[i], eng.x[0])
        assert np.array_equal(venv.engine.tracker.max_rate[i], eng.tracker.max_rate[0])
        assert venv.engine.phi_prev[i] == eng.phi_prev[0]
        assert np.array_equal(venv.last_action[i], rec.last_action[h, j])
        assert np.array_equal(venv.last_action[i], a if h else np.zeros(8))


def test_an_episode_that_ends_while_guided_restarts_and_bad_guides_are_refused():
    # h = the whole episode: the controller's episodes end (success at ≈ t0 + 1.25 s, or a failure)
    # before the handover, so each is restarted with a new case, at most MAX_RESTARTS times, and then
    # handed over from step 0: the learner never receives a finished episode.
    guide = GuidedStarts(AttitudeControllerPolicy, lambda rng: 10_000)
    venv = PerchVectorEnv(2, nthread=1, guide=guide, randomize=False)
    venv.reset(seed=0)
    tr = venv.engine.tracker
    assert not (tr.success | tr.failed).any()
    assert (venv.guided_steps == 0).all() or (venv.guided_steps == venv.config.n_steps - 1).all()
    assert not venv.engine.done_by_time(np.arange(2)).any()
    with pytest.raises(ValueError, match="int >= 0"):
        GuidedStarts(AttitudeControllerPolicy, lambda rng: -1).draw(300)
    with pytest.raises(ValueError, match="int >= 0"):
        GuidedStarts(AttitudeControllerPolicy, lambda rng: 1.5).draw(300)
    with pytest.raises(ValueError, match="GuidedStarts"):
        PerchVectorEnv(1, guide=object())
    with pytest.raises(ValueError, match="callables"):
        GuidedStarts(None, lambda rng: 0)

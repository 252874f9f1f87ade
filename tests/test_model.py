"""The MJCF against the paper: Table I, eq. rotation_matrices, linear_position, energy."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import mujoco
import numpy as np
import pytest
from _scripts import load_script
from _states import random_state

from aerobat_mj import params
from aerobat_mj.gait import JOINT_ORDER, FlappingGait
from aerobat_mj.model import BODY_NAMES, load_model, model_path

P = params.PAPER


def Rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def quat2mat(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def paper_kinematics(p_B, R_B, theta):
    """Bodies' CoM positions and rotations from eq. rotation_matrices/linear_position.

    The right wing in the paper's own coordinates uses the same formulas with
    l_R and the mirrored angles; in the mirrored convention of the model that
    is R_right = S·R_left(θ_R)·S with S = diag(1, -1, 1).
    """
    S = np.diag([1.0, -1.0, 1.0])
    out = {"torso": (p_B, R_B)}
    for side, th in (("left", theta[:4]), ("right", theta[4:])):
        tp, tm, te, tf = th
        RA = Rz(tm) @ Rx(tp)
        RW = Rx(te) @ Rz(tf)
        if side == "right":
            RA, RW = S @ RA @ S, S @ RW @ S
        l1 = P.side_l1(side)
        pA = p_B + R_B @ l1 + 0.5 * R_B @ RA @ P.l2
        pW = pA + 0.5 * R_B @ RA @ P.l2 + R_B @ RA @ RW @ P.l3
        out[f"arm_{side}"] = (pA, R_B @ RA)
        out[f"wing_{side}"] = (pW, R_B @ RA @ RW)
    return out


def test_model_card(model, index):
    assert (model.nq, model.nv, model.nu) == (15, 14, 8)
    names = [model.body(i).name for i in range(1, model.nbody)]
    assert names == list(BODY_NAMES[:3]) + list(BODY_NAMES[3:])
    assert [model.actuator(i).name for i in range(model.nu)] == list(JOINT_ORDER)
    hinge_names = {model.joint(i).name for i in range(model.njnt)} - {"root"}
    assert hinge_names == set(JOINT_ORDER)
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    assert np.sum(model.jnt_type == mujoco.mjtJoint.mjJNT_FREE) == 1
    b = index.body
    np.testing.assert_allclose(model.body_mass[b["torso"]], 5e-3, rtol=0, atol=1e-15)
    for side in ("left", "right"):
        np.testing.assert_allclose(model.body_mass[b[f"arm_{side}"]], 0.35e-3, atol=1e-15)
        np.testing.assert_allclose(model.body_mass[b[f"wing_{side}"]], 5.6e-3, atol=1e-15)
        np.testing.assert_allclose(model.body_inertia[b[f"arm_{side}"]], [0.147e-7, 0.147e-7, 0.040e-7], rtol=1e-12)
        np.testing.assert_allclose(model.body_inertia[b[f"wing_{side}"]], [1.05e-7, 2.11e-7, 2.11e-7], rtol=1e-12)
    np.testing.assert_allclose(model.body_inertia[b["torso"]], [0.625e-7, 3.65e-7, 3.65e-7], rtol=1e-12)
    np.testing.assert_allclose(model.body_subtreemass[b["torso"]], 16.9e-3, rtol=1e-12)
    np.testing.assert_allclose(P.total_mass, 16.9e-3, rtol=1e-12)
    np.testing.assert_allclose(model.opt.gravity, [0, 0, -9.81])
    # principal frames are the body frames (no rotated inertia)
    for i in range(1, model.nbody):
        np.testing.assert_allclose(model.body_iquat[i], [1, 0, 0, 0], atol=1e-12)
    # visual geoms: massless and collision-free
    assert np.all(model.geom_contype == 0) and np.all(model.geom_conaffinity == 0)
    for name in ("angular_momentum", "torso_quat", "torso_gyro"):
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name) >= 0


def test_kinematics_match_paper(model, index, rng):
    d = mujoco.MjData(model)
    for _ in range(50):
        qpos, _ = random_state(model, index, rng)
        d.qpos[:] = qpos
        mujoco.mj_kinematics(model, d)
        ref = paper_kinematics(qpos[0:3], quat2mat(qpos[3:7]), index.joints(qpos))
        for name, (p, R) in ref.items():
            bid = index.body[name]
            np.testing.assert_allclose(d.xipos[bid], p, atol=1e-12, err_msg=name)
            np.testing.assert_allclose(d.ximat[bid].reshape(3, 3), R, atol=1e-12, err_msg=name)


def _paper_kinetic_energy(model, index, qpos, qvel, h=1e-6):
    """T of eq. energy, with body velocities from central differences of the
    paper's kinematics along the velocity direction (independent of MuJoCo)."""

    def integrate(eps):
        q = qpos.copy()
        q[0:3] += eps * qvel[0:3]
        R = quat2mat(qpos[3:7])
        w = qvel[3:6] * eps
        angle = np.linalg.norm(w)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        dR = np.eye(3) + (np.sin(angle) / angle) * K + ((1 - np.cos(angle)) / angle**2) * K @ K if angle else np.eye(3)
        th = index.joints(qpos) + eps * index.joint_rates(qvel)
        return paper_kinematics(q[0:3], R @ dR, th)

    fp, fm = integrate(h), integrate(-h)
    T = 0.0
    for name in BODY_NAMES:
        bid = index.body[name]
        (pp, Rp), (pm, Rm) = fp[name], fm[name]
        v = (pp - pm) / (2 * h)
        R0 = 0.5 * (Rp + Rm)
        Wskew = R0.T @ (Rp - Rm) / (2 * h)
        w = np.array([Wskew[2, 1], Wskew[0, 2], Wskew[1, 0]])
        T += 0.5 * model.body_mass[bid] * v @ v + 0.5 * w @ (model.body_inertia[bid] * w)
    return T


def test_kinetic_energy_matches_paper(model, index, rng):
    d = mujoco.MjData(model)
    M = np.zeros((model.nv, model.nv))
    for _ in range(20):
        qpos, qvel = random_state(model, index, rng)
        d.qpos[:], d.qvel[:] = qpos, qvel
        mujoco.mj_forward(model, d)
        mujoco.mj_fullM(model, d, M)
        T_mj = 0.5 * qvel @ M @ qvel
        T_paper = _paper_kinetic_energy(model, index, qpos, qvel)
        np.testing.assert_allclose(T_mj, T_paper, rtol=1e-7)


def test_mirror_symmetry(model, index, rng):
    """Reflecting a state through the x-z plane reflects every body."""
    S = np.diag([1.0, -1.0, 1.0])
    d1, d2 = mujoco.MjData(model), mujoco.MjData(model)
    for _ in range(20):
        qpos, _ = random_state(model, index, rng)
        th = index.joints(qpos)
        q2 = qpos.copy()
        q2[1] = -qpos[1]  # reflect the position
        w, x, y, z = qpos[3:7]
        q2[3:7] = [w, -x, y, -z]  # S R S for a rotation: negate the x and z vector parts
        index.set_joints(q2, np.concatenate([th[4:], th[:4]]))
        d1.qpos[:], d2.qpos[:] = qpos, q2
        mujoco.mj_kinematics(model, d1)
        mujoco.mj_kinematics(model, d2)
        for a, b in (("torso", "torso"), ("arm_left", "arm_right"), ("wing_left", "wing_right"),
                     ("arm_right", "arm_left"), ("wing_right", "wing_left")):
            ia, ib = index.body[a], index.body[b]
            np.testing.assert_allclose(d2.xipos[ib], S @ d1.xipos[ia], atol=1e-12)
            np.testing.assert_allclose(d2.ximat[ib].reshape(3, 3), S @ d1.ximat[ia].reshape(3, 3) @ S, atol=1e-12)


# ----------------------------------------------------------------------------
# the model file on its own: stable in plain MuJoCo for every ctrl in range
# ----------------------------------------------------------------------------

MODEL_DIR = Path(model_path()).parent
SERVO_SPAN_S = 10.0
"""Simulated time of every random-ctrl run, s (the menagerie standard)."""


def _warnings(data: mujoco.MjData) -> dict[str, int]:
    """Every MuJoCo warning raised so far, by name."""
    return {mujoco.mjtWarning(i).name: int(data.warning[i].number) for i in range(len(data.warning))
            if data.warning[i].number}


def _random_ctrl_run(model: mujoco.MjModel, seed: int, duration: float = SERVO_SPAN_S) -> mujoco.MjData:
    """``duration`` s at the model's own step under piecewise-constant ctrl drawn uniformly in
    ctrlrange, each target held 20–100 ms; starts from qpos0 (the robot at rest, hinges at zero)."""
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    lo, hi = model.actuator_ctrlrange.T
    n_total = int(round(duration / model.opt.timestep))
    done = 0
    while done < n_total:
        data.ctrl[:] = rng.uniform(lo, hi)
        n = min(n_total - done, max(1, int(round(rng.uniform(0.02, 0.1) / model.opt.timestep))))
        mujoco.mj_step(model, data, nstep=n)
        done += n
    return data


def _load_spec_model(name: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(MODEL_DIR / name))


@pytest.mark.parametrize("name", ["aerobat.xml", "scene.xml"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_ctrl_in_range_raises_no_warning(name, seed):
    """Menagerie-style: 10 s of random targets within ctrlrange at the file's own step, no warning.

    With the previous stiff servos (320 Hz) this failed within 0.1 s (mjWARN_BADQACC).
    """
    model = _load_spec_model(name)
    assert np.all(model.actuator_ctrllimited == 1)
    data = _random_ctrl_run(model, seed)
    assert data.time == pytest.approx(SERVO_SPAN_S, abs=0.5 * model.opt.timestep)  # no auto-reset happened
    assert not _warnings(data), f"{name}, seed {seed}: {_warnings(data)}"
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))


def _attached_world(n_robots: int = 2) -> mujoco.MjModel:
    """``n_robots`` Aerobats attached with MjSpec.attach into a world on MuJoCo's default options."""
    world = mujoco.MjSpec()  # MuJoCo's default options; the child's 0.2 ms implicitfast are dropped
    for k in range(n_robots):
        robot = mujoco.MjSpec.from_file(str(MODEL_DIR / "aerobat.xml"))
        frame = world.worldbody.add_frame(pos=[0.0, 1.0 * k, 0.0])
        frame.attach_body(robot.body("torso"), f"bat{k}_", "")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Attach conflict")  # "keeping parent value": wanted
        return world.compile()


def test_attached_into_a_default_world_under_random_ctrl_raises_no_warning():
    """Two robots in someone else's world (2 ms, Euler: MuJoCo's defaults), 10 s of random ctrl."""
    model = _attached_world()
    defaults = mujoco.MjModel.from_xml_string("<mujoco/>").opt
    assert model.opt.timestep == defaults.timestep == 0.002
    assert model.opt.integrator == defaults.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert model.nu == 16 and model.njnt == 18
    for seed in range(4):
        data = _random_ctrl_run(model, seed)
        assert data.time == pytest.approx(SERVO_SPAN_S, abs=1e-9)
        assert not _warnings(data), f"seed {seed}: {_warnings(data)}"
        assert np.all(np.isfinite(data.qpos))


def test_stiffer_servos_do_diverge_in_the_default_world():
    """The check above can fail: servos 4× faster (ω·h = 4 > 2 for the stiffest mode) blow up."""
    model = _attached_world()
    model.actuator_gainprm[:, 0] *= 16.0
    model.actuator_biasprm[:, 1] *= 16.0
    model.dof_damping[:] *= 4.0
    warned = [_warnings(_random_ctrl_run(model, seed)).get("mjWARN_BADQACC", 0) > 0 for seed in range(2)]
    assert all(warned), warned


def _step_map_radius(Lam: np.ndarray, kp: np.ndarray, damping: np.ndarray, h: float, *,
                     implicit_damping: bool) -> float:
    """Spectral radius of one linearized Euler step of the servo system, in hinge space.

    MuJoCo's Euler (eulerdamp on) solves (M + h·D)·q̈ = f for joint damping D, then
    v⁺ = v + h·q̈, x⁺ = x + h·v⁺; an actuator's kv is not in D (explicit).  With forces only
    on the hinges this reduces, through the Schur complement Λ of M, to
    (Λ + h·D)·v⁺ = Λ·v − h·Kp·x (joint damping) or Λ·v⁺ = Λ·v − h·(Kp·x + D·v) (actuator kv).
    """
    n = kp.size
    K, D = np.diag(kp), np.diag(damping)
    if implicit_damping:
        A = np.linalg.solve(Lam + h * D, np.hstack([-h * K, Lam]))  # v⁺ from (x, v)
    else:
        A = np.linalg.solve(Lam, np.hstack([-h * K, Lam - h * D]))
    step = np.vstack([np.hstack([np.eye(n), np.zeros((n, n))]) + h * A, A])
    return float(np.abs(np.linalg.eigvals(step)).max())


def test_servo_damping_must_be_joint_damping_for_euler(model, index):
    """Why the file's servo damping is the hinges' joint damping: linearized at sampled poses in
    the ctrlrange box, the 2-ms Euler step map is stable (ρ < 1) with it, and unstable (ρ > 1)
    had the same damping been the actuators' kv (explicit: the light modes get h·D/Λ ≫ 2).

    ρ < 1 holds with margin in exact arithmetic (every mode is damped); the eigenvalue error,
    ~n·eps·‖step‖ ≈ 16·2.2e-16·O(10), is far below the 1e-9 slack.
    """
    rng = np.random.default_rng(5)
    lo, hi = model.actuator_ctrlrange[index.actuator_id].T
    kp = model.actuator_gainprm[index.actuator_id, 0]
    damping = model.dof_damping[index.dof_adr]
    assert np.all(model.actuator_biasprm[index.actuator_id, 2] == 0)  # no actuator kv
    d = mujoco.MjData(model)
    M = np.zeros((model.nv, model.nv))
    worst_joint = worst_kv = 0.0
    for _ in range(500):
        d.qpos[:] = model.qpos0
        index.set_joints(d.qpos, rng.uniform(lo, hi))
        mujoco.mj_fwdPosition(model, d)
        mujoco.mj_fullM(model, d, M)
        Lam = np.linalg.inv(np.linalg.inv(M)[np.ix_(index.dof_adr, index.dof_adr)])
        worst_joint = max(worst_joint, _step_map_radius(Lam, kp, damping, 0.002, implicit_damping=True))
        worst_kv = max(worst_kv, _step_map_radius(Lam, kp, damping, 0.002, implicit_damping=False))
    assert worst_joint < 1.0 - 1e-9, worst_joint
    assert worst_kv > 1.0 + 1e-9, worst_kv


def test_model_file_gains_follow_the_documented_rule(model, index):
    """kp = Ī·ω₀², joint damping = 2Ī·ω₀, ω₀ = 1/(r·2 ms) (scripts/update_model_gains.py).

    The file stores 5 significant digits: relative error ≤ 5e-5.
    """
    rule = load_script("update_model_gains")
    kp, damping, f0, r = rule.file_gains(model)
    np.testing.assert_allclose(model.actuator_gainprm[index.actuator_id, 0], kp, rtol=5e-5)
    np.testing.assert_allclose(model.dof_damping[index.dof_adr], damping, rtol=5e-5)
    np.testing.assert_allclose(model.actuator_biasprm[index.actuator_id, 1], -model.actuator_gainprm[:, 0])
    np.testing.assert_array_equal(model.actuator_biasprm[index.actuator_id, 2], 0.0)
    np.testing.assert_array_equal(model.dof_damping[:6], 0.0)  # the free joint is undamped
    np.testing.assert_array_equal(model.dof_armature, 0.0)  # Table I has no reflected rotor inertia
    assert not np.any(model.jnt_limited)  # no limit constraint: the exact constraint assumes none
    # the numbers the header quotes
    text = (MODEL_DIR / "aerobat.xml").read_text()
    assert f"ω₀ = 2π·{f0:.3g} Hz" in text and f"r = {r:.0f}" in text


def test_ctrlrange_covers_every_committed_gait_with_margin(model, index):
    """ctrlrange holds the paper's gait and perching offsets and the committed optimised k1/k2
    (θ̄ ± A, plus |d| for the perching offset on the paper gait) with at least 20° to spare."""
    results = MODEL_DIR.parent / "results"
    k1s = [np.asarray(params.PAPER_K1_DEG)]
    k1s += [np.asarray(json.loads((results / f"{n}.json").read_text())["params"]["k1_deg"])
            for n in ("gait_cmaes_exact", "gait_cmaes_batch", "gait_trustconstr_batch")]
    d_perch = [np.asarray(params.PAPER_K2[1]),
               np.asarray(json.loads((results / "perch_cmaes.json").read_text())["params"]["k2"]["d_deg"])]
    lo = np.min([k[:4] - k[4:8] for k in k1s] + [params.PAPER_K1_DEG[:4] - params.PAPER_K1_DEG[4:8] - np.abs(d)
                                                for d in d_perch], axis=0)
    hi = np.max([k[:4] + k[4:8] for k in k1s] + [params.PAPER_K1_DEG[:4] + params.PAPER_K1_DEG[4:8] + np.abs(d)
                                                for d in d_perch], axis=0)
    rng_lo, rng_hi = np.rad2deg(model.actuator_ctrlrange[index.actuator_id].T)
    np.testing.assert_array_equal(rng_lo[:4], rng_lo[4:])  # mirrored hinges: equal ranges
    np.testing.assert_array_equal(rng_hi[:4], rng_hi[4:])
    assert np.all(rng_lo[:4] <= lo - 20.0), (rng_lo[:4], lo)
    assert np.all(rng_hi[:4] >= hi + 20.0), (rng_hi[:4], hi)


# ----------------------------------------------------------------------------
# keyframes
# ----------------------------------------------------------------------------

def test_home_keyframe_is_the_upright_pose(model, index):
    """home: torso at qpos0, every hinge zero, arms and wings straight up: each wingtip at
    torso + l1 + l2 + w_r·ẑ (Table I), to round-off (~1e-16 m)."""
    key = model.key("home")
    np.testing.assert_array_equal(key.qpos[:7], model.qpos0[:7])
    np.testing.assert_array_equal(index.joints(key.qpos), np.zeros(8))
    np.testing.assert_array_equal(key.ctrl, np.zeros(8))
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, key.id)
    mujoco.mj_kinematics(model, d)
    up = np.array([0.0, 0.0, 1.0])
    for side in ("left", "right"):
        expect = key.qpos[:3] + P.side_l1(side) + P.l2 + P.wing_span * up
        np.testing.assert_allclose(d.site(f"wingtip_{side}").xpos, expect, rtol=0, atol=1e-14)
        np.testing.assert_allclose(d.site(f"elbow_{side}").xpos, key.qpos[:3] + P.side_l1(side) + P.l2,
                                   rtol=0, atol=1e-14)


def test_paper_gait_keyframe_is_the_gait_at_t0(model, index):
    """paper_gait: the hinges at FlappingGait.paper()(0) (qpos in tree order, ctrl in paper
    order).  The file prints 6 decimals: |error| ≤ 5e-7 rad."""
    key = model.key("paper_gait")
    theta0 = FlappingGait.paper()(0.0)[0]
    np.testing.assert_array_equal(key.qpos[:7], model.qpos0[:7])
    np.testing.assert_allclose(index.joints(key.qpos), theta0, rtol=0, atol=5e-7)
    np.testing.assert_allclose(key.ctrl, theta0, rtol=0, atol=5e-7)
    # tree order really differs from paper order: mediolateral comes first in qpos
    expect = model.qpos0.copy()
    index.set_joints(expect, theta0)
    np.testing.assert_allclose(key.qpos, expect, rtol=0, atol=5e-7)
    assert key.qpos[7] == pytest.approx(theta0[1], abs=5e-7)  # mediolateral_left
    lo, hi = model.actuator_ctrlrange.T
    assert np.all((key.ctrl >= lo) & (key.ctrl <= hi))


def test_bad_model_path_is_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_model(tmp_path / "nope.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(ValueError, match="could not compile MJCF"):
        load_model(bad)
    other = tmp_path / "other.xml"
    other.write_text("<mujoco><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>")
    with pytest.raises(ValueError, match="not an Aerobat model"):
        load_model(other)


def test_index_paper_order(model, index):
    qpos = model.qpos0.copy()
    theta = np.arange(1.0, 9.0)
    index.set_joints(qpos, theta)
    np.testing.assert_array_equal(index.joints(qpos), theta)
    for k, name in enumerate(JOINT_ORDER):
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert qpos[model.jnt_qposadr[jid]] == theta[k]


# ----------------------------------------------------------------------------
# the scenes: cameras and scenery (models/scene*.xml)
# ----------------------------------------------------------------------------

SCENES = ("scene.xml", "scene_aero.xml", "scene_flight.xml")
SCENE_SPAN_S = 10.0  # the scenery must hold every scene's robot this long (models/scene.xml's header)
SCENE_SAMPLE_S = 0.1


def _cam(m: mujoco.MjModel, name: str) -> int:
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)


@pytest.fixture(scope="module")
def scene_runs():
    """Each scene opened as a viewer opens it (MjData at qpos0, the file's own options) and stepped
    10 s: (model, times, qpos every 0.1 s)."""
    runs = {}
    for name in SCENES:
        m = mujoco.MjModel.from_xml_path(str(MODEL_DIR / name))
        d = mujoco.MjData(m)
        every = int(round(SCENE_SAMPLE_S / m.opt.timestep))
        ts, qs = [0.0], [d.qpos.copy()]
        for _ in range(int(round(SCENE_SPAN_S / SCENE_SAMPLE_S))):
            mujoco.mj_step(m, d, nstep=every)
            ts.append(d.time)
            qs.append(d.qpos.copy())
        assert np.all(np.isfinite(qs[-1])), name
        runs[name] = (m, np.array(ts), np.array(qs))
    return runs


@pytest.mark.parametrize("name", SCENES)
def test_every_scene_opens_on_the_camera_that_follows_the_robot(name):
    """<global cameraid> is an index: it must name `follow`, the scene's cameras compiling before the
    robot's `track` (the world body's come first).  An index past the cameras compiles silently, so
    only this check catches a camera added or moved in the file."""
    m = mujoco.MjModel.from_xml_path(str(MODEL_DIR / name))
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)]
    assert names == ["follow", "side", "fall", "track"]
    assert names[m.vis.global_.cameraid] == "follow"
    for cam in ("follow", "side"):  # they move with the centre of mass of the world's subtree: the robot
        c = _cam(m, cam)
        assert m.cam_bodyid[c] == 0 and m.cam_mode[c] == mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM


def test_follow_camera_is_the_render_follow_view(scene_runs):
    """The scene's default camera is `aerobat render`'s default view (render.FOLLOW_CAMERA about the
    robot's CoM), at every sampled state of a flight.

    Error model: the file writes the camera's offset and axes to 5 decimals (≤ 5e-6 each) from the
    CoM at qpos0, also to 5 decimals: position ≤ √3·1e-5 m, axes ≤ 1e-5 after MuJoCo orthonormalises
    them; the bound 2e-5 holds with margin.
    """
    from aerobat_mj.render import FOLLOW_CAMERA

    m, _, qs = scene_runs["scene_flight.xml"]
    d = mujoco.MjData(m)
    c = _cam(m, "follow")
    torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso")
    az, el = np.deg2rad(FOLLOW_CAMERA["azimuth"]), np.deg2rad(FOLLOW_CAMERA["elevation"])
    forward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    for q in qs[::10]:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_camlight(m, d)
        np.testing.assert_allclose(d.subtree_com[0], d.subtree_com[torso], rtol=0, atol=1e-12)
        np.testing.assert_allclose(d.cam_xpos[c], d.subtree_com[0] - FOLLOW_CAMERA["distance"] * forward,
                                   rtol=0, atol=2e-5)
        R = d.cam_xmat[c].reshape(3, 3)
        np.testing.assert_allclose(R, np.column_stack([right, up, -forward]), rtol=0, atol=2e-5)


def _plane_hit(d: mujoco.MjData, m: mujoco.MjModel, g: int, origin: np.ndarray, ray: np.ndarray):
    """(distance, local xy) where ``ray`` from ``origin`` meets plane geom ``g``, or None."""
    n = d.geom_xmat[g].reshape(3, 3)[:, 2]
    den = float(ray @ n)
    if abs(den) < 1e-12:
        return None
    s = float((d.geom_xpos[g] - origin) @ n) / den
    if s <= 0:
        return None
    local = d.geom_xmat[g].reshape(3, 3).T @ (origin + s * ray - d.geom_xpos[g])
    return s, local[:2]


@pytest.mark.parametrize("name", SCENES)
def test_scenery_holds_the_robot_for_the_first_10_s(scene_runs, name):
    """For 10 s, as a viewer runs it: the robot stays ≥ 1 m in front of both backdrops and above the
    ground, and behind it `follow` and `side` see a backdrop over their whole vertical field of view
    (the centre ray meets one inside its rectangle shrunk by the half-height of the view there).

    It can fail: the former scene lost the plain robot below its ground at 3.2 s and the aero and
    flight robots behind its back backdrop at 2.6 s and 6.3 s."""
    m, ts, qs = scene_runs[name]
    d = mujoco.MjData(m)
    geoms = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("ground", "backdrop_side", "backdrop_far")}
    assert min(geoms.values()) >= 0
    for t, q in zip(ts, qs, strict=True):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_camlight(m, d)
        com = d.subtree_com[0]
        for g in geoms.values():
            n = d.geom_xmat[g].reshape(3, 3)[:, 2]
            assert (com - d.geom_xpos[g]) @ n > 1.0, f"{name}: at {t:.1f} s the robot is past {m.geom(g).name}"
        for cam in ("follow", "side"):
            c = _cam(m, cam)
            ray = -d.cam_xmat[c].reshape(3, 3)[:, 2]
            half = np.tan(np.deg2rad(m.cam_fovy[c]) / 2)
            hits = []
            for gname in ("backdrop_side", "backdrop_far"):
                g = geoms[gname]
                hit = _plane_hit(d, m, g, d.cam_xpos[c], ray)
                if hit is not None:
                    s, xy = hit
                    margin = s * half  # the view's half-height at the backdrop, m (the planes are upright)
                    if abs(xy[0]) <= m.geom_size[g][0] and abs(xy[1]) <= m.geom_size[g][1] - margin:
                        hits.append(gname)
            assert hits, f"{name}: at {t:.1f} s `{cam}` sees past the scenery"


def test_the_measured_10_s_excursions_are_the_documented_ones(scene_runs):
    """models/scene.xml's header and docs/VIEWING.md: in 10 s the plain robot falls 490 m, the aero
    robot 98 m down and 51 m downwind, the flight robot 25 m down and 10 m downwind (torso, from
    z = 1 m).  The plain fall is 4.9·t² to the integrator's O(g·h·t) = 0.02 m; the others are
    rounded to the metre: |error| ≤ 0.6 m."""
    expect = {"scene.xml": (0.0, 490.0), "scene_aero.xml": (51.0, 98.0), "scene_flight.xml": (10.0, 25.0)}
    for name, (drift, fall) in expect.items():
        _, _, qs = scene_runs[name]
        assert abs(-qs[-1, 0] - drift) <= 0.6 and abs(1.0 - qs[-1, 2] - fall) <= 0.6, (name, qs[-1, :3])


@pytest.mark.parametrize("name", SCENES)
def test_default_camera_shows_the_robot_at_0_3_and_8_s(scene_runs, name):
    """Offscreen, through the scene's default camera, as the viewer opens it: the robot covers ≥ 1 % of
    the image (MuJoCo's segmentation rendering: pixels of geoms on the robot's bodies) at 0, 3, 8 s."""
    m, ts, qs = scene_runs[name]
    d = mujoco.MjData(m)
    with mujoco.Renderer(m, 120, 160) as r:
        r.enable_segmentation_rendering()
        for t in (0.0, 3.0, 8.0):
            d.qpos[:] = qs[int(np.argmin(np.abs(ts - t)))]
            mujoco.mj_forward(m, d)
            r.update_scene(d, camera=int(m.vis.global_.cameraid))
            seg = r.render()
            robot = (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM) & (m.geom_bodyid[np.maximum(seg[..., 0], 0)] > 0)
            assert robot.mean() >= 0.01, f"{name}: robot covers {robot.mean():.2%} of the frame at {t} s"

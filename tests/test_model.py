"""The MJCF against the paper: Table I, eq. rotation_matrices, linear_position, energy."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
from _states import random_state

from aerobat_mj import params
from aerobat_mj.gait import JOINT_ORDER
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


@pytest.mark.parametrize("name", ["aerobat.xml", "scene.xml"])
def test_scenes_step_without_warnings(name, rng):
    """Menagerie-style: 2 s under deterministic ctrl noise, no MuJoCo warning, no NaN."""
    model = mujoco.MjModel.from_xml_path(str(Path(model_path()).parent / name))
    data = mujoco.MjData(model)
    key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")
    mujoco.mj_resetDataKeyframe(model, data, key)
    lo, hi = model.actuator_ctrlrange.T
    steps = int(round(2.0 / model.opt.timestep))
    noise = np.random.default_rng(7)
    for _ in range(steps):
        data.ctrl[:] = np.clip(data.ctrl + 0.01 * noise.standard_normal(model.nu), lo, hi)
        mujoco.mj_step(model, data)
    assert np.all(np.isfinite(data.qpos))
    for w in mujoco.mjtWarning.__members__.values():
        if w == mujoco.mjtWarning.mjNWARNING:
            continue
        assert data.warning[w].number == 0, f"MuJoCo warning {w.name} in {name}"


def test_keyframes_store_qpos_and_ctrl(model):
    assert model.nkey >= 2
    for k in range(model.nkey):
        assert np.all(np.isfinite(model.key_qpos[k])) and model.key_ctrl.shape[1] == model.nu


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

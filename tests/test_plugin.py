"""The native aerodynamics plugin ``aerobat.strip_aero`` against its Python reference (aero.py).

Error model for plugin-vs-reference comparisons: both evaluate the same closed-form strip sums
(N = 16 strips, ~40 flops per strip, then one mj_applyFT), in different operation orders (numpy
reductions vs a sequential C loop).  Each wrench component is then exact to within
~N·40·eps ≈ 1.4e-13 of the largest term it sums, and the generalized force (a 14×6 Jacobian
product) adds ~14·eps.  The issue's bound of 1e-10 relative (norm-wise, |Δ|∞ / |ref|∞) leaves three
orders of magnitude of margin for operation-order effects while still catching any wrong term
(a wrong sign, lever or coefficient changes the result at the 1e-3 level or more).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import mujoco
import mujoco.batch
import mujoco.rollout
import numpy as np
import pytest
from _states import roundoff

import aerobat_mj as ab
from aerobat_mj import aero, native, sim
from aerobat_mj.aero import DEFAULT_N_STRIPS
from aerobat_mj.model import (
    AERO_PLUGIN,
    AerobatIndex,
    aero_instance,
    aero_model_xml,
    aero_scene_xml,
    load_aero_model,
    load_model,
    model_path,
)
from aerobat_mj.native import build as native_build
from aerobat_mj.params import PAPER

pytestmark = pytest.mark.skipif(not native.available(), reason=f"native plugins: {native.status()}")

REL_TOL = 1e-10
"""Plugin vs Python reference, norm-wise relative (see the module docstring's error model)."""


def _random_state(rng, model):
    q = model.qpos0.copy()
    q[0:3] = rng.normal(size=3)
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    q[7:] = rng.uniform(-np.pi, np.pi, model.nq - 7)
    v = rng.normal(size=model.nv) * np.r_[np.full(3, 2.0), np.full(3, 20.0), np.full(model.nv - 6, 60.0)]
    return q, v


def _reference_qfrc(model, data, wind, aero_model, n_strips=16, prefixes=("",), params=PAPER):
    """Σ over wings of aero.wing_wrench applied at the elbow with mj_applyFT (the Python path)."""
    out = np.zeros(model.nv)
    for prefix, side in ((p, s) for p in prefixes for s in ("left", "right")):
        b = model.body(f"{prefix}wing_{side}").id
        R = data.xmat[b].reshape(3, 3)
        o = data.xpos[b]
        w = data.cvel[b, :3]
        v = data.cvel[b, 3:] + np.cross(w, o - data.subtree_com[model.body_rootid[b]])
        f, t = aero.wing_wrench(R, o, v, w, side, wind=wind, model=aero_model, n_strips=n_strips, params=params)
        mujoco.mj_applyFT(model, data, f, t, o, b, out)
    return out


@pytest.mark.parametrize("aero_model", ["quasi-steady", "paper"])
def test_generalized_force_equals_reference_over_random_states(aero_model):
    plain = load_model()
    m = load_aero_model(aero_model=aero_model)
    d, d0 = mujoco.MjData(m), mujoco.MjData(plain)
    adr = m.plugin_stateadr[aero_instance(m)]
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(1000):
        q, v = _random_state(rng, m)
        wind = rng.normal(size=3) * 3.0
        d.qpos[:], d.qvel[:] = q, v
        d0.qpos[:], d0.qvel[:] = q, v
        d.plugin_state[adr:adr + 3] = wind
        mujoco.mj_forward(m, d)
        mujoco.mj_forward(plain, d0)
        got = d.qfrc_passive - d0.qfrc_passive
        ref = _reference_qfrc(plain, d0, wind, aero_model)
        scale = np.abs(ref).max()
        assert scale > 1e-6, "a random state with no aerodynamic force proves nothing"
        worst = max(worst, np.abs(got - ref).max() / scale)
    assert worst <= REL_TOL, f"plugin vs reference: worst relative difference {worst:.2e}"


def test_strip_count_is_honoured():
    """n_strips changes the integral exactly as the reference's n_strips does."""
    m4 = load_aero_model(n_strips=4)
    plain = load_model()
    d, d0 = mujoco.MjData(m4), mujoco.MjData(plain)
    q, v = _random_state(np.random.default_rng(3), m4)
    for dd, mm in ((d, m4), (d0, plain)):
        dd.qpos[:], dd.qvel[:] = q, v
        mujoco.mj_forward(mm, dd)
    got = d.qfrc_passive - d0.qfrc_passive
    ref4 = _reference_qfrc(plain, d0, (-2, 0, 0), "quasi-steady", n_strips=4)
    ref16 = _reference_qfrc(plain, d0, (-2, 0, 0), "quasi-steady", n_strips=16)
    assert np.abs(got - ref4).max() <= REL_TOL * np.abs(ref4).max()
    assert np.abs(ref4 - ref16).max() > 1e3 * REL_TOL * np.abs(ref16).max()  # the count matters


PLATE = {"chord": 0.11, "span": 0.19, "density": 1.3}
"""A plate with chord ≠ span in air with density ≠ 1 (m, m, kg/m³): at Table I's 0.15 × 0.15 m plate in
ρ = 1 air a chord/span swap or an ignored density would pass every test."""


def _params(chord, span, density):
    return dataclasses.replace(PAPER, wing_chord=chord, wing_span=span, air_density=density)


@pytest.mark.parametrize("aero_model", ["quasi-steady", "paper"])
def test_chord_span_and_density_act_as_in_the_reference(aero_model):
    """The plugin configured with PLATE against aero.py with the same plate and air (the error model of
    the module docstring), over random states; the swapped plate (chord ↔ span) misses the reference
    by O(1), so the comparison tells the two keys apart."""
    plain = load_model()
    m = load_aero_model(aero_model=aero_model, **PLATE)
    swapped = load_aero_model(aero_model=aero_model, chord=PLATE["span"], span=PLATE["chord"],
                              density=PLATE["density"])
    d, d0, ds = mujoco.MjData(m), mujoco.MjData(plain), mujoco.MjData(swapped)
    rng = np.random.default_rng(23)
    worst, gaps = 0.0, []
    for _ in range(300):
        q, v = _random_state(rng, m)
        wind = rng.normal(size=3) * 3.0
        for dd in (d, d0, ds):
            dd.qpos[:], dd.qvel[:] = q, v
        d.plugin_state[:] = ds.plugin_state[:] = wind  # the aero instance's state is all of it
        for dd, mm in ((d, m), (d0, plain), (ds, swapped)):
            mujoco.mj_forward(mm, dd)
        ref = _reference_qfrc(plain, d0, wind, aero_model, params=_params(**PLATE))
        scale = np.abs(ref).max()
        worst = max(worst, np.abs(d.qfrc_passive - d0.qfrc_passive - ref).max() / scale)
        gaps.append(np.abs(ds.qfrc_passive - d0.qfrc_passive - ref).max() / scale)
    assert worst <= REL_TOL, f"plugin vs reference: worst relative difference {worst:.2e}"
    assert np.median(gaps) > 1e-2, "the swapped plate must not pass for the configured one"


def _with_wrench_sensor(**config) -> mujoco.MjModel:
    """The aero model configured so, with the instance's sensor: each wing's [force N, torque about
    its root N·m], world frame, left then right."""
    xml = aero_model_xml(**config).replace(
        "  </sensor>", '    <plugin name="wing_wrench" instance="aero"/>\n  </sensor>', 1)
    return mujoco.MjModel.from_xml_string(xml)


def _wrenches(m: mujoco.MjModel, qpos, qvel) -> tuple[np.ndarray, mujoco.MjData]:
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos, qvel
    mujoco.mj_forward(m, d)
    s = m.sensor("wing_wrench")
    return d.sensordata[s.adr[0]:s.adr[0] + s.dim[0]].reshape(2, 6).copy(), d


def test_force_is_proportional_to_density_bit_for_bit():
    """q = ρ/2·(chord·span)/N multiplies every strip force and nothing else depends on ρ.  Doubling ρ
    doubles q exactly (scaling by a power of two is exact in binary floating point and commutes with
    every later rounding, away from underflow), so every wrench doubles bit for bit; ρ = 0: none."""
    rng = np.random.default_rng(29)
    q, v = _random_state(rng, load_model())
    w1, _ = _wrenches(_with_wrench_sensor(**PLATE), q, v)
    w2, _ = _wrenches(_with_wrench_sensor(**(PLATE | {"density": 2 * PLATE["density"]})), q, v)
    w0, _ = _wrenches(_with_wrench_sensor(**(PLATE | {"density": 0.0})), q, v)
    assert np.abs(w1).max() > 1e-3
    assert np.array_equal(w2, 2.0 * w1)
    assert not w0.any()


def test_in_pure_translation_the_force_is_the_areas_and_acts_at_quarter_chord_mid_span():
    """Robot translating without rotation: every strip sees the same airfoil velocity, so the force
    depends on the plate's area alone (chord·span: a swapped plate gives the same force bit for bit,
    the product being commutative) and its moment about the root is (chord/4·e_c + span/2·e_r) × F
    (Σ r_k = N·span/2), to the round-off of N strip sums: here the two keys have different levers."""
    rng = np.random.default_rng(31)
    plain = load_model()
    q, _ = _random_state(rng, plain)
    v = np.zeros(plain.nv)
    v[0:3] = rng.normal(size=3) * 4.0  # the free joint's linear velocity only: all bodies translate
    out = {}
    for chord, span in ((PLATE["chord"], PLATE["span"]), (PLATE["span"], PLATE["chord"])):
        m = _with_wrench_sensor(chord=chord, span=span, density=PLATE["density"])
        w, d = _wrenches(m, q, v)
        for k, side in enumerate(("left", "right")):
            R = d.xmat[m.body(f"wing_{side}").id].reshape(3, 3)
            force, torque = w[k, :3], w[k, 3:]
            lever = 0.25 * chord * R[:, 0] + 0.5 * span * R[:, 2]
            n = DEFAULT_N_STRIPS
            assert np.abs(torque - np.cross(lever, force)).max() <= roundoff(4 * n + 20, np.abs(force).max() * span)
        out[chord] = w
    a, b = out[PLATE["chord"]], out[PLATE["span"]]
    assert np.abs(a[:, :3]).max() > 1e-3
    assert np.array_equal(a[:, :3], b[:, :3])
    assert np.abs(a[:, 3:] - b[:, 3:]).max() > 1e-2 * np.abs(a[:, 3:]).max()


def test_a_plate_flapping_about_its_root_in_still_air_follows_the_closed_form():
    """Only the elbows turn (axis e_c through the root while feathering is 0), wind 0: strip k moves
    along the normal at ω·r_k, α = 90°, so its normal force is the drag C_D(90°)·q·(ω r_k)², q =
    ρ/2·chord·span/N, with r_k = (k + ½)/N·span (quasi-steady).  Summed (Σ(k+½)² = N(4N²−1)/12,
    Σ(k+½)³ = N²(2N²−1)/8):
        F·e_y = sgn(ω)·C_D(90°)·ρ/2·ω²·chord·span³·(4N²−1)/(12N²)
        τ·e_r = (chord/4)·F·e_y,   τ·e_c = −sgn(ω)·C_D(90°)·ρ/2·ω²·chord·span⁴·(2N²−1)/(8N²)
    (e_y = e_r × e_c; at α = 90° the lift lies along e_c, whose sign the model leaves to a ≈ 0, so the
    components that carry it are not compared).  Linear in chord and ρ, cubic and quartic in span: no
    swap passes.  Tolerance: the C_D interpolant's 1e-13 (init checks it) plus N-term sums' round-off."""
    plain = load_model()
    ix = AerobatIndex(plain)
    rng = np.random.default_rng(37)
    n = 12
    cd90 = 1.92 - 1.55 * np.cos(np.deg2rad(2.04 * 90.0 - 9.82))
    for chord, span, density in ((0.11, 0.19, 1.3), (0.19, 0.11, 0.7)):
        m = _with_wrench_sensor(chord=chord, span=span, density=density, wind=(0, 0, 0), n_strips=n)
        q = plain.qpos0.copy()
        quat = rng.normal(size=4)
        q[3:7] = quat / np.linalg.norm(quat)
        th = rng.uniform(-1.5, 1.5, 8)
        th[[3, 7]] = 0.0  # feathering 0: the elbow axis is the plate's chord axis e_c
        ix.set_joints(q, th)
        rates = np.zeros(8)
        rates[[2, 6]] = rng.uniform(5, 40, 2) * rng.choice([-1, 1], 2)  # elbows only
        v = np.zeros(plain.nv)
        ix.set_joint_rates(v, rates)
        w, d = _wrenches(m, q, v)
        for k, side in enumerate(("left", "right")):
            b = m.body(f"wing_{side}").id
            R = d.xmat[b].reshape(3, 3)
            ec, ey, er = R[:, 0], R[:, 1], R[:, 2]
            omega = d.cvel[b, :3] @ ec
            np.testing.assert_allclose(d.cvel[b, :3], omega * ec, rtol=0, atol=1e-12 * abs(omega))
            f_y = np.sign(omega) * cd90 * 0.5 * density * omega**2 * chord * span**3 * (4 * n * n - 1) / (12 * n * n)
            m_c = -np.sign(omega) * cd90 * 0.5 * density * omega**2 * chord * span**4 * (2 * n * n - 1) / (8 * n * n)
            got = np.array([w[k, :3] @ ey, w[k, 3:] @ er, w[k, 3:] @ ec])
            expect = np.array([f_y, 0.25 * chord * f_y, m_c])
            tol = (1e-13 / cd90 + roundoff(4 * n + 20, 1.0)) * np.abs(expect)
            assert np.all(np.abs(got - expect) <= tol), (got, expect)


def test_forces_are_added_not_overwritten_and_xfrc_is_left_alone():
    m = load_aero_model()
    plain = load_model()
    d, d0 = mujoco.MjData(m), mujoco.MjData(plain)
    q, v = _random_state(np.random.default_rng(11), m)
    for dd, mm in ((d, m), (d0, plain)):
        dd.qpos[:], dd.qvel[:] = q, v
        dd.xfrc_applied[2] = [0.1, -0.2, 0.3, 1e-3, 2e-3, -1e-3]
        mujoco.mj_forward(mm, dd)
    assert np.array_equal(d.xfrc_applied, d0.xfrc_applied)
    got = d.qfrc_passive - d0.qfrc_passive  # the plain model's passive force is MuJoCo's own
    ref = _reference_qfrc(plain, d0, (-2, 0, 0), "quasi-steady")
    assert np.abs(got - ref).max() <= REL_TOL * np.abs(ref).max()


def test_mirror_symmetric_state_gives_mirror_symmetric_wrenches():
    """Equal joint angles and rates on both sides, torso on the symmetry plane, wind in it:
    the lateral force and the roll and yaw moments vanish (to round-off of the terms)."""
    m = load_aero_model()
    ix = AerobatIndex(m)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(5)
    th = rng.uniform(-1, 1, 4)
    thd = rng.uniform(-30, 30, 4)
    d.qpos[3:7] = [1, 0, 0, 0]
    ix.set_joints(d.qpos, np.r_[th, th])
    ix.set_joint_rates(d.qvel, np.r_[thd, thd])
    d.qvel[0], d.qvel[2], d.qvel[4] = 0.7, -0.3, 2.0  # forward, vertical, pitch rate
    d.plugin_state[:] = [-2.0, 0.0, 0.5]
    mujoco.mj_forward(m, d)
    f = d.qfrc_passive
    scale = np.abs(f).max()
    # free joint dofs: [vx vy vz wx wy wz]; lateral force, roll and yaw moment must vanish
    assert scale > 1e-3
    assert np.abs(f[[1, 3, 5]]).max() <= 1e3 * np.finfo(float).eps * scale


def test_wind_is_per_simulation_state_and_reset_restores_config():
    m = load_aero_model()
    d = mujoco.MjData(m)
    adr = m.plugin_stateadr[aero_instance(m)]
    assert m.plugin_statenum[aero_instance(m)] == 3
    assert np.array_equal(d.plugin_state[adr:adr + 3], [-2.0, 0.0, 0.0])
    d.plugin_state[adr:adr + 3] = [1.0, 2.0, 3.0]
    mujoco.mj_resetData(m, d)
    assert np.array_equal(d.plugin_state[adr:adr + 3], [-2.0, 0.0, 0.0])
    m2 = load_aero_model(wind=(0.5, -1.0, 0.25))
    assert np.array_equal(mujoco.MjData(m2).plugin_state, [0.5, -1.0, 0.25])


def _rk4_without_servos():
    """The aero model, RK4, servos off: an unactuated robot under gravity and air (the file's stiff
    servos are meant for its own implicit integrator)."""
    m = load_aero_model()
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    m.actuator_gainprm[:] = 0
    m.actuator_biasprm[:] = 0
    m.dof_damping[:] = 0
    return m


def _batch_states(m, n, seed):
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n):
        q, v = _random_state(rng, m)
        v *= 0.05
        q[0:3] = [0, 0, 1]
        rows.append((q, v, rng.normal(size=3)))
    return rows


def test_batch_with_two_threads_is_bit_identical_to_serial_stepping_with_per_member_wind():
    m = _rk4_without_servos()
    n, nstep = 6, 200
    rows = _batch_states(m, n, 2)
    batch = mujoco.batch.Batch(m, nsim=n, nthread=2)
    batch.reset()
    for i, (q, v, w) in enumerate(rows):
        batch.qpos[i], batch.qvel[i] = q, v
        batch.plugin_state[i] = w
    batch.step(nstep=nstep)
    qpos_batch = np.array(batch.qpos)
    for i, (q, v, w) in enumerate(rows):
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:], d.plugin_state[:] = q, v, w
        for _ in range(nstep):
            mujoco.mj_step(m, d)
        assert np.array_equal(qpos_batch[i], d.qpos), f"member {i} differs from serial stepping"
    # the wind really is per member: equal states with different winds diverge
    assert not np.array_equal(qpos_batch[0], qpos_batch[1])


def test_rollout_runs_the_plugin_model_with_no_python_in_the_loop():
    m = _rk4_without_servos()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("paper_gait").id)
    size = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    s0 = np.empty(size)
    mujoco.mj_getState(m, d, s0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    state, _ = mujoco.rollout.rollout(m, d, s0[None], nstep=100)
    ref = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, ref, m.key("paper_gait").id)
    for _ in range(100):
        mujoco.mj_step(m, ref)
    final = np.empty(size)
    mujoco.mj_getState(m, ref, final, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    assert np.array_equal(state[0, -1], final)


def _two_robot_world(robot_xml: str) -> mujoco.MjModel:
    world = mujoco.MjSpec()
    world.option.timestep = 2e-4
    world.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    world.worldbody.add_body(name="ballast", pos=[0, 0, 3]).add_geom(size=[0.01, 0, 0], mass=0.01)
    for prefix, x in (("a_", 0.0), ("b_", 1.0)):
        frame = world.worldbody.add_frame(pos=[x, 0, 1])
        world.attach(mujoco.MjSpec.from_string(robot_xml), prefix=prefix, frame=frame)
    return world.compile()


def test_wing_side_comes_from_the_body_not_from_fixed_ids():
    """Two robots attached behind an extra body (all ids shifted): each wing's force matches the
    reference, so the plugin finds its wings and their sides from the bodies it is attached to."""
    m = _two_robot_world(aero_model_xml())
    m0 = _two_robot_world(model_path().read_text())
    assert m.nplugin == 2 and m0.nplugin == 0 and m.nv == m0.nv
    d, d0 = mujoco.MjData(m), mujoco.MjData(m0)
    rng = np.random.default_rng(9)
    qvel = rng.normal(size=m.nv) * 5
    d.qvel[:], d0.qvel[:] = qvel, qvel
    for j in range(m.njnt):
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
            angle = rng.uniform(-1, 1)
            d.qpos[m.jnt_qposadr[j]] = d0.qpos[m.jnt_qposadr[j]] = angle
    mujoco.mj_forward(m, d)
    mujoco.mj_forward(m0, d0)
    ref = _reference_qfrc(m0, d0, (-2.0, 0.0, 0.0), "quasi-steady", prefixes=("a_", "b_"))
    got = d.qfrc_passive - d0.qfrc_passive
    assert np.abs(got - ref).max() <= REL_TOL * np.abs(ref).max()


@pytest.mark.parametrize("key, value, fragment", [
    ("model", "laminar", 'model="laminar"'),
    ("n_strips", "0", 'n_strips="0"'),
    ("n_strips", "2.5", 'n_strips="2.5"'),
    ("wind", "north", 'wind="north"'),
    ("wind", "1 2", 'wind="1 2"'),
    ("chord", "-0.1", 'chord="-0.1"'),
    ("density", "nan", 'density="nan"'),
])
def test_bad_config_is_refused_at_load_naming_key_and_value(key, value, fragment):
    xml, n = re.subn(f'<config key="{key}" value="[^"]*"/>', f'<config key="{key}" value="{value}"/>',
                     aero_model_xml())
    assert n == 1
    with pytest.raises(ValueError) as err:
        mujoco.MjData(mujoco.MjModel.from_xml_string(xml))
    assert fragment in str(err.value)


def test_load_aero_model_errors_are_one_line():
    with pytest.raises(ValueError) as err:
        load_aero_model(n_strips=0)
    msg = str(err.value)
    assert "\n" not in msg and 'n_strips="0"' in msg and AERO_PLUGIN in msg


def test_committed_model_files_match_their_generators():
    assert model_path(aero=True).read_text() == aero_model_xml(airspeed=native.FILE_AIRSPEED["aerobat_aero.xml"])
    assert model_path(scene=True, aero=True).read_text() == aero_scene_xml()


def test_aero_model_has_the_plain_models_structure():
    plain = load_model()
    m = load_aero_model()
    for field in ("body_parentid", "body_mass", "body_inertia", "body_pos", "jnt_type", "jnt_axis",
                  "jnt_qposadr", "actuator_trnid", "actuator_gainprm", "actuator_ctrlrange"):
        assert np.array_equal(getattr(plain, field), getattr(m, field)), field
    for obj, n in ((mujoco.mjtObj.mjOBJ_BODY, plain.nbody), (mujoco.mjtObj.mjOBJ_JOINT, plain.njnt),
                   (mujoco.mjtObj.mjOBJ_ACTUATOR, plain.nu)):
        assert [mujoco.mj_id2name(plain, obj, i) for i in range(n)] == \
               [mujoco.mj_id2name(m, obj, i) for i in range(n)]


def test_scene_aero_under_random_ctrl_raises_no_warning():
    """10 s of random targets within ctrlrange, at the file's own step: no MuJoCo warning."""
    m = mujoco.MjModel.from_xml_path(str(model_path(scene=True, aero=True)))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(17)
    lo, hi = m.actuator_ctrlrange.T
    hold = max(1, int(round(0.05 / m.opt.timestep)))
    nstep = int(round(10.0 / m.opt.timestep))
    for i in range(nstep):
        if i % hold == 0:
            d.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(m, d)
    warnings = {mujoco.mjtWarning(i).name: d.warning[i].number for i in range(len(d.warning))
                if d.warning[i].number}
    assert not warnings, warnings
    assert np.all(np.isfinite(d.qpos))


def test_a_process_that_imports_only_mujoco_loads_the_aero_scene():
    code = ("import mujoco, sys\n"
            f"m = mujoco.MjModel.from_xml_path({str(model_path(scene=True, aero=True))!r})\n"
            "d = mujoco.MjData(m)\n"
            "mujoco.mj_forward(m, d)\n"
            "assert 'aerobat_mj.sim' not in sys.modules\n"
            "print(m.nplugin, abs(d.qfrc_passive).max() > 0)\n")
    env = {k: v for k, v in os.environ.items() if k != "AEROBAT_MJ_NO_NATIVE"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1", "True"]


def test_library_built_for_another_mujoco_is_refused_with_a_clear_reason(tmp_path, monkeypatch):
    lib = tmp_path / native_build.LIBRARY_NAME
    lib.write_bytes(b"not a library")  # never dlopen-ed: the version check comes first
    (tmp_path / native_build.BUILD_INFO_NAME).write_text(json.dumps({"mujoco": "3.9.9"}))
    monkeypatch.setattr(native, "LIBRARY_PATH", lib)
    monkeypatch.setattr(native, "_BUILD_INFO", tmp_path / native_build.BUILD_INFO_NAME)
    st = native._try_register()
    assert not st.loaded
    assert "3.9.9" in st.reason and mujoco.mj_versionString() in st.reason and "rebuild" in st.reason


def test_missing_library_is_reported_not_raised(tmp_path, monkeypatch):
    monkeypatch.setattr(native, "LIBRARY_PATH", tmp_path / "absent.so")
    st = native._try_register()
    assert not st.loaded and "not built" in st.reason


def test_build_without_a_compiler_fails_with_one_clear_error(tmp_path):
    with pytest.raises(RuntimeError, match="no C compiler"):
        native_build.build(tmp_path, cc="no-such-compiler-aerobat", quiet=True)
    assert not list(tmp_path.iterdir())  # nothing half-written


SIM_QPOS_TOL = 1e-10
"""simulate() with the plugin vs the Python callback, qpos over 0.5 s at RK4 0.2 ms: the forces agree
to ~2e-15 relative (above), so each step differs by δ ≈ a few eps·|q| ≈ 1e-15; over n = 2500 steps
that accumulates to n·δ ≈ 3e-12, amplified by the trajectory's sensitivity to perturbations, which
grows by at most ~30 over 0.5 s (docs/VALIDATION.md, growth factor): ≈ 1e-10 worst case."""


@pytest.mark.parametrize("aero_model", ["quasi-steady", "paper"])
def test_simulate_with_the_plugin_agrees_with_the_python_callback(aero_model):
    a = ab.simulate(None, 0.5, aero=aero_model, aero_backend="plugin", wind=(-2.0, 0.3, 0.1))
    b = ab.simulate(None, 0.5, aero=aero_model, aero_backend="python", wind=(-2.0, 0.3, 0.1))
    assert a.meta["aero_backend"] == "plugin" and b.meta["aero_backend"] == "python"
    assert a.meta["integrator"] == "RK4" and a.meta["timestep"] == 2e-4
    assert np.abs(a.qpos - b.qpos).max() <= SIM_QPOS_TOL
    # the recorded wrenches are the same quantity in both (REL_TOL of their scale, plus the drift above)
    scale = np.abs(b.aero_force).max()
    assert np.abs(a.aero_force - b.aero_force).max() <= 1e3 * SIM_QPOS_TOL * scale
    # and the air matters: without it the run is different by far more than the agreement
    c = ab.simulate(None, 0.5, aero=None)
    assert np.abs(c.qpos - b.qpos).max() > 1e6 * SIM_QPOS_TOL


def test_plugin_is_the_default_and_the_callback_stays_off():
    seen = []
    traj = ab.simulate(None, 0.01, constraint="pd",
                       progress=lambda t: seen.append(mujoco.get_mjcb_control()))
    assert traj.meta["aero_backend"] == "plugin"
    assert seen and all(cb is None for cb in seen)  # PD + plugin: no process-global hook at all


def test_models_carrying_the_plugin_are_not_given_air_twice_or_silently_none():
    m = load_aero_model()
    with pytest.raises(ValueError, match="twice"):
        ab.simulate(None, 0.01, model=m, aero_backend="python")
    with pytest.raises(ValueError, match="aero=None"):
        ab.simulate(None, 0.01, model=m, aero=None)
    with pytest.raises(ValueError, match="aero_backend must be"):
        ab.simulate(None, 0.01, aero_backend="cuda")
    assert ab.simulate(None, 0.01, model=m).meta["aero_backend"] == "plugin"


def test_without_the_plugin_simulate_falls_back_with_a_one_line_notice(monkeypatch, capsys):
    fake = native.NativeStatus(False, "native plugins not built (test)", "x.so", None, None)
    monkeypatch.setattr(native, "_STATUS", fake)
    monkeypatch.setattr(native, "_NOTICED", False)
    monkeypatch.setattr(native, "register", lambda: fake)
    traj = ab.simulate(None, 0.005)
    assert traj.meta["aero_backend"] == "python"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not built (test)" in err[0] and "Python aerodynamics" in err[0]
    with pytest.raises(native.NativeUnavailableError, match="not built"):
        ab.simulate(None, 0.005, aero_backend="plugin")
    plan = ab.engine.plan_run(sim.SimConfig.make(0.1, "exact", "paper", (0, 0, 0)), [ab.FlappingGait.paper()])
    assert plan.engine == "reference" and plan.air == "python" and "not available" in plan.reasons[0]


def test_sanitizer_run_uses_the_sanitizer_build():
    """scripts/sanitize.sh points AEROBAT_MJ_NATIVE_LIB at its build: the tests must really load it."""
    lib = os.environ.get("AEROBAT_MJ_NATIVE_LIB")
    if not lib:
        pytest.skip("not a sanitizer run")
    assert native.status().library == lib and native.status().loaded


@pytest.mark.parametrize("source, heading", [("strip_aero.c", "## `aerobat.strip_aero`"),
                                             ("gait_constraint.c", "## `aerobat.gait_constraint`")])
def test_the_docs_table_every_config_key_the_plugin_declares(source, heading):
    """docs/PLUGINS.md's config table of each plugin lists exactly the keys its C source declares."""
    root = Path(__file__).resolve().parents[1]
    text = (root / "aerobat_mj" / "native" / source).read_text()
    block = text.split("kAttributes[] = {", 1)[1].split("};", 1)[0]
    declared = re.findall(r'^\s*"(\w+)",', block, re.M)
    section = (root / "docs" / "PLUGINS.md").read_text().split(heading, 1)[1].split("\n## ", 1)[0]
    documented = re.findall(r"^\| `(\w+)` \|", section, re.M)
    assert declared and documented == declared


def test_the_plugin_has_the_python_readings_and_no_other():
    """aerobat_mj.aero.READINGS and strip_aero.c's table of readings name the same readings: each
    Python name compiles in the plugin, and an unknown one is refused naming every known reading."""
    from aerobat_mj.model import aero_model_xml

    for name in aero.READINGS:
        mujoco.MjModel.from_xml_string(aero_model_xml(aero_model=name))
    with pytest.raises(ValueError) as err:
        mujoco.MjModel.from_xml_string(aero_model_xml(aero_model="viscous"))
    line = [ln for ln in str(err.value).splitlines() if "aerobat.strip_aero" in ln][-1]
    assert all(f'"{name}"' in line for name in aero.READINGS) and 'model="viscous"' in line


def test_the_strip_bound_is_the_plugins():
    """aerobat_mj.params.MAX_N_STRIPS (the Python check and the CLI's --strips range) is the plugin's bound."""
    from aerobat_mj.model import aero_model_xml
    from aerobat_mj.params import MAX_N_STRIPS

    assert aero.MAX_N_STRIPS == MAX_N_STRIPS
    mujoco.MjModel.from_xml_string(aero_model_xml(n_strips=MAX_N_STRIPS))
    with pytest.raises(ValueError, match="n_strips"):
        mujoco.MjModel.from_xml_string(aero_model_xml(n_strips=MAX_N_STRIPS + 1))
    with pytest.raises(ValueError, match=rf"\[1, {MAX_N_STRIPS}\]"):
        aero.check_strips(MAX_N_STRIPS + 1)

"""simulate(): the constrained system, conservation laws, step convergence, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from _states import roundoff

from aerobat_mj import aero
from aerobat_mj.constraint import ClosedLoopTarget
from aerobat_mj.gait import FlappingGait
from aerobat_mj.sim import SimulationDiverged, initial_state, simulate
from aerobat_mj.trajectory import Trajectory

G = FlappingGait.paper()


@pytest.fixture(scope="module")
def exact_short():
    return simulate(G, 0.3)


def test_exact_constraint_holds_joints_on_gait(exact_short):
    tr = exact_short
    assert np.abs(tr.joints - tr.target).max() < 1e-8
    assert tr.joints.shape == (1501, 8) and tr.qpos.shape == (1501, 15) and tr.qvel.shape == (1501, 14)
    assert np.all(np.abs(tr.aero_force).sum(axis=(1, 2)) > 0)


def test_momentum_consistent_initial_state(model):
    qpos, qvel = initial_state(model, G, "momentum")
    tr = simulate(G, 0.001, aero=None, initial="momentum")
    # Π(0) = 0 and v_CoM(0) = 0 by a 6×6 solve: the residual is the round-off (≤ 4·14 roundings) of the
    # momentum terms that cancel, the wings' |A_ij q̇_j| (A = [CoM Jacobian; momentum matrix])
    import mujoco

    from aerobat_mj.momentum import momentum_matrices
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_fwdPosition(model, d)
    jc, am = momentum_matrices(model, d)
    np.testing.assert_allclose(tr.angular_momentum[0], 0.0, rtol=0, atol=roundoff(4 * 14, (np.abs(am) @ np.abs(qvel)).max()))
    np.testing.assert_allclose(tr.com_vel[0], 0.0, rtol=0, atol=roundoff(4 * 14, (np.abs(jc) @ np.abs(qvel)).max()))
    np.testing.assert_array_equal(tr.qvel[0], qvel)      # bit identity: the same function, the same inputs
    rest = simulate(G, 0.001, aero=None, initial="rest")
    assert np.all(rest.qvel[0, :6] == 0) and np.linalg.norm(rest.angular_momentum[0]) > 1e-4


def _drift(ts):
    tr = simulate(G, 1.0, aero=None, initial="rest", timestep=ts)
    P = tr.angular_momentum
    return np.abs(P - P[0]).max() / np.linalg.norm(P[0]), tr


def test_falling_cat_angular_momentum_conserved_at_rk4_order():
    """No aero: only gravity acts, which exerts no moment about the CoM, so Π is constant."""
    d1, tr = _drift(2e-4)
    d2, _ = _drift(1e-4)
    assert d1 < 1e-4
    assert d1 / d2 > 8.0
    # and the centre of mass falls with exactly g (to integration error, also at 4th order)
    vz = tr.com_vel[:, 2]
    err = np.abs(vz - (vz[0] - 9.81 * tr.time)).max()
    assert err < 2e-3
    assert np.allclose(tr.com_vel[:, :2], tr.com_vel[0, :2], atol=1e-3)


def test_com_free_fall_exact_with_joints_locked():
    """Locked joints (θ̈_c = 0 from rest): the robot is a rigid body in free fall."""

    class Locked:
        def __call__(self, t):
            th = G(0.0)[0]
            return th, np.zeros(8), np.zeros(8)

    tr = simulate(Locked(), 0.5, aero=None, initial="rest")
    np.testing.assert_allclose(tr.com_vel[:, 2], -9.81 * tr.time, atol=1e-10)
    np.testing.assert_allclose(tr.com_pos[:, 2], tr.com_pos[0, 2] - 0.5 * 9.81 * tr.time**2, atol=1e-10)
    np.testing.assert_allclose(tr.angular_momentum, 0.0, atol=1e-14)


def test_pd_tracks_paper_gait_and_cost(exact_short):
    pd = simulate(G, 0.3, constraint="pd")
    err = np.abs(pd.joints - pd.target).max(axis=0)
    assert np.rad2deg(err[[0, 1, 2, 4, 5, 6]]).max() < 1.0  # plunge, mediolateral, elbow
    assert np.rad2deg(err[[3, 7]]).max() < 4.0  # feathering: light joint, large aero torque
    c_pd, c_ex = pd.gait_cost(reference_step=2e-4), exact_short.gait_cost(reference_step=2e-4)
    assert pd.meta["timestep"] == 1e-4 and pd.meta["integrator"] == "implicitfast"
    assert abs(c_pd / c_ex - 1) < 0.02


def test_same_inputs_bit_identical():
    a = simulate(G, 0.05)
    b = simulate(G, 0.05)
    for name in ("qpos", "qvel", "torque", "aero_force", "angular_momentum"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_closed_loop_constraint_tracks_from_the_reference():
    c = ClosedLoopTarget(G, 120, 120, feedforward=True)
    tr = simulate(c, 0.1)
    assert np.abs(tr.joints - tr.target).max() < 1e-7
    lit = simulate(ClosedLoopTarget(G, 120, 120, feedforward=False), 0.1)
    assert np.abs(lit.joints - lit.target).max() > 0.05  # the literal form lags the 10 Hz gait


@pytest.mark.filterwarnings("ignore:timestep .* is beyond the largest validated")
def test_divergence_names_the_time():
    """The reported time is the step at which the state first blows up, not just some time in the run."""
    dt = 5e-3
    wild = FlappingGait.from_k1([0, 0, 0, 0, 100, 100, 100, 100, 0, 0, 0])   # blows up after ~50 steps
    kw = dict(timestep=dt, allow_unvalidated_timestep=True)   # a step far too coarse, on purpose
    with pytest.raises(SimulationDiverged, match=r"t = \d+\.\d+ s") as info:
        simulate(wild, 0.5, **kw)
    t_bad = info.value.time
    assert f"t = {t_bad:.6f} s" in str(info.value)          # the message and the attribute agree
    n_bad = int(round(t_bad / dt))
    assert 5 < n_bad < 90                                   # neither the start nor the end of the run
    # one step earlier the same run is still finite and completes (its final check is the full one) ...
    before = simulate(wild, (n_bad - 1) * dt, **kw)
    assert np.all(np.isfinite(before.qvel)) and before.time[-1] == pytest.approx((n_bad - 1) * dt)
    # ... and stayed within every physical bound of the divergence guard up to its last sample, so the
    # reported step is the first bad one (a guard reporting late would leave a ratio ≥ 1 here)
    peaks = before.meta["divergence_guard"]["peak_ratios"]
    assert peaks and max(peaks.values()) < 1.0, peaks
    # stopping exactly at the reported time reproduces the same failure at the same step
    with pytest.raises(SimulationDiverged) as again:
        simulate(wild, n_bad * dt, **kw)
    assert again.value.time == t_bad


def test_bad_arguments_are_clear():
    with pytest.raises(ValueError, match="duration"):
        simulate(G, -1)
    with pytest.raises(ValueError, match="constraint"):
        simulate(G, 0.1, constraint="soft")
    with pytest.raises(ValueError, match="aero"):
        simulate(G, 0.1, aero="cfd")
    with pytest.raises(ValueError, match="wind"):
        simulate(G, 0.1, wind=(1, 2))
    with pytest.raises(ValueError, match="timestep"):
        simulate(G, 0.1, timestep=0)
    with pytest.raises(ValueError, match="integrator"):
        simulate(G, 0.1, integrator="leapfrog")
    with pytest.raises(ValueError, match="initial"):
        simulate(G, 0.1, initial="hover")
    with pytest.raises(ValueError, match="gait must be callable"):
        simulate(42, 0.1)


def test_simulate_refuses_a_busy_callback(model):
    with aero.aero_callback(model):
        with pytest.raises(aero.CallbackBusyError):
            simulate(G, 0.01)


def test_save_and_load_roundtrip(tmp_path, exact_short):
    p = exact_short.save(tmp_path / "run.npz")
    back = Trajectory.load(p)
    for name in ("time", "qpos", "qvel", "joints", "angular_momentum", "aero_force", "torque"):
        np.testing.assert_array_equal(getattr(back, name), getattr(exact_short, name))
    assert back.meta["constraint"] == "exact"
    assert back.gait_cost() == exact_short.gait_cost()
    assert list(tmp_path.iterdir()) == [p]  # no temporary left behind
    with pytest.raises(FileNotFoundError, match="does not exist"):
        exact_short.save(tmp_path / "missing" / "run.npz")
    with pytest.raises(FileNotFoundError):
        Trajectory.load(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not an aerobat trajectory"):
        Trajectory.load(tmp_path / "junk.npz")


def test_continuous_euler_angles_through_a_flip():
    """A steady roll about x through 360° and a pitch through ±90° plot as continuous curves."""
    from aerobat_mj.trajectory import euler_zyx, euler_zyx_continuous

    t = np.linspace(0, 2 * np.pi, 400)
    Rx = np.array([[[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]] for a in t])
    e = euler_zyx_continuous(Rx)
    np.testing.assert_allclose(e[:, 0], t, atol=1e-9)
    Ry = np.array([[[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]] for a in 0.5 * t])
    e = euler_zyx_continuous(Ry)
    assert np.abs(np.diff(e, axis=0)).max() < 0.05
    np.testing.assert_allclose(e[:, 1], 0.5 * t, atol=1e-6)
    # every sample is still a valid ZYX decomposition of its rotation
    for (r, p, y), R in zip(e, Ry):
        cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
        rebuilt = (np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
                   @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]]))
        np.testing.assert_allclose(rebuilt, R, atol=1e-9)
    assert np.abs(euler_zyx(Ry)[:, 1]).max() <= np.pi / 2 + 1e-12  # the principal solution cannot do this

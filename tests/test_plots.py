"""The paper's figures: each panel draws the trajectory's own numbers in the stated units, with its title
and labels; files are written atomically as non-empty PNGs, errors are clear."""

from __future__ import annotations

import argparse
import os

import numpy as np
import pytest
from _states import roundoff
from matplotlib.figure import Figure
from matplotlib.image import imread

from aerobat_mj import plots
from aerobat_mj.cli import render as cli_render
from aerobat_mj.gait import FlappingGait, PerchingGait, PerchingOffset, RollTarget
from aerobat_mj.model import AerobatIndex, load_model
from aerobat_mj.trajectory import Trajectory

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def synthetic_trajectory(duration=0.3, dt=1e-3, gait=None) -> Trajectory:
    """Joint angles from ``gait`` on the paper_gait keyframe; a made-up roll so every panel has data."""
    model = load_model()
    ix = AerobatIndex(model)
    gait = FlappingGait.paper() if gait is None else gait
    t = np.arange(int(round(duration / dt)) + 1) * dt
    qpos = np.tile(model.key("paper_gait").qpos, (t.size, 1))
    theta, theta_dot, _ = gait(t)
    ix.set_joints(qpos, theta)
    n = t.size
    roll = RollTarget(t0=0.05, T=0.1)
    euler = np.zeros((n, 3))
    euler[:, 0] = np.angle(np.exp(1j * roll.angle(t)))  # wrapped to (-pi, pi] as a real run would be
    omega = np.zeros((n, 3))
    omega[:, 0] = roll.rate(t)
    pi = 1e-6 * np.stack([np.sin(20 * np.pi * t), np.cos(20 * np.pi * t), 0 * t], axis=1)
    vel = np.stack([-0.1 + 0 * t, 0 * t, 0.05 * np.sin(20 * np.pi * t)], axis=1)
    qvel = np.zeros((n, model.nv))
    qvel[:, 0:3] = vel
    z3, z8 = np.zeros((n, 3)), np.zeros((n, 8))
    return Trajectory(time=t, qpos=qpos, qvel=qvel, joints=theta, joint_rates=theta_dot, target=theta.copy(),
                      omega_body=omega, euler=euler, angular_momentum=pi, com_pos=z3, com_vel=z3.copy(),
                      torque=z8, aero_force=np.zeros((n, 2, 3)), aero_torque=np.zeros((n, 2, 3)),
                      meta={"roll_target": {"t0": 0.05, "T": 0.1}})


@pytest.fixture(scope="module")
def traj():
    return synthetic_trajectory()


def _assert_png(p, min_bytes=10_000):
    assert p.is_file() and p.stat().st_size > min_bytes
    assert p.read_bytes()[:8] == PNG_MAGIC
    img = imread(p)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 400
    assert img[..., :3].std() > 0.05  # not a blank canvas


@pytest.mark.parametrize("kind", ["gait", "perching", "control"])
def test_figures_written(traj, tmp_path, kind):
    fn = {"gait": plots.plot_gait, "perching": plots.plot_perching, "control": plots.plot_control}[kind]
    p = fn(traj, tmp_path / f"{kind}.png")
    _assert_png(p)
    assert os.listdir(tmp_path) == [f"{kind}.png"]  # no temp file left behind


def _lines(ax):
    """The panel's lines that carry data (legend proxies have none)."""
    return [ln for ln in ax.get_lines() if len(ln.get_xdata())]


def _assert_line(line, x, y, label=None):
    """A plotted line is exactly (x, y): the plot converts units with the same single operation
    (rad → deg: one product) as the expected values here, so equality is exact."""
    assert np.array_equal(line.get_xdata(), x) and np.array_equal(line.get_ydata(), y)
    if label is not None:
        assert line.get_label() == label


def _check_euler(ax, traj):
    e = np.rad2deg(np.unwrap(traj.euler, axis=0))
    lines = _lines(ax)
    for j, name in enumerate(("roll φ", "pitch θ", "yaw ψ")):
        _assert_line(lines[j], traj.time, e[:, j], name)
    assert ax.get_ylabel() == "Euler angle [deg]"


def _check_joints(ax, t, theta, ylabel):
    lines = _lines(ax)
    assert len(lines) == 8 and ax.get_ylabel() == ylabel
    for j in range(4):   # left wing solid, then its right-wing twin dashed
        _assert_line(lines[2 * j], t, np.rad2deg(theta[:, j]))
        _assert_line(lines[2 * j + 1], t, np.rad2deg(theta[:, j + 4]))
        assert lines[2 * j].get_linestyle() == "-" and lines[2 * j + 1].get_linestyle() == "--"
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert {"plunge θp", "mediolateral θm", "elbow θe", "feathering θf", "left wing", "right wing"} == set(labels)


def _check_roll_rate(ax, traj, target):
    lines = _lines(ax)
    _assert_line(lines[0], traj.time, np.rad2deg(traj.omega_body[:, 0]), "ω_B,x (simulated)")
    _assert_line(lines[1], traj.time, np.rad2deg(target.rate(traj.time)), "φ̇_r (target)")
    assert ax.get_ylabel() == "roll rate [deg/s]"


def test_gait_figure_draws_the_trajectory(traj):
    fig = plots.gait_figure(traj)
    assert fig._suptitle.get_text() == "Flapping gait (paper Fig. 5)"
    ax = fig.axes
    assert len(ax) == 4 and ax[-1].get_xlabel() == "time t [s]"
    _check_euler(ax[0], traj)
    for j, c in enumerate("xyz"):
        _assert_line(_lines(ax[1])[j], traj.time, traj.angular_momentum[:, j], f"Π_{c}")
        _assert_line(_lines(ax[2])[j], traj.time, traj.body_vel[:, j], f"ṗ_B,{c}")
    assert ax[1].get_ylabel() == "Π [kg·m²/s]" and ax[2].get_ylabel() == "velocity [m/s]"
    _check_joints(ax[3], traj.time, traj.joints, "joint angle [deg]")


def test_perching_and_control_figures_draw_the_trajectory(traj):
    target = plots.roll_target_of(traj)
    fig = plots.perching_figure(traj)
    assert fig._suptitle.get_text() == "Perching roll (paper Fig. 6)" and len(fig.axes) == 2
    _check_roll_rate(fig.axes[0], traj, target)
    _check_euler(fig.axes[1], traj)
    # the target roll, shifted to start at the run's initial roll
    ref = target.angle(traj.time) - target.angle(traj.time[0]) + np.unwrap(traj.euler[:, 0])[0]
    _assert_line(_lines(fig.axes[1])[3], traj.time, np.rad2deg(ref), "φ_r target (from initial roll)")
    offsets = np.random.default_rng(0).normal(0.0, 0.2, (len(traj), 8))
    fig = plots.control_figure(traj, offsets=offsets)
    assert fig._suptitle.get_text() == "Closed-loop roll control (paper Fig. 7)" and len(fig.axes) == 3
    _check_roll_rate(fig.axes[0], traj, target)
    _check_joints(fig.axes[2], traj.time, offsets, "joint offset [deg]")
    # by default the offsets are the target minus the paper's gait: zero for this trajectory of that gait
    fig = plots.control_figure(traj)
    for line in _lines(fig.axes[2]):
        assert np.all(line.get_ydata() == 0.0)


def test_roll_target_from_meta_and_override(traj):
    assert plots.roll_target_of(traj).t0 == 0.05 and plots.roll_target_of(traj).T == 0.1
    rt = RollTarget(t0=0.2, T=0.05)
    assert plots.roll_target_of(traj, rt) is rt
    bare = Trajectory(**{**traj.__dict__, "meta": {}})
    assert plots.roll_target_of(bare) == RollTarget()


def test_joint_offsets_recover_the_perching_offset():
    g = PerchingGait(FlappingGait.paper(), PerchingOffset(d=np.deg2rad([-20.0, 0.0, 0.0, -10.0]), t0=0.05, T=0.1))
    tr = synthetic_trajectory(gait=g)
    d = plots.joint_offsets(tr)
    # target = fl(base + offset), and joint_offsets subtracts the same base samples again: one rounding of
    # |base + offset| and one of the difference (scale |base| + |offset|).  Subtracting another base gait
    # (or another time grid) leaves O(1 rad) residuals
    base = g.base(tr.time)[0]
    off = g.offset(tr.time)[0]
    err = np.abs(d - off)
    assert np.all(err <= roundoff(2, np.abs(base) + np.abs(off))), err.max()
    assert np.rad2deg(np.abs(d).max()) == pytest.approx(20.0, abs=0.5)


def test_control_plot_with_explicit_offsets(traj, tmp_path):
    p = plots.plot_control(traj, tmp_path / "c.png", roll_target=RollTarget(t0=0.05, T=0.1),
                           offsets=np.zeros((len(traj), 8)))
    _assert_png(p)
    with pytest.raises(ValueError, match=r"\(301, 8\)"):
        plots.plot_control(traj, tmp_path / "c.png", offsets=np.zeros((3, 8)))


def test_errors(traj, tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(FileNotFoundError, match="create it") as info:
        plots.plot_gait(traj, missing / "g.png")
    assert str(missing) in str(info.value)
    with pytest.raises(ValueError, match=r"\.png"):
        plots.plot_gait(traj, tmp_path / "g.jpg")
    with pytest.raises(TypeError, match="Trajectory"):
        plots.plot_gait(np.zeros((3, 15)), tmp_path / "g.png")
    assert os.listdir(tmp_path) == []


def test_failed_save_leaves_nothing(traj, tmp_path, monkeypatch):
    target = tmp_path / "g.png"
    target.write_bytes(b"old")

    def broken(self, fname, **kw):
        with open(fname, "wb") as fh:
            fh.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(Figure, "savefig", broken)
    with pytest.raises(OSError, match="disk full"):
        plots.plot_gait(traj, target)
    assert os.listdir(tmp_path) == ["g.png"] and target.read_bytes() == b"old"


def test_cli_plot(traj, tmp_path, capsys):
    src = traj.save(tmp_path / "run.npz")
    parser = argparse.ArgumentParser()
    cli_render.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["plot", str(src), "--kind", "perching"])
    assert args.func(args) == 0
    assert "wrote" in capsys.readouterr().out
    _assert_png(tmp_path / "run_perching.png")


def test_a_run_without_perching_gets_no_roll_target_and_says_so(tmp_path):
    """`plot --kind perching` of a plain gait run: no φ̇_r/φ_r lines (the run never had them), a note."""
    from aerobat_mj.sim import simulate

    tr = simulate(None, 0.01)
    assert plots.has_perching(tr) is False and plots.roll_target_of(tr) is None
    fig = plots.perching_figure(tr)
    ax = fig.axes[0]
    labels = [ln.get_label() for ln in ax.get_lines()]
    assert labels == ["ω_B,x (simulated)"] and ax.get_title() == plots.NO_PERCHING
    assert all("φ_r" not in ln.get_label() for ln in fig.axes[1].get_lines())
    perch = simulate(PerchingGait(FlappingGait.paper(), PerchingOffset.paper()), 0.01)
    assert plots.has_perching(perch) is True and plots.roll_target_of(perch) == RollTarget()

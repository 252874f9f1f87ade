"""The paper's figures: files are written atomically as non-empty PNGs, errors are clear."""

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

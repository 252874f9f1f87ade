"""Headless rendering: frames, videos, filmstrips and their error messages (fast, small images)."""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mediapy  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from aerobat_mj import render  # noqa: E402
from aerobat_mj.cli import render as cli_render  # noqa: E402
from aerobat_mj.gait import FlappingGait  # noqa: E402
from aerobat_mj.model import AerobatIndex, load_model  # noqa: E402
from aerobat_mj.trajectory import Trajectory  # noqa: E402

W, H = 160, 120


def synthetic_trajectory(model, duration=0.1, dt=1e-3) -> Trajectory:
    """The paper gait's joint angles on a fixed torso (the paper_gait keyframe), other fields zero."""
    ix = AerobatIndex(model)
    t = np.arange(int(round(duration / dt)) + 1) * dt
    qpos = np.tile(model.key("paper_gait").qpos, (t.size, 1))
    theta, theta_dot, _ = FlappingGait.paper()(t)
    ix.set_joints(qpos, theta)
    n = t.size
    z3, z8 = np.zeros((n, 3)), np.zeros((n, 8))
    return Trajectory(time=t, qpos=qpos, qvel=np.zeros((n, model.nv)), joints=theta, joint_rates=theta_dot,
                      target=theta.copy(), omega_body=z3, euler=z3.copy(), angular_momentum=z3.copy(),
                      com_pos=z3.copy(), com_vel=z3.copy(), torque=z8, aero_force=np.zeros((n, 2, 3)),
                      aero_torque=np.zeros((n, 2, 3)), meta={"synthetic": True})


@pytest.fixture(scope="module")
def scene():
    return load_model(scene=True)


@pytest.fixture(scope="module")
def traj(scene):
    return synthetic_trajectory(scene)


def _render(*args, **kw):
    """render_frames, skipping the test only when no offscreen GL context can be made."""
    try:
        return render.render_frames(*args, **kw)
    except render.RenderUnavailableError as err:
        pytest.skip(f"no offscreen OpenGL (EGL) context on this machine: {err}")


@pytest.fixture(scope="module")
def frames(traj, scene):
    # 0.1 s at 40 fps: frames at t = 0, 25, 50, 75, 100 ms (one wingbeat)
    return _render(traj, model=scene, fps=40, width=W, height=H, fast=True, progress=False)


def test_frames_shape_and_not_blank(frames):
    assert frames.shape == (5, H, W, 3) and frames.dtype == np.uint8
    for f in frames:
        assert f.std() > 10.0, "a frame is (nearly) uniform: nothing was drawn"


def test_frames_follow_the_wings(frames):
    diff = lambda a, b: float(np.abs(a.astype(int) - b.astype(int)).mean())  # noqa: E731
    assert diff(frames[0], frames[2]) > 2.0  # mid-stroke vs start: the wings moved
    # t = 0 and t = 0.1 s are one wingbeat apart: the same pose, the same picture
    assert diff(frames[0], frames[4]) < 0.5 * diff(frames[0], frames[2])


def test_default_quality_and_named_camera(traj, scene):
    img = _render(traj.qpos[0], model=scene, width=W, height=H, camera="track", progress=False)
    assert img.shape == (1, H, W, 3) and img.std() > 10.0


def test_force_arrows_are_drawn(traj, scene):
    f = np.zeros((len(traj), 2, 3))
    f[:, :, 2] = 0.2  # 0.2 N up on each wing -> 0.1 m arrows
    kw = dict(model=scene, times=traj.time[:1], width=W, height=H, fast=True, progress=False)
    plain = _render(traj.qpos[:1], **kw)
    with_arrows = _render(traj.qpos[:1], show_forces=True, aero_force=f[:1], **kw)
    changed = int(np.any(plain != with_arrows, axis=-1).sum())
    assert changed > 30, f"only {changed} pixels changed: no force arrows drawn"
    with pytest.warns(UserWarning, match="zero"):
        zero = _render(traj.qpos[:1], show_forces=True, aero_force=0 * f[:1], **kw)
    # zero force: no arrow.  Bit-identical: with no arrow geom the same scene is drawn by the same renderer
    np.testing.assert_array_equal(zero, plain)


def test_frame_indices_real_time_and_slow_motion():
    t = np.arange(101) * 1e-3
    np.testing.assert_array_equal(render.frame_indices(t, fps=40), [0, 25, 50, 75, 100])
    slow = render.frame_indices(t, fps=40, speed=0.25)
    assert slow.size == 17 and slow[1] == 6  # 6.25 ms -> nearest sample 6 ms
    with pytest.raises(ValueError, match="fps"):
        render.frame_indices(t, fps=0)
    with pytest.raises(ValueError, match="speed"):
        render.frame_indices(t, speed=-1)


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_video_roundtrip(frames, tmp_path, suffix):
    p = render.write_video(frames, tmp_path / f"gait{suffix}", fps=40)
    assert p.is_file() and p.stat().st_size > 0
    video = render.read_video(p)
    assert video.shape == frames.shape
    assert np.abs(video.astype(int) - frames.astype(int)).mean() < 12  # lossy, but the same pictures
    assert sorted(os.listdir(tmp_path)) == [f"gait{suffix}"]  # no temp file left


def test_mediapy_decodes_the_mp4(frames, tmp_path):
    p = render.write_video(frames, tmp_path / "gait.mp4", fps=40)
    try:
        video = mediapy.read_video(p)
    except RuntimeError as err:
        if "vsync" in str(err):  # mediapy 1.2.7 passes -vsync, which FFmpeg 9 removed (mediapy PR #88)
            pytest.xfail("mediapy.read_video is incompatible with FFmpeg >= 9 (-vsync removed)")
        raise
    assert video.shape[0] == frames.shape[0]


def test_filmstrip(frames, tmp_path):
    p = render.write_filmstrip(frames, tmp_path / "strip.png", n=4)
    img = mediapy.read_image(p)
    assert img.shape[:2] == (H, 4 * W)
    # bit-identical: the filmstrip copies uint8 frames into a lossless PNG
    np.testing.assert_array_equal(img[:, :W], frames[0])  # first frame first
    np.testing.assert_array_equal(img[:, -W:], frames[-1])  # last frame last
    p = render.write_filmstrip(frames, tmp_path / "all.png", n=50)  # more than available
    assert mediapy.read_image(p).shape[1] == frames.shape[0] * W


def test_missing_output_directory(frames, traj, tmp_path):
    missing = tmp_path / "no" / "such"
    for call in (lambda: render.write_video(frames, missing / "a.mp4", 30),
                 lambda: render.write_filmstrip(frames, missing / "a.png"),
                 lambda: render.render_trajectory(traj, missing / "a.gif")):
        with pytest.raises(FileNotFoundError, match="create it") as info:
            call()
        assert str(missing) in str(info.value)


def test_bad_suffix_and_frames(frames, tmp_path):
    with pytest.raises(ValueError, match=r"\.mp4"):
        render.write_video(frames, tmp_path / "a.avi", 30)
    with pytest.raises(ValueError, match="uint8"):
        render.write_video(frames.astype(float), tmp_path / "a.mp4", 30)
    with pytest.raises(ValueError, match="fps"):
        render.write_video(frames, tmp_path / "a.mp4", 0)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("w, h, match", [(2000, 480, "1280"), (640, 1000, "720"), (0, 480, "positive"),
                                         (640, -5, "positive"), (640.5, 480, "integer")])
def test_bad_resolution(traj, scene, w, h, match):
    with pytest.raises(ValueError, match=match):
        render.render_frames(traj, model=scene, width=w, height=h, progress=False)


def test_bad_camera_and_fps(traj, scene):
    with pytest.raises(ValueError, match="unknown camera"):
        render.render_frames(traj, model=scene, camera="nope", width=W, height=H, progress=False)
    with pytest.raises(ValueError, match="fps"):
        render.render_frames(traj, model=scene, fps=float("nan"), width=W, height=H, progress=False)


def test_failed_write_leaves_nothing(frames, tmp_path, monkeypatch):
    target = tmp_path / "v.mp4"
    target.write_bytes(b"old")

    def broken(path, images, **kw):
        with open(path, "wb") as fh:
            fh.write(b"partial")
        raise RuntimeError("ffmpeg died")

    monkeypatch.setattr(mediapy, "write_video", broken)
    with pytest.raises(RuntimeError, match="ffmpeg died"):
        render.write_video(frames, target, 30)
    assert os.listdir(tmp_path) == ["v.mp4"] and target.read_bytes() == b"old"


def test_egl_unavailable_is_explained(traj, scene, monkeypatch):
    class NoEGL:
        def __init__(self, *a):
            raise ImportError("Cannot initialize a EGL device display")

    monkeypatch.setattr(render, "_gl_context_class", lambda: ("egl", NoEGL))
    with pytest.raises(RuntimeError, match="MUJOCO_GL") as info:
        render.render_frames(traj, model=scene, width=W, height=H, progress=False)
    assert "Mesa" in str(info.value) and isinstance(info.value, render.RenderUnavailableError)
    monkeypatch.undo()
    monkeypatch.setenv("MUJOCO_GL", "bogus")
    with pytest.raises(RuntimeError, match="MUJOCO_GL"):
        render.render_frames(traj, model=scene, width=W, height=H, progress=False)


def test_cli_render(traj, tmp_path, capsys):
    src = traj.save(tmp_path / "run.npz")
    parser = argparse.ArgumentParser()
    cli_render.register(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "run.gif"
    args = parser.parse_args(["render", str(src), "--out", str(out), "--fps", "20", "--width", str(W),
                              "--height", str(H), "--speed", "2", "--fast", "--camera", "track"])
    try:
        assert args.func(args) == 0
    except render.RenderUnavailableError as err:
        pytest.skip(f"no offscreen OpenGL (EGL) context: {err}")
    assert "wrote" in capsys.readouterr().out
    assert render.read_video(out).shape[0] == 2  # 0.1 s at 2x speed, 20 fps: t = 0, 0.1 s


# ----------------------------------------------------------------------------
# filmstrip time labels, cameras from the model, the video size checked up front
# ----------------------------------------------------------------------------

def test_time_labels_tell_neighbouring_panels_apart():
    labels = render.time_labels(np.array([0.0, 0.5 / 7, 1.0 / 7, 0.5]))
    assert labels[0] == "t = 0.000 s" and len(set(labels)) == 4  # spacing 0.071 s: three decimals
    assert render.time_labels(np.array([0.0, 0.25, 0.5])) == ["t = 0.00 s", "t = 0.25 s", "t = 0.50 s"]
    assert render.time_labels(np.array([-0.0])) == ["t = 0.00 s"]  # no negative zero


def test_filmstrip_panels_carry_their_time(frames, tmp_path):
    """Each panel differs from the unlabelled strip only inside a box at its top-left corner (the label),
    and every panel's box differs: the labels are there, where they belong, and not all alike."""
    times = np.arange(frames.shape[0]) * 0.025
    plain = mediapy.read_image(render.write_filmstrip(frames, tmp_path / "plain.png", n=4))
    labelled = mediapy.read_image(render.write_filmstrip(frames, tmp_path / "t.png", n=4, times=times))
    assert labelled.shape == plain.shape
    diff = np.any(labelled != plain, axis=2)
    boxes = []
    for k in range(4):
        panel = diff[:, k * W:(k + 1) * W]
        rows, cols = np.nonzero(panel)
        assert rows.size, f"panel {k} has no label"
        assert rows.max() < H // 3 and cols.max() < W * 3 // 4, f"panel {k}: label outside the top-left corner"
        boxes.append(labelled[:H // 3, k * W:k * W + W * 3 // 4])
    assert all(not np.array_equal(boxes[0], b) for b in boxes[1:])  # t = 0.000 s is not t = 0.050 s ...
    with pytest.raises(ValueError, match="times"):
        render.write_filmstrip(frames, tmp_path / "bad.png", times=times[:-1])


def test_render_trajectory_labels_a_png_with_the_frames_times(traj, scene, tmp_path):
    """render_trajectory passes each frame's simulated time on (same frames as render_frames + labels)."""
    kw = dict(model=scene, fps=40, width=W, height=H, fast=True, progress=False)
    try:
        p = render.render_trajectory(traj, tmp_path / "strip.png", filmstrip_frames=5, **kw)
    except render.RenderUnavailableError as err:
        pytest.skip(f"no offscreen OpenGL (EGL) context: {err}")
    frames = render.render_frames(traj, **kw)  # 0, 25, ..., 100 ms
    expect = render.write_filmstrip(frames, tmp_path / "expect.png", n=5, times=np.arange(5) * 0.025)
    np.testing.assert_array_equal(mediapy.read_image(p), mediapy.read_image(expect))
    with pytest.raises(TypeError, match="unexpected"):
        render.render_trajectory(traj, tmp_path / "x.png", colour="red")


def test_camera_names_come_from_the_model_and_a_model_camera_wins(scene):
    import mujoco

    names = render.camera_names(scene)
    model_cams = [mujoco.mj_id2name(scene, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(scene.ncam)]
    assert names[:2] == ("follow", "free")
    assert set(names) == {"follow", "free", *model_cams} and len(names) == len(set(names))
    cam, follows = render._make_camera(scene, "follow")
    if "follow" not in model_cams:
        assert follows and cam.type == mujoco.mjtCamera.mjCAMERA_FREE
    spec = mujoco.MjSpec()
    spec.worldbody.add_camera(name="follow", pos=[1, 0, 0])
    spec.worldbody.add_camera(name="free", pos=[0, 1, 0])
    m = spec.compile()
    assert render.camera_names(m) == ("follow", "free")
    for i, name in enumerate(("follow", "free")):
        cam, follows = render._make_camera(m, name)
        assert cam.type == mujoco.mjtCamera.mjCAMERA_FIXED and cam.fixedcamid == i and not follows
    with pytest.raises(ValueError, match="follow, free"):
        render._make_camera(m, "side")


def test_video_size_is_checked_before_rendering(scene):
    assert render.check_video_size(0.5, fps=30, speed=0.25, width=480, height=360, model=scene) == 61
    with pytest.raises(ValueError, match=r"^width 5000 px"):
        render.check_video_size(0.5, width=5000, model=scene)
    with pytest.raises(ValueError, match=r"^duration 1000 s at speed 0.25 is 120001 frames"):
        render.check_video_size(1000, fps=30, speed=0.25, width=1280, height=720, model=scene)

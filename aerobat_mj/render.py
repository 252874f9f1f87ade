"""Headless offscreen rendering of Aerobat runs: frames, MP4/GIF videos, filmstrips.

Rendering is offscreen and needs no display.  The OpenGL backend is chosen by
the ``MUJOCO_GL`` environment variable, defaulting to ``egl`` (set here with
``os.environ.setdefault`` before MuJoCo is imported).  On a machine without a
GPU, Mesa's EGL renders on the CPU (llvmpipe).  The backend is resolved each
time a renderer is created, so it works even when :mod:`mujoco` was imported
before this module.

Units: time in s, lengths in m, forces in N, frame rates in frames per second
of *video* time, image sizes in pixels.

Cameras (``camera=``; :func:`camera_names` lists them for a model):

any camera name of the model
    The model's own camera, as the MJCF defines it (the bundled scene's are
    described in ``models/scene.xml``; ``track`` lives in the robot, ``aerobat.xml``).
    A model camera takes precedence over the two names below.
``"follow"`` (default, where the model has no camera of that name)
    A free camera looking at the robot's centre of mass (the torso subtree
    CoM, wings included) from a fixed world direction, front-left and above
    (:data:`FOLLOW_CAMERA`).  It translates with the robot but never rotates,
    so a roll or a flip is seen as such.
``"free"``
    MuJoCo's default free camera (fixed, from ``<statistic>``).
an ``int`` camera id or a :class:`mujoco.MjvCamera`
    Used as given.

Filmstrips (``.png``) label each panel with its simulated time.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import inspect  # noqa: E402
import math  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from ._atomic import atomic_output, check_output_path  # noqa: E402
from .model import load_model  # noqa: E402
from .params import PAPER  # noqa: E402
from .trajectory import Trajectory  # noqa: E402

__all__ = [
    "FOLLOW_CAMERA",
    "FORCE_SCALE",
    "PSEUDO_CAMERAS",
    "RenderUnavailableError",
    "camera_names",
    "check_video_size",
    "frame_indices",
    "render_frames",
    "write_video",
    "write_filmstrip",
    "time_labels",
    "read_video",
    "render_trajectory",
]

FOLLOW_CAMERA = {"azimuth": -150.0, "elevation": -20.0, "distance": 0.75}
"""The ``follow`` camera: azimuth and elevation in degrees (MuJoCo's free-camera
convention: azimuth −150° looks from the robot's front-left), distance in m."""

FORCE_SCALE = 0.5
"""Default length of the force arrows per newton of aerodynamic force, m/N."""

PSEUDO_CAMERAS = ("follow", "free")
"""The camera names this module provides itself (module docstring), unless the model has a camera so named."""

_ARROW_WIDTH = 0.006  # m
_ARROW_RGBA = {"left": (0.95, 0.35, 0.1, 1.0), "right": (0.1, 0.75, 0.95, 1.0)}
_MAX_FRAME_BYTES = 4 * 1024**3
_VIDEO_SUFFIXES = (".mp4", ".gif")


class RenderUnavailableError(RuntimeError):
    """No offscreen OpenGL context could be created (EGL/OSMesa missing or broken)."""


# ----------------------------------------------------------------------------
# argument checks
# ----------------------------------------------------------------------------

def _positive(name: str, value: Any, fix: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}; {fix}") from None
    if isinstance(value, bool) or not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}; {fix}")
    return v


def _check_resolution(model: mujoco.MjModel, width: Any, height: Any) -> tuple[int, int]:
    limit_w, limit_h = int(model.vis.global_.offwidth), int(model.vis.global_.offheight)
    out = []
    for name, value, limit, attr in (("width", width, limit_w, "offwidth"),
                                     ("height", height, limit_h, "offheight")):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{name} must be an integer number of pixels, got {value!r}")
        if value <= 0:
            raise ValueError(f"{name} must be a positive number of pixels, got {value}; try 640x480")
        if value > limit:
            raise ValueError(
                f"{name} {value} px exceeds the model's offscreen buffer limit of {limit} px "
                f"(<visual><global {attr}=\"{limit}\"/> in the MJCF); render at most "
                f"{limit_w}x{limit_h} or raise {attr} in the XML"
            )
        out.append(int(value))
    return out[0], out[1]


def _check_frame_bytes(n_frames: int, width: int, height: int, duration: float, speed: float) -> None:
    nbytes = n_frames * width * height * 3
    if nbytes > _MAX_FRAME_BYTES:
        raise ValueError(
            f"duration {duration:g} s at speed {speed:g} is {n_frames} frames of {width}x{height}, which need "
            f"{nbytes / 1024**3:.1f} GiB (at most {_MAX_FRAME_BYTES / 1024**3:g} GiB); raise speed, lower fps "
            "or the resolution, or render a shorter time window"
        )


def _frame_count(duration: float, fps: float, speed: float) -> int:
    return int(math.floor(duration * fps / speed + 1e-9)) + 1


def check_video_size(duration: float, *, fps: float = 30.0, speed: float = 1.0, width: int = 640,
                     height: int = 480, model: mujoco.MjModel | None = None) -> int:
    """Check a video of ``duration`` simulated seconds before anything is simulated or rendered.

    Args:
        duration: simulated time, s.  fps: frames per second of video.  speed: simulated seconds
            per video second.  width, height: px, within the model's offscreen buffer.
        model: default ``load_model(scene=True)``.

    Returns:
        The number of frames.

    Raises:
        ValueError: a bad or too large size (naming ``width``/``height``), or frames that would not
            fit in memory (naming ``duration``).
    """
    model = load_model(scene=True) if model is None else model
    width, height = _check_resolution(model, width, height)
    fps = _positive("fps", fps, "use e.g. fps=30")
    speed = _positive("speed", speed, "use 1.0 for real time or e.g. 0.25 for 4x slow motion")
    duration = _positive("duration", duration, "a simulated time in s")
    n = _frame_count(duration, fps, speed)
    _check_frame_bytes(n, width, height, duration, speed)
    return n


def frame_indices(times: np.ndarray, fps: float = 30.0, speed: float = 1.0) -> np.ndarray:
    """Indices of the samples nearest to each video frame's simulation time.

    Frame k shows simulation time ``times[0] + k·speed/fps`` for every k up to
    ``times[-1]``: ``speed=1`` is real time, ``speed=0.25`` four-fold slow motion.

    Args:
        times: (N,) non-decreasing sample times, s.
        fps: video frames per second (> 0).
        speed: simulated seconds per second of video (> 0).

    Returns:
        (F,) int sample indices, F = ⌊(t_end − t_0)·fps/speed⌋ + 1.
    """
    fps = _positive("fps", fps, "use e.g. fps=30")
    speed = _positive("speed", speed, "use 1.0 for real time or e.g. 0.25 for 4x slow motion")
    t = np.asarray(times, dtype=float).reshape(-1)
    if t.size == 0:
        raise ValueError("the trajectory is empty: nothing to render")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
        raise ValueError("times must be finite and non-decreasing (s)")
    n = _frame_count(t[-1] - t[0], fps, speed)
    if t.size == 1:
        return np.zeros(n, dtype=int)
    tf = t[0] + np.arange(n) * (speed / fps)
    hi = np.clip(np.searchsorted(t, tf), 1, t.size - 1)
    lo = hi - 1
    return np.where(np.abs(t[hi] - tf) < np.abs(tf - t[lo]), hi, lo).astype(int)


# ----------------------------------------------------------------------------
# the offscreen GL context
# ----------------------------------------------------------------------------

def _gl_context_class() -> tuple[str, type]:
    """The GLContext class for the MUJOCO_GL backend (resolved now, not at mujoco import)."""
    backend = os.environ.get("MUJOCO_GL", "egl").strip().lower() or "egl"
    # lazy: importing a backend module opens its GL library; only the chosen one may be loaded
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    elif backend in ("glfw", "glx"):
        from mujoco.glfw import GLContext
    else:
        raise RenderUnavailableError(
            f"MUJOCO_GL={backend!r} is not an offscreen backend this package supports; "
            "set MUJOCO_GL=egl (default) or MUJOCO_GL=osmesa"
        )
    return backend, GLContext


def _unavailable(backend: str, err: BaseException) -> RenderUnavailableError:
    return RenderUnavailableError(
        f"cannot create an offscreen OpenGL context with MUJOCO_GL={backend} "
        f"({type(err).__name__}: {err}). Headless rendering needs EGL: install Mesa's EGL and "
        "software rasteriser (Debian/Ubuntu: apt install libegl1 libgl1-mesa-dri; it renders on "
        "the CPU without a GPU) and keep MUJOCO_GL=egl, or install OSMesa (libosmesa6) and set "
        "MUJOCO_GL=osmesa. Set MUJOCO_GL before Python starts (or before importing mujoco); if "
        "PYOPENGL_PLATFORM is set it must match (egl or osmesa)."
    )


class _Offscreen:
    """An offscreen framebuffer: GL context, MjrContext and an MjvScene."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int, *, fast: bool) -> None:
        self.model, self.width, self.height = model, width, height
        self._gl = None
        self._con = None
        backend = os.environ.get("MUJOCO_GL", "egl")
        saved = int(model.vis.quality.offsamples)
        try:
            backend, cls = _gl_context_class()
            self._gl = cls(width, height)
            self._gl.make_current()
            if fast:
                model.vis.quality.offsamples = 0  # read by MjrContext only; restored below
            self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        except RenderUnavailableError:
            self.close()
            raise
        except Exception as err:  # ImportError, RuntimeError, mujoco.FatalError, GLError ...
            self.close()
            raise _unavailable(backend, err) from err
        finally:
            model.vis.quality.offsamples = saved
        self.scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom + 100))
        self.option = mujoco.MjvOption()
        if fast:
            self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._buf = np.empty((height, width, 3), dtype=np.uint8)

    def update(self, data: mujoco.MjData, camera: mujoco.MjvCamera) -> None:
        mujoco.mjv_updateScene(self.model, data, self.option, None, camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self.scene)

    def add_arrow(self, start: np.ndarray, end: np.ndarray, rgba: Sequence[float]) -> None:
        scn = self.scene
        if scn.ngeom >= scn.maxgeom:
            return
        g = scn.geoms[scn.ngeom]
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_ARROW, np.zeros(3), np.zeros(3),
                            np.eye(3).ravel(), np.asarray(rgba, dtype=np.float32))
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_ARROW, _ARROW_WIDTH,
                             np.asarray(start, dtype=float), np.asarray(end, dtype=float))
        scn.ngeom += 1

    def render(self) -> np.ndarray:
        self._gl.make_current()
        mujoco.mjr_render(self._rect, self.scene, self._con)
        mujoco.mjr_readPixels(self._buf, None, self._rect, self._con)
        return np.flipud(self._buf).copy()  # OpenGL's origin is bottom-left

    def close(self) -> None:
        if self._con is not None:
            try:
                self._gl.make_current()
            except Exception:  # pragma: no cover - context already gone
                pass
            self._con.free()
            self._con = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self) -> _Offscreen:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------
# frames
# ----------------------------------------------------------------------------

def camera_names(model: mujoco.MjModel) -> tuple[str, ...]:
    """The names ``camera=`` accepts for ``model``: ``"follow"``, ``"free"`` and the model's cameras,
    each once (a model camera named ``follow`` or ``free`` replaces the module's own)."""
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) or f"#{i}" for i in range(model.ncam)]
    return tuple(dict.fromkeys([*PSEUDO_CAMERAS, *names]))


def _make_camera(model: mujoco.MjModel, camera: str | int | mujoco.MjvCamera) -> tuple[mujoco.MjvCamera, bool]:
    """(MjvCamera, follows_com) for the ``camera`` argument (see the module docstring)."""
    if isinstance(camera, mujoco.MjvCamera):
        return camera, False
    cam = mujoco.MjvCamera()
    if isinstance(camera, str):
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cid < 0 and camera in PSEUDO_CAMERAS:
            mujoco.mjv_defaultFreeCamera(model, cam)
            if camera == "follow":
                cam.azimuth = FOLLOW_CAMERA["azimuth"]
                cam.elevation = FOLLOW_CAMERA["elevation"]
                cam.distance = FOLLOW_CAMERA["distance"]
            return cam, camera == "follow"
    elif isinstance(camera, (int, np.integer)) and not isinstance(camera, bool):
        cid = int(camera) if 0 <= int(camera) < model.ncam else -1
    else:
        cid = -1
    if cid < 0:
        names = ", ".join(camera_names(model))
        raise ValueError(f"unknown camera {camera!r}; this model's cameras are {names}")
    cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
    cam.fixedcamid = cid
    return cam, False


def _as_qpos(traj_or_qpos: Trajectory | np.ndarray, model: mujoco.MjModel,
             times: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(traj_or_qpos, Trajectory):
        qpos = np.asarray(traj_or_qpos.qpos, dtype=float)
        t = np.asarray(traj_or_qpos.time if times is None else times, dtype=float)
    else:
        qpos = np.asarray(traj_or_qpos, dtype=float)
        if qpos.ndim == 1:
            qpos = qpos[None]
        t = np.arange(qpos.shape[0]) * model.opt.timestep if times is None else np.asarray(times, dtype=float)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos must have shape (N, {model.nq}) for this model, got {qpos.shape}")
    if t.shape != (qpos.shape[0],):
        raise ValueError(f"times must have shape ({qpos.shape[0]},) to match qpos, got {t.shape}")
    if not np.all(np.isfinite(qpos)):
        raise ValueError("qpos contains NaN or inf: the run diverged; render only its finite part")
    return qpos, t


def render_frames(traj_or_qpos: Trajectory | np.ndarray, *, model: mujoco.MjModel | None = None,
                  times: np.ndarray | None = None, fps: float = 30, speed: float = 1.0,
                  width: int = 640, height: int = 480,
                  camera: str | int | mujoco.MjvCamera = "follow", show_forces: bool = False,
                  aero_force: np.ndarray | None = None, force_scale: float = FORCE_SCALE,
                  fast: bool = False, progress: bool = True) -> np.ndarray:
    """Render a run offscreen into RGB frames.

    Each video frame shows the recorded sample nearest to its simulation time
    (:func:`frame_indices`).  Only ``qpos`` is used; the pose is rebuilt by
    forward kinematics.

    Args:
        traj_or_qpos: a :class:`~aerobat_mj.trajectory.Trajectory`, or a (N, nq)
            (or (nq,)) array of MuJoCo positions.
        model: the model to draw; default ``load_model(scene=True)`` (floor, light).
        times: (N,) sample times, s; default ``traj.time``, or ``model.opt.timestep``
            spacing for a bare qpos array.
        fps: video frame rate, frames per second of video.
        speed: simulated seconds per video second (1 real time, 0.25 four-fold slow motion).
        width, height: image size, px; at most the model's offscreen buffer
            (``offwidth``×``offheight``, 1280×720 for the bundled model).
        camera: ``"follow"`` (default), ``"free"``, a model camera name
            (``"track"``, ``"side"``), a camera id or an ``MjvCamera`` (see the module docstring).
        show_forces: draw each wing's aerodynamic force as an arrow from its
            quarter-chord mid-span point (orange left, blue right).
        aero_force: (N, 2, 3) left/right wing forces, world frame, N; default
            ``traj.aero_force``.
        force_scale: arrow length per newton, m/N (default 0.5 m per N).
        fast: skip shadows, the floor reflection and multisampling (about 3–5×
            faster on software Mesa, slightly plainer images).
        progress: show a tqdm progress bar.

    Returns:
        (F, height, width, 3) uint8 RGB frames.

    Raises:
        ValueError: bad resolution, fps, speed, camera or array shapes.
        RenderUnavailableError: (a RuntimeError) no offscreen OpenGL context.
    """
    return _render(traj_or_qpos, model=model, times=times, fps=fps, speed=speed, width=width, height=height,
                   camera=camera, show_forces=show_forces, aero_force=aero_force, force_scale=force_scale,
                   fast=fast, progress=progress)[0]


_RENDER_DEFAULTS = {k: v.default for k, v in inspect.signature(render_frames).parameters.items()
                    if v.default is not inspect.Parameter.empty}
"""render_frames' keyword defaults: render_trajectory passes them on with its own ``kw``."""


def _render(traj_or_qpos: Trajectory | np.ndarray, *, model: mujoco.MjModel | None, times: np.ndarray | None,
            fps: float, speed: float, width: int, height: int, camera: str | int | mujoco.MjvCamera,
            show_forces: bool, aero_force: np.ndarray | None, force_scale: float, fast: bool,
            progress: bool) -> tuple[np.ndarray, np.ndarray]:
    """:func:`render_frames`, and the simulated time (s) each frame shows."""
    if model is None:
        model = load_model(scene=True)
    width, height = _check_resolution(model, width, height)
    qpos, t = _as_qpos(traj_or_qpos, model, times)
    idx = frame_indices(t, fps, speed)
    force_scale = _positive("force_scale", force_scale, "arrow length per newton, e.g. 0.5 m/N")
    _check_frame_bytes(idx.size, width, height, float(t[-1] - t[0]), float(speed))
    cam, follow = _make_camera(model, camera)  # a bad name is refused before the GL context is made
    forces = None
    wing_ids: list[int] = []
    if show_forces:
        if aero_force is None and isinstance(traj_or_qpos, Trajectory):
            aero_force = traj_or_qpos.aero_force
        if aero_force is None:
            raise ValueError("show_forces=True needs aero_force (N, 2, 3) in N for a bare qpos array")
        forces = np.asarray(aero_force, dtype=float)
        if forces.shape != (qpos.shape[0], 2, 3):
            raise ValueError(f"aero_force must have shape ({qpos.shape[0]}, 2, 3), got {forces.shape}")
        if not np.any(forces):
            warnings.warn("show_forces=True but every aerodynamic force is zero (run without aero?)",
                          stacklevel=2)
        wing_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in ("wing_left", "wing_right")]
        if min(wing_ids) < 0:
            raise ValueError("show_forces needs bodies 'wing_left' and 'wing_right' in the model")
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    root = max(root, 0)
    # quarter-chord, mid-span point of the plate in the wing frame (aero.strip_points' line)
    point_w = np.array([0.25 * PAPER.wing_chord, 0.0, 0.5 * PAPER.wing_span])

    data = mujoco.MjData(model)
    frames = np.empty((idx.size, height, width, 3), dtype=np.uint8)
    with _Offscreen(model, width, height, fast=fast) as gl:
        for k, i in enumerate(tqdm(idx, desc="render", unit="frame", disable=not progress, leave=False)):
            data.qpos[:] = qpos[i]
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            mujoco.mj_camlight(model, data)
            if follow:
                cam.lookat[:] = data.subtree_com[root]
            gl.update(data, cam)
            if forces is not None:
                for side, (bid, f) in enumerate(zip(wing_ids, forces[i], strict=True)):
                    start = data.xpos[bid] + data.xmat[bid].reshape(3, 3) @ point_w
                    if np.linalg.norm(f) * force_scale > 1e-4:
                        gl.add_arrow(start, start + force_scale * f, _ARROW_RGBA[("left", "right")[side]])
            frames[k] = gl.render()
    return frames, t[idx]


# ----------------------------------------------------------------------------
# writers
# ----------------------------------------------------------------------------

def _check_frames(frames: np.ndarray) -> np.ndarray:
    f = np.asarray(frames)
    if f.ndim == 3:
        f = f[None]
    if f.ndim != 4 or f.shape[-1] != 3 or f.shape[0] == 0:
        raise ValueError(f"frames must be (F, H, W, 3) RGB with F >= 1, got shape {f.shape}")
    if f.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 RGB (as render_frames returns), got {f.dtype}")
    return f


def _ensure_ffmpeg() -> None:
    """Point mediapy at imageio-ffmpeg's bundled binary when no ffmpeg is on PATH."""
    import mediapy  # lazy: mediapy loads matplotlib.pyplot; only writing a file needs it

    if shutil.which("ffmpeg") is None:
        mediapy.set_ffmpeg(_ffmpeg_exe())


def write_video(frames: np.ndarray, path: str | os.PathLike, fps: float = 30) -> Path:
    """Write frames as an H.264 ``.mp4`` or an animated ``.gif``, atomically.

    Args:
        frames: (F, H, W, 3) uint8 RGB.  Odd H or W make a yuv444p MP4, which
            some players reject: prefer even sizes.  GIF frame delays are whole
            centiseconds, so a GIF plays at 100/round(100/fps) fps.
        path: destination; its suffix picks the format.  Its directory must exist.
        fps: playback frames per second.

    Returns:
        The written path.

    Raises:
        FileNotFoundError: the output directory does not exist.
        ValueError: bad suffix, fps or frames.
    """
    p = check_output_path(path, _VIDEO_SUFFIXES)
    fps = _positive("fps", fps, "use e.g. fps=30")
    f = _check_frames(frames)
    import mediapy  # lazy: loads matplotlib.pyplot (see _ensure_ffmpeg)

    _ensure_ffmpeg()
    codec = "gif" if p.suffix.lower() == ".gif" else "h264"
    with atomic_output(p) as tmp:
        mediapy.write_video(tmp, f, fps=fps, codec=codec)
    return p


def _ffmpeg_exe() -> str:
    exe = shutil.which("ffmpeg")
    if exe is None:
        import imageio_ffmpeg  # lazy: the fallback binary, needed only without an ffmpeg on PATH

        exe = imageio_ffmpeg.get_ffmpeg_exe()
    return exe


def read_video(path: str | os.PathLike) -> np.ndarray:
    """Decode an ``.mp4`` or ``.gif`` into (F, H, W, 3) uint8 RGB frames, one per stored frame.

    Calls ffmpeg directly (``-fps_mode passthrough``, FFmpeg >= 5.1): mediapy 1.2.7's
    ``read_video`` passes ``-vsync``, an option FFmpeg 9 (imageio-ffmpeg's binary) removed.

    Raises:
        FileNotFoundError: no such file.
        RuntimeError: ffmpeg could not decode it (the message carries ffmpeg's).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"video file not found: {p}")
    cmd = [_ffmpeg_exe(), "-nostdin", "-hide_banner", "-v", "info", "-i", str(p), "-map", "0:v:0",
           "-fps_mode", "passthrough", "-f", "rawvideo", "-pix_fmt", "rgb24", "-"]
    proc = subprocess.run(cmd, capture_output=True, check=False)
    err = proc.stderr.decode("utf-8", "replace")
    out_info = err.split("Output #0", 1)[-1]
    size = re.search(r"Video: rawvideo.*?, (\d+)x(\d+)", out_info)
    if proc.returncode != 0 or size is None:
        raise RuntimeError(f"ffmpeg could not decode {p}: {err.strip()[-800:]}")
    w, h = int(size.group(1)), int(size.group(2))
    n = len(proc.stdout) // (w * h * 3)
    return np.frombuffer(proc.stdout, dtype=np.uint8, count=n * w * h * 3).reshape(n, h, w, 3).copy()


def write_filmstrip(frames: np.ndarray, path: str | os.PathLike, n: int = 8,
                    times: np.ndarray | None = None) -> Path:
    """Write a PNG of ``n`` evenly spaced frames side by side (first and last included), atomically.

    The strip is ``min(n, F)·W`` px wide and H px high.

    Args:
        frames: (F, H, W, 3) uint8 RGB.
        path: a ``.png`` whose directory exists.
        n: panels.
        times: (F,) the simulated time of each frame, s: each panel is labelled "t = … s" in its
            top-left corner, with as many decimals as tell the panels apart.  None: no labels.

    Raises:
        FileNotFoundError: the output directory does not exist.
        ValueError: bad suffix (must be ``.png``), ``n``, frames or times.
    """
    p = check_output_path(path, (".png",))
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer number of frames, got {n!r}")
    f = _check_frames(frames)
    k = min(int(n), f.shape[0])
    pick = np.round(np.linspace(0, f.shape[0] - 1, k)).astype(int)
    panels = list(f[pick])
    if times is not None:
        t = np.asarray(times, dtype=float).reshape(-1)
        if t.shape != (f.shape[0],) or not np.all(np.isfinite(t)):
            raise ValueError(f"times must be {f.shape[0]} finite numbers (s), one per frame, got shape {t.shape}")
        panels = [_label(panel, text) for panel, text in zip(panels, time_labels(t[pick]), strict=True)]
    strip = np.concatenate(panels, axis=1)
    import mediapy  # lazy: loads matplotlib.pyplot (see _ensure_ffmpeg)

    with atomic_output(p) as tmp:
        mediapy.write_image(tmp, strip, fmt="png")
    return p


def time_labels(times: np.ndarray) -> list[str]:
    """"t = 0.143 s" for each of ``times`` (s), with the fewest decimals (at least 2) that keep
    neighbouring labels apart."""
    t = np.asarray(times, dtype=float)
    gaps = np.diff(t)
    gaps = gaps[gaps > 0]
    decimals = 2 if gaps.size == 0 else int(np.clip(math.ceil(-math.log10(gaps.min())) + 1, 2, 6))
    return [f"t = {v + 0.0:.{decimals}f} s" for v in t]


def _label(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` with ``text`` in white on a dark box in its top-left corner (Pillow, which matplotlib
    brings; the font scales with the image height)."""
    from PIL import Image, ImageDraw, ImageFont  # lazy: only filmstrips draw text

    h = image.shape[0]
    size = max(10, h // 18)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        font = ImageFont.load_default()
    img = Image.fromarray(image)
    draw = ImageDraw.Draw(img)
    pad = max(2, size // 4)
    x0, y0, x1, y1 = draw.textbbox((pad, pad), text, font=font)
    draw.rectangle((x0 - pad, y0 - pad, x1 + pad, y1 + pad), fill=(0, 0, 0))
    draw.text((pad, pad), text, fill=(255, 255, 255), font=font)
    return np.asarray(img)


def render_trajectory(traj: Trajectory | np.ndarray, path: str | os.PathLike, *,
                      filmstrip_frames: int = 8, **kw: Any) -> Path:
    """Render ``traj`` and write it by ``path``'s suffix: ``.mp4``/``.gif`` video or ``.png`` filmstrip
    (its panels labelled with their simulated time).

    The output path is checked (suffix, writable) before rendering.  ``kw`` goes to
    :func:`render_frames` (``fps`` also sets the video's playback rate).

    Returns:
        The written path.
    """
    p = check_output_path(path, _VIDEO_SUFFIXES + (".png",))
    unknown = sorted(set(kw) - set(_RENDER_DEFAULTS))
    if unknown:
        raise TypeError(f"render_trajectory() got unexpected keyword arguments {unknown}")
    opts = {**_RENDER_DEFAULTS, **kw}
    frames, times = _render(traj, **opts)
    if p.suffix.lower() == ".png":
        return write_filmstrip(frames, p, n=filmstrip_frames, times=times)
    return write_video(frames, p, fps=opts["fps"])

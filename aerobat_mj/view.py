"""Live viewing: an Aerobat scene flying in ``mujoco.viewer`` or MuJoCo Studio, or a saved run replayed.

Two sources of what is shown, both with the same small interface (a :class:`Show`):

:class:`LiveFlight`
    A scene file compiled in this process, whose native plugins (``aerobat.strip_aero``,
    ``aerobat.gait_constraint``) are registered here (importing :mod:`aerobat_mj.model` does it),
    stepped live.  Given a gait, the gait plugin's state is set from it and the run starts as
    :func:`aerobat_mj.simulate` starts (``initial="momentum"``), so the live flight is the
    trajectory ``simulate(gait, ...)`` records.
:class:`Replay`
    A saved :class:`~aerobat_mj.trajectory.Trajectory`, played back in ``scene.xml``.

Each has ``display``, a model of the same bodies without engine plugins, and ``show(data)``, which
writes the state at ``data.time`` into an ``MjData`` of it.  MuJoCo Studio's web viewer needs
that: it sends the model to the browser, whose WebAssembly MuJoCo has none of this package's
plugins, so the browser draws ``display`` while the physics runs here
(:mod:`aerobat_mj.studio_plugin`).  The desktop viewer runs in this process and draws a live
flight's own model.

:func:`robot_camera` points a ``mujoco.viewer.launch_passive`` viewer (which starts at its own
default camera, not the model's) at the scene's default camera.  :func:`view_desktop` is what
``aerobat view`` runs; ``aerobat view --web`` runs :func:`aerobat_mj.studio_plugin.view_web`.

Units: time in s, lengths in m, angles in rad; ``speed`` is simulated seconds per wall second.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time as _time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import mujoco
import numpy as np

from .constraint import GAIT_STATE_SIZE, gait_state
from .engine import initial_state
from .model import GAIT_PLUGIN, AerobatIndex, gait_instance, model_path
from .render import FOLLOW_CAMERA
from .trajectory import Trajectory

__all__ = [
    "DEFAULT_SCENE",
    "FRAME_PERIOD",
    "Show",
    "robot_camera",
    "compile_scene",
    "display_model",
    "LiveFlight",
    "Replay",
    "require_display",
    "view_desktop",
]

DEFAULT_SCENE = model_path(scene=True).with_name("scene_flight.xml")
"""The scene ``aerobat view`` opens by default: the robot with air and the exact constraint."""

FRAME_PERIOD = 1.0 / 60.0
"""Wall time between frames of the desktop viewer, s."""

_MAX_LAG = 0.1  # s of simulated time the desktop loop may fall behind before it stops catching up


class Show(Protocol):
    """What a viewer shows: a plugin-free ``display`` model and the state at a given time."""

    path: Path  # the scene file it comes from
    display: mujoco.MjModel

    def restart(self, key: int | None = None) -> None:
        """Back to the start (or to keyframe ``key``)."""

    def show(self, data: mujoco.MjData) -> None:
        """Write the state at ``data.time`` (s), advancing to it if need be, into ``data`` (of ``display``)."""

    def take(self, data: mujoco.MjData) -> None:
        """Continue from the state in ``data`` (of ``display``), which someone else set."""


def robot_camera(model: mujoco.MjModel, cam: mujoco.MjvCamera | None = None) -> mujoco.MjvCamera:
    """Point ``cam`` (e.g. a passive viewer's ``viewer.cam``) at the robot; returns it.

    The model's default camera (``<visual><global cameraid>``: ``follow`` in the bundled scenes,
    which moves with the robot's centre of mass) if it has one; otherwise a free camera tracking the
    torso from :data:`aerobat_mj.render.FOLLOW_CAMERA`'s azimuth, elevation (degrees) and distance (m).
    """
    cam = mujoco.MjvCamera() if cam is None else cam
    cid = int(model.vis.global_.cameraid)
    if 0 <= cid < model.ncam:
        cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        cam.fixedcamid = cid
        return cam
    mujoco.mjv_defaultFreeCamera(model, cam)
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = max(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso"), 0)
    cam.azimuth = FOLLOW_CAMERA["azimuth"]
    cam.elevation = FOLLOW_CAMERA["elevation"]
    cam.distance = FOLLOW_CAMERA["distance"]
    return cam


def _spec(path: Path) -> mujoco.MjSpec:
    if not path.is_file():
        raise FileNotFoundError(f"scene file not found: {path}; pass an MJCF scene such as {DEFAULT_SCENE}")
    try:
        return mujoco.MjSpec.from_file(str(path))
    except ValueError as err:
        raise ValueError(f"could not read MJCF {path}: {' '.join(str(err).split())}") from None


def _compile(spec: mujoco.MjSpec, path: Path) -> mujoco.MjModel:
    try:
        return spec.compile()
    except ValueError as err:
        raise ValueError(f"could not compile MJCF {path}: {' '.join(str(err).split())}") from None


def compile_scene(path: str | Path) -> mujoco.MjModel:
    """Compile an MJCF scene of the Aerobat with its plugins, as MuJoCo's own tools do.

    Raises:
        FileNotFoundError: no such file.
        ValueError: MuJoCo cannot compile it (its reason, one line), or it is not an Aerobat model.
    """
    p = Path(path)
    model = _compile(_spec(p), p)
    try:
        AerobatIndex(model)
    except ValueError as err:
        raise ValueError(f"{p}: {err}") from None
    return model


def display_model(path: str | Path) -> mujoco.MjModel:
    """The scene ``path`` without engine plugins: same bodies, joints, geoms, cameras, keyframes and
    state layout (nq, nv), for a renderer that lacks the plugins (MuJoCo Studio's browser client).

    Removed: every plugin instance, the actuators a plugin drives, and all sensors (a display needs
    none, and some refer to those actuators).  Its physics is not the scene's: a :class:`Show`
    writes the state into it.
    """
    p = Path(path)
    spec = _spec(p)
    for act in list(spec.actuators):
        if act.plugin.active or act.plugin.name or act.plugin.plugin_name:
            spec.delete(act)
    for sensor in list(spec.sensors):
        spec.delete(sensor)
    for body in spec.bodies:
        if body.plugin.active or body.plugin.name or body.plugin.plugin_name:
            body.plugin.active = False
            body.plugin.name = ""
            body.plugin.plugin_name = ""
    for plugin in list(spec.plugins):
        spec.delete(plugin)
    nu = len(spec.actuators)
    for key in spec.keys:
        if len(key.ctrl) not in (0, nu):
            key.ctrl = []
    return _compile(spec, p)


class LiveFlight:
    """A scene's robot simulated live in this process, with the package's native plugins.

    Args:
        path: the scene (MJCF), e.g. ``models/scene_flight.xml``.
        gait: None: the file as it is (its own reset state and plugin configuration); or a gait the
            ``aerobat.gait_constraint`` plugin can express (:func:`aerobat_mj.constraint.gait_state`):
            its state is set from it and the run starts from :func:`aerobat_mj.engine.initial_state`
            (``initial``), as :func:`aerobat_mj.simulate` does.  Needs the gait plugin in the scene.
        initial: ``"momentum"`` (simulate's default) or ``"rest"``.

    Attributes:
        model, data: the physics (plugins included); ``display``: the plugin-free model.
    """

    def __init__(self, path: str | Path, gait=None, *, initial: str = "momentum") -> None:
        self.path = Path(path)
        self.model = compile_scene(self.path)
        self.data = mujoco.MjData(self.model)
        self.gait = None
        self._gait: tuple[int, np.ndarray] | None = None
        self._start: tuple[np.ndarray, np.ndarray] | None = None
        self.display = display_model(self.path)
        if (self.display.nq, self.display.nv) != (self.model.nq, self.model.nv):  # pragma: no cover - by construction
            raise RuntimeError(f"{self.path}: the display model's state layout differs from the scene's")
        if gait is not None:
            self.fly(gait, initial=initial)
        else:
            self.restart()

    @property
    def has_gait_plugin(self) -> bool:
        """Whether the scene's robot flies a gait (its hinges are driven by ``aerobat.gait_constraint``)."""
        return gait_instance(self.model) >= 0

    def fly(self, gait, *, initial: str = "momentum") -> None:
        """Fly ``gait`` from :func:`aerobat_mj.engine.initial_state` (``initial``), as
        :func:`aerobat_mj.simulate` does, and restart.

        Raises:
            ValueError: the scene has no gait plugin, or the plugin cannot express ``gait``.
        """
        gi = gait_instance(self.model)
        if gi < 0:
            raise ValueError(f"{self.path} has no {GAIT_PLUGIN} plugin, so it flies no gait; drop the gait, "
                             f"or use a flight scene such as models/{DEFAULT_SCENE.name}")
        st = gait_state(gait)
        if st is None:
            raise ValueError(f"gait {type(gait).__name__} cannot be expressed by {GAIT_PLUGIN}; "
                             "use a FlappingGait, PerchingGait or ClosedLoopTarget")
        self.gait = gait
        self._gait = (int(self.model.plugin_stateadr[gi]), st)
        self._start = initial_state(self.model, gait, initial)
        self.restart()

    @property
    def timestep(self) -> float:
        """The scene's step, s."""
        return float(self.model.opt.timestep)

    def restart(self, key: int | None = None) -> None:
        """Reset to the start: the chosen gait's initial state (or the file's reset state), or keyframe ``key``."""
        m, d = self.model, self.data
        if key is None or not 0 <= key < m.nkey:
            mujoco.mj_resetData(m, d)
        else:
            mujoco.mj_resetDataKeyframe(m, d, key)
        if self._gait is not None:
            adr, st = self._gait
            d.plugin_state[adr:adr + GAIT_STATE_SIZE] = st
            if key is None:
                d.qpos[:], d.qvel[:] = self._start
        mujoco.mj_forward(m, d)

    def advance(self, t: float) -> None:
        """Step the physics to simulated time ``t`` (s): the whole steps that reach it (none if past)."""
        n = int(math.floor((t - self.data.time) / self.timestep + 0.5))
        if n > 0:
            mujoco.mj_step(self.model, self.data, nstep=n)

    def show(self, data: mujoco.MjData) -> None:
        """Advance to ``data.time``, pass on the display's inputs (``ctrl`` where the actuators match,
        applied forces), and write time, qpos and qvel into ``data``."""
        d = self.data
        if data.ctrl.shape == d.ctrl.shape:
            d.ctrl[:] = data.ctrl
        d.xfrc_applied[:] = data.xfrc_applied
        d.qfrc_applied[:] = data.qfrc_applied
        self.advance(data.time)
        data.time = d.time
        data.qpos[:] = d.qpos
        data.qvel[:] = d.qvel

    def take(self, data: mujoco.MjData) -> None:
        """Continue from ``data``'s time, qpos and qvel (a rewind or an edit in the viewer); the plugin
        state (gait, wind) is kept."""
        d = self.data
        d.time = data.time
        d.qpos[:] = data.qpos
        d.qvel[:] = data.qvel
        mujoco.mj_forward(self.model, d)


class Replay:
    """A saved run played back in ``scene.xml`` (the bundled plain scene), looping.

    Args:
        traj: a :class:`~aerobat_mj.trajectory.Trajectory` (qpos (N, 15), time (N,) s).
    """

    def __init__(self, traj: Trajectory) -> None:
        self.traj = traj
        self.path = model_path(scene=True)
        self.display = display_model(self.path)
        if traj.qpos.shape[1] != self.display.nq or traj.qvel.shape[1] != self.display.nv:
            raise ValueError(f"the run's state has {traj.qpos.shape[1]} positions and {traj.qvel.shape[1]} "
                             f"velocities; {self.path.name} needs {self.display.nq} and {self.display.nv}")
        self._t = np.asarray(traj.time, dtype=float) - float(traj.time[0])
        self.duration = float(self._t[-1])

    def sample(self, t: float) -> int:
        """The index of the sample nearest to ``t`` (s since the replay started; it loops)."""
        if self.duration <= 0.0:
            return 0
        u = math.fmod(max(t, 0.0), self.duration)
        hi = int(np.clip(np.searchsorted(self._t, u), 1, self._t.size - 1))
        return hi if self._t[hi] - u < u - self._t[hi - 1] else hi - 1

    def restart(self, key: int | None = None) -> None:
        """Nothing to reset: the time alone says what is shown."""

    def show(self, data: mujoco.MjData) -> None:
        """Write the sample at ``data.time`` into ``data`` (qpos, qvel)."""
        i = self.sample(data.time)
        data.qpos[:] = self.traj.qpos[i]
        data.qvel[:] = self.traj.qvel[i]

    def take(self, data: mujoco.MjData) -> None:
        """Nothing to take: a replay shows the recorded states only."""


# ----------------------------------------------------------------------------
# the desktop viewer
# ----------------------------------------------------------------------------

def require_display() -> None:
    """Fail at once where no window can open (GLFW would otherwise fail inside the viewer's thread)."""
    import glfw  # lazy: the GLFW library loads only when a window is wanted

    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RuntimeError("no display for the desktop viewer (DISPLAY is not set); use --web for the browser "
                           "viewer, or run under a desktop session or xvfb-run")
    if not glfw.init():
        raise RuntimeError(f"cannot open a window on display {os.environ.get('DISPLAY', '')!r} (GLFW failed); "
                           "use --web for the browser viewer")


def view_desktop(show: LiveFlight | Replay, *, speed: float = 1.0,
                 on_open: Callable[[], None] | None = None) -> None:
    """Open ``mujoco.viewer`` on ``show`` and run it in real time (``speed`` simulated s per wall s)
    until the window closes or Ctrl-C.

    A live flight is drawn from its own model (plugins included); its inputs are the viewer's
    (perturbations, ``ctrl`` sliders).  The viewer's reset (Backspace) restarts it from the start.
    Space pauses and resumes.  Falls behind gracefully: at most :data:`FRAME_PERIOD` of stepping per
    frame, after which the clock is moved on rather than caught up.

    Raises:
        RuntimeError: no display (the message says to use the web viewer).
    """
    import mujoco.viewer  # lazy: GLFW and the viewer's GUI load only when a window opens

    require_display()
    live = isinstance(show, LiveFlight)
    if live:
        m, d = show.model, show.data
    else:
        m = show.display
        d = mujoco.MjData(m)
        show.show(d)
        mujoco.mj_forward(m, d)
    paused = [False]

    def on_key(key: int) -> None:
        if key == 32:  # space
            paused[0] = not paused[0]

    before = set(threading.enumerate())
    viewer = mujoco.viewer.launch_passive(m, d, key_callback=on_key)
    window = [t for t in threading.enumerate() if t not in before]  # the viewer's GUI thread
    with viewer:
        with viewer.lock():
            robot_camera(m, viewer.cam)
        if on_open is not None:
            on_open()
        wall0, sim0, last = _time.perf_counter(), float(d.time), float(d.time)
        try:
            while viewer.is_running():
                frame0 = _time.perf_counter()
                with viewer.lock():
                    if d.time < last - 0.5 * m.opt.timestep:  # the viewer reset the data
                        show.restart()
                        wall0, sim0 = frame0, float(d.time)
                    if paused[0]:
                        wall0, sim0 = frame0, float(d.time)
                    else:
                        target = sim0 + speed * (frame0 - wall0)
                        if live:
                            while d.time < target - 0.5 * m.opt.timestep and \
                                    _time.perf_counter() - frame0 < FRAME_PERIOD:
                                show.advance(min(target, d.time + 0.005))
                        else:
                            d.time = target
                            show.show(d)
                            mujoco.mj_forward(m, d)
                        if target - d.time > _MAX_LAG:  # slower than real time: run slower, stay responsive
                            wall0, sim0 = _time.perf_counter(), float(d.time)
                    last = float(d.time)
                viewer.sync()
                _time.sleep(max(0.0, FRAME_PERIOD - (_time.perf_counter() - frame0)))
        except KeyboardInterrupt:
            pass
    for thread in window:  # let the GUI close before the interpreter ends (GLFW's teardown would crash it)
        thread.join(timeout=10.0)

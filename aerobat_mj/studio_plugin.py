"""MuJoCo Studio plugin: the Aerobat scenes with native plugins in Studio's web viewer.

Use it from Studio itself (this file is a Studio plugin file; the path is the installed package's,
``python -c "import aerobat_mj.studio_plugin as p; print(p.__file__)"`` prints it)::

    mujoco-studio --plugins aerobat_mj/studio_plugin.py --gfx web models/scene_flight.xml

or through ``aerobat view --web`` (:func:`view_web`), which also chooses the gait and listens on
this machine only.

Why it is needed: Studio runs the physics in its Python process, where ``import mujoco`` registers
this package's engine plugins, but its web viewer sends the compiled model to the browser, whose
WebAssembly MuJoCo has none of them, and a model with them does not load there.  So for a model
with engine plugins :class:`AerobatStudio` publishes the plugin-free model of the same bodies
(:func:`aerobat_mj.view.display_model`) as Studio's model, and after every step copies time, qpos
and qvel into it from the scene's own model, which it steps here (:class:`aerobat_mj.view.LiveFlight`).
Studio's stepping plugin keeps pacing the display model, so pause, speed, reset and the history
scrubber work; a model without engine plugins is left to Studio.  The display's ``ctrl`` (where
the actuators match) and applied forces are passed to the physics; a state edited in Studio's panels
or loaded from its history is continued from.

Studio imports this file as ``studio_plugins.studio_plugin`` (not as part of the package) and
makes one :class:`AerobatStudio` with no arguments, which shows a file as the file is (its own
reset state and plugin configuration), and with no model path ``models/scene_flight.xml``; and one
:class:`StartOnFirstFrame`: the first model shown waits, paused, for the first frame the viewer
draws (in the browser: the page opening), and starts from the beginning then.

Units: time in s.
"""

import logging
import os
import socket
from collections.abc import Callable
from pathlib import Path

import mujoco
from mujoco.studio import app as studio_app
from mujoco.studio import launch_thread, messages, plugin, sim, viewer_handle, viewer_protocol, web_viewer

try:
    from aerobat_mj.view import DEFAULT_SCENE, LiveFlight, Show
except ImportError as err:  # Studio runs this file in its own Python: the package must be installed there
    raise ImportError(f"aerobat_mj is not importable in this Python ({err}); install aerobat-mj into the "
                      "environment that runs mujoco-studio") from None

__all__ = ["DEFAULT_HOST", "AerobatStudio", "StartOnFirstFrame", "has_engine_plugins", "check_port", "view_web"]

logger = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
"""The interface :func:`view_web` listens on unless asked otherwise: this machine only (Studio's
server has no authentication or encryption; ``mujoco-studio --gfx web`` itself listens on every
interface)."""


def has_engine_plugins(path: str | os.PathLike) -> bool:
    """Whether the MJCF file declares engine plugin instances (False if it cannot be read)."""
    try:
        return len(mujoco.MjSpec.from_file(os.fspath(path)).plugins) > 0
    except ValueError:
        return False


class AerobatStudio(plugin.SimPlugin):
    """Shows a scene with engine plugins through its plugin-free display model (see the module docstring).

    Args:
        show: what ``aerobat view`` prepared (a live flight with its gait, or a replay), shown when
            Studio loads its ``path``; None (as Studio makes it): every model file with engine plugins
            is shown as a :class:`~aerobat_mj.view.LiveFlight` of the file as it is.
    """

    def __init__(self, show: Show | None = None) -> None:
        self._given = show
        self._show: Show | None = None
        self._display: mujoco.MjModel | None = None
        self._shown = 0.0
        self._loaded = False

    def _choose(self, path: str) -> Show | None:
        given = self._given
        if given is not None and os.path.realpath(path) == os.path.realpath(given.path):
            given.restart()
            return given
        if not has_engine_plugins(path):
            return None
        return LiveFlight(path)

    @messages.handler(priority=messages.Priority.LIBRARY)
    def _aerobat_on_load_model(self, event: messages.LoadModelEvent) -> bool:
        path = event.path or str(self._given.path if self._given is not None else DEFAULT_SCENE)
        try:
            show = self._choose(path)
        except (OSError, ValueError) as err:
            logger.error("aerobat: cannot show %s: %s", path, err)
            show = None
        self._show = show
        if show is None:
            return False  # Studio loads the file itself (it has no engine plugins, or it failed here)
        data = mujoco.MjData(show.display)
        show.show(data)
        self._display, self._shown = show.display, float(data.time)
        self.handle.set_model(show.display, path=path, data=data)
        if not self._loaded:  # the first model waits for the first frame (StartOnFirstFrame)
            self._loaded = True
            self.handle.dispatch(messages.RequestPauseEvent(pause_state=sim.PauseState.NORMAL_PAUSED))
        return True

    @messages.handler(priority=messages.Priority.LIBRARY)
    def _aerobat_on_post_model(self, event: messages.PostModelEvent) -> None:
        if event.model is not self._display:
            self._show = None  # another model is on screen: Studio runs it

    @messages.handler(priority=messages.Priority.LIBRARY)
    def _aerobat_on_reset(self, event: messages.ResetEvent) -> None:
        if self._show is not None:
            self._show.restart(event.key)
            self._shown = 0.0

    @messages.handler(priority=messages.Priority.LIBRARY)
    def _aerobat_on_state(self, event: messages.StateEvent) -> bool:
        h = self._handle
        if self._show is not None and h is not None and h.model is self._display and h.data is not None:
            mujoco.mj_setState(h.model, h.data, event.state, event.state_sig)
            self._show.take(h.data)
            self._shown = float(h.data.time)
        return False  # Studio applies it to the display as well

    @messages.handler(priority=messages.Priority.LIBRARY)
    def _aerobat_on_post_step(self, event: messages.PostStepEvent) -> None:
        show = self._show
        if show is None or event.model is not self._display:
            return
        d = event.data
        if d.time < self._shown - 0.5 * event.model.opt.timestep:
            show.take(d)  # Studio moved the time back (its history scrubber)
        show.show(d)
        self._shown = float(d.time)


class StartOnFirstFrame(plugin.ViewerPlugin):
    """Starts the simulation from the beginning when the viewer draws its first frame (in the web
    viewer: when the first browser connects), so that nobody misses the first seconds of a flight.

    :class:`AerobatStudio` pauses the first model it shows; this resets and resumes it once.
    """

    def __init__(self) -> None:
        self._started = False

    @messages.handler(priority=messages.Priority.LIBRARY)
    def _aerobat_on_update(self, event: messages.UpdateEvent) -> None:
        if not self._started:
            self._started = True
            self.viewer.send_to_sim(messages.ResetEvent())
            self.viewer.send_to_sim(messages.RequestPauseEvent(pause_state=sim.PauseState.UNPAUSED))


def check_port(host: str, port: int) -> None:
    """Raise a one-line ``OSError`` if ``host:port`` cannot be listened on (``port`` 0: only the host is
    checked; Studio picks the first free port from 8080)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        if os.name == "posix":
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as err:
            fix = ("pick another --port, or 0 for the first free one from 8080" if port else
                   "give --host an address of this machine, such as 127.0.0.1")
            raise OSError(f"cannot listen on {host}:{port} ({err.strerror or err}); {fix}") from None


def view_web(show: Show, *, host: str = DEFAULT_HOST, port: int = 0,
             on_ready: Callable[[int], None] | None = None) -> None:
    """Serve ``show`` (a :class:`~aerobat_mj.view.LiveFlight` or :class:`~aerobat_mj.view.Replay`) in
    MuJoCo Studio's web viewer on ``host:port`` until Ctrl-C.

    The physics runs in this process, paced by Studio (pause, speed, reset and history work as in
    Studio); the browser draws ``show.display``.  ``on_ready(port)`` is called once the server
    listens (``port`` 0: the first free one from 8080).
    """
    check_port(host, port)

    class LocalWebViewer(web_viewer.WebViewer):
        """Studio's web viewer listening on ``host`` (Studio's own listens on every interface)."""

        @property
        def _host(self) -> str:
            return host

        @_host.setter
        def _host(self, value: str) -> None:
            pass  # WebViewer.__init__ assigns "::" (every interface) just before it binds

    config = viewer_protocol.ViewerConfig(gfx="web", http_port=port, title=f"Aerobat: {Path(show.path).name}")
    viewer_plugins, sim_plugins = plugin.split_plugins(
        [studio_app.App(), *studio_app.SIM_PLUGINS, AerobatStudio(show), StartOnFirstFrame()])

    def target(endpoint) -> None:
        viewer = LocalWebViewer(config, endpoint, plugins=viewer_plugins)
        if on_ready is not None:
            on_ready(viewer.port)
        viewer_protocol.run_viewer_loop(viewer)

    with launch_thread.launch_thread(target, sim_plugins=sim_plugins) as handle:
        handle.dispatch(messages.LoadModelEvent(path=str(show.path)))
        viewer_handle.run_sim_loop(handle)

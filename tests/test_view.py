"""Live viewing: the display model, the live flight against simulate(), the Studio plugin's state
handling, `aerobat view`'s errors, and the viewers themselves: the web viewer in headless Chromium
(driven over the Chrome DevTools protocol) and the desktop viewer under Xvfb."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import mujoco
import numpy as np
import pytest
from _signals import interruptible

from aerobat_mj import studio_plugin, view
from aerobat_mj.cli import main
from aerobat_mj.gait import FlappingGait
from aerobat_mj.model import MODEL_DIR
from aerobat_mj.sim import simulate
from aerobat_mj.trajectory import Trajectory

SCENES = ("scene.xml", "scene_aero.xml", "scene_flight.xml")
FLIGHT = MODEL_DIR / "scene_flight.xml"
ROOT = Path(__file__).resolve().parent.parent
AEROBAT = [sys.executable, "-m", "aerobat_mj.cli"]


# ----------------------------------------------------------------------------
# the display model and the shows
# ----------------------------------------------------------------------------

@pytest.mark.parametrize("name", SCENES)
def test_display_model_is_the_scene_without_plugins(name, rng):
    """Same bodies, geoms, cameras and state layout, no plugin; the same qpos puts every body in the
    same place bit for bit (forward kinematics reads only the kinematic tree, which the two models
    share number for number)."""
    full = view.compile_scene(MODEL_DIR / name)
    disp = view.display_model(MODEL_DIR / name)
    assert disp.nplugin == 0 and disp.nsensor == 0
    assert (disp.nq, disp.nv, disp.nbody, disp.ngeom, disp.ncam) == (full.nq, full.nv, full.nbody, full.ngeom, full.ncam)
    assert disp.vis.global_.cameraid == full.vis.global_.cameraid
    for obj, n in ((mujoco.mjtObj.mjOBJ_BODY, full.nbody), (mujoco.mjtObj.mjOBJ_CAMERA, full.ncam)):
        assert [mujoco.mj_id2name(disp, obj, i) for i in range(n)] == [mujoco.mj_id2name(full, obj, i) for i in range(n)]
    df, dd = mujoco.MjData(full), mujoco.MjData(disp)
    for _ in range(5):
        q = full.qpos0 + rng.normal(scale=0.5, size=full.nq)
        q[3:7] /= np.linalg.norm(q[3:7])
        df.qpos[:] = dd.qpos[:] = q
        mujoco.mj_kinematics(full, df)
        mujoco.mj_kinematics(disp, dd)
        np.testing.assert_array_equal(dd.xpos, df.xpos)
        np.testing.assert_array_equal(dd.xmat, df.xmat)


@pytest.fixture(scope="module")
def paper_run() -> Trajectory:
    return simulate(FlappingGait.paper(), 0.1)


def test_live_flight_is_the_simulate_run(paper_run):
    """`aerobat view` flies what `aerobat simulate` records: the flight scene with the paper gait, stepped
    live, equals simulate(paper, 0.1 s) bit for bit.  Why exactly: the scene's robot is
    aerobat_flight.xml, the text simulate's native engine compiles (a test keeps the file and its
    generator equal); the scenery adds only massless, non-colliding world geoms; the start is
    engine.initial_state and the plugin state constraint.gait_state, as simulate's; and mujoco.rollout
    runs the same mj_step."""
    live = view.LiveFlight(FLIGHT, FlappingGait.paper())
    q = [live.data.qpos.copy()]
    for _ in range(len(paper_run) - 1):
        live.advance(live.data.time + live.timestep)
        q.append(live.data.qpos.copy())
    np.testing.assert_array_equal(np.array(q), paper_run.qpos)
    assert live.data.time == paper_run.time[-1]


def test_live_flight_without_a_gait_is_the_file_as_it_is():
    """No gait: the file's own reset state and plugin config, as `python -m mujoco.viewer` runs it."""
    live = view.LiveFlight(FLIGHT)
    m = mujoco.MjModel.from_xml_path(str(FLIGHT))
    d = mujoco.MjData(m)
    live.advance(0.05)
    mujoco.mj_step(m, d, nstep=250)
    np.testing.assert_array_equal(live.data.qpos, d.qpos)
    assert live.gait is None and live.has_gait_plugin


def test_a_gait_needs_the_gait_plugin():
    live = view.LiveFlight(MODEL_DIR / "scene_aero.xml")
    assert not live.has_gait_plugin
    with pytest.raises(ValueError, match="no aerobat.gait_constraint plugin"):
        live.fly(FlappingGait.paper())


def test_replay_shows_the_sample_at_each_time_and_loops(paper_run):
    rep = view.Replay(paper_run)
    h = paper_run.time[1] - paper_run.time[0]
    assert rep.duration == pytest.approx(0.1)
    n = len(paper_run) - 1
    assert [rep.sample(t) for t in (0.0, 0.4 * h, 0.6 * h, 0.05, 0.1 - 0.4 * h)] == [0, 0, 1, n // 2, n]
    assert rep.sample(0.1 + 0.4 * h) == 0 and rep.sample(0.15) == rep.sample(0.05)  # loops
    d = mujoco.MjData(rep.display)
    d.time = 0.05
    rep.show(d)
    np.testing.assert_array_equal(d.qpos, paper_run.qpos[rep.sample(0.05)])


# ----------------------------------------------------------------------------
# the Studio plugin, driven as Studio drives it (no browser)
# ----------------------------------------------------------------------------

class _Handle:
    """What AerobatStudio uses of Studio's ViewerHandle: set_model, dispatch, model, data."""

    def __init__(self) -> None:
        self.model = self.data = None
        self.dispatched = []

    def set_model(self, model, path="", data=None):
        self.model, self.data = model, data if data is not None else mujoco.MjData(model)
        mujoco.mj_forward(self.model, self.data)

    def dispatch(self, message) -> None:
        self.dispatched.append(message)


def _studio_steps(handle: _Handle, n: int) -> None:
    """Studio's StepControl stepping the display model, then the PostStepEvent the plugin sees."""
    mujoco.mj_step(handle.model, handle.data, nstep=n)


def test_studio_plugin_shows_the_flight_in_the_display_model(paper_run):
    """After Studio steps the display model n times, the plugin has written the flight's state at that
    time into it (bit for bit the simulate run); a rewind (Studio's history) continues from the
    rewound state and replays the same run; a reset goes back to the start."""
    from mujoco.studio import messages, sim

    show = view.LiveFlight(FLIGHT, FlappingGait.paper())
    plug = studio_plugin.AerobatStudio(show)
    h = _Handle()
    plug.handle = h
    assert plug._aerobat_on_load_model(messages.LoadModelEvent(path=str(FLIGHT))) is True
    assert h.model is show.display
    np.testing.assert_array_equal(h.data.qpos, paper_run.qpos[0])
    assert [type(m).__name__ for m in h.dispatched] == ["RequestPauseEvent"]  # waits for the first frame
    assert h.dispatched[0].pause_state == sim.PauseState.NORMAL_PAUSED

    def step(n: int) -> None:
        _studio_steps(h, n)
        plug._aerobat_on_post_step(messages.PostStepEvent(model=h.model, data=h.data))

    step(300)
    np.testing.assert_array_equal(h.data.qpos, paper_run.qpos[300])
    step(200)
    np.testing.assert_array_equal(h.data.qpos, paper_run.qpos[500])
    # rewind to sample 200 as the history scrubber does (it restores the display's state)
    h.data.time, h.data.qpos[:], h.data.qvel[:] = paper_run.time[200], paper_run.qpos[200], paper_run.qvel[200]
    plug._aerobat_on_post_step(messages.PostStepEvent(model=h.model, data=h.data))
    step(100)
    np.testing.assert_array_equal(h.data.qpos, paper_run.qpos[300])
    # reset: the plugin restarts the flight, Studio resets the display
    plug._aerobat_on_reset(messages.ResetEvent())
    mujoco.mj_resetData(h.model, h.data)
    step(100)
    np.testing.assert_array_equal(h.data.qpos, paper_run.qpos[100])
    # another model on screen: the plugin leaves it alone
    other = mujoco.MjModel.from_xml_path(str(MODEL_DIR / "scene.xml"))
    plug._aerobat_on_post_model(messages.PostModelEvent(model=other, data=mujoco.MjData(other)))
    before = h.data.qpos.copy()
    plug._aerobat_on_post_step(messages.PostStepEvent(model=h.model, data=h.data))
    np.testing.assert_array_equal(h.data.qpos, before)


def test_studio_plugin_takes_only_models_with_engine_plugins():
    from mujoco.studio import messages

    plug = studio_plugin.AerobatStudio()
    plug.handle = h = _Handle()
    assert plug._aerobat_on_load_model(messages.LoadModelEvent(path=str(MODEL_DIR / "scene.xml"))) is False
    assert h.model is None  # Studio loads a plugin-free file itself
    assert plug._aerobat_on_load_model(messages.LoadModelEvent(path=str(MODEL_DIR / "scene_aero.xml"))) is True
    assert h.model.nplugin == 0 and h.model.nq == 15
    assert plug._aerobat_on_load_model(messages.LoadModelEvent(path="")) is True  # no path: scene_flight.xml
    assert h.model.nu == 0  # the flight scene's plugin actuators are gone from the display


def test_studio_loads_the_plugin_file_as_its_own_loader_does():
    """`mujoco-studio --plugins <file>`: Studio's loader imports the file outside the package (as
    studio_plugins.studio_plugin) and makes one instance of each plugin class it defines."""
    code = ("from mujoco.studio import plugin; import aerobat_mj.studio_plugin as sp; "
            "ps = plugin.load_plugins([sp.__file__]); print(sorted(type(p).__name__ for p in ps), "
            "sorted({type(p).__module__ for p in ps}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['AerobatStudio', 'StartOnFirstFrame'] ['studio_plugins.studio_plugin']"


def test_robot_camera_is_the_scene_default_or_a_tracking_camera():
    m = mujoco.MjModel.from_xml_path(str(FLIGHT))
    cam = view.robot_camera(m)
    assert cam.type == mujoco.mjtCamera.mjCAMERA_FIXED and cam.fixedcamid == m.camera("follow").id
    plain = view.compile_scene(MODEL_DIR / "aerobat.xml")  # no cameraid
    cam = view.robot_camera(plain)
    assert cam.type == mujoco.mjtCamera.mjCAMERA_TRACKING and cam.trackbodyid == plain.body("torso").id


# ----------------------------------------------------------------------------
# aerobat view: bad input
# ----------------------------------------------------------------------------

def _exit_status(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's own errors
        return int(exc.code)


@pytest.mark.parametrize("argv, fragment", [
    (["view", "run.txt"], "neither a scene (.xml) nor a saved run (.npz)"),
    (["view", "missing.xml"], "scene file not found: missing.xml"),
    (["view", "missing.npz"], "run file not found: missing.npz"),
    (["view", "--port", "8080"], "--port sets up the web viewer; add --web"),
    (["view", "--web", "--port", "70000"], "expected a port number 0-65535"),
    (["view", str(MODEL_DIR / "scene_aero.xml"), "--gait", "paper", "--web"], "no aerobat.gait_constraint plugin"),
    (["view", "--gait", "nope.json", "--web"], "gait file not found: nope.json"),
    (["view", "--speed", "0"], "expected a positive finite number"),
])
def test_view_refuses_bad_input_in_one_line(argv, fragment, capsys):
    rc = _exit_status(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and fragment in err and len(err.splitlines()) == 1, err


def test_view_refuses_a_busy_port_a_bad_host_and_a_model_that_is_not_the_robot(tmp_path, capsys):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(OSError, match=f"cannot listen on 127.0.0.1:{port}.*pick another --port"):
            studio_plugin.check_port("127.0.0.1", port)
    with pytest.raises(OSError, match="give --host an address of this machine"):
        studio_plugin.check_port("no-such-host.invalid", 0)
    other = tmp_path / "ball.xml"
    other.write_text("<mujoco><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>")
    assert _exit_status(["view", str(other), "--web"]) == 2
    err = capsys.readouterr().err.strip()
    assert "not an Aerobat model" in err and len(err.splitlines()) == 1, err


def test_view_refuses_a_run_with_a_gait_and_no_display(tmp_path, paper_run, capsys, monkeypatch):
    run = paper_run.save(tmp_path / "run.npz")
    assert main(["view", str(run), "--gait", "paper"]) == 2
    assert "--gait does not apply to a saved run" in capsys.readouterr().err
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert "no display for the desktop viewer" in err and "--web" in err and len(err.splitlines()) == 1


# ----------------------------------------------------------------------------
# pixels: is the robot drawn?
# ----------------------------------------------------------------------------

def robot_pixels(rgb: np.ndarray) -> np.ndarray:
    """Mask of the robot's brown (wings 0.62 0.45 0.36, torso 0.45 0.36 0.3: red highest, hue 10°–40°)
    in a screenshot; the scenery is grey or blue and the viewers' interfaces grey, blue, green or
    red-to-pink (hue outside that band)."""
    x = rgb[..., :3].astype(float) / 255.0
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    span = r - b
    ratio = np.divide(g - b, span, out=np.zeros_like(span), where=span > 0)
    return (r >= g) & (g > b) & (span > 0.08) & (ratio > 0.17) & (ratio < 0.67) & (r > 0.15)


def _read_xwd(path: Path) -> np.ndarray:
    """RGB of an X window dump (Xvfb's -fbdir screen file: 32 bits per pixel, ZPixmap)."""
    b = path.read_bytes()
    hdr = struct.unpack(">25I", b[:100])
    header_size, width, height, byte_order, bytes_per_line, ncolors = hdr[0], hdr[4], hdr[5], hdr[7], hdr[12], hdr[19]
    px = np.frombuffer(b, dtype=np.uint8, count=height * bytes_per_line, offset=header_size + 12 * ncolors)
    px = px.reshape(height, bytes_per_line)[:, :4 * width].reshape(height, width, 4)
    return px[..., [2, 1, 0]] if byte_order == 0 else px[..., [1, 2, 3]]


def _stop(proc: subprocess.Popen, timeout: float = 15.0) -> tuple[int, str]:
    """Ctrl-C the process and return (exit status, its output)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        return -999, out
    return proc.returncode, out


# ----------------------------------------------------------------------------
# the web viewer in headless Chromium
# ----------------------------------------------------------------------------

def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


class DevTools:
    """A headless Chromium page driven over the Chrome DevTools protocol (websockets)."""

    def __init__(self, exe: str, width: int = 800, height: int = 600) -> None:
        self.profile = tempfile.mkdtemp(prefix="aerobat-chromium-")
        self.proc = subprocess.Popen(
            [exe, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--no-first-run", "--remote-debugging-port=0", f"--user-data-dir={self.profile}",
             f"--window-size={width},{height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        port = None
        while port is None and time.monotonic() < deadline:
            line = self.proc.stderr.readline()
            if not line and self.proc.poll() is not None:
                break
            m = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
            port = int(m.group(1)) if m else None
        if port is None:
            self.close()
            raise RuntimeError("chromium did not start its DevTools server")
        pages = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
        self.ws_url = next(p["webSocketDebuggerUrl"] for p in pages if p["type"] == "page")
        self.errors: list[str] = []
        self.console: list[str] = []

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        shutil.rmtree(self.profile, ignore_errors=True)

    def _note(self, event: dict) -> None:
        method, p = event.get("method"), event.get("params", {})
        if method == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", []))
            self.console.append(text)
            if p.get("type") in ("error", "assert"):
                self.errors.append(f"console.{p['type']}: {text}")
        elif method == "Runtime.exceptionThrown":
            self.errors.append(f"exception: {json.dumps(p.get('exceptionDetails', {}))[:400]}")
        elif method == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
            self.errors.append(f"log: {p['entry'].get('text', '')}")

    def shots(self, url: str, *, within: float, apart: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Open ``url`` and watch its frames (the DevTools screencast: every frame the page draws, with
        its time) for at most ``within`` s: a frame that shows the robot, and the first frame drawn at
        least ``apart`` s after it; while the two do not differ (the flight waits, paused, for the
        viewer's first frame) the later one takes the first one's place.  Returns the pair and the
        seconds between them (the last pair seen if none differed; the caller's asserts say so)."""
        import mediapy
        import websockets

        def differ(a: np.ndarray, b: np.ndarray) -> bool:
            return float(np.abs(_view_region(a).astype(float) - _view_region(b).astype(float)).mean()) > 2.0

        async def run():
            async with websockets.connect(self.ws_url, max_size=2**28) as ws:
                counter = [0]

                async def send(method, **params):
                    counter[0] += 1
                    await ws.send(json.dumps({"id": counter[0], "method": method, "params": params}))

                for domain in ("Runtime", "Log", "Page"):
                    await send(f"{domain}.enable")
                await send("Page.navigate", url=url)
                await send("Page.startScreencast", format="png")
                first = t_first = img = None
                deadline = time.monotonic() + within
                while time.monotonic() < deadline:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), timeout=within))
                    if msg.get("method") != "Page.screencastFrame":
                        self._note(msg)
                        continue
                    p = msg["params"]
                    await send("Page.screencastFrameAck", sessionId=p["sessionId"])
                    t = float(p["metadata"]["timestamp"])
                    if first is not None and t - t_first < apart:
                        continue
                    img = mediapy.decompress_image(base64.b64decode(p["data"]))
                    if first is None:
                        if robot_pixels(_view_region(img)).sum() > 200:
                            first, t_first = img, t
                    elif differ(first, img):
                        return first, img, t - t_first
                    else:
                        first, t_first = img, t
                return (first if first is not None else img), img, 0.0

        return asyncio.run(run())


def _view_region(rgb: np.ndarray) -> np.ndarray:
    """The middle of Studio's page: inside its 3-D view, clear of its side panels and bars."""
    h, w = rgb.shape[:2]
    return rgb[int(0.12 * h):int(0.82 * h), int(0.3 * w):int(0.7 * w)]


def _listening_addresses(port: int) -> set[str]:
    """Local addresses listening on TCP ``port`` (Linux /proc/net/tcp and tcp6)."""
    found = set()
    for table, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            local, state = row.split()[1], row.split()[3]
            addr, p = local.split(":")
            if state == "0A" and int(p, 16) == port:
                found.add(addr if width == 32 else ".".join(str(int(addr[i:i + 2], 16)) for i in (6, 4, 2, 0)))
    return found


@pytest.mark.skipif(_chromium() is None, reason="headless Chromium is not installed (Debian: apt-get install -y "
                                                  "chromium; .ci/run installs it)")
@pytest.mark.parametrize("scene", ["scene_flight.xml", "scene_aero.xml"])
def test_web_viewer_draws_the_flying_robot_in_a_browser(scene):
    """`aerobat view <scene> --web` in headless Chromium: no console error, the robot drawn in the 3-D
    view (not uniform, the robot's pixels present) and moving (two screenshots ≥ 2 s apart differ); the
    server listens on 127.0.0.1 only; Ctrl-C ends it with status 0 and no traceback."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.Popen([*AEROBAT, "view", str(MODEL_DIR / scene), "--web"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=interruptible)
    browser = None
    try:
        url, lines, deadline = None, [], time.monotonic() + 120
        while url is None and time.monotonic() < deadline and proc.poll() is None:
            line = proc.stdout.readline()
            lines.append(line)
            m = re.search(r"open (http://localhost:(\d+)/)", line)
            url = m and f"http://127.0.0.1:{m.group(2)}/"
        assert url, "".join(lines)
        port = int(url.rsplit(":", 1)[1].strip("/"))
        assert _listening_addresses(port) in ({"127.0.0.1"}, set())  # set(): not Linux
        browser = DevTools(_chromium())
        a, b, dt = browser.shots(url, within=60.0, apart=2.0)
        assert not browser.errors, browser.errors
        assert any("Model loaded" in c for c in browser.console), browser.console[-5:]
        va, vb = _view_region(a).astype(float), _view_region(b).astype(float)
        assert va.std() > 10.0 and vb.std() > 10.0  # not a uniform (black) view
        assert robot_pixels(va.astype(np.uint8)).sum() > 200 and robot_pixels(vb.astype(np.uint8)).sum() > 200
        assert dt >= 2.0 and np.abs(va - vb).mean() > 2.0  # it moves
    finally:
        if browser is not None:
            browser.close()
        rc, out = _stop(proc)
    assert rc == 0 and "Traceback" not in out and "aerobat view: stopped" in out, out[-2000:]


# ----------------------------------------------------------------------------
# the desktop viewer under Xvfb
# ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def xvfb():
    """A virtual X display (Xvfb, 1024x768) whose screen Xvfb keeps in a file (-fbdir)."""
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (Debian: apt-get install -y xvfb; .ci/run installs it)")
    fbdir = Path(tempfile.mkdtemp(prefix="aerobat-xvfb-"))
    r, w = os.pipe()
    proc = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", "1024x768x24", "-fbdir", str(fbdir),
                             "-nolisten", "tcp"], pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(w)
    with os.fdopen(r) as f:
        number = f.readline().strip()
    if not number:
        proc.kill()
        pytest.skip("Xvfb did not start")
    yield f":{number}", fbdir / "Xvfb_screen0"
    proc.terminate()
    proc.wait(timeout=10)
    shutil.rmtree(fbdir, ignore_errors=True)


def _screen_robot(screen: Path) -> int:
    return int(robot_pixels(_read_xwd(screen)).sum())


def _desktop_run(cmd: list[str], display: str, screen: Path, times: tuple[float, ...], *, stop=signal.SIGINT):
    """Run ``cmd`` on ``display``; count the robot's pixels on the screen ``times`` s after its window
    first shows the robot (at most 60 s after the start); then send ``stop``.  Returns (counts,
    exit status, output)."""
    env = dict(os.environ, DISPLAY=display)
    env.pop("WAYLAND_DISPLAY", None)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=interruptible)
    counts = []
    try:
        deadline = time.monotonic() + 60
        while _screen_robot(screen) == 0 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.25)
        t0 = time.monotonic()
        for t in times:
            time.sleep(max(0.0, t0 + t - time.monotonic()))
            assert proc.poll() is None, proc.communicate()[0][-2000:]
            counts.append(_screen_robot(screen))
    finally:
        if proc.poll() is None and stop != signal.SIGINT:
            proc.send_signal(stop)
        rc, out = _stop(proc)
    return counts, rc, out


def test_mujoco_viewer_shows_the_robot_at_3_and_8_s(xvfb):
    """`python -m mujoco.viewer --mjcf=models/scene_flight.xml` opens on `follow` and keeps the robot on
    screen: its pixels at 3 s and 8 s after the window first shows it (the viewer runs the physics in
    real time where the machine keeps up)."""
    display, screen = xvfb
    counts, _, out = _desktop_run([sys.executable, "-m", "mujoco.viewer", f"--mjcf={FLIGHT}"], display, screen,
                                  (3.0, 8.0), stop=signal.SIGTERM)  # its GUI loop does not take Ctrl-C
    assert min(counts) > 300, (counts, out[-1500:])


def test_aerobat_view_desktop_shows_the_robot_and_stops_on_ctrl_c(xvfb):
    """`aerobat view` (the flight scene, the paper gait) in a window under Xvfb: the robot on screen at 3
    and 6 s, then Ctrl-C: status 0, no traceback."""
    display, screen = xvfb
    counts, rc, out = _desktop_run([*AEROBAT, "view"], display, screen, (3.0, 6.0))
    assert min(counts) > 300, (counts, out[-1500:])
    assert rc == 0 and "Traceback" not in out and "aerobat view: stopped" in out, out[-2000:]

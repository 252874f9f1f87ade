"""Monte-Carlo studies (aerobat_mj.studies): the distribution, the results file, the executors
(local pool, local Ray, a two-node loopback Ray cluster with a node killed), resume after SIGKILL,
Ctrl-C, the CLI's errors, and the Ray optimisation evaluator.

The cases are short (t0 = 0.02 s, 0.06 s after it: ~0.3 s of wall time each) so that the whole file
stays well under two minutes; their outcome is not the point here, the agreement between independent
execution paths is.  Every row field except ``wall_s`` is a deterministic function of (settings, case):
the same floating-point operations run whatever the process, so executors must agree *exactly*.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _signals import interruptible

from aerobat_mj import studies as st

ROOT = Path(__file__).resolve().parent.parent
VENV_BIN = Path(sys.executable).parent
SHORT = {"horizon": 0.06, "hold": 0.02, "distribution": st.Distribution(t0=0.02)}
HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="Ray is not installed (pip install 'ray>=2.50': test extras)")
OBJECT_STORE = 80_000_000  # bytes: Ray's minimum is 75 MB; the rows are ~1 kB each


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in st.NONDETERMINISTIC_KEYS} for r in rows]


def _rows(path):
    return st.read_results(path)[1]


def _raw_cases(path):
    """The case index of every row line of a results file (duplicates kept)."""
    lines = Path(path).read_text().splitlines()[1:]
    return [json.loads(x)["case"] for x in lines]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Cases 0–7 in this process, one after another: the path every executor must reproduce."""
    out = tmp_path_factory.mktemp("ref") / "ref.jsonl"
    st.control_study(8, out=out, executor="local", workers=1, chunk_size=8, **SHORT)
    return _strip(_rows(out))


# --------------------------------------------------------------------------
# distribution, interval, file
# --------------------------------------------------------------------------

def test_distribution_draws_the_committed_control_study_cases():
    """``Distribution().draw(k)`` against ``results/control_study.json``, written by the script's former,
    independent copy of the rule (before the one definition): the same generator calls in the same
    order give the same floats, so the 100 committed cases must be reproduced bit for bit, and so must
    the script's ``draw_case`` (now a wrapper) that resumes that file."""
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import control_study as script
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    data = json.loads((ROOT / "results" / "control_study.json").read_text())
    cfg = data["settings"]
    d = st.Distribution(seed=cfg["seed"], noise_attitude_deg=cfg["noise_attitude_deg"], noise_rate=cfg["noise_rate"])
    rows = {r["case"]: r for r in data["rows"]}
    assert len(rows) >= 100 and 0 in rows
    for k, row in rows.items():
        mine = d.draw(k)
        assert mine.pop("t0") == d.t0 == cfg["t0"]
        assert {f: row[f] for f in mine} == mine, k
        assert script.draw_case(k, cfg["seed"], cfg["noise_attitude_deg"], cfg["noise_rate"]) == mine, k


def test_draw_is_sample_of_the_case_generator():
    """Case k ≥ 1 is ``sample(default_rng([seed, k]))`` (the env's draw from its own generator), and
    the sampling rule, spelled out here call by call, holds for non-default spreads (incl. t0): every
    field equal bit for bit, in the documented order (a reordering changes every later field)."""
    d = st.Distribution(seed=5, mass_spread=0.3, wind=(1.0, -0.5, 2.0), wind_spread=0.25, phase_spread=0.5,
                        noise_attitude_deg=2.0, noise_rate=0.3, t0=0.9, t0_spread=0.05)
    for k in (1, 2, 77):
        row = d.draw(k)
        s = d.sample(np.random.default_rng([5, k]))
        assert row == {"case": k, **s, "mass_scale": s["mass_scale"].tolist(), "wind": s["wind"].tolist()}
        rng = np.random.default_rng([5, k])
        want = {"case": k, "mass_scale": rng.uniform(0.7, 1.3, 5).tolist(),
                "wind": (np.array([1.0, -0.5, 2.0]) + rng.uniform(-0.25, 0.25, 3)).tolist(),
                "phase_shift": float(rng.uniform(0.0, 0.5)), "noise_attitude_deg": 2.0, "noise_rate": 0.3,
                "noise_seed": int(rng.integers(0, 2**31 - 1)), "t0": float(0.9 + rng.uniform(-0.05, 0.05))}
        assert list(row) == list(want) and row == want
    # a zero spread still draws (U(a, a) = a exactly), so the other fields do not move
    z = st.Distribution(seed=5, mass_spread=0.0, wind_spread=0.0, phase_spread=0.0)
    a, b = z.draw(3), st.Distribution(seed=5).draw(3)
    assert a["mass_scale"] == [1.0] * 5 and a["wind"] == [-2.0, 0.0, 0.0] and a["phase_shift"] == 0.0
    assert a["noise_seed"] == b["noise_seed"]
    n = st.Distribution.nominal(seed=5)
    assert (n.mass_spread, n.wind_spread, n.phase_spread, n.noise_attitude_deg, n.noise_rate, n.t0_spread) == (0,) * 6
    assert {k: v for k, v in n.draw(3).items() if k != "noise_seed"} == \
        {k: v for k, v in n.draw(0).items() if k not in ("noise_seed", "case")} | {"case": 3}


def test_distribution_ranges_and_independence_of_order():
    d = st.Distribution(seed=7, t0_spread=0.05)
    rows = [d.draw(k) for k in range(1, 200)]
    assert [d.draw(k) for k in (150, 3, 77)] == [rows[149], rows[2], rows[76]]  # (seed, k) only
    for r in rows:
        f = st.features(r)
        for name, (lo, hi) in d.ranges().items():
            assert lo <= f[name] <= hi, name
    # every feature actually varies over its range (a draw stuck at one value is a defect)
    for name, (lo, hi) in d.ranges().items():
        vals = [st.features(r)[name] for r in rows]
        assert max(vals) - min(vals) > 0.5 * (hi - lo), name
    assert st.Distribution(seed=8).draw(1) != st.Distribution(seed=7).draw(1)
    with pytest.raises(ValueError, match="mass_spread"):
        st.Distribution(mass_spread=1.5)


def test_wilson_interval_solves_its_defining_equation():
    """The bounds p of the Wilson interval solve (p̂ − p)² = z² p (1 − p) / n; round-off of a few
    operations on numbers ≤ 1: 1e-14 absolute."""
    for k, n in ((94, 99), (0, 10), (10, 10), (3, 7)):
        ph = k / n
        lo, hi = st.wilson_interval(k, n)
        assert 0 <= lo <= ph <= hi <= 1
        for p in (lo, hi):
            if 0 < p < 1:
                assert (ph - p) ** 2 == pytest.approx(st.Z95**2 * p * (1 - p) / n, abs=1e-14)
    assert st.wilson_interval(0, 0) == (0.0, 1.0)


def test_results_file_drops_a_torn_line_and_never_writes_a_case_twice(tmp_path):
    p = tmp_path / "r.jsonl"
    settings = st.StudySpec(**SHORT).settings()
    with st.ResultsFile(p, settings) as f:
        assert f.append({"case": 0, "success": True})
        assert f.append({"case": 1, "success": False})
        assert not f.append({"case": 1, "success": True})  # a duplicate (e.g. a retried chunk)
    good = p.read_bytes()
    with open(p, "ab") as fh:
        fh.write(b'{"case": 2, "succ')  # a kill in the middle of a line
    with pytest.raises(FileExistsError, match="--resume"):
        st.ResultsFile(p, settings)
    with pytest.raises(ValueError, match="other settings"):
        st.ResultsFile(p, {**settings, "horizon": 9.0}, resume=True)
    with st.ResultsFile(p, settings, resume=True) as f:
        assert sorted(f.rows) == [0, 1]
        assert p.read_bytes() == good  # the torn tail is gone before anything is appended
        assert f.append({"case": 2, "success": True})
    assert _raw_cases(p) == [0, 1, 2]


def test_a_study_that_fails_before_its_first_row_leaves_no_file(tmp_path, monkeypatch):
    """A start that fails (here: the first chunk raises) removes the results file it created, so the same
    command runs again without --resume; a failure after rows keeps them for --resume."""
    out = tmp_path / "s.jsonl"

    def broken(settings, cases):
        raise RuntimeError("the controller cannot start")

    monkeypatch.setattr(st, "run_chunk", broken)
    with pytest.raises(RuntimeError, match="cannot start"):
        st.control_study(2, out=out, workers=1, **SHORT)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    calls, run_chunk = [], st.run_chunk

    def second_fails(settings, cases):
        calls.append(cases)
        if len(calls) > 1:
            raise RuntimeError("a later chunk failed")
        return run_chunk(settings, cases)

    monkeypatch.setattr(st, "run_chunk", second_fails)
    with pytest.raises(RuntimeError, match="later chunk"):
        st.control_study(2, out=out, workers=1, chunk_size=1, **SHORT)
    assert _raw_cases(out) == [0]
    monkeypatch.undo()
    st.control_study(2, out=out, workers=1, chunk_size=1, resume=True, **SHORT)
    assert _raw_cases(out) == [0, 1]


def test_executor_helpers_check_their_arguments():
    from aerobat_mj import executors as ex

    assert ex.chunks(list(range(5)), 2) == [[0, 1], [2, 3], [4]] and ex.chunks([], 3) == []
    assert ex.check_workers(None) is None and ex.check_workers(np.int64(3)) == 3
    for bad in (0, -2, 1.5, True, "2"):
        with pytest.raises(ValueError, match="workers must be a whole number"):
            ex.check_workers(bad)
    with pytest.raises(ValueError, match="chunk size"):
        ex.chunks([1], 0)


# --------------------------------------------------------------------------
# executors
# --------------------------------------------------------------------------

def test_local_pool_equals_this_process_whatever_the_chunking(tmp_path, reference):
    out = tmp_path / "pool.jsonl"
    s = st.control_study(8, out=out, executor="local", workers=2, chunk_size=3, **SHORT)
    assert _strip(_rows(out)) == reference
    assert sorted(_raw_cases(out)) == list(range(8))
    assert s["cases"] == 8 and s["perturbed_cases"] == 7


def test_a_module_callable_controller_is_the_same_as_the_builtin(tmp_path, reference):
    """``module:callable`` reaches the same factory as ``pid`` (the attitude reference differs: so the
    outcome must differ from it and equal a direct pid run)."""
    a = tmp_path / "a.jsonl"
    b = tmp_path / "b.jsonl"
    st.control_study(2, out=a, controller="pid", workers=1, **SHORT)
    st.control_study(2, out=b, controller="aerobat_mj.studies:_pid", workers=1, **SHORT)
    keys = ("tracking_rms", "reached", "success")
    ra, rb = _rows(a), _rows(b)
    assert [[r[k] for k in keys] for r in ra] == [[r[k] for k in keys] for r in rb]
    assert [r["tracking_rms"] for r in ra] != [r["tracking_rms"] for r in reference[:2]]


@contextlib.contextmanager
def _cluster_mode(on: bool):
    """Ray's "cluster mode" switch, in this process (Ray read it at import) and in its subprocesses.

    Loopback only: Ray replaces the address 127.0.0.1 by this machine's outward address unless
    cluster mode is off, and refuses a second node when it is off.  So the single local instance runs
    with it off (on 127.0.0.1), and the two-node cluster with it on, at 127.0.0.2 (loopback too, and
    not rewritten: Ray rewrites only localhost, 127.0.0.1 and ::1).
    """
    import ray._private.ray_constants as rc

    var = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
    old_env, old = os.environ.get(var), rc.ENABLE_RAY_CLUSTER
    os.environ[var] = "1" if on else "0"
    rc.ENABLE_RAY_CLUSTER = on
    try:
        yield
    finally:
        rc.ENABLE_RAY_CLUSTER = old
        if old_env is None:
            os.environ.pop(var, None)
        else:
            os.environ[var] = old_env


@pytest.fixture(scope="module")
def local_ray():
    if not HAVE_RAY:
        pytest.skip("Ray is not installed (pip install 'ray>=2.50': test extras)")
    import ray

    os.environ.pop("RAY_ADDRESS", None)
    with _cluster_mode(False):  # one local instance on 127.0.0.1 (see _cluster_mode)
        ray.init(address="local", num_cpus=2, object_store_memory=OBJECT_STORE, include_dashboard=False, log_to_driver=False)
        try:
            yield ray
        finally:
            ray.shutdown()


@needs_ray
def test_local_ray_study_equals_the_local_executor(tmp_path, reference, local_ray):
    out = tmp_path / "ray.jsonl"
    st.control_study(8, out=out, executor="ray", chunk_size=2, **SHORT)
    assert _strip(_rows(out)) == reference
    assert sorted(_raw_cases(out)) == list(range(8))


@needs_ray
def test_ray_evaluator_gives_the_exact_and_batch_costs(local_ray):
    """Through Ray: the batch inner path is one exact simulate_batch per chunk, whose members are
    bit-identical to simulate(); the costs are sums over n = duration/dt samples in another order, so
    they agree with the serial cost to n·eps relative.  The exact inner path is the problem's own cost:
    the same operations, so identical."""
    from aerobat_mj import native
    from aerobat_mj.optimize import GaitProblem, RayEvaluator

    p = GaitProblem(duration=0.1)
    xs = [p.x0, p.x0 + 0.5, p.x0 - 0.3]
    serial = np.array([p.cost(x) for x in xs])
    ev = RayEvaluator(p, chunk_size=2, inner="exact")
    try:
        assert np.array_equal(ev(xs), serial)
        assert sorted(i for i, _ in ev.imap_unordered(xs)) == [0, 1, 2]
    finally:
        ev.close()
    if native.available():
        ev = RayEvaluator(p, chunk_size=2)
        try:
            assert ev.inner == "batch"
            n = round(p.duration / 2e-4)
            assert np.allclose(ev(xs), serial, rtol=n * np.finfo(float).eps, atol=0)
        finally:
            ev.close()


@needs_ray
def test_cmaes_on_the_ray_evaluator_is_the_serial_run(tmp_path, local_ray):
    """optimize() through RayEvaluator (imap_unordered, chunks of 3 on two workers) follows the same
    CMA-ES path as the serial evaluator: every cost is the same computation, so the results are equal."""
    from aerobat_mj.optimize import GaitProblem, RayEvaluator, SerialEvaluator, optimize

    p = GaitProblem(duration=0.02)
    kw = {"method": "cmaes", "max_iter": 2, "popsize": 5, "seed": 3, "progress": False, "log": None}
    ev = RayEvaluator(p, chunk_size=3, inner="exact")
    try:
        a = optimize(p, out=tmp_path / "a.json", evaluator=ev, **kw)
    finally:
        ev.close()
    b = optimize(p, out=tmp_path / "b.json", evaluator=SerialEvaluator(p), **kw)
    assert a.x == b.x and a.cost == b.cost and a.n_evaluations == b.n_evaluations


LOOPBACK = "127.0.0.2"
"""The two-node cluster's address (see _cluster_mode)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def _ray_node(*args: str) -> subprocess.Popen:
    """``ray start ... --block`` in a session of its own: every process of that node, whatever
    process group Ray gives it, stays in the session, so the test can kill exactly those."""
    env = {**os.environ, "RAY_health_check_period_ms": "500", "RAY_health_check_failure_threshold": "3",
           "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ADDRESS", None)
    cmd = [str(VENV_BIN / "ray"), "start", f"--node-ip-address={LOOPBACK}", "--num-cpus=1",
           f"--object-store-memory={OBJECT_STORE}", "--block", "--disable-usage-stats", *args]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def _session_pids(sid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            fields = stat[stat.rindex(")") + 2:].split()
            if int(fields[3]) == sid:  # field 6 of proc(5): the session id
                out.append(int(d))
    return out


def _running(pid: int) -> bool:
    """``pid`` exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


def _kill_node(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
    """Send ``sig`` to every process of the node started as ``proc``; SIGKILL what is left after 10 s."""
    for pid in _session_pids(proc.pid):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(map(_running, _session_pids(proc.pid))):
        time.sleep(0.1)
    for pid in _session_pids(proc.pid):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(5)


@needs_ray
def test_two_node_cluster_survives_a_killed_node(tmp_path, reference):
    """A head and a worker node on a loopback address, one CPU each; the worker node is SIGKILLed
    (all its processes) as soon as the first case is in: its tasks are retried on the head and the file
    holds every case exactly once, equal to the in-process reference."""
    import ray

    if ray.is_initialized():
        ray.shutdown()
    with _cluster_mode(True):
        port = _free_port()
        head = _ray_node("--head", f"--port={port}", "--include-dashboard=false")
        worker = None
        try:
            deadline = time.monotonic() + 60
            while True:  # wait until the head's GCS accepts connections
                if time.monotonic() > deadline or head.poll() is not None:
                    pytest.fail(f"the Ray head did not start at {LOOPBACK}:{port} within 60 s")
                with socket.socket() as s:
                    if s.connect_ex((LOOPBACK, port)) == 0:
                        break
                time.sleep(0.5)
            ray.init(address=f"{LOOPBACK}:{port}", _node_ip_address=LOOPBACK, log_to_driver=False)
            worker = _ray_node(f"--address={LOOPBACK}:{port}")
            while sum(n["Alive"] for n in ray.nodes()) < 2:
                if time.monotonic() > deadline or worker.poll() is not None:
                    pytest.fail("the second Ray node did not join within 60 s")
                time.sleep(0.5)
            assert {n["NodeManagerAddress"] for n in ray.nodes()} == {LOOPBACK}
            killed = []

            def on_row(row, n_done, n_total):
                if not killed:
                    _kill_node(worker)
                    killed.append(n_done)

            out = tmp_path / "cluster.jsonl"
            st.control_study(8, out=out, executor="ray", ray_address=f"{LOOPBACK}:{port}", chunk_size=1,
                             max_retries=5, progress=on_row, **SHORT)
            assert killed == [1]
            assert sorted(_raw_cases(out)) == list(range(8))
            assert _strip(_rows(out)) == reference
        finally:
            ray.shutdown()
            if worker is not None:
                _kill_node(worker)
            _kill_node(head, signal.SIGTERM)


# --------------------------------------------------------------------------
# the driver killed or interrupted; the CLI
# --------------------------------------------------------------------------

SHORT_CLI = ["--t0", "0.02", "--horizon", "0.06", "--hold", "0.02", "--no-progress"]


def _cli(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "aerobat_mj.cli", "study", "control", *args, *SHORT_CLI],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=interruptible)


def _wait_rows(path: Path, n: int, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + 60
    while not (path.exists() and len(path.read_bytes().split(b"\n")) - 2 >= n):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no progress in 60 s"
        time.sleep(0.05)


def test_resume_after_sigkill_of_the_driver(tmp_path, reference):
    out = tmp_path / "k.jsonl"
    proc = _cli("--cases", "8", "--workers", "1", "--out", str(out))
    _wait_rows(out, 2, proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(10)
    complete = out.read_bytes()
    complete = complete[:complete.rfind(b"\n") + 1]  # the kill may itself have torn the last line
    first = [json.loads(x)["case"] for x in complete.decode().splitlines()[1:]]
    with open(out, "ab") as fh:
        fh.write(b'{"case": 99, "tor')  # as if killed inside a write
    assert 2 <= len(first) < 8
    st.control_study(8, out=out, executor="local", workers=2, chunk_size=2, resume=True, **SHORT)
    cases = _raw_cases(out)
    assert cases[:len(first)] == first and sorted(cases) == list(range(8))
    assert _strip(_rows(out)) == reference


def test_ctrl_c_leaves_a_valid_file(tmp_path):
    out = tmp_path / "c.jsonl"
    proc = _cli("--cases", "40", "--workers", "2", "--chunk-size", "1", "--out", str(out))
    _wait_rows(out, 1, proc)
    os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C reaches the whole process group
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert out.read_bytes().endswith(b"\n")
    cases = _raw_cases(out)
    assert len(cases) == len(set(cases)) < 40
    # one line: how many cases were saved where, and how to continue
    assert err.strip().splitlines() == [f"aerobat study: interrupted; {len(cases)} of 40 cases saved in {out}; "
                                        "run the same command with --resume to continue"]


@pytest.mark.parametrize(("args", "needle"), [
    (["--executor", "dask"], "--executor"),
    (["--executor", "ray", "--ray-address", "nohost"], "--ray-address 'nohost'"),
    (["--ray-address", "auto"], "--executor ray"),
    (["--controller", "no_such_module_xyz:f"], "no_such_module_xyz"),
    (["--controller", "attitude_typo"], "attitude_typo"),
    (["--out", "x.json"], ".jsonl"),
])
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, needle):
    from aerobat_mj.cli import main

    try:
        code = main(["study", "control", "--out", str(tmp_path / "e.jsonl"), *args])
    except SystemExit as exc:  # argparse's own refusals
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and needle in err
    assert not (tmp_path / "e.jsonl").exists()


def test_plot_and_summary(tmp_path, reference):
    rows = reference
    s = st.summarise(rows)
    assert s["perturbed_cases"] == 7 and s["failures"] == [r["case"] for r in rows if not r["success"]]
    for tab in s["failures_by_bin"].values():  # every perturbed case lands in exactly one bin
        assert sum(b["cases"] for b in tab) == 7
        assert sum(b["failures"] for b in tab) == sum(not r["success"] for r in rows[1:])
    text = st.format_summary(s)
    assert "95 % Wilson interval" in text
    png = st.plot_study(rows, tmp_path / "s.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["s.png"]  # no temporary left behind
    # the figure's content: one panel per perturbation feature that varies, each the cases' own numbers
    dist = SHORT["distribution"]
    fig = st.study_figure(rows, dist)
    names = [n for n, (lo, hi) in dist.ranges().items() if hi > lo]
    used = [ax for ax in fig.axes if ax.axison]
    assert [ax.get_xlabel() for ax in used] == names and len(names) == 9  # 5 masses, 3 wind components, phase
    pert = rows[1:]
    tilts = [r["max_tilt_after_deg"] for r in pert if r["max_tilt_after_deg"] is not None]
    top = max([30.0] + tilts) * 1.1
    for ax, name in zip(used, names, strict=True):
        assert ax.get_ylabel() == "max tilt after flip, deg"
        ok, bad = ax.collections
        for coll, want in ((ok, True), (bad, False)):
            sel = [r for r in pert if r["success"] == want]
            xy = np.array([[st.features(r)[name], top if r["max_tilt_after_deg"] is None else r["max_tilt_after_deg"]]
                           for r in sel]).reshape(-1, 2)
            assert np.array_equal(np.asarray(coll.get_offsets()), xy), (name, want)
        assert [ln.get_ydata()[0] for ln in ax.get_lines()] == [15.0]  # the criterion's hold tilt
    assert "outcome against each perturbation" in fig._suptitle.get_text()


@pytest.mark.parametrize(("args", "needle"), [
    (["--evaluator", "ray", "--ray-address", "nohost"], "--ray-address 'nohost'"),
    (["--ray-address", "auto"], "--evaluator ray"),
    (["--batch-constraint", "pd"], "--evaluator batch"),
])
def test_optimize_ray_evaluator_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, needle):
    from aerobat_mj.cli import main

    out = tmp_path / "o.json"
    code = main(["optimize", "gait", "--duration", "0.02", "--max-iter", "1", "--out", str(out), *args])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and needle in err
    assert list(tmp_path.iterdir()) == []

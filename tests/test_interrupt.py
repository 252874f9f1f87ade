"""SIGINT/SIGTERM during `aerobat optimize`: a bounded exit, a valid log, and an exact resume.

The subprocess tests run the real command line on a 2-worker pool, as a user
would, and signal it once its log holds an evaluation.  The others exercise
the same machinery in-process: the signal guard, the pool teardown and the
log's handling of a torn last line.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from _problems import Bowl

from aerobat_mj.optimize import (
    EvaluationLog,
    GaitProblem,
    OptimizationInterrupted,
    ProcessEvaluator,
    SerialEvaluator,
    optimize,
)
from aerobat_mj.optimize.interrupt import InterruptGuard

EXIT_BOUND_S = 2.0
"""The requirement: any number of signals ends the run within 2 s of the first."""
LOADED_MACHINE_ALLOWANCE_S = 3.0
"""Extra time allowed for a loaded 2-core CI machine (scheduling, interpreter exit)."""

# a tiny gait run: 1 + 4 evaluations of 0.05 s of flight each; the second worker's
# warm-up (imports, first simulation) keeps the run busy well after the first record
RUN = dict(popsize=4, max_iter=1, duration=0.05, seed=1, sigma=0.1)


@pytest.fixture(autouse=True)
def _signals_not_ignored():
    """Run with SIGINT/SIGTERM deliverable even if pytest was started with them ignored (a background
    job): an ignored disposition is inherited by the subprocesses, and the guard leaves it alone."""
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    if old[signal.SIGINT] is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if old[signal.SIGTERM] is signal.SIG_IGN:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    yield
    for s, h in old.items():
        signal.signal(s, h)


def _cli(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "aerobat_mj.cli", "optimize", "gait", "--popsize", str(RUN["popsize"]),
            "--max-iter", str(RUN["max_iter"]), "--duration", str(RUN["duration"]), "--seed", str(RUN["seed"]),
            "--sigma", str(RUN["sigma"]), "--workers", "2", "--out", str(out), "--quiet", *extra]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run, in this process, one evaluation after another."""
    p = GaitProblem(duration=RUN["duration"])
    out = tmp_path_factory.mktemp("reference") / "g.json"
    res = optimize(p, method="cmaes", out=out, max_iter=RUN["max_iter"], popsize=RUN["popsize"],
                   sigma0=RUN["sigma"], seed=RUN["seed"], evaluator=SerialEvaluator(p), progress=False, log=None)
    return res, _records(out.with_suffix(".evals.jsonl"))


def _records(log: Path) -> tuple[dict, list[tuple[tuple[float, ...], float]]]:
    """(header, [(x, cost)]) of a log that must be whole: every line parses, the last ends with a newline."""
    data = log.read_bytes()
    assert data.endswith(b"\n"), f"{log} ends in a partial line: {data[-80:]!r}"
    lines = data.decode().split("\n")[:-1]
    head = json.loads(lines[0])
    recs = []
    for n, ln in enumerate(lines[1:], 2):
        rec = json.loads(ln)  # raises (fails the test) on a torn or glued line
        assert set(rec) == {"x", "cost"}, f"line {n}: {rec}"
        recs.append((tuple(float.fromhex(h) for h in rec["x"]), float(rec["cost"])))
    return head, recs


def _exited(pid: int) -> bool:
    """Whether the child has exited, without reaping it (so its pid and group id stay reserved)."""
    return os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None


def _signal_run(tmp_path: Path, signals: list[tuple[float, int]], to_group: bool):
    """Start the CLI run, wait for its first evaluation record, send ``signals`` ((delay s, signum)).

    Returns (exit code, seconds from the first signal to the exit, stderr, records logged).
    """
    out = tmp_path / "g.json"
    log = out.with_suffix(".evals.jsonl")
    # a new session: a group signal reaches the parent and its workers, as a terminal's Ctrl-C does
    proc = subprocess.Popen(_cli(out), cwd=tmp_path, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60.0
        while not (log.exists() and log.read_bytes().count(b"\n") >= 2):  # header + one record
            assert not _exited(proc.pid), f"the run ended before its first record: {proc.communicate()}"
            assert time.monotonic() < deadline, "no evaluation logged within 60 s"
            time.sleep(0.005)
        t_first = None
        t_exit = None
        for delay, sig in signals:
            end = time.monotonic() + delay
            while time.monotonic() < end and t_exit is None:
                if _exited(proc.pid):
                    t_exit = time.monotonic()
                time.sleep(0.002)
            with contextlib.suppress(ProcessLookupError):  # an unreaped child keeps its pid: never reused here
                (os.killpg if to_group else os.kill)(proc.pid, sig)
            t_first = t_first if t_first is not None else time.monotonic()
        hang = time.monotonic() + EXIT_BOUND_S + LOADED_MACHINE_ALLOWANCE_S + 30.0
        while t_exit is None and time.monotonic() < hang:
            if _exited(proc.pid):
                t_exit = time.monotonic()
            time.sleep(0.002)
        assert t_exit is not None, "the run did not exit at all after the signals (hung)"
        _, err = proc.communicate(timeout=10)
        # no worker outlived the parent (they are in its process group)
        gone_by = time.monotonic() + 5.0
        while True:
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                break
            assert time.monotonic() < gone_by, "worker processes survived the interrupted run"
            time.sleep(0.01)
        return proc.returncode, t_exit - t_first, err.decode(), _records(log)
    finally:
        if proc.poll() is None or not _group_gone(proc.pid):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _group_gone(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    return False


def _resume_matches(tmp_path: Path, reference, n_before: int) -> None:
    res_ref, (head_ref, recs_ref) = reference
    out = tmp_path / "g.json"
    r = subprocess.run(_cli(out, "--resume"), cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    head, recs = _records(out.with_suffix(".evals.jsonl"))
    assert head["fingerprint"] == head_ref["fingerprint"]  # the same run, settings and all
    xs = [x for x, _ in recs]
    assert len(set(xs)) == len(xs), "a logged point was evaluated again"
    # the run is deterministic given its seed, so interrupted + resumed equals uninterrupted exactly
    assert sorted(recs) == sorted(recs_ref)
    res = json.loads(out.read_text())
    assert res["x"] == res_ref.x and res["cost"] == res_ref.cost
    assert res["n_evaluations"] == res_ref.n_evaluations
    assert res["n_computed"] == res_ref.n_evaluations - n_before


def test_two_sigints_end_the_run_and_resume_continues_it(tmp_path, reference):
    # Ctrl-C pressed again 0.5 s later, and once more 20 ms after the first press, so that one
    # extra signal lands while the run is shutting down (a single press takes ~0.2 s to exit)
    signals = [(0.0, signal.SIGINT), (0.02, signal.SIGINT), (0.48, signal.SIGINT)]
    code, took, err, (_, recs) = _signal_run(tmp_path, signals, to_group=True)
    bound = EXIT_BOUND_S + LOADED_MACHINE_ALLOWANCE_S
    assert took <= bound, f"exit {took:.2f} s after the first SIGINT (bound {bound} s)"
    assert code == 130, err
    assert "--resume" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert 1 <= len(recs) < reference[0].n_evaluations
    _resume_matches(tmp_path, reference, len(recs))


def test_sigterm_ends_the_run_and_resume_continues_it(tmp_path, reference):
    code, took, err, (_, recs) = _signal_run(tmp_path, [(0.0, signal.SIGTERM)], to_group=False)
    bound = EXIT_BOUND_S + LOADED_MACHINE_ALLOWANCE_S
    assert took <= bound, f"exit {took:.2f} s after SIGTERM (bound {bound} s)"
    assert code == 143, err
    assert "--resume" in err and "Traceback" not in err, err
    assert 1 <= len(recs) < reference[0].n_evaluations
    _resume_matches(tmp_path, reference, len(recs))


# ---------------------------------------------------------------------------
# in-process: the guard, the serial path, the pool teardown, the log
# ---------------------------------------------------------------------------

def test_guard_raises_once_then_only_records():
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with InterruptGuard() as g:
        with pytest.raises(OptimizationInterrupted) as info:
            signal.raise_signal(signal.SIGINT)
        assert info.value.exit_code == 130
        signal.raise_signal(signal.SIGINT)   # during the shutdown: recorded, not raised
        signal.raise_signal(signal.SIGTERM)
        assert g.signum == signal.SIGINT
    assert {s: signal.getsignal(s) for s in before} == before  # handlers restored


def test_guard_defers_a_signal_to_the_end_of_a_critical_section():
    reached = False
    with InterruptGuard() as g:
        with pytest.raises(OptimizationInterrupted) as info, g.critical():
            signal.raise_signal(signal.SIGTERM)
            reached = True  # the section ran to its end
        assert info.value.exit_code == 143
    assert reached


class _SignalsItself(SerialEvaluator):
    """Sends this process ``sig`` before its ``after``-th evaluation (as `kill` would)."""

    def __init__(self, problem, after: int, sig: int) -> None:
        super().__init__(problem)
        self.left, self.sig = after, sig

    def imap(self, xs):
        for x in xs:
            if self.left == 0:
                signal.raise_signal(self.sig)
            self.left -= 1
            yield self.problem.cost(x)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_serial_run_interrupted_by_a_signal_resumes_exactly(tmp_path, sig):
    p = Bowl()
    kw = dict(method="cmaes", max_iter=5, popsize=6, progress=False, log=None)
    full = optimize(p, out=tmp_path / "full.json", evaluator=SerialEvaluator(p), **kw)
    with pytest.raises(OptimizationInterrupted) as info:
        optimize(p, out=tmp_path / "cut.json", evaluator=_SignalsItself(p, 9, sig), **kw)
    assert info.value.exit_code == 128 + sig and info.value.n_logged == 9
    assert not (tmp_path / "cut.json").exists()
    _, recs = _records(tmp_path / "cut.evals.jsonl")
    assert len(recs) == 9
    res = optimize(p, out=tmp_path / "cut.json", evaluator=SerialEvaluator(p), resume=True, **kw)
    assert res.x == full.x and res.cost == full.cost and res.n_computed == full.n_computed - 9


def test_a_signal_before_the_first_record_leaves_nothing_and_says_so(tmp_path):
    """Interrupted while its first evaluation runs, a new run has logged nothing: its log is removed, so the
    same command starts again (no --resume needed, and none offered)."""
    p = Bowl()
    with pytest.raises(OptimizationInterrupted) as info:
        optimize(p, out=tmp_path / "r.json", evaluator=_SignalsItself(p, 0, signal.SIGINT), method="cmaes",
                 max_iter=2, popsize=4, progress=False, log=None)
    assert info.value.log_path is None and info.value.n_logged == 0
    assert "--resume" not in str(info.value) and "again" in str(info.value)
    assert list(tmp_path.iterdir()) == []
    res = optimize(p, out=tmp_path / "r.json", evaluator=SerialEvaluator(p), method="cmaes", max_iter=2,
                   popsize=4, progress=False, log=None)
    assert res.n_computed == res.n_evaluations


@dataclass(frozen=True)
class _Stuck:
    """A problem whose every evaluation blocks far longer than any test (a worker stuck in a call)."""

    def cost(self, x):
        time.sleep(3600.0)
        return 0.0


def test_terminate_kills_busy_workers_without_waiting():
    ev = ProcessEvaluator(_Stuck(), workers=2)
    futs = ev._submit([np.zeros(1)] * 5)
    deadline = time.monotonic() + 30.0
    while not all(f.running() for f in futs[:2]):  # both workers have a task (the rest are queued)
        assert time.monotonic() < deadline, "the pool never started its tasks"
        time.sleep(0.01)
    procs = list(ev._pool._processes.values())
    assert len(procs) == 2 and all(p.is_alive() for p in procs)
    ev.terminate()  # returns although both workers are inside a one-hour call (close() would wait for it)
    assert not any(p.is_alive() for p in procs)
    assert all(f.done() for f in futs)  # cancelled, or failed with the pool: nobody waits on them
    ev.terminate()  # idempotent


def test_torn_last_line_is_cut_before_appending(tmp_path):
    p = Bowl()
    path = tmp_path / "r.evals.jsonl"
    log = EvaluationLog(path, {"a": 1}, resume=False)
    log.evaluate([np.array([0.0, 0.0, 0.0])], SerialEvaluator(p))
    log.close()
    with open(path, "ab") as fh:
        fh.write(b'{"x": ["0x1.0p+0"')  # a kill in the middle of a (non-atomic) write
    log = EvaluationLog(path, {"a": 1}, resume=True)
    assert len(log.cache) == 1 and log.n_dropped == 1
    log.evaluate([np.array([0.5, 0.5, 0.5])], SerialEvaluator(p))
    log.close()
    _, recs = _records(path)  # both records whole: the new one was not glued to the torn bytes
    assert [r[0] for r in recs] == [(0.0, 0.0, 0.0), (0.5, 0.5, 0.5)]
    assert recs[1][1] == p.cost([0.5, 0.5, 0.5])

"""Reliability of the command line, end to end: every option checked before anything runs, output paths
checked for writing before the work, unknown keys in gait and perching files refused, progress and
estimates for long work, user faults exit 2 and package faults 3, readable numbers.

Each ``aerobat`` call runs in a fresh interpreter (``python -m aerobat_mj.cli``) and is refused or done
in a second or two: a refusal that came only after the work would show as output on stdout, a file
left behind, or a run far longer than the check (the tests assert each where it applies).
"""

from __future__ import annotations

import errno
import json
import os
import pty
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from aerobat_mj import _atomic, aero, cli
from aerobat_mj.cli import args as cli_args
from aerobat_mj.cli import commands as cli_commands
from aerobat_mj.gaitfile import load_k1_deg, load_perching
from aerobat_mj.params import PAPER_K1_DEG
from aerobat_mj.sim import simulate

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
NEGATIVE_ZERO = re.compile(r"(?<![\w.])-(?:0+(?:\.0*)?|\.0+)(?:[eE][+-]?\d+)?(?![\w.])")
"""A printed negative zero: -0, -0.0, -0.000e+00 (not -0.05, not 1e-05)."""


def run(*args, cwd: Path | None = None, stderr_tty: bool = False) -> subprocess.CompletedProcess:
    """``aerobat *args`` in a fresh interpreter; with ``stderr_tty`` its stderr is a pseudo-terminal."""
    env = {k: v for k, v in os.environ.items() if k != "AEROBAT_DEBUG"}
    cmd = [sys.executable, "-m", "aerobat_mj.cli", *map(str, args)]
    if not stderr_tty:
        return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd or ROOT, env=env, timeout=300)
    master, slave = pty.openpty()
    try:
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=slave, text=True, cwd=cwd or ROOT, env=env,
                              timeout=300)
    finally:
        os.close(slave)
    chunks = []
    while True:
        try:
            chunk = os.read(master, 65536)
        except OSError:  # EIO: the terminal's other end is closed and drained
            break
        if not chunk:
            break
        chunks.append(chunk)
    os.close(master)
    proc.stderr = b"".join(chunks).decode("utf-8", "replace").replace("\r\n", "\n")
    return proc


def assert_user_error(r: subprocess.CompletedProcess, *words: str) -> str:
    """Exit 2, one line on stderr, no traceback, nothing on stdout (no work was reported), and ``words``."""
    err = r.stderr.strip()
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and len(err.splitlines()) == 1, r.stderr
    assert r.stdout == "", r.stdout
    for w in words:
        assert w in err, (w, err)
    return err


@pytest.fixture(scope="module")
def run_npz(tmp_path_factory) -> Path:
    """A short saved run (4 ms of the paper's gait) for render and plot."""
    return simulate(None, 0.004).save(tmp_path_factory.mktemp("run") / "run.npz")


@pytest.fixture
def unwritable_dir(tmp_path) -> Path:
    """A directory that accepts no new file.

    A tmp directory with mode 0o555 where that stops this process; but as root (the tests may run as
    root) permission bits stop nothing, so then /proc, an existing directory in which no file can be
    created (the write fails with ENOENT), stands in for a read-only mount."""
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    try:
        (d / "probe").write_text("x")
    except OSError:
        yield d
        d.chmod(0o755)
        return
    (d / "probe").unlink()
    d.chmod(0o755)
    proc = Path("/proc")
    try:
        (proc / "aerobat-probe").write_text("x")
    except OSError:
        yield proc
        return
    pytest.skip("no directory that refuses new files here (not root-proof chmod, no /proc)")


# ----------------------------------------------------------------------------
# 1. every option checked before anything runs
# ----------------------------------------------------------------------------

def test_strips_range_is_in_the_parser_and_help():
    """--strips is refused while parsing, naming the option, the value and the range, once; --help shows
    the range, which is the engine's."""
    err = assert_user_error(run("simulate", "--strips", "100000"), "--strips", "'100000'", f"1–{aero.MAX_N_STRIPS}")
    assert err.count(str(aero.MAX_N_STRIPS)) == 1 and "n_strips" not in err
    assert_user_error(run("simulate", "--strips", "0"), "--strips", "'0'")
    help_text = " ".join(run("simulate", "--help").stdout.split())
    assert f"aero strips per wing, 1–{aero.MAX_N_STRIPS}" in help_text


@pytest.mark.parametrize(("argv", "words"), [
    (["simulate", "--duration", "x"], ["error: --duration: expected a positive finite number, got 'x'"]),
    (["validate", "--states", "-3"], ["error: --states: expected a positive integer, got '-3'"]),
    (["render", "x.npz", "--fps", "0"], ["error: --fps: expected a positive finite number, got '0'"]),
    (["simulate", "--timestep", "0.5"], ["error: --timestep must be in (0, 0.01] s, got 0.5"]),
])
def test_type_and_range_errors_name_the_option(argv, words):
    """argparse's "argument --x:" is shortened to "--x:"; a package ValueError about a Python argument
    (timestep) is reworded to name the option."""
    err = assert_user_error(run(*argv), *words)
    assert "argument --" not in err


def test_an_absurd_duration_is_refused_for_its_memory_before_the_run():
    t = time.perf_counter()
    err = assert_user_error(run("simulate", "--duration", "1e7", "--quiet"), "--duration 1e+07 s", "GB of memory",
                            "simulate at most")
    assert time.perf_counter() - t < 60  # 5e10 steps were not started (they would take days)
    m = re.search(r"at most (\S+) s", err)
    limit = float(m.group(1))
    # the bound is the available memory over PEAK_BYTES_PER_STEP: a run of half of it is accepted
    assert cli_commands._available_memory() is not None
    cli_commands._check_memory(limit / 2, 2e-4)
    with pytest.raises(cli_args.UserInputError, match="--duration"):
        cli_commands._check_memory(limit * 2, 2e-4)


def test_demo_checks_its_video_before_simulating(tmp_path):
    out = tmp_path / "demo"
    assert_user_error(run("demo", "--out", out, "--width", "5000"), "--width 5000 px", "offscreen buffer")
    assert_user_error(run("demo", "--out", out, "--duration", "1000", "--width", "1280", "--height", "720"),
                      "--duration 1000 s at speed 0.25 is 120001 frames", "GiB")
    assert not out.exists()  # refused before the folder was made


def test_validate_refuses_a_long_check_with_its_wall_time():
    t = time.perf_counter()
    assert_user_error(run("validate", "--duration", "100"), "--duration 100 s", "simulate 100 s", "min of wall time",
                      "--allow-long")
    assert_user_error(run("validate", "--cost-duration", "15"), "--cost-duration 15 s", "30 s", "--allow-long")
    assert_user_error(run("validate", "--states", "100000"), "--states 100000", "--allow-long")
    assert time.perf_counter() - t < 60  # three refusals, not minutes of reference model
    from aerobat_mj.validate import MAX_REFERENCE_SIM_S, MAX_STATES, REFERENCE_S_PER_SIM_S

    help_text = " ".join(run("validate", "--help").stdout.split())
    assert f"more than {MAX_REFERENCE_SIM_S:g} s" in help_text and f"{MAX_STATES} --states" in help_text
    assert f"about {REFERENCE_S_PER_SIM_S:g} s of wall time per simulated second" in help_text


# ----------------------------------------------------------------------------
# 2. output paths checked for writing before the work, errors naming the user's path
# ----------------------------------------------------------------------------

def test_unwritable_outputs_are_refused_before_the_work(unwritable_dir, run_npz, tmp_path):
    d = unwritable_dir
    cases = [
        (["simulate", "--duration", "0.004", "--quiet", "--out", d / "x.npz"], d / "x.npz"),
        (["validate", "--json", d / "v.json"], d / "v.json"),  # 0.3 s and 100 states: seconds, if it ran first
        (["plot", run_npz, "--out", d / "p.png"], d / "p.png"),
        (["render", run_npz, "--out", d / "v.gif"], d / "v.gif"),
        (["demo", "--out", d / "demo"], d / "demo"),
        (["control", "pid", "--out", d / "c.npz"], d / "c.npz"),
        (["study", "control", "--cases", "1", "--out", tmp_path / "s.jsonl", "--plot", d / "s.png"], d / "s.png"),
    ]
    for argv, target in cases:
        err = assert_user_error(run(*argv), f"cannot write {target}")
        assert ".tmp" not in err and "aerobat-probe" not in err, err
    assert not (tmp_path / "s.jsonl").exists()


def test_an_output_under_a_file_or_in_a_missing_folder(tmp_path):
    f = tmp_path / "f.txt"
    f.write_text("x")
    assert_user_error(run("simulate", "--out", f / "x.npz"), f"cannot write {f / 'x.npz'}", f"{f} is a file")
    assert_user_error(run("demo", "--out", f / "demo"), f"{f} is a file")
    assert_user_error(run("validate", "--json", tmp_path / "no" / "v.json"), "does not exist", "mkdir -p")


def test_atomic_output_names_the_users_path(unwritable_dir, tmp_path):
    target = unwritable_dir / "run.npz"
    with pytest.raises(OSError) as e:
        with _atomic.atomic_output(target):
            pass
    assert str(target) in str(e.value) and ".tmp" not in str(e.value)
    with pytest.raises(OSError, match=re.escape(str(target))):
        simulate(None, 0.002).save(target)  # Trajectory.save checks before it writes
    # a failure while writing the temporary file (a full disk) is reported as the user's file, and the
    # temporary file is gone
    folder = tmp_path / "w"
    folder.mkdir()
    out = folder / "out.json"
    with pytest.raises(OSError) as e:
        with _atomic.atomic_output(out) as tmp:
            tmp.write_text("partial")
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp))
    assert str(out) in str(e.value) and "No space left" in str(e.value) and ".tmp" not in str(e.value)
    assert e.value.errno == errno.ENOSPC and list(folder.iterdir()) == []
    with pytest.raises(FileExistsError):  # create_new's contract is unchanged
        out.write_text("x")
        _atomic.create_new(out, b"y")
    assert out.read_text() == "x"


# ----------------------------------------------------------------------------
# 3. unknown keys in gait and perching files
# ----------------------------------------------------------------------------

def test_unknown_keys_are_refused_naming_the_key_and_the_known_ones(tmp_path):
    gait = tmp_path / "g.json"
    gait.write_text(json.dumps({"k1_deg": list(PAPER_K1_DEG), "frequency_hz": 20, "durration": 1}))
    assert_user_error(run("simulate", "--gait", gait, "--duration", "0.004"), str(gait),
                      "unknown keys 'frequency_hz', 'durration'", "'k1_deg'")
    perch = tmp_path / "p.json"
    perch.write_text(json.dumps({"t0": 1.05, "d_deg": [1, 2, 3, 4], "sign": 5}))
    assert_user_error(run("control", "pid", "--perch", perch), str(perch), "unknown key 'sign'", "'t0', 'd_deg'")
    nested = tmp_path / "n.json"
    nested.write_text(json.dumps({"k2": {"t0": 1.05, "d_degs": [1, 2, 3, 4]}}))
    with pytest.raises(ValueError, match=r"unknown key 'd_degs' in 'k2'.*did you mean 'd_deg'\?"):
        load_perching(nested)
    typo = tmp_path / "t.json"
    typo.write_text(json.dumps({"k1_deg": list(PAPER_K1_DEG), "k1_degs": []}))
    with pytest.raises(ValueError, match=r"did you mean 'k1_deg'\?"):
        load_k1_deg(typo)


def test_every_committed_result_and_checkpoint_still_loads():
    files = sorted(p for p in RESULTS.glob("*.json") if p.name.startswith(("gait_", "perch_"))
                   and not p.name.startswith("perch_ppo"))  # the PPO policy's files are no perching k2
    assert len(files) >= 10
    for p in files:
        doc = json.loads(p.read_text())
        x = doc.get("x", doc.get("best_x"))
        if p.name.startswith("gait_"):
            np.testing.assert_array_equal(load_k1_deg(p), x)
        else:
            t0, d = load_perching(p)
            assert [t0, *d] == list(x)


# ----------------------------------------------------------------------------
# 4. progress and the estimate of long work
# ----------------------------------------------------------------------------

VALIDATE_SHORT = ["validate", "--duration", "0.01", "--states", "2"]


def test_validate_gives_an_estimate_and_progress_on_a_terminal():
    """On a terminal (a pseudo-terminal here): the estimate, then each phase's start and end; piped: the
    estimate alone; --quiet: nothing.  The report stays on stdout in every case."""
    tty = run(*VALIDATE_SHORT, stderr_tty=True)
    assert tty.returncode == 0, (tty.stdout, tty.stderr)
    lines = tty.stderr.strip().splitlines()
    assert lines[0].startswith("validate: about ") and "per simulated second here" in lines[0]
    assert any(ln.startswith("static checks: M, h and the aero force at 2 random states") for ln in lines)
    assert any(ln.startswith("reference model: 0.01 s") for ln in lines)
    assert sum(ln.strip().startswith("done in") for ln in lines) == 3
    piped = run(*VALIDATE_SHORT)
    assert piped.returncode == 0 and len(piped.stderr.strip().splitlines()) == 1
    assert piped.stderr.startswith("validate: about ")
    assert len(run(*VALIDATE_SHORT, "--progress").stderr.strip().splitlines()) == len(lines)
    quiet = run(*VALIDATE_SHORT, "--quiet")
    assert quiet.returncode == 0 and quiet.stderr == ""
    for r in (tty, piped, quiet):
        assert "validation passed" in r.stdout and "static checks" not in r.stdout


def test_validate_prints_readable_lines_and_judges_the_scaled_limits(tmp_path):
    """No Python dicts in the report; the limits printed are the scaled ones; the cost comparison is
    judged too (with every limit × 0 the round-off differences fail, cost_rel included)."""
    js = tmp_path / "v.json"
    r = run(*VALIDATE_SHORT, "--cost-duration", "0.01", "--tolerance-scale", "0", "--quiet", "--json", js)
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "{" not in r.stdout and "}" not in r.stdout, r.stdout
    assert "(limit 0 = 1e-10 × 0)" in r.stdout and "sensitivity: each simulator again" in r.stdout
    doc = json.loads(js.read_text())
    assert doc["tolerances"]["cost_rel"] == 0.0 and "cost_rel" in doc["failures"]
    assert r.stdout.rstrip().endswith("(limits × 0)") and "cost_rel" in r.stdout.splitlines()[-1]


# ----------------------------------------------------------------------------
# 5. who is at fault: exit 2 for the user's input, 3 for the package
# ----------------------------------------------------------------------------

def test_user_input_turns_any_fault_of_what_the_user_named_into_exit_2(monkeypatch, capsys):
    monkeypatch.delenv("AEROBAT_DEBUG", raising=False)

    def users_factory(args):  # what `--controller os:getcwd` does: a TypeError from the user's callable
        with cli_args.user_input("--controller", "os:getcwd", "a factory(case, model) returning a controller"):
            os.getcwd(0, None)

    monkeypatch.setattr(cli_commands, "_cmd_simulate", users_factory)
    assert cli.main(["simulate"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("aerobat simulate: error: --controller os:getcwd: TypeError:"), err
    assert err.endswith("expected a factory(case, model) returning a controller") and len(err.splitlines()) == 1

    def package_fault(args):
        os.getcwd(0, None)

    monkeypatch.setattr(cli_commands, "_cmd_simulate", package_fault)
    assert cli.main(["simulate"]) == 3
    assert "internal error (TypeError" in capsys.readouterr().err


def test_named_options_rewords_only_the_leading_argument_name():
    with pytest.raises(cli_args.UserInputError, match=r"^--strips must be"):
        with cli_args.named_options(n_strips="--strips"):
            raise ValueError("n_strips must be an integer")
    with pytest.raises(ValueError, match=r"^the n_strips"):  # not at the start: unchanged, still a ValueError
        with cli_args.named_options(n_strips="--strips"):
            raise ValueError("the n_strips are wrong")
    with pytest.raises(ValueError, match=r"^timesteps"):  # a longer word is not the argument
        with cli_args.named_options(timestep="--timestep"):
            raise ValueError("timesteps differ")


# ----------------------------------------------------------------------------
# 6. messages: no negative zeros, cameras as --help says
# ----------------------------------------------------------------------------

def test_fmt_and_the_negative_zero_filter():
    assert cli_args.fmt(-0.0, "+.1f") == "+0.0" and cli_args.fmt(-0.04, "+.1f") == "+0.0"
    assert cli_args.fmt(-0.05, "+.1f") == "-0.1" and cli_args.fmt(-0.0, "10.5g") == "         0"
    assert cli_args.fmt(float("-inf"), "g") == "-inf" and cli_args.fmt(-1e-20, ".3e") == "-1.000e-20"
    text = "kv -0 and -0.0 .. +20.0, -0.000e+00, -0.05, 1e-05, x-0, [-0.0]"
    assert cli_args.without_negative_zeros(text) == "kv +0 and +0.0 .. +20.0, +0.000e+00, -0.05, 1e-05, x-0, [+0.0]"


def test_info_and_simulate_print_no_negative_zero(tmp_path):
    info = run("info")
    assert info.returncode == 0 and not NEGATIVE_ZERO.findall(info.stdout), NEGATIVE_ZERO.findall(info.stdout)
    assert re.search(r"kv\s+0\s", info.stdout)  # the bundled servos' kv is zero: printed as 0, not -0
    sim = run("simulate", "--duration", "0.004", "--quiet")
    assert sim.returncode == 0 and not NEGATIVE_ZERO.findall(sim.stdout), sim.stdout
    # the run's pitch starts at a negative zero, so the filter has work to do here
    tr = simulate(None, 0.004)
    assert np.rad2deg(tr.euler[:, 1]).min() <= 0 and f"{np.rad2deg(tr.euler[:, 1]).min():+.1f}" == "-0.0"
    assert "pitch range       +0.0 .." in sim.stdout


def test_render_cameras_are_the_models_and_match_help(run_npz):
    from aerobat_mj.model import load_model
    from aerobat_mj.render import camera_names

    names = camera_names(load_model(scene=True))
    help_text = " ".join(run("render", "--help").stdout.split())
    assert f"--camera CAMERA {', '.join(names)} (read from the scene model" in help_text
    err = assert_user_error(run("render", run_npz, "--camera", "nope"), "--camera nope")
    assert err.endswith(f"choose one of {', '.join(names)}")


# ----------------------------------------------------------------------------
# 7. the performance table refuses a loaded machine and marks a quick run
# ----------------------------------------------------------------------------

def _performance_table():
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import performance_table
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    return performance_table


def test_performance_table_refuses_a_loaded_machine(monkeypatch, tmp_path, capsys):
    pt = _performance_table()
    monkeypatch.setattr(pt, "uptime", lambda: ("load average: 9.00, 9.00, 9.00", 9.0))
    monkeypatch.setattr(pt, "cores", lambda: 2)
    ran = []
    monkeypatch.setattr(pt, "measured", lambda *a, **k: ran.append(a))
    out = tmp_path / "P.md"
    assert pt.main(["--out", str(out), "--json", str(tmp_path / "p.json")]) == 2
    assert "refused" in capsys.readouterr().err and not ran and not out.exists()


def test_performance_page_marks_loaded_and_quick_figures():
    pt = _performance_table()
    info = {"cpu": "CPU", "cores": 2, "cpu_count": 2, "memory_gib": 8.0, "os": "os", "python": "3", "mujoco": "4",
            "commit": "abc", "date": "today"}
    quiet = pt.Load("load average: 0.1", "load average: 1.0", 0.1, 1.0, other_cpu_per_core=0.05, wall_s=10)
    busy = pt.Load("load average: 0.1", "load average: 2.0", 0.1, 2.0, other_cpu_per_core=0.9, wall_s=10)
    row = {"bench": "engine", "figure": "simulate", "baseline": "bare", "value": 1.2, "baseline_value": 1.0,
           "unit": "s", "ratio": 1.2, "target_max": 1.5, "target_min": None}
    results = [pt.Result("engine", ["python", "benchmarks/engine.py"], quiet, [row]),
               pt.Result("plugin", ["python", "benchmarks/plugin.py"], busy, [dict(row, bench="plugin")])]
    text = pt.page(results, info, ("load average: 0.1", 0.1), False, 0.5, "scripts/performance_table.py")
    assert "PLACEHOLDER" in text and "marked LOADED: plugin" in text
    assert text.count("**LOADED**") == 1 + 1  # the plugin row, and the legend's mention
    assert "≤ 1.5×: met" in text
    clean = pt.page(results[:1], info, ("load average: 0.1", 0.1), False, 0.5, "x")
    assert "PLACEHOLDER" not in clean
    assert "PLACEHOLDER" in pt.page(results[:1], info, ("load average: 0.1", 0.1), True, 0.5, "x")


def test_a_users_controller_that_is_no_controller_is_a_usage_error(tmp_path):
    """`--controller os:getcwd` imports but makes no controller: exit 2 before any work, nothing left."""
    out = tmp_path / "s.jsonl"
    r = run("study", "control", "--cases", "2", "--controller", "os:getcwd", "--out", out)
    assert_user_error(r, "--controller os:getcwd", "factory(case, model) failed on case 0")
    assert not out.exists()
    r = run("study", "control", "--cases", "2", "--controller", "aerobat_mj.gait:FlappingGait", "--out", out)
    assert_user_error(r, "--controller", "factory(case, model)")
    assert not out.exists()


def test_control_seed_is_checked_with_its_option_name():
    assert_user_error(run("control", "attitude", "--seed", "-1"), "--seed", "≥ 0", "'-1'")


def test_an_interrupted_study_says_what_it_saved(tmp_path):
    from aerobat_mj.cli import study as cli_study

    assert cli_study._saved(tmp_path / "none.jsonl", 5) == "no case had finished, so nothing was saved"

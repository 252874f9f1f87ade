"""The command line: the one gait/perching loader, argument checks, error mapping, and end-to-end runs.

End-to-end tests run ``python -m aerobat_mj.cli`` as a subprocess with tiny
durations.  Error model: runs are deterministic, so a CLI run and the same run
made in-process agree bit for bit; printed numbers carry the rounding of their
format (``%.6g``: relative error ≤ 5e-6).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np
import pytest

from aerobat_mj import cli
from aerobat_mj.cli import args as cli_args
from aerobat_mj.cli import commands as cli_commands
from aerobat_mj.gait import FlappingGait
from aerobat_mj.gaitfile import load_gait, load_k1_deg, load_perching
from aerobat_mj.optimize import GaitProblem, SerialEvaluator, optimize
from aerobat_mj.params import PAPER, PAPER_K1_DEG, PAPER_K2
from aerobat_mj.sim import MAX_VALIDATED_TIMESTEP, simulate
from aerobat_mj.trajectory import Trajectory

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
GAIT_RESULTS = sorted(p for p in RESULTS.glob("gait_*.json") if not p.name.endswith(".checkpoint.json"))


def run(*args: str, cwd: Path | None = None, env: dict | None = None) -> subprocess.CompletedProcess:
    """``aerobat *args`` in a fresh interpreter."""
    e = {k: v for k, v in os.environ.items() if k != "AEROBAT_DEBUG"}
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "aerobat_mj.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd or ROOT, env=e, timeout=300)


def assert_user_error(r: subprocess.CompletedProcess, *words: str) -> str:
    """Exit 2, exactly one line on stderr, no traceback, and the line names ``words``."""
    err = r.stderr.strip()
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and len(err.splitlines()) == 1, r.stderr
    for w in words:
        assert w in err, err
    return err


# ----------------------------------------------------------------------------
# the one loader
# ----------------------------------------------------------------------------

def test_project_results_load_and_agree_with_their_recorded_optimum():
    """Result, its params block and its checkpoint are three records of the same optimum."""
    assert GAIT_RESULTS, "no gait results in results/"
    for res in GAIT_RESULTS:
        data = json.loads(res.read_text())
        k1 = load_k1_deg(res)
        np.testing.assert_array_equal(k1, data["x"])
        ck = res.with_suffix(".checkpoint.json")
        if ck.exists():
            np.testing.assert_array_equal(load_k1_deg(ck), k1)
        assert np.array_equal(load_gait(res).mean, np.deg2rad(k1[:4]))
    perch = RESULTS / "perch_cmaes.json"
    x = json.loads(perch.read_text())["x"]
    for path in (perch, perch.with_suffix(".checkpoint.json")):
        t0, d = load_perching(path)
        assert t0 == x[0]
        np.testing.assert_array_equal(d, x[1:])


def test_paper_and_small_json_forms(tmp_path):
    np.testing.assert_array_equal(load_k1_deg("paper"), PAPER_K1_DEG)
    t0, d = load_perching("paper")
    assert t0 == PAPER_K2[0]
    np.testing.assert_array_equal(d, PAPER_K2[1])
    k1 = [float(i) for i in range(11)]
    for i, obj in enumerate(({"k1_deg": k1}, k1)):
        p = tmp_path / f"g{i}.json"
        p.write_text(json.dumps(obj))
        np.testing.assert_array_equal(load_k1_deg(p), k1)
    for i, obj in enumerate(({"t0": 1.05, "d_deg": [1, 2, 3, 4]}, {"k2": {"t0": 1.05, "d_deg": [1, 2, 3, 4]}},
                             {"k2": [1.05, 1, 2, 3, 4]})):
        p = tmp_path / f"k{i}.json"
        p.write_text(json.dumps(obj))
        t0, d = load_perching(p)
        assert t0 == 1.05
        np.testing.assert_array_equal(d, [1, 2, 3, 4])


GAIT_BAD = [
    ('{"k1_deg": [1, 2,\n 3 4]}', ["not JSON", "line 2, col 4"]),
    ("[1, 2]", ["JSON list of 2 items", "k1_deg"]),
    ('"paper"', ["JSON str", "k1_deg"]),
    ('{"k2": [1, 2, 3, 4, 5]}', ["no 'k1_deg'"]),
    ('{"k1_deg": [1, 2, 3]}', ["'k1_deg'", "11 numbers", "list of 3"]),
    ('{"k1_deg": [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, "x"]}', ["'k1_deg'", "non-numbers"]),
    ('{"k1_deg": [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, NaN]}', ["'k1_deg'", "finite"]),
    ('{"problem": "gait", "params": {"k1_rad": []}}', ["params.k1_deg"]),
    ('{"problem": "perch", "params": {"k2": {}}}', ["perch", "not a gait file"]),
    ("", ["not JSON", "line 1, col 1"]),
]
PERCH_BAD = [
    ('{"k2": {"t0": 1.0,\n "d_deg": [1, 2,\n   3 4]}}', ["not JSON", "line 3, col 6"]),
    ("[1, 2, 3, 4, 5]", ["JSON list", "'k2'"]),
    ('{"k2": {"t0": 1.0}}', ["'k2'", "'d_deg'"]),
    ('{"t0": 1.0}', ["'d_deg'"]),
    ('{"k2": {"t0": "soon", "d_deg": [1, 2, 3, 4]}}', ["'k2.t0'", "seconds"]),
    ('{"k2": {"t0": 1.0, "d_deg": [1, 2]}}', ["'k2.d_deg'", "4 numbers"]),
    ('{"k2": 5}', ["'k2'", "int"]),
    ('{"k1_deg": []}', ["no 'k2'"]),
    ('{"problem": "gait", "params": {}}', ["gait", "not a perching file"]),
]


@pytest.mark.parametrize(("text", "words"), GAIT_BAD)
def test_bad_gait_files_name_the_file_and_the_fault(tmp_path, text, words):
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(ValueError) as e:
        load_gait(p)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{p}: ")
    for w in words:
        assert w in msg, msg


@pytest.mark.parametrize(("text", "words"), PERCH_BAD)
def test_bad_perching_files_name_the_file_and_the_fault(tmp_path, text, words):
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(ValueError) as e:
        load_perching(p)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{p}: ")
    for w in words:
        assert w in msg, msg


def test_missing_unreadable_and_log_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="gait file not found.*'paper'"):
        load_gait(tmp_path / "nope.json")
    with pytest.raises(ValueError, match="directory"):
        load_perching(tmp_path)
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ValueError, match="not UTF-8"):
        load_gait(tmp_path / "bin.json")
    log = tmp_path / "r.evals.jsonl"
    log.write_text('{"a": 1}\n{"b": 2}\n')
    with pytest.raises(ValueError, match="evaluation log"):
        load_gait(log)


# ----------------------------------------------------------------------------
# argument types and the error mapping (in-process)
# ----------------------------------------------------------------------------

@pytest.mark.parametrize("text", ["-1", "0", "inf", "-inf", "nan", "x", ""])
def test_positive_float_refuses(text):
    with pytest.raises(argparse.ArgumentTypeError, match="positive finite"):
        cli_args.positive_float(text)


def test_wind_forms():
    p = cli.Parser(prog="t")
    cli_args.add_wind_arg(p)
    assert p.parse_args([]).wind == (-2.0, 0.0, 0.0)
    assert p.parse_args(["--wind", "-1", "0", "0.5"]).wind == (-1.0, 0.0, 0.5)
    assert p.parse_args(["--wind=-1,0,0.5"]).wind == (-1.0, 0.0, 0.5)


@pytest.mark.parametrize("argv", [["simulate", "--wind", "north"], ["simulate", "--wind", "1", "2"],
                                  ["simulate", "--wind", "1", "2", "inf"], ["control", "pid", "--wind", "1,2,3,4"]])
def test_bad_wind_is_one_line(argv, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--wind: expected three numbers 'x,y,z' in m/s" in err


def test_output_suffix_is_refused_not_appended(tmp_path):
    check = cli_args.output_file((".npz",), "a trajectory")
    assert check(str(tmp_path / "a.npz")) == tmp_path / "a.npz"
    with pytest.raises(argparse.ArgumentTypeError, match=r"\.npz.*a\.txt.*a\.npz"):
        check(str(tmp_path / "a.txt"))
    with pytest.raises(argparse.ArgumentTypeError, match="does not exist"):
        check(str(tmp_path / "no" / "a.npz"))


@pytest.mark.parametrize(("exc", "code", "words"), [
    (ValueError("bad value\nsecond line"), 2, ["error: bad value second line"]),
    (FileNotFoundError("x.json not found"), 2, ["error: x.json not found"]),
    (PermissionError(13, "Permission denied", "out.npz"), 2, ["Permission denied", "out.npz"]),
    (json.JSONDecodeError("Expecting value", "", 0), 2, ["Expecting value"]),
    (RuntimeError("no EGL"), 2, ["no EGL"]),
    (TypeError("unsupported operand"), 3, ["internal error (TypeError: unsupported operand)", "please report"]),
    (KeyError("k2"), 3, ["internal error (KeyError"]),
])
def test_main_maps_exceptions_to_one_line(monkeypatch, capsys, exc, code, words):
    def boom(args):
        raise exc

    monkeypatch.delenv("AEROBAT_DEBUG", raising=False)
    monkeypatch.setattr(cli_commands, "_cmd_simulate", boom)
    assert cli.main(["simulate"]) == code
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("aerobat simulate: "), err
    for w in words:
        assert w in err, err
    # with --debug (anywhere) the traceback follows
    assert cli.main(["simulate", "--debug"]) == code
    assert "Traceback" in capsys.readouterr().err


def test_keyboard_interrupt_is_130(monkeypatch, capsys):
    def stop(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli_commands, "_cmd_simulate", stop)
    assert cli.main(["simulate"]) == 130
    assert capsys.readouterr().err.strip() == "aerobat simulate: interrupted"


# ----------------------------------------------------------------------------
# the package: entry points and start-up
# ----------------------------------------------------------------------------

ENGINE_SIDE = ("mujoco", "matplotlib", "mediapy", "scipy", "cma", "aerobat_mj.native", "aerobat_mj.model",
               "aerobat_mj.sim", "aerobat_mj.batch", "aerobat_mj.control", "aerobat_mj.optimize.problems",
               "aerobat_mj.optimize.evaluators", "aerobat_mj.optimize.driver", "aerobat_mj.studies",
               "aerobat_mj.validate", "aerobat_mj.render", "aerobat_mj.plots")
"""What the CLI's import rule (aerobat_mj.cli docstring) keeps out of start-up (the optimiser registry,
aerobat_mj.optimize.optimisers, is read at start-up: it loads only numpy)."""


def test_start_up_and_parsing_load_no_engine_study_or_output():
    """Building the parser and parsing every subcommand's arguments loads none of ENGINE_SIDE
    (a fresh interpreter: the test process has them all loaded)."""
    argvs = [["info"], ["simulate", "--duration", "0.1"], ["demo"], ["render", "x.npz"], ["plot", "x.npz"],
             ["validate"], ["optimize", "gait"], ["control", "attitude"]]
    code = ("import sys\n"
            "from aerobat_mj.cli import build_parser\n"
            f"for argv in {argvs!r}:\n"
            "    build_parser().parse_args(argv)\n"
            f"print([m for m in {ENGINE_SIDE!r} if m in sys.modules])\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


def test_console_script_is_cli_main():
    """pyproject's `aerobat` entry point resolves to aerobat_mj.cli.main (the installed metadata)."""
    (ep,) = entry_points(group="console_scripts", name="aerobat")
    assert ep.value == "aerobat_mj.cli:main"
    assert ep.load() is cli.main


# ----------------------------------------------------------------------------
# end to end, as subprocesses
# ----------------------------------------------------------------------------

def test_e2e_info_is_a_model_card():
    r = run("info")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    for name in ("torso", "arm_left", "wing_left", "arm_right", "wing_right", "plunge_left", "feathering_right",
                 "angular_momentum", "torso_gyro", "paper_gait", "IMPLICITFAST"):
        assert name in out, name
    # the MJCF's masses against Table I (params): printed with 3 decimals in g
    total = float(re.search(r"mass\s+([\d.]+) g total", out).group(1))
    assert abs(total - PAPER.total_mass * 1e3) <= 5e-4
    torso = float(re.search(r"^\s+torso\s+([\d.]+)", out, re.M).group(1))
    assert abs(torso - PAPER.m_body * 1e3) <= 5e-4
    assert len(re.findall(r"^\s+\S+\s+hinge", out, re.M)) == 8
    assert len(re.findall(r"^\s+\S+\s+kp ", out, re.M)) == 8
    assert re.search(r"^native plugins: \S", out, re.M)


def test_e2e_simulate_an_optimisation_result(tmp_path):
    """`--gait results/gait_cmaes_exact.json` runs the recorded optimum, bit for bit as in-process."""
    res = RESULTS / "gait_cmaes_exact.json"
    out = tmp_path / "run.npz"
    r = run("simulate", "--gait", res, "--duration", "0.01", "--quiet", "--out", out)
    assert r.returncode == 0, r.stderr
    cli_traj = Trajectory.load(out)
    direct = simulate(FlappingGait.from_k1(json.loads(res.read_text())["x"]), 0.01)
    np.testing.assert_array_equal(cli_traj.qpos, direct.qpos)
    printed = float(re.search(r"gait cost\s+(\S+)\s+\(.*0\.2-ms", r.stdout).group(1))
    assert printed == pytest.approx(direct.gait_cost(reference_step=2e-4), rel=5e-6, abs=0)
    assert f"saved {out}" in r.stdout


def test_e2e_gait_cost_is_normalised_to_the_reference_step(tmp_path):
    """At 0.1 and 0.2 ms the printed costs estimate the same ∫ zᵀQz dt / 0.2 ms.

    Error model: each is a right-endpoint Riemann sum Σ f_i·dt / 0.2 ms of
    f = zᵀQz, whose error is at most dt·TV(f) / 0.2 ms (TV: the total variation
    of f, measured on the finer run); RK4's O(dt⁴) difference between the two
    runs' states is far below it.  An unnormalised print would differ by 2×.
    """
    printed, f = {}, {}
    for dt in (2e-4, 1e-4):
        out = tmp_path / f"r{dt:g}.npz"
        r = run("simulate", "--duration", "0.02", "--timestep", f"{dt:g}", "--quiet", "--out", out)
        assert r.returncode == 0, r.stderr
        printed[dt] = float(re.search(r"gait cost\s+(\S+)", r.stdout).group(1))
        tr = Trajectory.load(out)
        z = np.concatenate([tr.angular_momentum, tr.body_vel[:, 2:3]], axis=1)
        f[dt] = (z * z * [5.0, 5.0, 5.0, 1e-5]).sum(axis=1)
    tv = np.abs(np.diff(f[1e-4])).sum()
    bound = (2e-4 + 1e-4) * tv / 2e-4 + 5e-6 * (printed[2e-4] + printed[1e-4])  # + the %.6g rounding
    assert abs(printed[1e-4] - printed[2e-4]) <= bound
    assert abs(2 * printed[1e-4] - printed[2e-4]) > bound  # the test can tell a missing normalisation


@pytest.mark.parametrize(("argv", "words"), [
    (["simulate", "--duration", "-1"], ["--duration", "'-1'"]),
    (["simulate", "--duration", "inf"], ["--duration", "'inf'"]),
    (["demo", "--duration", "-1"], ["--duration"]),
    (["demo", "--duration", "nan"], ["--duration"]),
    (["simulate", "--wind", "north"], ["--wind: expected three numbers 'x,y,z' in m/s", "'north'"]),
    (["simulate", "--out", "{tmp}/a.txt"], ["--out", ".npz", "a.txt"]),
    (["simulate", "--gait", "{tmp}/missing.json"], ["gait file not found", "missing.json"]),
    (["simulate", "--gait", "results/perch_cmaes.json"], ["perch_cmaes.json", "not a gait file"]),
    (["control", "pid", "--out", "{tmp}/a.txt"], ["--out", ".npz"]),
    (["validate", "--json", "{tmp}/v.txt"], ["--json", ".json"]),
    (["render", "{tmp}/missing.npz"], ["trajectory file not found"]),
])
def test_e2e_user_errors_exit_2_with_one_line(tmp_path, argv, words):
    r = run(*(a.replace("{tmp}", str(tmp_path)) for a in argv))
    assert_user_error(r, *words)
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_e2e_bad_input_files(tmp_path):
    malformed = tmp_path / "malformed.json"
    malformed.write_text('{"k2": {"t0": 1.0,\n "d_deg": [1, 2,\n   3 4]}}')
    assert_user_error(run("control", "pid", "--perch", malformed), str(malformed), "not JSON (line 3, col 6")
    lst = tmp_path / "list.json"
    lst.write_text("[1, 2]")
    assert_user_error(run("control", "pid", "--perch", lst), str(lst), "JSON list")
    nok2 = tmp_path / "nok2.json"
    nok2.write_text('{"k2": {"t0": 1.0}}')
    assert_user_error(run("control", "pid", "--perch", nok2), str(nok2), "'d_deg'")
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(b"PK\x03\x04 truncated")
    assert_user_error(run("render", trunc, "--out", tmp_path / "v.gif"), str(trunc), "not an aerobat trajectory")
    npy = tmp_path / "renamed.npz"
    with open(npy, "wb") as fh:
        np.save(fh, np.zeros(3))
    assert_user_error(run("plot", npy, "--out", tmp_path / "p.png"), str(npy))
    assert not (tmp_path / "v.gif").exists() and not (tmp_path / "p.png").exists()


def test_e2e_demo(tmp_path):
    out = tmp_path / "demo"
    r = run("demo", "--duration", "0.01", "--out", out, "--quiet", "--width", "64", "--height", "48")
    if r.returncode == 2 and re.search(r"EGL|OpenGL|render", r.stderr):
        pytest.skip(f"no offscreen rendering here: {r.stderr.strip()}")
    assert r.returncode == 0, r.stderr
    tr = Trajectory.load(out / "demo.npz")
    assert len(tr) == 51 and tr.time[-1] == pytest.approx(0.01, rel=0, abs=1e-12)  # 50 steps of 0.2 ms
    assert (out / "demo.mp4").stat().st_size > 0


def test_e2e_control_with_a_small_perching_file(tmp_path):
    """A perching JSON with an early t0 flows through to the judged trajectory; no 'nan' is printed."""
    k2 = tmp_path / "k2.json"
    k2.write_text(json.dumps({"t0": 0.02, "d_deg": [-55.7, 0.0, 0.0, -16.6]}))
    out = tmp_path / "c.npz"
    r = run("control", "pid", "--perch", k2, "--duration", "0.06", "--out", out)
    assert r.returncode == 0, r.stderr
    assert "roll relative to t0 = 0.0200 s" in r.stdout and "success: False" in r.stdout
    assert "nan" not in r.stdout
    tr = Trajectory.load(out)
    assert tr.meta["roll_target"]["t0"] == 0.02
    assert tr.time[-1] == pytest.approx(0.06, abs=1e-9)
    assert_user_error(run("control", "pid", "--perch", k2, "--duration", "0.01"), "--duration", "t0 = 0.0200")


def test_e2e_validate_exits_1_when_a_limit_is_exceeded(tmp_path):
    """With every limit scaled to 0, the two simulators' round-off differences (not bitwise equal: the
    reference computes M, h and the aero force by other formulas) must fail, exit 1."""
    js = tmp_path / "v.json"
    r = run("validate", "--duration", "0.01", "--states", "2", "--quiet", "--tolerance-scale", "0", "--json", js)
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "validation FAILED" in r.stdout
    doc = json.loads(js.read_text())
    assert doc["failures"] and doc["tolerance_scale"] == 0
    for k, limit in doc["tolerances"].items():
        assert limit == 0.0
        assert (k in doc["failures"]) == (not doc[k] <= limit)


def test_e2e_optimize_resume_equals_an_uninterrupted_run(tmp_path):
    """Stop after 1 CMA-ES generation, resume to 2: the same optimum as an uninterrupted 2-generation
    run made in-process (serial evaluator), with none of the first generation's simulations redone."""
    common = ["optimize", "gait", "--duration", "0.004", "--popsize", "3", "--workers", "1", "--quiet"]
    part = tmp_path / "part.json"
    r1 = run(*common, "--max-iter", "1", "--out", part)
    assert r1.returncode == 0, r1.stderr
    first = json.loads(part.read_text())
    r2 = run(*common, "--max-iter", "2", "--out", part, "--resume")
    assert r2.returncode == 0, r2.stderr
    resumed = json.loads(part.read_text())
    problem = GaitProblem(duration=0.004)
    fresh = optimize(problem, method="cmaes", out=tmp_path / "full.json", max_iter=2, popsize=3,
                     evaluator=SerialEvaluator(problem), progress=False, log=None)
    assert resumed["x"] == fresh.x and resumed["cost"] == fresh.cost
    assert resumed["n_evaluations"] == fresh.n_evaluations
    assert resumed["n_computed"] == fresh.n_computed - first["n_computed"]
    np.testing.assert_array_equal(load_k1_deg(part), fresh.x)  # the result feeds straight back in


def test_e2e_unvalidated_timestep_needs_the_flag(tmp_path):
    """A step beyond sim.MAX_VALIDATED_TIMESTEP is refused on one line naming the opt-in flag; with the
    flag it runs, is marked unvalidated, and equals the same run made in-process bit for bit (deterministic)."""
    limit = MAX_VALIDATED_TIMESTEP[("exact", "RK4")]
    ts = 2.0 * limit  # refused by the table; 3 steps of it stay far from diverging (the paper's step is 0.2 ms)
    assert ts <= 0.01  # within the hard bound of SimConfig, so only the table refuses it
    out = tmp_path / "x.npz"
    argv = ["simulate", "--duration", f"{3 * ts:g}", "--timestep", f"{ts:g}", "--out", out, "--quiet"]
    err = assert_user_error(run(*argv), "--allow-unvalidated-timestep", f"--timestep {ts:g}", f"{limit:g}")
    assert "allow_unvalidated_timestep=True" not in err  # the CLI's words, not the Python argument
    assert list(tmp_path.iterdir()) == []

    r = run(*argv, "--allow-unvalidated-timestep")
    assert r.returncode == 0, r.stderr
    warn = r.stderr.strip().splitlines()  # one warning line, not Python's warning dump
    assert len(warn) == 1 and "timestep_validated=false" in warn[0], r.stderr
    tr = Trajectory.load(out)
    assert tr.meta["timestep"] == ts and tr.meta["timestep_validated"] is False and len(tr) == 4
    with pytest.warns(UserWarning):
        ref = simulate(None, 3 * ts, timestep=ts, allow_unvalidated_timestep=True)
    np.testing.assert_array_equal(tr.qpos, ref.qpos)
    np.testing.assert_array_equal(tr.qvel, ref.qvel)

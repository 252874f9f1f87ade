"""`aerobat optimize` outputs: default folder, existing runs, --resume without a log, --gait as the start;
every option checked before anything is created (end to end, as a user runs it), the ranges in --help,
the choices read from the registries."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np
import pytest

from aerobat_mj.cli import build_parser, main
from aerobat_mj.optimize import GAIT_BOUNDS_DEG
from aerobat_mj.optimize.evaluators import BATCH_CONSTRAINTS
from aerobat_mj.optimize.optimisers import OPTIMISERS, SETTINGS, Optimiser
from aerobat_mj.params import PAPER_K1_DEG

# one CMA-ES generation of 2 members, 10 ms of flight each, on a one-process pool
TINY = ["--max-iter", "1", "--popsize", "2", "--duration", "0.01", "--workers", "1", "--quiet"]


def _run(capsys, *argv: str) -> tuple[int, str]:
    code = main(["optimize", *argv])
    return code, capsys.readouterr().err


def test_gait_starts_from_gait_and_defaults_go_under_out(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    # a start inside the bounds that is not the paper's: every entry moved 10 % towards the upper bound
    k1 = PAPER_K1_DEG + 0.1 * (GAIT_BOUNDS_DEG[1] - PAPER_K1_DEG)
    (tmp_path / "start.json").write_text(json.dumps({"k1_deg": k1.tolist()}))
    code, err = _run(capsys, "gait", "--gait", "start.json", *TINY)
    assert code == 0, err
    res = json.loads((tmp_path / "out" / "gait_cmaes.json").read_text())  # not results/
    assert not (tmp_path / "results").exists()
    assert res["x0"] == k1.tolist()
    log = (tmp_path / "out" / "gait_cmaes.evals.jsonl").read_text().splitlines()
    first = np.array([float.fromhex(h) for h in json.loads(log[1])["x"]])
    # the first evaluation is the given gait, up to the round trip through the unit cube the optimiser
    # works in: u = (x − lo)/w, then lo + u·w, four roundings of at most eps·(|lo| + |hi|) each
    lo, hi = np.abs(GAIT_BOUNDS_DEG)
    np.testing.assert_array_less(np.abs(first - k1), 4 * np.finfo(float).eps * (lo + hi))

    # the same command again: refused in one line, pointing at both ways on
    code, err = _run(capsys, "gait", "--gait", "start.json", *TINY)
    assert code == 2
    assert err.strip().endswith("exists; pass --resume to continue it, or choose a new --out"), err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err

    # --resume continues it (nothing left to compute); another start is another run
    code, err = _run(capsys, "gait", "--gait", "start.json", "--resume", *TINY)
    assert code == 0, err
    code, err = _run(capsys, "gait", "--gait", "paper", "--resume", *TINY)
    assert code == 2 and "different settings" in err


def test_resume_without_a_log_is_refused(tmp_path, capsys):
    out = tmp_path / "new.json"
    code, err = _run(capsys, "gait", "--out", str(out), "--resume", *TINY)
    assert code == 2 and "nothing to resume" in err and "without --resume" in err, err
    assert not out.exists() and not out.with_suffix(".evals.jsonl").exists()


def test_result_without_a_log_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / "done.json"
    out.write_text("{}")
    code, err = _run(capsys, "gait", "--out", str(out), *TINY)
    assert code == 2 and "choose a new --out" in err, err
    assert out.read_text() == "{}"


def test_gait_outside_the_bounds_is_named(tmp_path, capsys):
    k1 = np.array(PAPER_K1_DEG, float)
    k1[0] = GAIT_BOUNDS_DEG[0, 0] - 1.0  # mean plunge below its bound
    (tmp_path / "far.json").write_text(json.dumps({"k1_deg": k1.tolist()}))
    code, err = _run(capsys, "gait", "--gait", str(tmp_path / "far.json"), "--out", str(tmp_path / "x.json"),
                     *TINY)
    assert code == 2 and "mean_p=-121" in err and "outside the optimisation bounds" in err, err


def test_missing_gait_file_is_one_line(tmp_path, capsys):
    code, err = _run(capsys, "gait", "--gait", str(tmp_path / "nope.json"), "--out", str(tmp_path / "x.json"),
                     *TINY)
    assert code == 2 and "nope.json" in err and len(err.strip().splitlines()) == 1, err


def _aerobat(*argv: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "aerobat_mj.cli", *argv], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


BAD_OPTIONS = [
    (["--popsize", "1"], "--popsize", "'1'", "≥ 2"),
    (["--popsize", "0"], "--popsize", "'0'", "≥ 2"),
    (["--sigma", "nan"], "--sigma", "'nan'", "(0, 1]"),
    (["--sigma", "-1"], "--sigma", "'-1'", "(0, 1]"),
    (["--seed", "-5"], "--seed", "'-5'", "1 … 4294967295"),
    (["--seed", "0"], "--seed", "'0'", "1 … 4294967295"),
    (["--workers", "-2"], "--workers", "'-2'", "positive integer"),
    (["--workers", "0"], "--workers", "'0'", "positive integer"),
    (["--max-iter", "0"], "--max-iter", "'0'", "≥ 1"),
    (["--fd-step", "0"], "--fd-step", "'0'", "(0, 0.5]"),
    (["--fd-step", "0.6"], "--fd-step", "'0.6'", "(0, 0.5]"),
    (["--duration", "nan"], "--duration", "'nan'", "positive"),
    (["--method", "sgd"], "--method", "'sgd'", "cmaes"),
    (["--batch-constraint", "pd"], "--batch-constraint", "", "--evaluator batch"),
    (["--ray-address", "auto"], "--ray-address", "", "--evaluator ray"),
    (["--evaluator", "ray", "--ray-address", "nohost"], "--ray-address", "'nohost'", "HOST:PORT"),
]


def test_every_bad_option_is_one_line_before_anything_and_the_rerun_works(tmp_path):
    """Each bad value: exit 2, one line naming the option, the value and the admissible range (the fix),
    and nothing written, so the same command with a good value and the same --out then runs."""
    out = tmp_path / "run.json"
    for argv, option, value, fix in BAD_OPTIONS:
        r = _aerobat("optimize", "gait", "--out", str(out), *TINY, *argv, cwd=tmp_path)
        err = r.stderr.strip()
        assert r.returncode == 2, (argv, r.stdout, r.stderr)
        assert len(err.splitlines()) == 1 and "Traceback" not in r.stderr, err
        assert option in err and value in err and fix in err, (argv, err)
        assert list(tmp_path.iterdir()) == [], (argv, list(tmp_path.iterdir()))
    r = _aerobat("optimize", "gait", "--out", str(out), *TINY, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["n_evaluations"] == 1 + 2


def test_help_shows_every_search_options_range():
    """Each search option is its registry entry: the option name, the default and the range in --help."""
    acts = _optimize_actions()
    for st in SETTINGS.values():
        act = acts[st.option]
        assert act.dest == st.name and act.default == st.default and st.range_text() in act.help, act.help
    assert "≥ 1" in acts["--workers"].help and "> 0" in acts["--duration"].help
    text = " ".join(build_parser()._subparsers._group_actions[0].choices["optimize"].format_help().split())
    assert "CMA-ES random seed (the run is deterministic given it), 1 … 4294967295 (default: 1)" in text


def _optimize_actions() -> dict[str, argparse.Action]:
    sub = build_parser()._subparsers._group_actions[0].choices["optimize"]
    return {a.option_strings[0]: a for a in sub._actions if a.option_strings}


def test_choices_are_the_registries(monkeypatch):
    """--method lists the optimiser registry (so a registered optimiser is on the command line with no
    change to it) and --batch-constraint the batch evaluator's constraints."""
    acts = _optimize_actions()
    assert acts["--method"].choices == list(OPTIMISERS) and acts["--method"].default == "cmaes"
    assert acts["--batch-constraint"].choices == list(BATCH_CONSTRAINTS)
    monkeypatch.setitem(OPTIMISERS, "grid", Optimiser("grid", "a coarse grid", lambda search, u0, s: None))
    acts = _optimize_actions()
    assert "grid" in acts["--method"].choices and "grid: a coarse grid" in acts["--method"].help


@pytest.mark.parametrize(("option", "text"), [("--max-iter", "1"), ("--popsize", "2"), ("--sigma", "1"),
                                              ("--seed", "4294967295"), ("--fd-step", "0.5")])
def test_the_ends_of_each_range_are_accepted(option, text):
    args = build_parser().parse_args(["optimize", "gait", option, text])
    (st,) = [st for st in SETTINGS.values() if st.option == option]
    assert getattr(args, st.name) == st.kind(text)

"""`aerobat optimize` outputs: default folder, existing runs, --resume without a log, --gait as the start."""

from __future__ import annotations

import json

import numpy as np

from aerobat_mj.cli import main
from aerobat_mj.optimize import GAIT_BOUNDS_DEG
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

"""The journal (aerobat_mj.optimize.journal): the one append-and-fsync JSON-lines file that the evaluation
log and the study's results file are, and its one rule for a torn last line.

The rule: only the bytes after the last newline can be torn (each record is one write ending in its
newline, on disk before the next); they are cut off when the journal is opened to append and ignored by a
reader, whatever they hold; every complete line must be a record, and one that is not is refused, naming
the line.  Each case below is written byte by byte, as a kill or a damaged disk would leave it.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from _problems import Bowl

from aerobat_mj import studies as st
from aerobat_mj.optimize import EvaluationLog, Journal, SerialEvaluator

HEADER = {"format": "test-1"}


def _key(rec: dict) -> int:
    return int(rec["k"])


def _check(head: dict) -> None:
    if head != HEADER:
        raise ValueError(f"other header {head}")


def _open(path, **kw) -> Journal:
    return Journal(path, HEADER, key=_key, check_header=_check, what="a test journal", **kw)


@pytest.fixture
def two(tmp_path):
    """A journal holding records 0 and 1, closed; (path, its bytes)."""
    path = tmp_path / "j.jsonl"
    with _open(path) as j:
        assert j.created and j.append({"k": 0, "v": 0.5}) and j.append({"k": 1, "v": 1.5})
        assert not j.append({"k": 1, "v": 9.0})  # a key already there is never written twice
    return path, path.read_bytes()


@pytest.mark.parametrize("tail", [b'{"k": 2, "v"', b'{"k": 2, "v": 2.5}', b"\x00\x00\x00", b"{"])
def test_the_bytes_after_the_last_newline_are_cut_off_whatever_they_hold(two, tail):
    """Torn tails: a half record, a whole record lacking only its newline (a write cut one byte short),
    zeros (an extended file whose data never reached the disk), a lone brace."""
    path, good = two
    with open(path, "ab") as fh:
        fh.write(tail)
    assert Journal.read(path, _key)[1].keys() == {0, 1}  # a reader ignores the tail ...
    assert path.read_bytes() == good + tail  # ... and leaves the file alone
    with _open(path, resume=True) as j:
        assert j.torn and sorted(j.records) == [0, 1]
        assert path.read_bytes() == good  # cut before anything is appended
        assert j.append({"k": 2, "v": 2.5})
    lines = path.read_bytes().split(b"\n")
    assert lines[-1] == b"" and [json.loads(x)["k"] for x in lines[1:-1]] == [0, 1, 2]  # nothing glued


@pytest.mark.parametrize(("damage", "line"), [(b'{"k": 1, "v"\n', 4), (b"[1, 2]\n", 4), (b'{"v": 1}\n', 4),
                                              (b"\n", 4)])
def test_a_complete_line_that_is_not_a_record_is_refused_naming_it(two, damage, line):
    """A complete line cannot come from an interrupted write, so it is damage, in the middle or last."""
    path, good = two
    path.write_bytes(good + damage)
    for read in (lambda: Journal.read(path, _key, "a test journal"), lambda: _open(path, resume=True)):
        with pytest.raises(ValueError, match=rf"j.jsonl: line {line} is not a record of a test journal"):
            read()
    assert path.read_bytes() == good + damage  # refused, not repaired
    head, body = good.split(b"\n", 1)
    path.write_bytes(head + b"\n" + damage + body)  # the same damage in the middle
    with pytest.raises(ValueError, match="line 2 is not a record"):
        _open(path, resume=True)


def test_headers_existing_files_and_failed_starts(tmp_path, two):
    path, good = two
    with pytest.raises(FileExistsError, match="--resume"):
        _open(path)
    with pytest.raises(ValueError, match="other header"):
        Journal(path, HEADER, key=_key, check_header=lambda h: _check({}), resume=True)
    for data in (b"", b"not json\n", b"[1]\n", b'{"format": "test-1"}'):  # the last: a header without newline
        (tmp_path / "bad.jsonl").write_bytes(data)
        with pytest.raises(ValueError, match="is not a test journal"):
            _open(tmp_path / "bad.jsonl", resume=True)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        _open(tmp_path / "no" / "j.jsonl")
    # a journal this process created that fails before its first record is removed; a resumed one is kept
    with pytest.raises(RuntimeError), _open(tmp_path / "new.jsonl"):
        raise RuntimeError("the run failed at its start")
    assert not (tmp_path / "new.jsonl").exists()
    with pytest.raises(RuntimeError), _open(path, resume=True):
        raise RuntimeError("the resumed run failed")
    assert path.read_bytes() == good


def test_duplicate_keys_keep_the_first(two):
    path, good = two
    path.write_bytes(good + b'{"k": 0, "v": 7.0}\n')
    assert Journal.read(path, _key)[1][0]["v"] == 0.5


def test_evaluation_log_and_results_file_are_journals_with_the_same_rule(tmp_path):
    """The two users: a torn tail is cut from each, a damaged line refused by each."""
    p = Bowl()
    log = EvaluationLog(tmp_path / "r.evals.jsonl", {"a": 1}, resume=False)
    log.evaluate([np.zeros(3)], SerialEvaluator(p))
    log.close()
    settings = st.StudySpec(horizon=0.06, hold=0.02).settings()
    with st.ResultsFile(tmp_path / "s.jsonl", settings) as f:
        f.append({"case": 0, "success": True})
    for path, open_ in ((tmp_path / "r.evals.jsonl", lambda: EvaluationLog(tmp_path / "r.evals.jsonl", {"a": 1},
                                                                           resume=True)),
                        (tmp_path / "s.jsonl", lambda: st.ResultsFile(tmp_path / "s.jsonl", settings, resume=True))):
        good = path.read_bytes()
        path.write_bytes(good + b'{"x": ["0x0p+0"')
        open_().close()
        assert path.read_bytes() == good
        path.write_bytes(good + b'{"torn": 1\n' + b'{"case": 5}\n')
        with pytest.raises(ValueError, match="line 3 is not a record"):
            open_()

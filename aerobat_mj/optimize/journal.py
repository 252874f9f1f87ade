"""The journal: an append-only, fsync'd JSON-lines file that a killed run resumes from.

One class serves both users: the optimiser's evaluation log
(:class:`aerobat_mj.optimize.EvaluationLog`, ``<out>.evals.jsonl``) and the Monte-Carlo study's
results file (:class:`aerobat_mj.studies.ResultsFile`).  Each says what its header must hold
and how a record is keyed; the journal owns the file.

Format: line 1 is a header, a JSON object, created with its file atomically
(:func:`aerobat_mj._atomic.create_new`: the file never exists without it).  Every further
line is one record, a JSON object, appended with a single ``write`` of the whole line
(newline included) to the file opened ``O_APPEND``, and fsync'd before the next record.
Records are keyed; a key already in the journal is never written again, and if a file holds
one key twice (written by hand, or by two runs racing on one file) the first is kept.

**The torn-line rule.**  Since each record is one write ending in its newline, and each is on
disk before the next is written, an interrupted write (SIGKILL, a full disk, power loss) can
leave incomplete bytes only *after the last newline*.  So:

* the bytes after the last newline are a torn record, whatever they hold (even a whole record
  that lacks only its newline): opening the journal to append cuts them off (``torn`` is then
  True), and :meth:`Journal.read`, which only reads, ignores them.  That record's work is done
  again, which a deterministic run repeats exactly;
* every complete line must be a record: one that does not parse, or that the user's key
  function rejects, cannot come from an interrupted write; it is damage, and opening or reading
  the journal raises ``ValueError`` naming the file and the line.

A journal created by this process that gets no record before the run fails is removed
(:meth:`Journal.remove_if_empty`; the context manager does it on an exception), so a failed
start never leaves a file that blocks the rerun.

Imports only the standard library and :mod:`aerobat_mj._atomic`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Hashable
from pathlib import Path

from .._atomic import create_new, write_all

__all__ = ["Journal", "KeyFn", "HeaderCheck"]

KeyFn = Callable[[dict], Hashable]
"""``key(record) -> hashable``: a record's identity; raises ValueError/KeyError/TypeError for a
line that is not a record of this journal."""

HeaderCheck = Callable[[dict], None]
"""``check(header)``: raises ValueError (one line: what differs and the fix) for a journal that this
run may not continue."""

_BAD_RECORD = (ValueError, KeyError, TypeError, IndexError, AttributeError)


def _parse(path: Path, data: bytes, key: KeyFn, what: str) -> tuple[dict, dict, int]:
    """(header, records by key, length of the complete lines) of a journal's bytes (the rule above)."""
    end = data.rfind(b"\n") + 1  # the complete lines are data[:end]; the rest is torn
    lines = data[:end].split(b"\n")[:-1]
    try:
        head = json.loads(lines[0]) if lines else None
    except ValueError:
        head = None
    if not isinstance(head, dict):
        raise ValueError(f"{path} is not {what} (its first line is not a JSON header); choose a new --out, or "
                         f"delete it to start over")
    records: dict = {}
    for n, line in enumerate(lines[1:], start=2):
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict):
                raise TypeError("not an object")
            k = key(rec)
        except _BAD_RECORD as exc:
            raise ValueError(f"{path}: line {n} is not a record of {what} ({type(exc).__name__}); the file is "
                             f"damaged: repair or remove that line, or choose a new --out") from None
        records.setdefault(k, rec)
    return head, records, end


class Journal:
    """An append-only JSON-lines file with a header line (the module docstring has the format and the
    torn-line rule).

    Args:
        path: the file.  Its directory must exist.
        header: the header of a new file (a JSON-serialisable dict, no NaN).
        key: the key of a record (:data:`KeyFn`).
        check_header: called with the header of an existing file (:data:`HeaderCheck`).
        resume: continue an existing file; without it an existing file is refused.
        what: the file's kind in messages, e.g. ``"an aerobat evaluation log"``.

    Attributes:
        records: key → record, in file order (the first of a repeated key).
        header: the file's header.
        created: this object created the file (False: it continues an existing one).
        torn: a torn last line was cut off on opening.
        n_appended: records this object wrote.

    Raises:
        FileExistsError: ``path`` exists and ``resume`` is False.
        FileNotFoundError: the directory does not exist.
        ValueError: an existing file has no header, a damaged line, or a header ``check_header`` refuses.
    """

    def __init__(self, path: str | os.PathLike, header: dict, *, key: KeyFn, check_header: HeaderCheck,
                 resume: bool = False, what: str = "a journal") -> None:
        self.path = Path(path)
        self.key = key
        self.what = what
        self.records: dict = {}
        self.torn = False
        self.n_appended = 0
        self._fd = -1
        self.created = not self.path.exists()
        if not self.created:
            if not resume:
                raise FileExistsError(f"{self.path} exists; pass --resume (resume=True) to continue it, "
                                      f"or choose a new --out")
            self._load(check_header)
        else:
            self._create(header)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)

    def _create(self, header: dict) -> None:
        parent = self.path.parent if str(self.path.parent) else Path(".")
        if not parent.is_dir():
            raise FileNotFoundError(f"output directory {parent} does not exist; create it first "
                                    f"(mkdir -p {parent})")
        line = json.dumps(header, allow_nan=False) + "\n"
        try:
            create_new(self.path, line.encode())
        except FileExistsError:  # another process created it since the check above
            raise FileExistsError(f"{self.path} exists; pass --resume (resume=True) to continue it, "
                                  f"or choose a new --out") from None
        self.header = json.loads(line)

    def _load(self, check_header: HeaderCheck) -> None:
        data = self.path.read_bytes()
        self.header, self.records, end = _parse(self.path, data, self.key, self.what)
        check_header(self.header)
        if end < len(data):  # the torn tail: cut it off, or the next record would be glued to it
            self.torn = True
            os.truncate(self.path, end)

    @staticmethod
    def read(path: str | os.PathLike, key: KeyFn, what: str = "a journal") -> tuple[dict, dict]:
        """(header, records by key) of the journal at ``path``, without changing it (a torn tail is
        ignored, not cut off).

        Raises:
            ValueError: no header, or a damaged line.
        """
        p = Path(path)
        head, records, _ = _parse(p, p.read_bytes(), key, what)
        return head, records

    def __contains__(self, k: Hashable) -> bool:
        return k in self.records

    def append(self, record: dict) -> bool:
        """Write ``record`` (one line, one write, then fsync) unless its key is in the journal already.

        Returns:
            True if it was written.
        """
        k = self.key(record)
        if k in self.records:
            return False
        if self._fd < 0:
            raise RuntimeError(f"{self.path} is closed")
        write_all(self._fd, (json.dumps(record, allow_nan=False) + "\n").encode())
        os.fsync(self._fd)
        self.records[k] = record
        self.n_appended += 1
        return True

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def remove_if_empty(self) -> bool:
        """Close, and delete the file if this object created it and wrote no record (a failed start).

        Returns:
            True if the file was removed.
        """
        self.close()
        if self.created and self.n_appended == 0 and not self.records:
            self.path.unlink(missing_ok=True)
            return True
        return False

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.remove_if_empty()
        self.close()

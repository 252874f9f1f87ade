"""Atomic file output shared by :mod:`aerobat_mj.render` and :mod:`aerobat_mj.plots`.

A file is written under a temporary name in its destination directory and
renamed over the destination only once complete (``os.replace``), so a reader
never sees a half-written file and a failure leaves nothing behind.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["check_output_path", "atomic_output", "create_new", "write_all", "json_default"]


def check_output_path(path: str | os.PathLike, suffixes: tuple[str, ...]) -> Path:
    """Validate an output file path before any expensive work.

    Args:
        path: the destination file.
        suffixes: accepted suffixes, lower case with the dot (e.g. ``(".mp4", ".gif")``).

    Returns:
        The path as a :class:`~pathlib.Path`.

    Raises:
        ValueError: the suffix is not one of ``suffixes``.
        FileNotFoundError: the destination directory does not exist.
        IsADirectoryError: ``path`` is an existing directory.
    """
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise ValueError(
            f"unsupported output file type {p.suffix or '(none)'!r} for {p}; "
            f"use one of {', '.join(suffixes)}"
        )
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(
            f"output directory {parent} does not exist; create it first (mkdir -p {parent})"
        )
    if p.is_dir():
        raise IsADirectoryError(f"output path {p} is a directory; give a file name ending in {suffixes[0]}")
    return p


@contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """``with atomic_output(p) as tmp:`` write ``tmp``; on success it replaces ``p``.

    The temporary file lives in ``p``'s directory (so the rename is atomic),
    keeps ``p``'s suffix (so writers that infer the format from it work), and
    is removed if the block raises.
    """
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.", suffix=f".tmp{p.suffix}", dir=p.parent or ".")
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file normal permissions
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def create_new(path: str | os.PathLike, data: bytes) -> None:
    """Create ``path`` holding exactly ``data``, atomically, and only if it does not exist.

    The bytes go to a temporary file in the same directory, are fsync'd, and
    the file is then hard-linked to ``path`` (which fails if ``path`` exists),
    so ``path`` is never seen empty or half-written, even after a kill.  On
    file systems without hard links it is renamed instead (then the existence
    check and the rename are not one atomic step).

    Raises:
        FileExistsError: ``path`` exists (nothing is written).
    """
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent or ".")
    try:
        try:
            write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.chmod(tmp, 0o666 & ~_umask())
        try:
            os.link(tmp, p)
        except FileExistsError:
            raise
        except OSError:  # no hard links here: fall back to a rename
            if p.exists():
                raise FileExistsError(f"{p} exists") from None
            os.replace(tmp, p)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_all(fd: int, data: bytes) -> None:
    """Write all of ``data`` to the file descriptor ``fd``.

    One ``os.write`` call on a regular file writes everything (the loop only
    matters when the disk fills up), so a record appended this way to a file
    opened with ``O_APPEND`` is never interleaved and never split by a Python
    signal handler, which runs between calls, not inside one.
    """
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def json_default(o):
    """``json.dumps(default=...)`` for numpy arrays and scalars (and anything else as str)."""
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    return str(o)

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

__all__ = ["check_output_path", "atomic_output", "json_default"]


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

"""Atomic file output shared by every writer of the package (trajectories, videos, figures, results).

A file is written under a temporary name in its destination directory and
renamed over the destination only once complete (``os.replace``), so a reader
never sees a half-written file and a failure leaves nothing behind.

Output paths are checked before any expensive work (:func:`check_output_path`,
:func:`check_writable`, :func:`check_writable_dir`): the check creates and removes
a temporary file in the destination directory, which is exactly what the write
will do, so it is true on a read-only mount, in ``/proc`` and for root (for whom
permission bits do not stop a write).  Every error names the caller's path, never
the temporary name.  Imports only the standard library.
"""

from __future__ import annotations

import errno
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["check_output_path", "check_writable", "check_writable_dir", "atomic_output", "create_new", "write_all",
           "json_default"]


def check_output_path(path: str | os.PathLike, suffixes: tuple[str, ...]) -> Path:
    """Validate an output file path before any expensive work: its suffix, then :func:`check_writable`.

    Args:
        path: the destination file.
        suffixes: accepted suffixes, lower case with the dot (e.g. ``(".mp4", ".gif")``).

    Returns:
        The path as a :class:`~pathlib.Path`.

    Raises:
        ValueError: the suffix is not one of ``suffixes``.
        OSError: the file cannot be written (see :func:`check_writable`).
    """
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise ValueError(
            f"unsupported output file type {p.suffix or '(none)'!r} for {p}; "
            f"use one of {', '.join(suffixes)}"
        )
    return check_writable(p, suffixes[0])


def check_writable(path: str | os.PathLike, suffix: str = "") -> Path:
    """Raise unless ``path`` can be created or replaced, before any work is spent on its content.

    Creates and removes a temporary file in the destination directory (what
    :func:`atomic_output` does), so a read-only mount, ``/proc`` or a directory
    without write permission is found even when running as root.

    Args:
        path: the destination file.
        suffix: the suffix to suggest when ``path`` is a directory.

    Raises:
        FileNotFoundError: the destination directory does not exist.
        NotADirectoryError: a parent of ``path`` is a file.
        IsADirectoryError: ``path`` is an existing directory.
        PermissionError or another OSError: the directory accepts no new file;
            the message names ``path`` and the reason.
    """
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        blocker = next((a for a in (parent, *parent.parents) if a.exists()), None)
        if blocker is not None and not blocker.is_dir():
            raise NotADirectoryError(f"cannot write {p}: {blocker} is a file, not a directory")
        raise FileNotFoundError(f"output directory {parent} does not exist; create it first (mkdir -p {parent})")
    if p.is_dir():
        raise IsADirectoryError(f"output path {p} is a directory; give a file name"
                                + (f" ending in {suffix}" if suffix else ""))
    _probe(parent, p)
    return p


def check_writable_dir(path: str | os.PathLike) -> Path:
    """Raise unless files can be written in the directory ``path``, which may not exist yet (then its
    nearest existing ancestor must accept a new directory).  The same probe as :func:`check_writable`.

    Raises:
        NotADirectoryError: ``path`` or an ancestor is a file.
        OSError: the directory (or the ancestor it would be made in) accepts no new file.
    """
    p = Path(path)
    base = next((a for a in (p, *p.parents) if a.exists()), Path("."))
    if not base.is_dir():
        raise NotADirectoryError(f"cannot write in {p}: {base} is a file, not a directory")
    _probe(base, p)
    return p


def _probe(directory: Path, target: Path) -> None:
    """Create and remove a temporary file in ``directory``; an OSError names ``target``."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".aerobat-probe.", suffix=".tmp", dir=directory)
    except OSError as err:
        raise _naming(err, target, directory) from None
    os.close(fd)
    os.unlink(tmp)


def _naming(err: OSError, path: Path, directory: Path | None = None) -> OSError:
    """``err`` (same class and errno) reworded to name the user's ``path``, not a temporary file."""
    d = directory if directory is not None else (path.parent if str(path.parent) else Path("."))
    reason = err.strerror or type(err).__name__
    if err.errno == errno.ENOENT:  # the directory exists (checked) but takes no files: /proc, /sys
        reason = f"{d} does not accept new files"
    elif err.errno in (errno.EACCES, errno.EPERM):
        reason = f"no permission to create files in {d}"
    elif err.errno == errno.EROFS:
        reason = f"{d} is on a read-only file system"
    out = type(err)(f"cannot write {path}: {reason}; choose another location")
    out.errno = err.errno
    return out


@contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """``with atomic_output(p) as tmp:`` write ``tmp``; on success it replaces ``p``.

    The temporary file lives in ``p``'s directory (so the rename is atomic),
    keeps ``p``'s suffix (so writers that infer the format from it work), and
    is removed if the block raises.  An OSError about the temporary file (it
    cannot be created, the disk fills up, the rename fails) is re-raised naming ``p``.
    """
    p = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.", suffix=f".tmp{p.suffix}", dir=p.parent or ".")
    except OSError as err:
        raise _naming(err, p) from None
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file normal permissions
        os.replace(tmp, p)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError) and _mentions(err, tmp):
            raise _naming(err, p) from None
        raise


def _mentions(err: OSError, tmp: str) -> bool:
    """Whether ``err`` is about the temporary file ``tmp`` (its filename, or its name in the message)."""
    return tmp in (str(err.filename), str(err.filename2)) or os.path.basename(tmp) in str(err)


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
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent or ".")
    except OSError as err:
        raise _naming(err, p) from None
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
    except FileExistsError:
        raise
    except OSError as err:
        if _mentions(err, tmp):
            raise _naming(err, p) from None
        raise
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

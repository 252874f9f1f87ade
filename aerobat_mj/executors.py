"""Where the studies' work runs: local process pools and Ray, in one place.

Both users, the optimiser's :class:`aerobat_mj.optimize.ProcessEvaluator` /
:class:`~aerobat_mj.optimize.RayEvaluator` and the Monte-Carlo study
(:func:`aerobat_mj.studies.control_study`), start their workers, stop them and join
Ray through this module:

* :func:`process_pool` makes a ``ProcessPoolExecutor`` whose workers run
  :func:`worker_init` (Ctrl-C is the parent's business; SIGTERM kills at once);
* :func:`kill_pool` stops a pool *now*: pending tasks are cancelled and busy workers are
  killed, not waited for (they hold nothing that needs cleaning up: results reach files
  through the parent only);
* :func:`ray_session` initialises Ray (a local instance, or a cluster given by
  :func:`check_ray_address`) and shuts down what it started;
* :func:`check_workers` is the one rule for a worker count, :func:`chunks` the one way
  work is split into tasks.

Imports only the standard library; Ray is imported inside :func:`ray_session` (an
optional dependency).  Units: s.
"""

from __future__ import annotations

import contextlib
import numbers
import re
import signal
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any, TypeVar

__all__ = [
    "KILL_WAIT_S",
    "RAY_OBJECT_STORE_BYTES",
    "worker_init",
    "process_pool",
    "kill_pool",
    "check_workers",
    "chunks",
    "check_ray_address",
    "ray_session",
]

KILL_WAIT_S = 1.0
"""Longest wait for killed workers, and then for a pool's manager thread, to finish, s."""

RAY_OBJECT_STORE_BYTES = 100_000_000
"""Object store of a Ray instance :func:`ray_session` starts itself, bytes (study rows are ~1 kB and
optimisation problems a few kB: little is needed)."""

T = TypeVar("T")


def worker_init() -> None:
    """Initialiser of every pool worker.

    A terminal's Ctrl-C reaches the whole process group, but only the parent acts on it
    (workers ignore SIGINT); SIGTERM gets its default action back (a forked worker inherits
    the parent's handler), so a worker told to stop stops at once.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def check_workers(value: Any, name: str = "workers") -> int | None:
    """``None`` (all CPUs) or an integer ≥ 1; anything else raises ValueError naming ``name``."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be a whole number ≥ 1 (or None for all CPUs), got {value!r}")
    return int(value)


def process_pool(workers: int, mp_context=None) -> ProcessPoolExecutor:
    """A process pool of ``workers`` (≥ 1) processes, each initialised by :func:`worker_init`.

    ``mp_context``: a ``multiprocessing`` context (default: the platform's).
    """
    return ProcessPoolExecutor(max_workers=check_workers(workers), mp_context=mp_context, initializer=worker_init)


def kill_pool(pool: ProcessPoolExecutor | None, wait_s: float = KILL_WAIT_S) -> None:
    """Stop ``pool`` now: cancel pending tasks, kill its workers, and wait at most ~2·``wait_s`` s.

    ``shutdown(wait=False)`` alone can leave the interpreter's exit waiting on busy workers
    (the pool's atexit hook joins its manager thread, which waits for them), so the workers
    are killed and the manager thread is joined here, both with a deadline.  Idempotent;
    ``None`` is a no-op.
    """
    if pool is None:
        return
    procs = list((getattr(pool, "_processes", None) or {}).values())
    manager = getattr(pool, "_executor_manager_thread", None)
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        with contextlib.suppress(Exception):
            proc.kill()
    deadline = time.monotonic() + wait_s
    for proc in procs:
        with contextlib.suppress(Exception):
            proc.join(max(0.0, deadline - time.monotonic()))
    if manager is not None and manager.is_alive():
        manager.join(wait_s)


def chunks(items: Sequence[T], size: int) -> list[list[T]]:
    """``items`` in consecutive lists of ``size`` (the last may be shorter): one task each."""
    if not (isinstance(size, int) and size >= 1):
        raise ValueError(f"chunk size must be a positive integer, got {size!r}")
    return [list(items[i:i + size]) for i in range(0, len(items), size)]


# --------------------------------------------------------------------------
# Ray
# --------------------------------------------------------------------------

_RAY_ADDRESS = re.compile(r"^(?:ray://)?(?P<host>[A-Za-z0-9.\-]+|\[[0-9A-Fa-f:]+\]):(?P<port>\d{1,5})$")


def check_ray_address(address: str | None) -> str | None:
    """``None`` (start a local Ray), ``"auto"`` (the cluster this machine belongs to) or ``HOST:PORT``.

    Raises:
        ValueError: anything else (one line naming the value).
    """
    if address is None or address == "auto":
        return address
    m = _RAY_ADDRESS.match(str(address))
    if not m or not 0 < int(m.group("port")) < 65536:
        raise ValueError(f"--ray-address {address!r} is not 'auto' or HOST:PORT (e.g. 127.0.0.1:6379, the "
                         f"head's GCS port printed by `ray start --head`)")
    return address


@contextlib.contextmanager
def ray_session(address: str | None, num_cpus: int | None = None) -> Iterator:
    """``ray`` initialised: a local instance (``address=None``, ``num_cpus`` CPUs) or the cluster at
    ``address``; shut down at the end if this call started it (an initialised Ray is reused).

    Raises:
        ValueError: a bad ``address`` or ``num_cpus``.
        RuntimeError: Ray is not installed.
        ConnectionError: the cluster at ``address`` cannot be joined (one line).
    """
    address = check_ray_address(address)
    num_cpus = check_workers(num_cpus, "num_cpus")
    try:
        import ray  # lazy: an optional dependency, slow to import
    except ImportError:
        raise RuntimeError("the ray executor needs Ray: pip install 'ray>=2.50'") from None
    started = False
    if not ray.is_initialized():
        kw = {"include_dashboard": False, "log_to_driver": False, "configure_logging": True,
              "logging_level": "error"}
        if address is None:  # "local": a new instance even if this machine is part of a cluster
            kw.update(num_cpus=num_cpus, object_store_memory=RAY_OBJECT_STORE_BYTES)
        try:
            ray.init(address=address or "local", **kw)
        except ConnectionError as exc:
            raise ConnectionError(f"cannot join the Ray cluster at {address!r} ({str(exc).splitlines()[0]}); "
                                  f"check `ray status` on the head and the address") from None
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()

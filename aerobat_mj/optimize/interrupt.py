"""SIGINT and SIGTERM while :func:`aerobat_mj.optimize.optimize` runs: the signal guard.

While an optimisation runs in the main thread, the first SIGINT or SIGTERM raises
:class:`OptimizationInterrupted` where the main thread is, unless it is inside a
:func:`critical_section` (a result being recorded, a task being submitted), in which case it is
raised when that section ends.  After that first signal, signals are only recorded, so the
shutdown that follows (killing the pool, closing the log) cannot be interrupted into a second
blocking wait.  The previous handlers are restored when the run ends.

Imports only the standard library.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

__all__ = ["OptimizationInterrupted", "InterruptGuard", "critical_section"]


class OptimizationInterrupted(KeyboardInterrupt):
    """The optimisation was stopped by SIGINT or SIGTERM; everything evaluated so far is in the log.

    Attributes:
        signum: the first signal received (``signal.SIGINT`` or ``signal.SIGTERM``).
        log_path: the evaluation log, or None if the run had none (it had not started, or had
            logged nothing, in which case its new log was removed).
        n_logged: evaluations recorded in the log.
        exit_code: the conventional shell status, 128 + signum (130 for SIGINT, 143 for SIGTERM).
    """

    def __init__(self, signum: int, log_path: Path | None = None, n_logged: int = 0) -> None:
        super().__init__(signum)
        self.signum = int(signum)
        self.log_path = log_path
        self.n_logged = int(n_logged)

    @property
    def signal_name(self) -> str:
        try:
            return signal.Signals(self.signum).name
        except ValueError:
            return f"signal {self.signum}"

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    def __str__(self) -> str:
        if self.log_path is None:
            return f"interrupted by {self.signal_name} before any evaluation was logged; run it again to start"
        return (f"interrupted by {self.signal_name}; {self.n_logged} evaluations are saved in {self.log_path}; "
                f"run again with resume=True (--resume) to continue")


class InterruptGuard:
    """SIGINT/SIGTERM handlers for the duration of one optimisation (main thread only; elsewhere a no-op).

    The first signal raises :class:`OptimizationInterrupted` unless the main thread is inside
    :meth:`critical` (then it is raised when that section ends).  After that, or after
    :meth:`hold`, signals are only recorded (:attr:`signum` keeps the first).  A signal whose
    disposition is SIG_IGN (e.g. SIGINT in a background job) stays ignored.
    """

    _SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._depth = 0
        self._raised = False
        self._old: dict[int, object] = {}

    def __enter__(self) -> InterruptGuard:
        global _ACTIVE_GUARD
        if threading.current_thread() is threading.main_thread():
            for s in self._SIGNALS:
                if signal.getsignal(s) is not signal.SIG_IGN:
                    self._old[s] = signal.signal(s, self._handler)
            _ACTIVE_GUARD = self
        return self

    def __exit__(self, *exc) -> None:
        global _ACTIVE_GUARD
        if _ACTIVE_GUARD is self:
            _ACTIVE_GUARD = None
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()

    def _handler(self, signum: int, frame) -> None:
        if self.signum is None:
            self.signum = signum
        if not (self._raised or self._depth):
            self._raised = True
            raise OptimizationInterrupted(signum)

    def hold(self) -> None:
        """From now on only record signals (used while shutting down)."""
        self._raised = True

    @contextlib.contextmanager
    def critical(self) -> Iterator[None]:
        """Defer a signal that arrives inside the block to its end."""
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
        if self.signum is not None and not self._raised and not self._depth:
            self._raised = True
            raise OptimizationInterrupted(self.signum)


_ACTIVE_GUARD: InterruptGuard | None = None


def critical_section() -> contextlib.AbstractContextManager:
    """The active guard's :meth:`InterruptGuard.critical` section (a no-op outside a guarded run or
    off the main thread)."""
    g = _ACTIVE_GUARD
    if g is None or threading.current_thread() is not threading.main_thread():
        return contextlib.nullcontext()
    return g.critical()

"""Subprocesses that a test interrupts with SIGINT, as a terminal's Ctrl-C would.

A shell without job control starts background commands with SIGINT ignored (POSIX), and a child inherits
that; Python then installs no KeyboardInterrupt handler, so a test's SIGINT would do nothing when the
suite itself runs in the background (``nohup ... &``, some CI runners).  ``preexec_fn=interruptible``
gives the child the default disposition a foreground terminal gives it.
"""

from __future__ import annotations

import signal

__all__ = ["interruptible"]


def interruptible() -> None:
    """In the child before exec: SIGINT back to its default (Python then raises KeyboardInterrupt)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)

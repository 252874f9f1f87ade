"""The env's renderer in a child process: ``PerchEnv.render()`` frames without GL in the caller's process.

Why.  Headless rendering goes through EGL, and on a machine without a GPU Mesa's llvmpipe loads its
own LLVM (``libLLVM-15.so.1`` on Debian 12) into the process, with its symbols global.  Triton, which
torch imports when it builds a model, carries a statically linked LLVM of another version; loading
``triton/_C/libtriton.so`` after Mesa's LLVM runs its static initialisers (``cl::Option::addArgument``
of ``BitcodeWriter.cpp``) against Mesa's LLVM symbols, and the process dies with a segmentation fault
(exit 139, in ``llvm::StringMapImpl::LookupBucketFor``; measured with gdb: render, then
``import triton``).  Importing triton first only hides it.  So the env renders in a child
interpreter started on first use (``python -c "...render_server import serve; serve()"``, never a
fork or a re-import of the caller's ``__main__``), which keeps the GL libraries to itself; frames come back
over a pipe.

Protocol (stdin/stdout of the child, binary): each message is an 8-byte little-endian length and a
pickle.  Request ``(qpos (nq,) float64, width px, height px)``, reply ``("ok", frame (h, w, 3) uint8)``
or ``("error", exception class name, message)``; an empty request (length 0) ends the child.  The
child's own stdout is moved to stderr, so nothing a library prints can corrupt the replies.
"""

from __future__ import annotations

import os
import pickle
import struct
import subprocess
import sys
from typing import BinaryIO

import numpy as np

__all__ = ["FrameServer", "serve"]


def _send(f: BinaryIO, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    f.write(struct.pack("<Q", len(data)))
    f.write(data)
    f.flush()


def _recv(f: BinaryIO):
    head = f.read(8)
    if len(head) < 8:
        raise EOFError("the render process ended")
    (n,) = struct.unpack("<Q", head)
    if n == 0:
        return None
    return pickle.loads(f.read(n))


class FrameServer:
    """A child process that renders frames of the bundled scene (:func:`aerobat_mj.render.render_frames`)."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen | None = None

    def frame(self, qpos: np.ndarray, width: int, height: int) -> np.ndarray:
        """The frame (height, width, 3) uint8 of the robot at ``qpos``; the child's errors re-raised
        here (``RenderUnavailableError`` when no GL context can be made)."""
        if self._proc is None or self._proc.poll() is not None:
            self._proc = subprocess.Popen([sys.executable, "-c", _CHILD],
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        try:
            _send(self._proc.stdin, (np.asarray(qpos, dtype=float), int(width), int(height)))
            reply = _recv(self._proc.stdout)
        except (BrokenPipeError, EOFError) as err:
            self.close()
            raise RuntimeError(f"the env's render process failed ({err}); see its messages on stderr") from None
        if reply[0] == "ok":
            return reply[1]
        from ..render import RenderUnavailableError  # lazy: only its class, no GL is loaded by it

        cls = RenderUnavailableError if reply[1] == "RenderUnavailableError" else RuntimeError
        raise cls(reply[2])

    def close(self) -> None:
        """End the child (if it runs)."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            if proc.poll() is None:
                proc.stdin.write(struct.pack("<Q", 0))
                proc.stdin.flush()
                proc.wait(timeout=10)
        except (BrokenPipeError, OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait()
        finally:
            for f in (proc.stdin, proc.stdout):
                if f is not None:
                    f.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001  (interpreter shutdown: nothing left to report to)
            pass


_CHILD = "from aerobat_mj.envs.render_server import serve; serve()"


def serve() -> None:
    """The child's loop (see the module docstring); returns at an empty request or a closed pipe."""
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)                      # stray prints go to stderr, not into the replies
    inp = sys.stdin.buffer
    from ..model import load_model
    from ..render import render_frames

    model = load_model(scene=True)
    while True:
        try:
            req = _recv(inp)
        except EOFError:
            return
        if req is None:
            return
        qpos, w, h = req
        try:
            frame = render_frames(qpos[None, :], model=model, width=w, height=h, progress=False)[0]
            _send(out, ("ok", np.ascontiguousarray(frame)))
        except Exception as err:  # noqa: BLE001  (every failure goes back to the caller, one line)
            _send(out, ("error", type(err).__name__, str(err)))



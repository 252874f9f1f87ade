"""``aerobat``: the command line.  Parses arguments, calls the package, prints.

No physics lives here.  Exit status: 0 success, 1 a check failed (``validate``),
2 a user error (bad argument or input file; one line on stderr, no traceback),
3 an internal error (one line asking for a report; the traceback with
``--debug`` or ``AEROBAT_DEBUG=1``), 130 interrupted.

Who is at fault decides between 2 and 3: :data:`USER_ERRORS` are what a user's input
causes (a package ``ValueError``, a file that cannot be read or written, ...); any
other exception is the package's own fault.  Code that runs something the user
named (a ``module:callable``) wraps that call in :func:`.args.user_input`, so that
whatever it raises is a :class:`.args.UserInputError` (exit 2) naming the option.

One module per group of subcommands, each with a ``register(sub)``:
:mod:`.info` (``info``), :mod:`.commands` (``simulate``, ``demo``),
:mod:`.render` (``render``, ``plot``), :mod:`.view` (``view``), :mod:`.validate`, :mod:`.optimize`,
:mod:`.control`; :mod:`.args` holds what they share (parser, exit codes,
argument types).  Gait and perching files are read by the one loader,
:mod:`aerobat_mj.gaitfile`.

Import rule: a CLI module imports at its top only what is cheap and MuJoCo-free
(the standard library, numpy, tqdm, :mod:`~aerobat_mj.gaitfile`,
:mod:`~aerobat_mj.gait`, :mod:`~aerobat_mj.trajectory`, :mod:`~aerobat_mj.executors`, and the
optimiser registry :mod:`aerobat_mj.optimize.optimisers`, which the ``--method`` choices come from).  The engine, the
studies and the outputs (MuJoCo, the native plugins, EGL, matplotlib) are
imported inside the command that uses them, marked ``# lazy``, so that
``aerobat --help`` and argument errors come at once and before anything slow
(``tests/test_cli.py`` checks that building the parser loads none of them).
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback

from . import commands, control, info, optimize, render, study, validate, view
from .args import EXIT_INTERNAL_ERROR, EXIT_USER_ERROR, CLIError, Parser, one_line
from .info import model_card

__all__ = ["main", "build_parser", "model_card", "CLIError", "Parser", "USER_ERRORS"]

SUBCOMMAND_MODULES = (info, commands, render, view, validate, optimize, control, study)
"""The modules whose ``register(sub)`` adds the subcommands, in ``aerobat --help`` order."""

USER_ERRORS: tuple[type[BaseException], ...] = (CLIError, ValueError, OSError, RuntimeError, MemoryError,
                                                 argparse.ArgumentTypeError, argparse.ArgumentError)
"""Exceptions a user can cause (bad values, files, a diverging run, no EGL): one line, exit 2.
CLIError covers UserInputError (anything raised inside :func:`.args.user_input`);
OSError covers FileNotFoundError, PermissionError, IsADirectoryError, a full disk;
json.JSONDecodeError is a ValueError."""


def _split_debug(argv: list[str] | None) -> tuple[list[str], bool]:
    """``argv`` without ``--debug`` (accepted anywhere before ``--``), and whether tracebacks are wanted."""
    args = list(sys.argv[1:] if argv is None else argv)
    end = args.index("--") if "--" in args else len(args)
    debug = "--debug" in args[:end]
    args = [a for a in args[:end] if a != "--debug"] + args[end:]
    return args, debug or os.environ.get("AEROBAT_DEBUG", "") not in ("", "0")


def build_parser() -> argparse.ArgumentParser:
    """The ``aerobat`` parser with every subcommand registered."""
    p = Parser(prog="aerobat", description="The Aerobat flapping bat robot in MuJoCo.",
               epilog="Exit status: 0 ok, 1 a check failed, 2 a user error, 3 an internal error. "
                      "--debug (or AEROBAT_DEBUG=1) shows tracebacks.")
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of any error (also accepted after the command; or AEROBAT_DEBUG=1)")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    for mod in SUBCOMMAND_MODULES:
        mod.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run ``aerobat`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    argv, debug = _split_debug(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    cmd = f"aerobat {args.command}"
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"{cmd}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout closed by the reader (`aerobat ... | head`): not an error to report
        try:  # point stdout at /dev/null so that the interpreter's final flush is silent
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141
    except USER_ERRORS as err:
        if debug:
            traceback.print_exc()
        msg = one_line(err) or type(err).__name__
        if isinstance(err, MemoryError):
            msg = "out of memory" + (f" ({msg})" if msg != "MemoryError" else "")
        print(f"{cmd}: error: {msg}", file=sys.stderr)
        return EXIT_USER_ERROR
    except Exception as err:
        if debug:
            traceback.print_exc()
        print(f"{cmd}: internal error ({type(err).__name__}: {one_line(err)}); please report it, "
              f"with the traceback from `aerobat --debug {args.command} ...` or AEROBAT_DEBUG=1", file=sys.stderr)
        return EXIT_INTERNAL_ERROR


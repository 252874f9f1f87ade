"""What every ``aerobat`` subcommand shares: the parser class, the exit codes, the argument types.

The argument types (:func:`positive_float`, :func:`positive_int`,
:class:`Vector3Action`, :func:`output_file`, ...) reject a bad value while
parsing, before anything slow starts, with one line that names the option and
the fix.  Imports only the standard library.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path

__all__ = ["EXIT_USER_ERROR", "EXIT_INTERNAL_ERROR", "CLIError", "Parser", "one_line", "alternatives",
           "DefaultsHelpFormatter", "positive_float", "nonnegative_float", "finite_float", "positive_int",
           "nonnegative_int",
           "Vector3Action", "add_wind_arg", "output_file"]

EXIT_USER_ERROR = 2
EXIT_INTERNAL_ERROR = 3


class CLIError(Exception):
    """A user-facing error: printed without a traceback, exit status 2."""


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line: ``aerobat <cmd>: error: … (see --help)``."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")


def one_line(text: object) -> str:
    """``text`` with every run of whitespace (newlines included) collapsed to one space."""
    return " ".join(str(text).split())


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows "(default: …)" after each option's help, except where there is nothing to show
    (no default, a flag that is off) or the help already states it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        d = action.default
        if "default" in text or d is None or d is False or d is argparse.SUPPRESS or not action.option_strings:
            return text
        return super()._get_help_string(action) or text

    def _format_args(self, action: argparse.Action, default_metavar: str) -> str:
        if isinstance(action, Vector3Action):
            return "VX VY VZ"
        return super()._format_args(action, default_metavar)


# ----------------------------------------------------------------------------
# argument types
# ----------------------------------------------------------------------------

def _float(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return v


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (durations in s, steps, speeds)."""
    v = _float(text, "a positive finite number")
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return v


def nonnegative_float(text: str) -> float:
    """argparse type: a finite number ≥ 0."""
    v = _float(text, "a finite number ≥ 0")
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number ≥ 0, got {text!r}")
    return v


def finite_float(text: str) -> float:
    """argparse type: any finite number."""
    return _float(text, "a finite number")


def _int_at_least(text: str, low: int, what: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if v < low:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return v


def positive_int(text: str) -> int:
    """argparse type: an integer ≥ 1."""
    return _int_at_least(text, 1, "a positive integer")


def nonnegative_int(text: str) -> int:
    """argparse type: an integer ≥ 0."""
    return _int_at_least(text, 0, "a whole number ≥ 0")


class Vector3Action(argparse.Action):
    """``--wind -2 0 0`` or ``--wind=-2,0,0``: three finite numbers, stored as a tuple of floats."""

    def __init__(self, option_strings, dest, unit: str = "m/s", **kw) -> None:
        self.unit = unit
        super().__init__(option_strings, dest, nargs="+", **kw)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        text = " ".join(values)
        parts = [s for s in text.replace(",", " ").split() if s]
        try:
            v = tuple(float(s) for s in parts)
        except ValueError:
            v = ()
        if len(v) != 3 or not all(math.isfinite(x) for x in v):
            raise argparse.ArgumentError(
                self, f"expected three numbers 'x,y,z' in {self.unit} (or x y z), got {text!r}")
        setattr(namespace, self.dest, v)


def add_wind_arg(s: argparse.ArgumentParser) -> None:
    """The ``--wind`` option (air velocity, world frame, m/s), default the paper's (−2, 0, 0)."""
    s.add_argument("--wind", action=Vector3Action, default=(-2.0, 0.0, 0.0),
                   help="air velocity, world frame, m/s (three numbers, as -2 0 0 or =-2,0,0)")


def alternatives(items: tuple[str, ...]) -> str:
    """``a``, ``a or b``, ``a, b or c``: the choices for a one-line message."""
    return items[0] if len(items) == 1 else f"{', '.join(items[:-1])} or {items[-1]}"


def output_file(suffixes: tuple[str, ...], what: str) -> Callable[[str], Path]:
    """argparse type: a path ending in one of ``suffixes`` whose directory exists.

    A wrong suffix is refused (never silently replaced or appended to), with the
    name the user probably meant.
    """

    def check(text: str) -> Path:
        p = Path(text)
        if p.suffix.lower() not in suffixes:
            stem = p.with_suffix("") if p.suffix else p
            raise argparse.ArgumentTypeError(
                f"{what} is written as {alternatives(suffixes)}, got {text!r}; use e.g. '{stem}{suffixes[0]}'")
        parent = p.parent if str(p.parent) else Path(".")
        if not parent.is_dir():
            raise argparse.ArgumentTypeError(
                f"output directory {parent} does not exist; create it first (mkdir -p {parent})")
        if p.is_dir():
            raise argparse.ArgumentTypeError(f"{text!r} is a directory; give a file name ending in {suffixes[0]}")
        return p

    check.__name__ = f"{what} file"
    return check



class RegistryChoices:
    """argparse ``choices`` read from a registry of the package (``module.name``: a tuple of names or a dict),
    plus ``extra`` names; the module is imported only when a given value is checked or the choices are
    listed (an error, ``--help``), so that building the parser and parsing stay free of what the registry's
    module imports (e.g. MuJoCo)."""

    def __init__(self, module: str, name: str, extra: tuple[str, ...] = ()) -> None:
        self.module, self.name, self.extra = module, name, tuple(extra)

    def names(self) -> tuple[str, ...]:
        """The registry's names, then ``extra``."""
        import importlib  # lazy: the registry's module is imported on first use (see the class docstring)

        return tuple(getattr(importlib.import_module(self.module), self.name)) + self.extra

    def __contains__(self, value) -> bool:
        return value in self.names()

    def __iter__(self):
        return iter(self.names())

    def __len__(self) -> int:
        return len(self.names())

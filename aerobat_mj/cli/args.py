"""What every ``aerobat`` subcommand shares: the parser class, the exit codes, the argument types,
the user-error mechanism and number formatting.

The argument types (:func:`positive_float`, :func:`positive_int`, :func:`int_range`,
:class:`Vector3Action`, :func:`output_file`, ...) reject a bad value while
parsing, before anything slow starts, with one line that names the option, the
value and the fix (argparse prefixes the option: ``--strips: expected …``).

Who is at fault decides the exit status (:mod:`aerobat_mj.cli`): the user's input
gives 2, the package's own fault 3.  A package ``ValueError`` is a user error; an
exception of another kind raised while the package runs something *the user named*
(a ``module:callable``, a file) is the user's too: wrap that call in
:func:`user_input`, which turns any exception into a :class:`UserInputError`
naming the option and the value.  :func:`named_options` rewords a package
``ValueError`` about a Python argument (``timestep must be …``) to name the CLI
option (``--timestep must be …``).

Imports only the standard library and :mod:`aerobat_mj._atomic` (standard library only).
"""

from __future__ import annotations

import argparse
import math
import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from .._atomic import check_writable, check_writable_dir

__all__ = ["EXIT_USER_ERROR", "EXIT_INTERNAL_ERROR", "CLIError", "UserInputError", "user_input", "named_options",
           "Parser", "lazy_help", "one_line", "alternatives", "fmt", "without_negative_zeros",
           "DefaultsHelpFormatter", "positive_float", "nonnegative_float", "finite_float", "positive_int",
           "nonnegative_int", "int_range", "float_range",
           "Vector3Action", "add_wind_arg", "output_file", "output_dir", "RegistryChoices"]

EXIT_USER_ERROR = 2
EXIT_INTERNAL_ERROR = 3


class CLIError(Exception):
    """A user-facing error: printed without a traceback, exit status 2."""


class UserInputError(CLIError):
    """The user's input is wrong (an option's value, an input file, a ``module:callable`` they named),
    whatever kind of exception revealed it: one line, exit status 2.  Raised by :func:`user_input`."""


@contextmanager
def user_input(option: str, value: object, expected: str = "") -> Iterator[None]:
    """Blame the user for what fails inside: any exception becomes a :class:`UserInputError` naming
    ``option`` and ``value`` (and what was ``expected``), so it exits 2, not 3.

    Use it around the call that runs what the user named, e.g. the study's controller factory::

        with user_input("--controller", args.controller, "a factory(case, model) returning a controller"):
            ctrl = studies.resolve_controller(args.controller)
            probe = ctrl(0, model)

    Keep it tight: a fault of the package inside the block would be reported as the user's.
    KeyboardInterrupt and SystemExit pass through; a :class:`CLIError` passes unchanged.
    """
    try:
        yield
    except CLIError:
        raise
    except Exception as err:
        what = f"{type(err).__name__}: {one_line(err)}" if str(err) else type(err).__name__
        if isinstance(err, (ValueError, OSError)) and str(err):
            what = one_line(err)
        fix = f"; expected {expected}" if expected else ""
        raise UserInputError(f"{option} {value}: {what}{fix}") from err


@contextmanager
def named_options(**options: str) -> Iterator[None]:
    """Reword a package ``ValueError`` whose message starts with a Python argument's name to start with
    the CLI option instead: ``with named_options(timestep="--timestep", n_strips="--strips"):`` turns
    "timestep must be in (0, 0.01] s, got 0.5" into "--timestep must be in (0, 0.01] s, got 0.5"
    (a :class:`UserInputError`).  Other exceptions pass unchanged."""
    try:
        yield
    except ValueError as err:
        msg = one_line(err)
        for name, option in options.items():
            if re.match(rf"{re.escape(name)}\b", msg):
                raise UserInputError(option + msg[len(name):]) from err
        raise


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line: ``aerobat <cmd>: error: --x: … (see --help)``,
    and whose help texts may be computed when the help is shown (:func:`lazy_help`)."""

    def format_help(self) -> str:
        for action in self._actions:
            make = getattr(action, "lazy_help", None)
            if make is not None:
                action.help = make()
        return super().format_help()

    def error(self, message: str) -> None:  # type: ignore[override]
        text = one_line(message)
        text = re.sub(r"^argument (-[\w-]+(?:/-[\w-]+)*): ", r"\1: ", text)  # "argument --x: ..." -> "--x: ..."
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {text} (see {self.prog} --help)\n")


def lazy_help(action: argparse.Action, make: Callable[[], str]) -> argparse.Action:
    """Give ``action`` (what ``add_argument`` returned) the help text ``make()``, computed only when
    ``--help`` is shown: for a help read from a model, which building the parser must not load."""
    action.lazy_help = make  # type: ignore[attr-defined]
    return action


def one_line(text: object) -> str:
    """``text`` with every run of whitespace (newlines included) collapsed to one space."""
    return " ".join(str(text).split())


# ----------------------------------------------------------------------------
# numbers as printed
# ----------------------------------------------------------------------------

def fmt(value: float, spec: str = "g") -> str:
    """``format(value, spec)`` without a negative zero: a value that rounds to zero in ``spec`` prints
    as zero, with the sign the spec asks for (``fmt(-0.0, "+.1f") == "+0.0"``, ``fmt(-1e-9, ".2f") == "0.00"``)."""
    text = format(value, spec)
    if math.isfinite(value) and "-" in text and not re.search(r"[1-9]", re.split(r"[eE]", text)[0]):
        return format(abs(value), spec)
    return text


_NEGATIVE_ZERO = re.compile(r"(?<![\w.])-(?=(?:0+(?:\.0*)?|\.0+)(?:[eE][+-]?\d+)?(?![\w.]))")


def without_negative_zeros(text: str) -> str:
    """``text`` with every printed negative zero (``-0``, ``-0.0``, ``-0.000e+00``) given a ``+`` instead:
    for text formatted elsewhere with signed formats (``+.1f``), where :func:`fmt` could not be used."""
    return _NEGATIVE_ZERO.sub("+", text)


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


def int_range(low: int, high: int, unit: str = "") -> Callable[[str], int]:
    """argparse type: an integer in [low, high]; state the range in the option's help too."""
    what = f"an integer in {low}–{high}" + (f" ({unit})" if unit else "")

    def check(text: str) -> int:
        v = _int_at_least(text, low, what)
        if v > high:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v

    check.__name__ = f"integer in {low}-{high}"
    return check


def float_range(low: float, high: float, unit: str = "", *, low_open: bool = True) -> Callable[[str], float]:
    """argparse type: a finite number in (low, high] (``low_open=False``: [low, high])."""
    what = f"a number in {'(' if low_open else '['}{low:g}, {high:g}]" + (f" {unit}" if unit else "")

    def check(text: str) -> float:
        v = _float(text, what)
        if not ((v > low if low_open else v >= low) and v <= high):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v

    check.__name__ = f"number in {low:g}-{high:g}"
    return check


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
    """argparse type: a path ending in one of ``suffixes`` that can be written now.

    A wrong suffix is refused (never silently replaced or appended to), with the
    name the user probably meant.  The directory must exist and accept a new file
    (:func:`aerobat_mj._atomic.check_writable`: a read-only mount, ``/proc`` or a
    missing parent is refused while parsing, before any work).
    """

    def check(text: str) -> Path:
        p = Path(text)
        if p.suffix.lower() not in suffixes:
            stem = p.with_suffix("") if p.suffix else p
            raise argparse.ArgumentTypeError(
                f"{what} is written as {alternatives(suffixes)}, got {text!r}; use e.g. '{stem}{suffixes[0]}'")
        try:
            return check_writable(p, suffixes[0])
        except OSError as err:
            raise argparse.ArgumentTypeError(one_line(err)) from None

    check.__name__ = f"{what} file"
    return check


def output_dir(text: str) -> Path:
    """argparse type: a folder that exists or can be made, and accepts new files
    (:func:`aerobat_mj._atomic.check_writable_dir`)."""
    try:
        return check_writable_dir(text)
    except OSError as err:
        raise argparse.ArgumentTypeError(one_line(err)) from None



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

"""The one loader of gait (k1) and perching (k2) files, for the CLI and scripts.

Accepted gait specifications (:func:`load_k1_deg`, :func:`load_gait`):

* ``"paper"``: the paper's k1 (eq. ``optimized_parameters``);
* a JSON object ``{"k1_deg": [11 angles]}``, or a bare JSON list of the 11 angles;
* a result of ``aerobat optimize gait`` (``{"problem": "gait", "params": {"k1_deg": ...}}``);
* its checkpoint (``….checkpoint.json``: ``{"best_x": [...], "settings": {"problem": {"kind": "gait"}}}``).

Accepted perching specifications (:func:`load_perching`):

* ``"paper"``: the paper's k2 (eq. ``optimized_parameters_2``);
* a JSON object ``{"t0": s, "d_deg": [4 angles]}``, or ``{"k2": {"t0": ..., "d_deg": ...}}``,
  or ``{"k2": [t0, dp, dm, de, df]}``;
* a result of ``aerobat optimize perch`` or its checkpoint.

k1 = [θ̄p, θ̄m, θ̄e, θ̄f, Ap, Am, Ae, Af, φm, φe, φf] in degrees; k2 = t0 in s and
d = [dp, dm, de, df] in degrees.  Every error is a :class:`ValueError` (or
:class:`FileNotFoundError`) whose one-line message names the file and what is
wrong with it.  A small JSON object with a key the loader does not know (a typo,
or a setting these files cannot carry, such as a frequency) is refused, naming the
key and the known keys, rather than run without it; results and checkpoints of
``aerobat optimize`` are recognised by their shape and read as they are.
Pure package code: no argparse, no MuJoCo.
"""

from __future__ import annotations

import difflib
import json
import math
from pathlib import Path

import numpy as np

from .gait import FlappingGait
from .params import PAPER_K1_DEG, PAPER_K2

__all__ = ["load_k1_deg", "load_gait", "load_perching", "read_json", "GAIT_KEYS", "PERCH_KEYS", "K2_KEYS"]

GAIT_KEYS = ("k1_deg",)
"""The keys of a small gait file: k1 in degrees (11 angles)."""
PERCH_KEYS = ("k2", "t0", "d_deg")
"""The keys of a small perching file: ``k2``, or ``t0`` (s) with ``d_deg`` (4 angles)."""
K2_KEYS = ("t0", "d_deg")
"""The keys of a ``k2`` object: ``t0`` (s) and ``d_deg`` (4 angles, deg)."""

_GAIT_FORMS = "'paper', a JSON object with 'k1_deg' (11 angles, deg), or an `aerobat optimize gait` result"
_PERCH_FORMS = ("'paper', a JSON object with 't0' (s) and 'd_deg' (4 angles, deg) or 'k2', "
                "or an `aerobat optimize perch` result")


def read_json(path: str | Path, what: str, forms: str = "") -> object:
    """Parse a JSON file; one-line errors that name the file.

    Args:
        path: the file.
        what: what the file should hold, for the messages (e.g. "gait file").
        forms: the accepted forms, appended to the not-found message.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a directory, unreadable, not UTF-8, or not JSON (with line and column).
    """
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{p}: is a directory, expected a {what} (JSON)")
    if not p.is_file():
        raise FileNotFoundError(f"{what} not found: {p}" + (f" (use {forms})" if forms else ""))
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{p}: not JSON (not UTF-8 text; expected a {what})") from None
    except OSError as err:
        raise ValueError(f"{p}: cannot read it ({err.strerror or err})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        hint = ""
        if p.name.endswith(".jsonl"):
            hint = "; this is an evaluation log, pass the result .json or its .checkpoint.json"
        raise ValueError(f"{p}: not JSON (line {err.lineno}, col {err.colno}: {err.msg}){hint}") from None
    except RecursionError:
        raise ValueError(f"{p}: not usable JSON (nested too deeply)") from None


def _numbers(src: str, field: str, value: object, n: int, unit: str) -> np.ndarray:
    """``value`` as n finite floats, else a ValueError naming ``src`` and ``field``."""
    ok = (isinstance(value, (list, tuple)) and len(value) == n
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value))
    if not ok:
        got = f"a list of {len(value)}" if isinstance(value, (list, tuple)) else type(value).__name__
        if isinstance(value, (list, tuple)) and len(value) == n:
            got = "a list holding non-numbers"
        raise ValueError(f"{src}: '{field}' must be a list of {n} numbers ({unit}), got {got}")
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{src}: '{field}' must be finite, got {arr.tolist()}")
    return arr


def _refuse_unknown_keys(src: str, where: str, data: dict, known: tuple[str, ...], what: str) -> None:
    """A ValueError naming the keys of ``data`` not in ``known`` (with the nearest known key for a typo)."""
    unknown = [k for k in data if k not in known]
    if not unknown:
        return
    near = [m[0] for k in unknown if (m := difflib.get_close_matches(str(k), known, n=1, cutoff=0.6))]
    hint = f"; did you mean {' and '.join(repr(m) for m in near)}?" if near else ""
    raise ValueError(f"{src}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(repr(k) for k in unknown)}"
                     f"{where} (the keys of {what}: {', '.join(repr(k) for k in known)}; nothing else is read){hint}")


def _kind(data: dict) -> str | None:
    """'gait' / 'perch' for an ``aerobat optimize`` result or checkpoint, else None."""
    if isinstance(data.get("problem"), str) and "params" in data:
        return data["problem"]
    settings = data.get("settings")
    if "best_x" in data and isinstance(settings, dict) and isinstance(settings.get("problem"), dict):
        kind = settings["problem"].get("kind")
        return kind if isinstance(kind, str) else None
    return None


def load_k1_deg(spec: str | Path) -> np.ndarray:
    """k1 (11,), degrees, from ``"paper"`` or a file (see the module docstring)."""
    if str(spec) == "paper":
        return np.array(PAPER_K1_DEG, dtype=float)
    src = str(spec)
    data = read_json(spec, "gait file", _GAIT_FORMS)
    if isinstance(data, list):
        if len(data) == 11:
            return _numbers(src, "k1_deg", data, 11, "deg")
        raise ValueError(f"{src}: a JSON list of {len(data)} items, expected 11 k1 angles (deg), "
                         f"an object with 'k1_deg' or an `aerobat optimize gait` result")
    if not isinstance(data, dict):
        raise ValueError(f"{src}: a JSON {type(data).__name__}, expected an object with 'k1_deg' "
                         f"or an `aerobat optimize gait` result")
    kind = _kind(data)
    if kind == "perch":
        raise ValueError(f"{src}: an `aerobat optimize perch` result (k2, not k1): "
                         f"it is a perching file, not a gait file")
    if kind == "gait":
        if "params" in data:
            params = data["params"]
            if not isinstance(params, dict) or "k1_deg" not in params:
                raise ValueError(f"{src}: an `aerobat optimize gait` result without 'params.k1_deg'")
            return _numbers(src, "params.k1_deg", params["k1_deg"], 11, "deg")
        return _numbers(src, "best_x", data["best_x"], 11, "deg")
    if kind is not None:
        raise ValueError(f"{src}: an `aerobat optimize` result of unknown problem {kind!r}, expected 'gait'")
    if "k1_deg" in data:
        _refuse_unknown_keys(src, "", data, GAIT_KEYS, "a gait file")
        return _numbers(src, "k1_deg", data["k1_deg"], 11, "deg")
    if "k1" in data or "k1_rad" in data:
        raise ValueError(f"{src}: has no 'k1_deg'; give k1 in degrees as 'k1_deg' (11 angles)")
    raise ValueError(f"{src}: has no 'k1_deg'; expected {_GAIT_FORMS}")


def load_gait(spec: str | Path) -> FlappingGait:
    """The :class:`~aerobat_mj.gait.FlappingGait` of ``"paper"`` or a gait/result file."""
    if str(spec) == "paper":
        return FlappingGait.paper()
    return FlappingGait.from_k1(load_k1_deg(spec))


def _k2_object(src: str, field: str, k2: object) -> tuple[float, np.ndarray]:
    if isinstance(k2, (list, tuple)):
        k = _numbers(src, field, k2, 5, "t0 in s, then dp, dm, de, df in deg")
        return float(k[0]), k[1:]
    if not isinstance(k2, dict):
        raise ValueError(f"{src}: '{field}' must be an object with 't0' and 'd_deg' or a list of 5 numbers, "
                         f"got {type(k2).__name__}")
    if field == "k2":  # a small file's k2 object (a result's params.k2 is the optimiser's record, read as it is)
        _refuse_unknown_keys(src, " in 'k2'", k2, K2_KEYS, "a k2 object")
    missing = [k for k in ("t0", "d_deg") if k not in k2]
    if missing:
        where = "" if field == "" else f"'{field}' "
        raise ValueError(f"{src}: {where}has no {' or '.join(repr(m) for m in missing)}; expected {_PERCH_FORMS}")
    pre = f"{field}." if field else ""
    t0 = k2["t0"]
    if isinstance(t0, bool) or not isinstance(t0, (int, float)) or not math.isfinite(t0):
        raise ValueError(f"{src}: '{pre}t0' must be a finite number of seconds, got {t0!r}")
    return float(t0), _numbers(src, f"{pre}d_deg", k2["d_deg"], 4, "deg")


def load_perching(spec: str | Path) -> tuple[float, np.ndarray]:
    """(t0 in s, d (4,) in degrees) from ``"paper"`` or a perching/result file (see the module docstring)."""
    if str(spec) == "paper":
        return float(PAPER_K2[0]), np.array(PAPER_K2[1], dtype=float)
    src = str(spec)
    data = read_json(spec, "perching file", _PERCH_FORMS)
    if not isinstance(data, dict):
        raise ValueError(f"{src}: a JSON {type(data).__name__}, expected an object with 'k2' "
                         f"(or 't0' and 'd_deg') or an `aerobat optimize perch` result")
    kind = _kind(data)
    if kind == "gait":
        raise ValueError(f"{src}: an `aerobat optimize gait` result (k1, not k2): "
                         f"it is a gait file, not a perching file")
    if kind == "perch":
        if "params" in data:
            params = data["params"]
            if not isinstance(params, dict) or "k2" not in params:
                raise ValueError(f"{src}: an `aerobat optimize perch` result without 'params.k2'")
            return _k2_object(src, "params.k2", params["k2"])
        return _k2_object(src, "best_x", data["best_x"])
    if kind is not None:
        raise ValueError(f"{src}: an `aerobat optimize` result of unknown problem {kind!r}, expected 'perch'")
    if "k2" in data:
        _refuse_unknown_keys(src, "", data, ("k2",), "a perching file with 'k2'")
        return _k2_object(src, "k2", data["k2"])
    if "t0" in data or "d_deg" in data:
        _refuse_unknown_keys(src, "", data, K2_KEYS, "a perching file")
        return _k2_object(src, "", data)
    raise ValueError(f"{src}: has no 'k2'; expected {_PERCH_FORMS}")

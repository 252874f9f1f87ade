"""The one layout table of the ``aerobat.gait_constraint`` plugin's per-simulation state.

Each instance of the plugin keeps its gait in ``plugin_state`` (:data:`NSTATE` numbers), so one
``mujoco.rollout`` or ``mujoco.batch.Batch`` call can hold a population of different gaits.  The
table :data:`FIELDS` below is the only definition of that layout:

- the C plugin gets it as a generated header (:func:`header_text`, written by ``build.py`` into the
  build's temporary folder before compiling, so the source tree holds no second copy that could
  go stale; the library exports :func:`signature`'s string as ``aerobat_gait_state_layout``, which
  the tests compare with this table);
- Python gets its sizes and offsets (:data:`NSTATE`, :data:`GAIT_SIZE`, :data:`OFFSET`) and
  :func:`pack` / :func:`unpack`, which ``aerobat_mj.constraint.gait_state`` and the model
  constants use.

The state holds three parts: the gait (:data:`GAIT_FIELDS`, what ``gait_state`` writes from a gait's
``plugin_fields()``), then the servo law's gains (:data:`SERVO_FIELDS`, set from the config on
reset), then the servo law's command shaping (:data:`COMMAND_FIELDS`: a fade-out of the flapping and
a ramped joint offset, 0 on reset, i.e. off; the Gymnasium env sets them).  Units are SI with angles
in radians.

Pure Python and numpy (no MuJoCo, no other module of this package), so the build can load this
file by its path, and ``python -m aerobat_mj.native.layout`` prints the header.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["Field", "GAIT_FIELDS", "SERVO_FIELDS", "COMMAND_FIELDS", "FIELDS", "OFFSET", "SIZE", "GAIT_SIZE", "NSTATE",
           "HEADER_NAME", "pack", "unpack", "signature", "header_text", "markdown_table"]


@dataclass(frozen=True)
class Field:
    """One field of the state: its ``plugin_fields`` key, the C enum name of its offset, its size
    (numbers), unit and meaning."""

    name: str
    c_name: str
    size: int
    unit: str
    meaning: str


GAIT_FIELDS: tuple[Field, ...] = (
    Field("k1", "S_K1", 11, "rad",
          "k1 of eq. optimizer_parameters: [mean_p mean_m mean_e mean_f A_p A_m A_e A_f phi_m phi_e phi_f]"),
    Field("frequency_hz", "S_FREQ", 1, "Hz", "flapping frequency f"),
    Field("perching", "S_PERCH", 1, "0/1", "1: add the perching offset of eq. offset_trajectory"),
    Field("t0", "S_T0", 1, "s", "start of the perching offset"),
    Field("T", "S_T", 1, "s", "ramp time of the perching offset, > 0"),
    Field("d", "S_D", 4, "rad", "perching offset amplitudes [d_p d_m d_e d_f] (left wing)"),
    Field("right_sign", "S_RIGHT", 1, "+-1", "sign of the offset on the right wing: -1 paper, +1 mirror"),
    Field("closed", "S_CLOSED", 1, "0/1", "1: closed loop of eq. optimization_2_constraints, 0: open loop"),
    Field("kp", "S_KP", 1, "1/s^2", "closed-loop position gain"),
    Field("kd", "S_KD", 1, "1/s", "closed-loop rate gain"),
    Field("feedforward", "S_FF", 1, "0/1", "1: add theta_ddot_r in the closed loop"),
    Field("shift", "S_SHIFT", 1, "s",
          "time shift of the flapping base: theta_base(t + shift); the offset and the loop are not shifted"),
)
"""The gait: the fields ``aerobat_mj.constraint.gait_state`` packs from ``gait.plugin_fields``."""

SERVO_FIELDS: tuple[Field, ...] = (
    Field("servo_kp", "S_SKP", 8, "N*m/rad", "servo law: position gains, paper joint order"),
    Field("servo_inertia", "S_SI", 8, "kg*m^2", "servo law: acceleration feed-forward inertias, paper order"),
)
"""The servo law's gains (law="servo"), after the gait; set from the config on every reset."""

COMMAND_FIELDS: tuple[Field, ...] = (
    Field("fade_t0", "S_FADE_T0", 1, "s",
          "servo law: start of the fade-out of the flapping base's oscillation about its mean"),
    Field("fade_T", "S_FADE_T", 1, "s",
          "servo law: fade duration (C2 smoothstep of (t - fade_t0)/fade_T); 0: no fade"),
    Field("offset_prev", "S_OPREV", 8, "rad", "servo law: joint offset at the ramp's start, paper order"),
    Field("offset_next", "S_ONEXT", 8, "rad", "servo law: joint offset at the ramp's end, paper order"),
    Field("ramp_t", "S_RAMP_T0", 1, "s", "servo law: start time of the offset ramp"),
    Field("ramp_T", "S_RAMP_T", 1, "s",
          "servo law: duration of the offset ramp (its rate is velocity feed-forward); 0: no offset"),
)
"""The servo law's command shaping (law="servo"), after the gains; 0 on every reset (no fade, no
offset: the servo law of the gait alone).  The Gymnasium env writes them per member and control step:
its base target's fade after t0, and the action's linear ramp from the previous offset to the new one."""

FIELDS: tuple[Field, ...] = GAIT_FIELDS + SERVO_FIELDS + COMMAND_FIELDS
"""The whole state, in order."""


def _offsets(fields) -> dict[str, int]:
    out, k = {}, 0
    for f in fields:
        out[f.name] = k
        k += f.size
    return out


OFFSET: dict[str, int] = _offsets(FIELDS)
"""Where each field starts in an instance's state."""
SIZE: dict[str, int] = {f.name: f.size for f in FIELDS}
"""Each field's number of values."""
GAIT_SIZE: int = sum(f.size for f in GAIT_FIELDS)
"""Numbers in the gait part (the first :data:`GAIT_SIZE` of the state)."""
NSTATE: int = sum(f.size for f in FIELDS)
"""Numbers in an instance's whole state (``model.plugin_statenum`` of the instance)."""
HEADER_NAME = "gait_state.h"
"""The generated header's file name (``#include``-d by gait_constraint.c)."""


def pack(values: Mapping[str, object], fields: tuple[Field, ...] = GAIT_FIELDS) -> np.ndarray:
    """The state of ``fields`` (default: the gait part, :data:`GAIT_SIZE` numbers) from ``values``,
    a mapping of every field's name to its value (a number, a bool, or ``size`` numbers).

    Raises:
        ValueError: a field is missing, unknown, of the wrong size or not finite (one line).
    """
    names = {f.name for f in fields}
    missing = [f.name for f in fields if f.name not in values]
    unknown = sorted(set(values) - names)
    if missing or unknown:
        raise ValueError(f"gait plugin state: missing fields {missing}, unknown fields {unknown}")
    out = np.empty(sum(f.size for f in fields))
    k = 0
    for f in fields:
        v = np.asarray(values[f.name], dtype=float).reshape(-1)
        if v.size != f.size or not np.all(np.isfinite(v)):
            raise ValueError(f"gait plugin state: field {f.name!r} must be {f.size} finite number(s) "
                             f"({f.unit}), got {values[f.name]!r}")
        out[k:k + f.size] = v
        k += f.size
    return out


def unpack(state, fields: tuple[Field, ...] | None = None) -> dict[str, float | np.ndarray]:
    """The fields of ``state``, one instance's state laid out as ``fields`` (default: by its size,
    the whole state, :data:`NSTATE` numbers, or its gait part, :data:`GAIT_SIZE`): a float for a
    one-number field, an array otherwise.

    Raises:
        ValueError: ``state`` does not have the layout's size.
    """
    s = np.asarray(state, dtype=float).reshape(-1)
    if fields is None:
        fields = GAIT_FIELDS if s.size == GAIT_SIZE else FIELDS
    n = sum(f.size for f in fields)
    if s.size != n:
        raise ValueError(f"gait plugin state must have {n} numbers, got {s.size}")
    out: dict[str, float | np.ndarray] = {}
    k = 0
    for f in fields:
        out[f.name] = float(s[k]) if f.size == 1 else s[k:k + f.size].copy()
        k += f.size
    return out


def signature() -> str:
    """The layout as one line, ``name@offset+size,...;NSTATE=n``: what the library embeds."""
    return ",".join(f"{f.name}@{OFFSET[f.name]}+{f.size}" for f in FIELDS) + \
        f";GAIT_SIZE={GAIT_SIZE};NSTATE={NSTATE}"


def header_text() -> str:
    """The C header the plugin is compiled with: the offsets of every field, NSTATE_GAIT, NSTATE and
    the layout signature (``AEROBAT_GAIT_STATE_LAYOUT``)."""
    width = max(len("NSTATE_GAIT"), *(len(f.c_name) for f in FIELDS))
    rows = [f"  {f.c_name + ' =':<{width + 2}} {OFFSET[f.name]:2d},  // {f.size} x {f.unit}: {f.meaning}"
            for f in FIELDS]
    return "\n".join([
        "// The aerobat.gait_constraint plugin's state layout: GENERATED from aerobat_mj/native/layout.py",
        "// by build.py before every compile.  Do not edit; change the table in layout.py.",
        "#ifndef AEROBAT_MJ_NATIVE_GAIT_STATE_H_",
        "#define AEROBAT_MJ_NATIVE_GAIT_STATE_H_",
        "",
        "// offsets into an instance's plugin_state (field size x unit: meaning)",
        "enum {",
        *rows,
        f"  {'NSTATE_GAIT =':<{width + 2}} {GAIT_SIZE:2d},  // numbers in the gait part (what gait_state writes)",
        f"  {'NSTATE =':<{width + 2}} {NSTATE:2d}   // numbers in an instance's state",
        "};",
        "",
        f'#define AEROBAT_GAIT_STATE_LAYOUT "{signature()}"',
        "",
        "#endif  // AEROBAT_MJ_NATIVE_GAIT_STATE_H_",
        "",
    ])


def markdown_table() -> str:
    """The table as Markdown (docs/PLUGINS.md holds it verbatim; a test keeps the two equal)."""
    rows = ["| offset | size | field (`plugin_fields` key) | C offset | unit | meaning |",
            "|---:|---:|---|---|---|---|"]
    for f in FIELDS:
        rows.append(f"| {OFFSET[f.name]} | {f.size} | `{f.name}` | `{f.c_name}` | {f.unit} | {f.meaning} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":  # pragma: no cover
    sys.stdout.write(header_text())

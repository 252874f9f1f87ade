"""The native MuJoCo engine plugins of aerobat-mj, and the loader that registers them.

One C file per plugin lives in this folder (``strip_aero.c``: ``aerobat.strip_aero``, the wing
aerodynamics; ``gait_constraint.c``: ``aerobat.gait_constraint``, the exact constraint and the servo
law), with ``config.h`` (their shared config readers) and ``layout.py`` (the one table of the gait
plugin's state, from which the build generates the C header); ``build.py`` compiles them at install
time into ``libaerobat_mj_plugins.so`` beside this file.  docs/PLUGINS.md documents both plugins.
:func:`register` loads that library into MuJoCo.  It runs

- when ``import mujoco`` runs, through the ``mujoco.plugins`` entry point, so that any script or
  tool that imports only ``mujoco`` (``python -m mujoco.viewer``, ``mujoco.rollout``, ...) can load
  ``models/aerobat_aero.xml``;
- when this package's MuJoCo modules are imported.

A library built for another MuJoCo release is never loaded (its SONAME names the exact version,
and loading it could crash): :func:`status` then says why, and the package falls back to its Python
aerodynamics with a one-line notice.  Rebuild with ``pip install -e .`` (or
``python -m aerobat_mj.native.build``).
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

__all__ = ["PLUGIN_NAMES", "LIBRARY_PATH", "FILE_AIRSPEED", "NativeStatus", "register", "status", "available",
           "require", "notice_once", "NativeUnavailableError"]

HERE = Path(__file__).resolve().parent
LIBRARY_PATH = Path(os.environ.get("AEROBAT_MJ_NATIVE_LIB") or HERE / "libaerobat_mj_plugins.so")
"""The compiled plugins: where the build puts them, or ``$AEROBAT_MJ_NATIVE_LIB`` (for example the
sanitizer build of ``scripts/sanitize.sh``); ``build_info.json`` sits beside it."""
PLUGIN_NAMES = ("aerobat.strip_aero", "aerobat.gait_constraint")
"""The MuJoCo plugins the library registers."""
_BUILD_INFO = LIBRARY_PATH.parent / "build_info.json"

FILE_AIRSPEED = {"aerobat_aero.xml": 15.0, "aerobat_flight.xml": 20.0}
"""The ``airspeed`` config (m/s) of the committed standalone files' ``aerobat.strip_aero`` instance:
the airspeed up to which a world's timestep and integrator must integrate the air stably, or the
plugin refuses the world (docs/PLUGINS.md).  Each is above the largest airspeed measured in 10 s of
its file at its own step: 10.6 m/s for ``aerobat_aero.xml`` under random ctrl (falling, feathering
spinning), 17.2 m/s for ``aerobat_flight.xml`` flapping the paper's gait; each still admits the
file's own options (implicitfast 0.2 ms: up to 19.3 m/s; RK4 0.2 ms: up to 26.8 m/s).  The files
are ``model.aero_model_xml(airspeed=15)`` and ``model.flight_model_xml(airspeed=20)``."""


class NativeUnavailableError(RuntimeError):
    """The native plugins are not built, or were built for another MuJoCo version."""


@dataclass(frozen=True)
class NativeStatus:
    """Whether the native plugins are registered, and if not, why (one line)."""

    loaded: bool
    reason: str
    library: str
    built_for: str | None
    mujoco: str | None

    def __str__(self) -> str:
        return self.reason


_STATUS: NativeStatus | None = None
_NOTICED = False


def _mujoco_version() -> str | None:
    mujoco = sys.modules.get("mujoco")
    if mujoco is None:
        import mujoco  # noqa: F401  (the caller asked for the plugins: MuJoCo is needed)

        mujoco = sys.modules["mujoco"]
    try:
        return str(mujoco.mj_versionString())
    except AttributeError:  # pragma: no cover - a partially imported mujoco
        return getattr(mujoco, "__version__", None)


def _try_register() -> NativeStatus:
    lib = str(LIBRARY_PATH)
    current = _mujoco_version()
    if not LIBRARY_PATH.is_file():
        return NativeStatus(False, f"native plugins not built ({lib} is missing; a C compiler is needed "
                                   "at install: reinstall with `pip install -e .`)", lib, None, current)
    try:
        built_for = json.loads(_BUILD_INFO.read_text())["mujoco"]
    except (OSError, ValueError, KeyError, TypeError):
        return NativeStatus(False, f"native plugins have no valid {_BUILD_INFO.name}; rebuild with "
                                   "`python -m aerobat_mj.native.build`", lib, None, current)
    if built_for != current:
        return NativeStatus(False, f"native plugins were built for MuJoCo {built_for} but MuJoCo {current} "
                                   "is installed; rebuild with `pip install -e .` or "
                                   "`python -m aerobat_mj.native.build`", lib, built_for, current)
    import mujoco

    already = _registered_names(mujoco)
    if all(n in already for n in PLUGIN_NAMES):
        return NativeStatus(True, f"native plugins {', '.join(PLUGIN_NAMES)} registered", lib, built_for,
                            current)
    try:
        mujoco.mj_loadPluginLibrary(lib)
    except Exception as err:  # noqa: BLE001 - a loader failure must never crash an import
        return NativeStatus(False, f"native plugins failed to load from {lib}: {err}", lib, built_for, current)
    missing = [n for n in PLUGIN_NAMES if n not in _registered_names(mujoco)]
    if missing:
        return NativeStatus(False, f"{lib} loaded but did not register {missing}; rebuild it", lib, built_for,
                            current)
    return NativeStatus(True, f"native plugins {', '.join(PLUGIN_NAMES)} registered", lib, built_for, current)


def _registered_names(mujoco) -> set[str]:
    """Names of the engine plugins MuJoCo has registered (probed by compiling a tiny model)."""
    names = set()
    for name in PLUGIN_NAMES:
        xml = (f'<mujoco><extension><plugin plugin="{name}"/></extension>'
               '<worldbody><body><freejoint/><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>'
               '</body></worldbody></mujoco>')
        try:
            spec = mujoco.MjSpec.from_string(xml)
            spec.compile()
            names.add(name)
        except Exception:  # noqa: BLE001 - "unknown plugin" is the answer we probe for
            pass
    return names


def register() -> NativeStatus:
    """Load the native plugins into MuJoCo once per process (idempotent, never raises).

    The ``mujoco.plugins`` entry point calls this while ``import mujoco`` runs.
    """
    global _STATUS
    if _STATUS is None or not _STATUS.loaded:
        if os.environ.get("AEROBAT_MJ_NO_NATIVE"):
            _STATUS = NativeStatus(False, "native plugins disabled by AEROBAT_MJ_NO_NATIVE", str(LIBRARY_PATH),
                                   None, None)
        else:
            _STATUS = _try_register()
    return _STATUS


def status() -> NativeStatus:
    """The native plugins' status (registering them first if that has not been tried)."""
    return register()


def available() -> bool:
    """True if the native plugins are registered in this process."""
    return register().loaded


def require() -> None:
    """Raise :class:`NativeUnavailableError` (one line: why, and the fix) unless the plugins are loaded."""
    st = register()
    if not st.loaded:
        raise NativeUnavailableError(st.reason)


def notice_once() -> None:
    """Print, once per process, the one-line notice that the Python path replaces the plugins."""
    global _NOTICED
    st = register()
    if not st.loaded and not _NOTICED:
        _NOTICED = True
        print(f"aerobat_mj: {st.reason}; using the Python aerodynamics instead", file=sys.stderr)

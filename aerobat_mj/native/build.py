"""Compile the native MuJoCo engine plugins against the installed ``mujoco`` wheel.

Used by the package's build hook (``hatch_build.py``, run by ``pip install``) and by
``python -m aerobat_mj.native.build`` (for example ``--sanitize`` for an AddressSanitizer build).
It needs only a C compiler (``$CC``, else ``cc``) and the headers and shared library that the
``mujoco`` wheel ships; it imports nothing else of this package, so the build hook can load it
by path.

The library links against the wheel's versioned ``libmujoco.so.<version>`` (MuJoCo's SONAME
carries the patch version, and Python loads libmujoco with RTLD_LOCAL, so the plugin must name
that exact file).  Beside the library, ``build_info.json`` records the MuJoCo version it was
built for; :mod:`aerobat_mj.native` refuses to load a library built for another version.

Before compiling, the gait plugin's state header (``gait_state.h``) is generated from the layout
table of ``layout.py`` (loaded by its path too) into the build's temporary folder, which is on the
include path: the table is the only copy in the source tree, so the header can never go stale, and
the library embeds the layout it was built with (``aerobat_gait_state_layout``, which the tests
compare with the table).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

__all__ = ["SOURCES", "LIBRARY_NAME", "BUILD_INFO_NAME", "mujoco_dist", "build", "main"]

HERE = Path(__file__).resolve().parent
SOURCES = ("strip_aero.c", "gait_constraint.c")
"""The plugin sources, one file per plugin, in this folder."""
LIBRARY_NAME = "libaerobat_mj_plugins.so"
BUILD_INFO_NAME = "build_info.json"

_WARNINGS = ["-Wall", "-Wextra", "-Wno-unused-parameter"]


def mujoco_dist() -> tuple[Path, Path, str]:
    """(include dir, versioned libmujoco path, version) of the importable ``mujoco`` wheel.

    Found without importing mujoco (the build environment may not be able to load it).
    """
    spec = importlib.util.find_spec("mujoco")
    if spec is None or spec.origin is None:
        raise RuntimeError("the mujoco package is not installed in this environment")
    root = Path(spec.origin).parent
    include = root / "include"
    libs = sorted(root.glob("libmujoco.so.*"))
    if not (include / "mujoco" / "mujoco.h").is_file() or not libs:
        raise RuntimeError(f"{root} has no MuJoCo headers or libmujoco.so.*: is it the PyPI wheel?")
    lib = libs[-1]
    version = lib.name[len("libmujoco.so."):]
    return include, lib, version


def _load_layout():
    """``layout.py`` of this folder, loaded by its path (the build imports nothing of the package)."""
    spec = importlib.util.spec_from_file_location("_aerobat_native_layout", HERE / "layout.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the class is created
    spec.loader.exec_module(mod)
    return mod


def build(out_dir: str | Path = HERE, *, sanitize: bool = False, cc: str | None = None,
          quiet: bool = False) -> Path:
    """Compile the plugins into ``out_dir/LIBRARY_NAME`` (written atomically); return its path.

    Args:
        out_dir: destination folder (default: this package folder, as an editable install needs).
        sanitize: build with ``-fsanitize=address,undefined`` (for the sanitizer run of the tests;
            such a library must be loaded with the ASan runtime preloaded).
        cc: the C compiler (default ``$CC`` or ``cc``).
        quiet: do not echo the compiler command.

    Raises:
        RuntimeError: no compiler, no MuJoCo headers, or a compile error (the message says which).
    """
    include, lib, version = mujoco_dist()
    compiler = shlex.split(cc or os.environ.get("CC") or "cc")
    if shutil.which(compiler[0]) is None:
        raise RuntimeError(f"no C compiler found ({compiler[0]!r}); install gcc or set CC")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / LIBRARY_NAME
    flags = ["-std=c11", "-fPIC", "-shared", "-O3", "-fno-math-errno", "-fno-fast-math", *_WARNINGS]
    if sanitize:
        flags += ["-O1", "-g", "-fno-omit-frame-pointer", "-fsanitize=address,undefined",
                  "-fno-sanitize-recover=undefined"]
    fd, tmp = tempfile.mkstemp(prefix=f".{LIBRARY_NAME}.", suffix=".tmp", dir=out_dir)
    os.close(fd)
    layout = _load_layout()
    try:
        with tempfile.TemporaryDirectory(prefix="aerobat-native-include-") as generated:
            (Path(generated) / layout.HEADER_NAME).write_text(layout.header_text())
            cmd = [*compiler, *flags, f"-I{generated}", f"-I{include}", *[str(HERE / s) for s in SOURCES],
                   "-o", tmp, f"-L{lib.parent}", f"-l:{lib.name}", "-lm"]
            if not quiet:
                print("+", " ".join(shlex.quote(c) for c in cmd), file=sys.stderr)
            proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the native plugins failed:\n{proc.stderr.strip()}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    info = {"mujoco": version, "libmujoco": lib.name, "sanitize": sanitize,
            "compiler": compiler[0], "sources": list(SOURCES), "gait_state_layout": layout.signature()}
    info_tmp = out_dir / f".{BUILD_INFO_NAME}.tmp"
    info_tmp.write_text(json.dumps(info, indent=2) + "\n")
    os.replace(info_tmp, out_dir / BUILD_INFO_NAME)
    return target


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m aerobat_mj.native.build",
                                description="Compile aerobat-mj's native MuJoCo plugins.")
    p.add_argument("--out", default=str(HERE), help="destination folder (default: %(default)s)")
    p.add_argument("--sanitize", action="store_true",
                   help="build with -fsanitize=address,undefined (see scripts/sanitize.sh)")
    args = p.parse_args(argv)
    try:
        path = build(args.out, sanitize=args.sanitize)
    except RuntimeError as err:
        print(f"aerobat_mj.native.build: error: {err}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

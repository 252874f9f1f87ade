"""Hatchling build hook: compile the native MuJoCo plugins (aerobat_mj/native/*.c) at install.

A hook of a few lines calling the C compiler is the simplest robust build here: the plugins are
one C file each with no dependency but MuJoCo's headers and library, which the ``mujoco`` wheel in
the build environment provides (pinned in ``[build-system] requires`` to the runtime version), so
CMake or scikit-build-core would add a toolchain layer and nothing else.

- Editable installs (``pip install -e .``) write the library into the source tree, where the
  package loads it from.
- Wheels carry it as package data and get a platform tag.
- No compiler, or a failed compile: the install still succeeds, with a one-line notice, and the
  package uses its Python aerodynamics (``aerobat_mj.native.status()`` says why).
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
from pathlib import Path

from hatchling.builders.hooks.plugin.interface import BuildHookInterface


def _load_build_module(root: Path):
    path = root / "aerobat_mj" / "native" / "build.py"
    spec = importlib.util.spec_from_file_location("_aerobat_native_build", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class NativePluginsHook(BuildHookInterface):
    PLUGIN_NAME = "custom"

    def initialize(self, version: str, build_data: dict) -> None:
        if self.target_name != "wheel":
            return
        root = Path(self.root)
        build = _load_build_module(root)
        editable = version == "editable"
        out = root / "aerobat_mj" / "native" if editable else Path(tempfile.mkdtemp(prefix="aerobat-native-"))
        try:
            lib = build.build(out, quiet=True)
        except Exception as err:  # noqa: BLE001 - the package must install without a compiler
            first = str(err).splitlines()[0]
            print(f"aerobat-mj: native plugins not built ({first}); the Python aerodynamics will be used",
                  file=sys.stderr)
            return
        if not editable:
            build_data["force_include"][str(lib)] = f"aerobat_mj/native/{build.LIBRARY_NAME}"
            info = lib.parent / build.BUILD_INFO_NAME
            build_data["force_include"][str(info)] = f"aerobat_mj/native/{build.BUILD_INFO_NAME}"
            build_data["pure_python"] = False
            build_data["infer_tag"] = True

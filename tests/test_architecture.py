"""The house rules of ../shared/ARCHITECTURE.md, checked on the source: imports point one way, no
import cycles, short functions, and the README's Layout section lists the tree.

The import graph is read from the source (module-level ``import``/``from`` statements, including
those under ``if TYPE_CHECKING`` and ``try``; function-local imports are listed separately and may
not hide a cycle either)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "aerobat_mj"
MAX_FUNCTION_LINES = 100

# Modules of the physics layer: they never import the engine, the studies, rendering or the CLI.
PHYSICS = ("params", "coefficients", "model", "gait", "so3", "aero", "constraint", "momentum", "trajectory")
ABOVE_PHYSICS = ("engine", "sim", "batch", "control", "optimize", "studies", "validate", "envs", "render", "plots",
                 "view", "cli", "limit_cycle", "perturbation", "executors")
ABOVE_ENGINE = ("control", "optimize", "studies", "validate", "envs", "render", "plots", "view", "cli", "limit_cycle")


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(mod: str, node: ast.ImportFrom, is_pkg: bool) -> list[str]:
    if node.level == 0:
        base = node.module or ""
        names = [base] if base.startswith("aerobat_mj") else []
    else:
        parts = mod.split(".")
        anchor = parts if is_pkg else parts[:-1]
        anchor = anchor[:len(anchor) - (node.level - 1)]
        base = ".".join(anchor + ([node.module] if node.module else []))
        names = [base]
    out = []
    for n in names:
        out.append(n)
        for alias in node.names:  # "from . import x" imports the submodule x
            out.append(f"{n}.{alias.name}")
    return out


def _graph() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """(module-level imports, function-local imports) between the package's modules."""
    modules = {_module_name(p): p for p in PKG.rglob("*.py")}
    top: dict[str, set[str]] = {m: set() for m in modules}
    local: dict[str, set[str]] = {m: set() for m in modules}
    for mod, path in modules.items():
        tree = ast.parse(path.read_text())
        is_pkg = path.name == "__init__.py"
        in_function = set()
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                in_function.update(id(n) for n in ast.walk(fn) if n is not fn)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                targets = _resolve(mod, node, is_pkg)
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names if a.name.startswith("aerobat_mj")]
            else:
                continue
            targets = [t for t in targets if t in modules and t != mod]
            (local if id(node) in in_function else top)[mod].update(targets)
    return top, local


def _layer(mod: str) -> str:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_no_import_cycles():
    top, local = _graph()
    both = {m: top[m] | local[m] for m in top}
    # packages import their submodules; a submodule importing its own package __init__ is not a cycle
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(both[m]):
            if n == m or (m.startswith(n + ".")):
                continue
            if state.get(n) == 1:
                cycle = stack[stack.index(n):] + [n]
                raise AssertionError(f"import cycle: {' -> '.join(cycle)}")
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(both):
        if m not in state:
            visit(m)


def test_imports_point_down():
    top, local = _graph()
    bad = []
    for mod in top:
        layer = _layer(mod)
        for n in top[mod] | local[mod]:
            target = _layer(n)
            if layer in PHYSICS and target in ABOVE_PHYSICS:
                bad.append(f"{mod} -> {n}")
            if layer in ("engine", "sim", "batch") and target in ABOVE_ENGINE:
                bad.append(f"{mod} -> {n}")
            if layer == "reference" and target not in ("reference", "params", "gait", "coefficients"):
                bad.append(f"{mod} -> {n} (reference/ shares only params, gait and the coefficient fits)")
    assert not bad, "imports pointing up:\n" + "\n".join(sorted(bad))


def test_functions_are_short():
    long = []
    for path in PKG.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, "functions longer than ~100 lines:\n" + "\n".join(long)


def _layout_entries() -> list[str]:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^## Layout\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    if m is None:
        pytest.fail("README.md has no '## Layout' section")
    return re.findall(r"`(aerobat_mj/[\w/.]+)`", m.group(1))


def test_readme_layout_lists_the_tree():
    entries = _layout_entries()
    listed = {e.rstrip("/") for e in entries}
    missing = []
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(ROOT)
        parent = str(rel.parent)
        if str(rel) not in listed and parent not in listed:
            missing.append(str(rel))
    stale = [e for e in listed if not (ROOT / e).exists()]
    assert not missing, f"README Layout does not list {missing}"
    assert not stale, f"README Layout lists what does not exist: {stale}"


def test_namesake_functions_are_callable_however_their_module_was_imported():
    """``aerobat_mj.validate`` and ``aerobat_mj.limit_cycle`` name a function and its module: whichever the
    package attribute is (importing the submodule rebinds it), calling it calls the function."""
    import subprocess
    import sys

    code = ("import aerobat_mj.validate, aerobat_mj.limit_cycle\n"
            "import aerobat_mj as ab\n"
            "from aerobat_mj.validate import validate\n"
            "from aerobat_mj.limit_cycle import limit_cycle\n"
            "assert callable(ab.validate) and callable(ab.limit_cycle)\n"
            "import aerobat_mj.validate as v\n"
            "assert v.validate is validate\n"
            "try:\n"
            "    ab.limit_cycle(None)\n"
            "except (TypeError, AttributeError, ValueError) as e:\n"
            "    print('called', type(e).__name__)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("called")

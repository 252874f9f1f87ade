#!/usr/bin/env bash
# Build the native plugins with -fsanitize=address,undefined and run the plugin tests against that
# build.  Any memory error or undefined behaviour in the C code aborts the run (non-zero exit).
#   bash scripts/sanitize.sh            # from the project root, after the README's set-up
# Python itself is not instrumented: the sanitizer runtimes are preloaded, leak checking is off
# (the interpreter keeps memory until exit by design), and only the plugin library is checked.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
"$PY" -m aerobat_mj.native.build --sanitize --out "$out" >/dev/null
asan=$(${CC:-cc} -print-file-name=libasan.so)
ubsan=$(${CC:-cc} -print-file-name=libubsan.so)
echo "+ plugin tests against the sanitizer build ($out)"
LD_PRELOAD="$asan $ubsan" \
ASAN_OPTIONS=detect_leaks=0:abort_on_error=1 \
UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1 \
AEROBAT_MJ_NATIVE_LIB="$out/libaerobat_mj_plugins.so" \
  "$PY" -m pytest -q -p no:cacheprovider tests/test_plugin.py "$@"

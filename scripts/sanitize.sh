#!/usr/bin/env bash
# Build the native plugins with -fsanitize=address,undefined and run both plugins' tests against that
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
export LD_PRELOAD="$asan $ubsan" ASAN_OPTIONS=detect_leaks=0:abort_on_error=1 \
  UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1 AEROBAT_MJ_NATIVE_LIB="$out/libaerobat_mj_plugins.so"
# the tests skip where the plugins are not loaded: make sure this build really loads
"$PY" -c "import sys, aerobat_mj.native as n; s = n.status(); print(s); sys.exit(0 if s.loaded else 1)"
echo "+ plugin tests against the sanitizer build ($out)"
# both plugins' own tests, the attach tests (init's refusals, copies), and the engine tests of the gait
# plugin's servo law (native PD)
"$PY" -m pytest -q -p no:cacheprovider tests/test_plugin.py tests/test_gait_plugin.py tests/test_attach.py \
  "tests/test_engine.py::test_servo_law_force_is_the_pd_command" \
  "tests/test_engine.py::test_native_pd_single_run_is_a_batch_of_one_and_the_guard_covers_pd" "$@"

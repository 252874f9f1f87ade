"""Regenerate docs/PERFORMANCE.md: every performance figure from the benchmark scripts and the timed
commands, with the machine and its load beside each figure, so that the table cannot go stale by hand.

    .venv/bin/python scripts/performance_table.py                         # the published table (~30 min)
    .venv/bin/python scripts/performance_table.py --quick --allow-load    # a smoke test (minutes), marked placeholder

What it runs (each in its own process, one after the other):

* the benchmarks ``benchmarks/{engine,plugin,aero_callback,batch,env}.py`` with ``--jsonl``: each
  figure is a ratio against a baseline measured in the same run (medians, interleaved);
* the timed commands whose wall times the README quotes: the exact gait optimisation on the native
  batch and on the process pool, the PD gait optimisation, the perching optimisation (each with the
  settings of its committed result in results/, and checked to reach the same optimum), ``aerobat
  demo``, and ``aerobat validate --cost-duration 2`` (which also gives the reference model's wall time
  per simulated second, :data:`aerobat_mj.validate.REFERENCE_S_PER_SIM_S`);
* with ``--with-studies``, ``benchmarks/studies.py --quick`` (Ray against the process pool).

The load: before anything, the 1-minute load average (``uptime``) must be at most ``--max-load`` per
core (default 0.5), or the run is refused (exit 2) unless ``--allow-load``.  Around every benchmark
and command it records ``uptime``'s load averages before and after, and the CPU time *other* processes
used while it ran: the machine's busy time (/proc/stat) minus the benchmark's own (its process tree's
rusage), per core and wall second.  The load average after a benchmark includes the benchmark itself,
so the other-processes share is the figure to judge the run by; a figure taken while it exceeded
``--max-load`` is marked LOADED, and the page says so at the top.

Exit status: 0 every figure measured on a quiet machine; 1 a benchmark or command failed, or a figure
is LOADED or from ``--quick``; 2 refused (a loaded machine without ``--allow-load``, bad options).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aerobat_mj._atomic import atomic_output, check_writable  # noqa: E402

BENCHMARKS = {
    # name: (full-run arguments, --quick arguments)
    "engine": (["--repeats", "5"], ["--quick"]),
    "plugin": ([], ["--quick"]),
    "aero_callback": ([], ["--quick"]),
    "batch": (["--quick"], ["--quick", "--repeats", "1"]),
    "env": ([], ["--quick"]),
}
"""The benchmark scripts (benchmarks/<name>.py) and their arguments: the full run's are those the
published figures use."""

OPTIMISATIONS = {
    # name: (committed result, CLI arguments beyond the result's settings, quick-run arguments)
    "exact gait optimisation, native batch": ("results/gait_cmaes_native.json",
                                              ["gait", "--evaluator", "batch"],
                                              {"--max-iter": "1", "--duration": "0.05"}),
    "exact gait optimisation, process pool": ("results/gait_cmaes_exact.json", ["gait", "--evaluator", "exact"],
                                              {"--max-iter": "1", "--duration": "0.05"}),
    "PD gait optimisation, native batch": ("results/gait_cmaes_pd_native.json",
                                           ["gait", "--evaluator", "batch", "--batch-constraint", "pd"],
                                           {"--max-iter": "1", "--duration": "0.05"}),
    "perching optimisation, native batch": ("results/perch_cmaes_native.json",
                                            ["perch", "--evaluator", "batch"], {"--max-iter": "1", "--popsize": "4"}),
}
"""The optimisations the README times: each is run with its committed result's settings (max_iter,
popsize, seed, sigma0) and must reach the committed cost (to 1e-9 relative: CMA-ES is deterministic and
the native batch reproduces its members bit for bit, so any difference means a different run)."""

SETTING_OPTIONS = {"max_iter": "--max-iter", "popsize": "--popsize", "seed": "--seed", "sigma0": "--sigma"}
"""A result file's search settings by the `aerobat optimize` option that sets them."""

SAME_OPTIMUM_RTOL = 1e-9


@dataclass
class Load:
    """The machine's load around one measured run."""

    uptime_before: str
    uptime_after: str = ""
    load1_before: float = 0.0
    load1_after: float = 0.0
    other_cpu_per_core: float = 0.0
    wall_s: float = 0.0

    def loaded(self, max_load: float) -> bool:
        return self.other_cpu_per_core > max_load


@dataclass
class Result:
    """One benchmark's or command's figures, with its load."""

    name: str
    command: list[str]
    load: Load
    rows: list[dict] = field(default_factory=list)
    error: str | None = None
    log: str = ""


# ----------------------------------------------------------------------------
# the machine and its load
# ----------------------------------------------------------------------------

def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def machine() -> dict:
    """CPU model, cores, memory, OS, Python, MuJoCo and the git commit."""
    from importlib.metadata import version

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem = int(line.split()[1]) / 2**20
    except (OSError, ValueError):
        pass
    git = subprocess.run(["git", "-C", str(ROOT), "describe", "--always", "--dirty"], capture_output=True,
                         text=True).stdout.strip() or "unknown"
    return {"cpu": cpu, "cores": cores(), "cpu_count": os.cpu_count(), "memory_gib": mem,
            "os": platform.platform(), "python": platform.python_version(), "mujoco": version("mujoco"),
            "commit": git, "date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}


def uptime() -> tuple[str, float]:
    """``uptime``'s line and the 1-minute load average."""
    load1 = os.getloadavg()[0]
    try:
        line = subprocess.run(["uptime"], capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        line = ""
    return line or "load average: {:.2f}, {:.2f}, {:.2f}".format(*os.getloadavg()), load1


def busy_seconds() -> float | None:
    """CPU seconds the whole machine has been busy (all cores; /proc/stat), or None where unknown."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except (OSError, IndexError):
        return None
    v = [int(x) for x in fields]
    idle = v[3] + (v[4] if len(v) > 4 else 0)  # idle + iowait
    return (sum(v[:8]) - idle) / os.sysconf("SC_CLK_TCK")  # user nice system idle iowait irq softirq steal


def children_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def measured(name: str, cmd: list[str], cwd: Path, log_dir: Path, timeout: float) -> Result:
    """Run ``cmd`` and record its load; the result's rows are filled by the caller."""
    line, load1 = uptime()
    load = Load(uptime_before=line, load1_before=load1)
    busy0, own0, t0 = busy_seconds(), children_seconds(), time.perf_counter()
    res = Result(name, cmd, load)
    try:
        proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
        res.log = proc.stdout + proc.stderr
        if proc.returncode != 0:
            tail = " | ".join((proc.stderr or proc.stdout).strip().splitlines()[-3:])
            res.error = f"exit status {proc.returncode}: {tail}"
    except subprocess.TimeoutExpired:
        res.error = f"timed out after {timeout:g} s"
    load.wall_s = time.perf_counter() - t0
    busy1, own1 = busy_seconds(), children_seconds()
    if busy0 is not None and busy1 is not None and load.wall_s > 0:
        load.other_cpu_per_core = max(0.0, (busy1 - busy0) - (own1 - own0)) / load.wall_s / cores()
    load.uptime_after, load.load1_after = uptime()
    (log_dir / f"{name.replace(' ', '_').replace(',', '')}.log").write_text(
        "$ " + display(cmd) + "\n" + res.log)
    return res


# ----------------------------------------------------------------------------
# what is measured
# ----------------------------------------------------------------------------

def run_benchmark(name: str, args: list[str], tmp: Path, log_dir: Path) -> Result:
    jsonl = tmp / f"{name}.jsonl"
    cmd = [sys.executable, str(ROOT / "benchmarks" / f"{name}.py"), *args, "--jsonl", str(jsonl)]
    res = measured(name, cmd, ROOT, log_dir, timeout=3600)
    if jsonl.exists():
        res.rows = [json.loads(line) for line in jsonl.read_text().splitlines() if line.strip()]
    if not res.rows and res.error is None:
        res.error = "printed no figures"
    return res


def aerobat(*args: str) -> list[str]:
    return [sys.executable, "-m", "aerobat_mj.cli", *args]


def run_optimisation(name: str, result_file: str, args: list[str], quick_args: dict[str, str], quick: bool,
                     tmp: Path, log_dir: Path) -> Result:
    committed = json.loads((ROOT / result_file).read_text())
    settings = committed["settings"]
    opts = {option: f"{settings[key]:g}" if isinstance(settings[key], float) else str(settings[key])
            for key, option in SETTING_OPTIONS.items() if settings.get(key) is not None}
    if quick:
        opts.update(quick_args)
    out = tmp / (Path(result_file).stem + "_rerun.json")
    cmd = aerobat("optimize", *args, *(w for kv in opts.items() for w in kv), "--out", str(out), "--quiet")
    res = measured(name, cmd, ROOT, log_dir, timeout=4 * 3600)
    row = {"bench": "command", "figure": name, "value": res.load.wall_s, "unit": "s",
           "committed": result_file, "committed_wall_s": committed.get("wall_time_s")}
    if res.error is None and out.exists():
        mine = json.loads(out.read_text())
        row["optimiser_wall_s"] = mine.get("wall_time_s")
        row["n_evaluations"] = mine.get("n_evaluations")
        if not quick:
            rel = abs(mine["cost"] - committed["cost"]) / abs(committed["cost"])
            row["same_optimum"] = rel <= SAME_OPTIMUM_RTOL
            row["check"] = (f"cost {mine['cost']:.13g} vs committed {committed['cost']:.13g}: "
                            + ("same optimum" if row["same_optimum"] else f"DIFFERENT (relative {rel:.1e})"))
            if not row["same_optimum"]:
                res.error = f"reached cost {mine['cost']:.13g}, not the committed {committed['cost']:.13g}"
        else:
            row["check"] = "quick run: shortened search, no comparison"
    res.rows = [row]
    return res


def run_demo(quick: bool, tmp: Path, log_dir: Path) -> Result:
    out = tmp / "demo"
    cmd = aerobat("demo", "--out", str(out), "--quiet", *(["--duration", "0.05"] if quick else []))
    res = measured("aerobat demo", cmd, ROOT, log_dir, timeout=1800)
    ok = (out / "demo.mp4").is_file() and (out / "demo.npz").is_file()
    if res.error is None and not ok:
        res.error = "demo.npz or demo.mp4 missing"
    res.rows = [{"bench": "command", "figure": "aerobat demo (0.5 s simulated, rendered to a 480x360 video)"
                 if not quick else "aerobat demo --duration 0.05", "value": res.load.wall_s, "unit": "s",
                 "check": "demo.npz and demo.mp4 written" if ok else "outputs missing"}]
    return res


def run_validate(quick: bool, tmp: Path, log_dir: Path) -> Result:
    js = tmp / "validate.json"
    extra = ["--duration", "0.05", "--states", "5", "--cost-duration", "0.05"] if quick else ["--cost-duration", "2"]
    cmd = aerobat("validate", *extra, "--json", str(js), "--quiet")
    res = measured("aerobat validate", cmd, ROOT, log_dir, timeout=3600)
    rows = [{"bench": "command", "figure": "aerobat validate " + " ".join(extra), "value": res.load.wall_s,
             "unit": "s"}]
    if js.exists():
        from aerobat_mj.validate import REFERENCE_S_PER_SIM_S, reference_sim_seconds

        doc = json.loads(js.read_text())
        st, ph = doc["settings"], doc.get("phase_wall_s", {})
        rows[0]["check"] = "passed" if not doc["failures"] else f"FAILED: {', '.join(doc['failures'])}"
        sim_s = reference_sim_seconds(st["duration"], st["cost_duration"])
        rate = (ph.get("reference", 0.0) + ph.get("reference_perturbed", 0.0)) / sim_s
        rows.append({"bench": "validate", "figure": "the reference model, wall s per simulated s (0.2-ms step)",
                     "baseline": "validate.REFERENCE_S_PER_SIM_S", "value": rate,
                     "baseline_value": REFERENCE_S_PER_SIM_S, "ratio": rate / REFERENCE_S_PER_SIM_S, "unit": "s",
                     "note": "the constant validate() quotes when it refuses a long check; update it if the "
                             "ratio leaves 0.67–1.5"})
    res.rows = rows
    return res


def run_studies(tmp: Path, log_dir: Path) -> Result:
    js = tmp / "studies.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "studies.py"), "--quick", "--json", str(js)]
    res = measured("studies", cmd, ROOT, log_dir, timeout=4 * 3600)
    if js.exists():
        doc = json.loads(js.read_text())
        for chunk, row in doc["chunks"].items():
            res.rows.append({"bench": "studies", "figure": f"control study on Ray, chunk size {chunk}",
                             "baseline": "the same study on the local process pool", "value": row["ray_wall_s"],
                             "baseline_value": row["local_wall_s"], "ratio": 1.0 + row["ray_overhead"],
                             "unit": "s", "target_max": 1.10})
    return res


# ----------------------------------------------------------------------------
# the page
# ----------------------------------------------------------------------------

def display(cmd: list[str]) -> str:
    """``cmd`` as a reader would type it: ``aerobat …`` or ``.venv/bin/python benchmarks/x.py …``, with
    temporary paths shortened to ``<tmp>/name``."""
    words = list(cmd)
    if words[1:3] == ["-m", "aerobat_mj.cli"]:
        words = ["aerobat", *words[3:]]
    out = []
    for w in words:
        if w == sys.executable:
            w = ".venv/bin/python"
        elif w.startswith(str(ROOT) + os.sep):
            w = str(Path(w).relative_to(ROOT))
        elif w.startswith(tempfile.gettempdir() + os.sep):
            w = f"<tmp>/{Path(w).name}"
        out.append(w)
    return shlex.join(out)


def _num(v, unit: str = "") -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    a = abs(v)
    text = f"{v:.3g}" if a < 1000 else f"{v:.0f}"
    return f"{text} {unit}".strip()


def _target(row: dict) -> str:
    if row.get("target_max") is not None:
        met = row["ratio"] is not None and row["ratio"] <= row["target_max"]
        return f"≤ {row['target_max']:g}×: {'met' if met else 'NOT met'}"
    if row.get("target_min") is not None:
        met = row["ratio"] is not None and row["ratio"] >= row["target_min"]
        return f"≥ {row['target_min']:g}×: {'met' if met else 'NOT met'}"
    return ""


def _load_cell(load: Load, max_load: float) -> str:
    mark = " **LOADED**" if load.loaded(max_load) else ""
    return f"{load.load1_before:.2f} → {load.load1_after:.2f}; others {load.other_cpu_per_core:.2f}/core{mark}"


def page(results: list[Result], info: dict, start: tuple[str, float], quick: bool, max_load: float,
         command: str) -> str:
    loaded = [r.name for r in results if r.load.loaded(max_load)]
    failed = [r for r in results if r.error]
    lines = ["# Performance", "",
             "<!-- generated by scripts/performance_table.py: do not edit by hand; rerun it -->", ""]
    if quick or loaded or start[1] / info["cores"] > max_load:
        lines += ["> **PLACEHOLDER, NOT FOR PUBLICATION.** "
                  + ("This was a `--quick` run (shortened benchmarks and commands). " if quick else "")
                  + (f"The machine was loaded (1-min load {start[1]:.2f} on {info['cores']} cores at the start; "
                     f"figures marked LOADED: {', '.join(loaded) or 'none'}). " if loaded or start[1] / info['cores']
                     > max_load else "")
                  + "Regenerate on an idle machine with `.venv/bin/python scripts/performance_table.py`.", ""]
    lines += [f"Generated {info['date']} by `{command}` at commit `{info['commit']}`.", "",
              f"Machine: {info['cpu']}, {info['cores']} cores available ({info['cpu_count']} CPUs), "
              + (f"{info['memory_gib']:.0f} GiB, " if info["memory_gib"] else "")
              + f"{info['os']}; Python {info['python']}, MuJoCo {info['mujoco']}.", "",
              f"Load at the start (`uptime`): {start[0]}.  Threshold: {max_load:g} per core.  "
              "Beside each figure: the 1-minute load average before → after its benchmark (the after value "
              "includes the benchmark itself) and the CPU time other processes used while it ran, per core "
              "and wall second (/proc/stat minus the benchmark's own rusage); above the threshold the figure "
              "is marked **LOADED**.", "",
              "Every ratio is measured in one run against a baseline measured in the same run (medians of "
              "interleaved repeats; these shared machines are noisy, read ratios as ±20 %).", ""]
    benches = [r for r in results if r.rows and r.rows[0]["bench"] not in ("command",)]
    for r in benches:
        lines += [f"## {r.name}", "", f"`{display(r.command)}`", "",
                  "| figure | value | baseline | baseline value | ratio | target | load |",
                  "|---|---|---|---|---|---|---|"]
        for row in r.rows:
            u = row.get("unit", "")
            lines.append(f"| {row['figure']} | {_num(row['value'], u)} | {row.get('baseline') or ''} | "
                         f"{_num(row.get('baseline_value'), u)} | "
                         f"{_num(row.get('ratio')) + '×' if row.get('ratio') is not None else ''} | {_target(row)} | "
                         f"{_load_cell(r.load, max_load)} |")
        lines.append("")
    cmds = [r for r in results if r.rows and r.rows[0]["bench"] == "command"]
    if cmds:
        lines += ["## Timed commands", "",
                  "Wall time of the whole command, start-up included (the optimiser's own figure in brackets); "
                  "each optimisation with the settings of its committed result, checked to reach its optimum.", "",
                  "| command | wall time | check | committed result (its recorded wall time) | load |",
                  "|---|---|---|---|---|"]
        for r in cmds:
            row = r.rows[0]
            inner = f" ({row['optimiser_wall_s']:.1f} s in the optimiser)" if row.get("optimiser_wall_s") else ""
            committed = (f"{row['committed']} ({row['committed_wall_s']:.0f} s)" if row.get("committed") else "")
            lines.append(f"| {row['figure']}: `{display(r.command)}` | {row['value']:.1f} s{inner} | "
                         f"{row.get('check', '')} | {committed} | "
                         f"{_load_cell(r.load, max_load)} |")
        lines.append("")
        for r in cmds:
            for row in r.rows[1:]:
                lines += [f"{row['figure'][0].upper()}{row['figure'][1:]}: **{row['value']:.2f}** "
                          f"(validate.REFERENCE_S_PER_SIM_S = "
                          f"{row['baseline_value']:g}, ratio {row['ratio']:.2f}; {row['note']}).", ""]
    lines += ["## Where the README's figures come from", "",
              "* the native exact run against bare stepping, the exact and PD batches, thread scaling, a bare RK4 "
              "step of the plain model: *engine*;",
              "* the aero plugin's cost per step: *plugin*; the Python callback: *aero_callback*;",
              "* batch throughput and memory: *batch*; the vector env: *env*;",
              "* the optimisations' and the demo's wall times, validate's speed: *Timed commands*.", ""]
    if failed:
        lines += ["## Failed", ""] + [f"* {r.name}: {r.error}" for r in failed] + [""]
    lines += ["## Regenerating", "",
              "```sh",
              ".venv/bin/python scripts/performance_table.py            # refuses a machine loaded above 0.5 per core",
              "```", "",
              "It runs the benchmarks and commands listed in its docstring one after the other (about half an "
              "hour on 2 cores) and rewrites this page and docs/performance.json; each run's output is kept in "
              "the log folder it names.  `--quick --allow-load` is a smoke test whose page is marked placeholder.",
              ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--quick", action="store_true", help="shortened benchmarks and commands: a smoke test")
    ap.add_argument("--allow-load", action="store_true", help="measure even on a loaded machine (marked)")
    ap.add_argument("--max-load", type=float, default=0.5, help="load per core above which a run is loaded")
    ap.add_argument("--wait", type=float, default=0.0,
                    help="wait up to this many seconds for the 1-minute load to fall to --max-load before refusing")
    ap.add_argument("--only", default=None,
                    help="comma-separated subset of: " + ", ".join([*BENCHMARKS, "optimize", "demo", "validate",
                                                                   "studies"]))
    ap.add_argument("--with-studies", action="store_true", help="also benchmarks/studies.py --quick (Ray; ~10 min)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "PERFORMANCE.md")
    ap.add_argument("--json", type=Path, default=ROOT / "docs" / "performance.json")
    ap.add_argument("--logs", type=Path, default=None, help="folder for each run's output (default: a temporary one)")
    args = ap.parse_args(argv)
    if not args.max_load > 0:
        ap.error(f"--max-load must be > 0, got {args.max_load}")
    wanted = set(args.only.split(",")) if args.only else {*BENCHMARKS, "optimize", "demo", "validate"}
    if args.with_studies:
        wanted.add("studies")
    unknown = wanted - {*BENCHMARKS, "optimize", "demo", "validate", "studies"}
    if unknown:
        ap.error(f"--only: unknown {', '.join(sorted(unknown))}")
    for p in (args.out, args.json):
        try:
            check_writable(p)
        except OSError as err:
            ap.error(str(err))
    info = machine()
    start = uptime()
    deadline = time.monotonic() + max(0.0, args.wait)
    while start[1] / info["cores"] > args.max_load and not args.allow_load and time.monotonic() < deadline:
        time.sleep(min(15.0, max(0.0, deadline - time.monotonic())))
        start = uptime()
    if start[1] / info["cores"] > args.max_load and not args.allow_load:
        print(f"performance_table: refused: the 1-minute load average is {start[1]:.2f} on {info['cores']} cores "
              f"({start[1] / info['cores']:.2f} per core > --max-load {args.max_load:g}); figures taken now would "
              f"not be the machine's.  Wait for an idle machine, or pass --allow-load to measure anyway (marked "
              f"LOADED).  uptime: {start[0]}", file=sys.stderr)
        return 2
    command = "scripts/performance_table.py" + ("".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:])))
    log_dir = args.logs or Path(tempfile.mkdtemp(prefix="aerobat-perf-logs."))
    log_dir.mkdir(parents=True, exist_ok=True)
    results: list[Result] = []
    with tempfile.TemporaryDirectory(prefix="aerobat-perf.") as tmpdir:
        tmp = Path(tmpdir)
        steps = [(name, lambda name=name: run_benchmark(name, BENCHMARKS[name][1 if args.quick else 0], tmp, log_dir))
                 for name in BENCHMARKS if name in wanted]
        if "optimize" in wanted:
            steps += [(name, lambda name=name, spec=spec: run_optimisation(name, *spec, args.quick, tmp, log_dir))
                      for name, spec in OPTIMISATIONS.items()]
        if "demo" in wanted:
            steps.append(("demo", lambda: run_demo(args.quick, tmp, log_dir)))
        if "validate" in wanted:
            steps.append(("validate", lambda: run_validate(args.quick, tmp, log_dir)))
        if "studies" in wanted:
            steps.append(("studies", lambda: run_studies(tmp, log_dir)))
        for name, step in steps:
            print(f"[{time.strftime('%H:%M:%S')}] {name} ...", file=sys.stderr, flush=True)
            r = step()
            results.append(r)
            state = f"FAILED ({r.error})" if r.error else f"{len(r.rows)} figures"
            print(f"    {r.load.wall_s:.0f} s, {state}; {_load_cell(r.load, args.max_load)}", file=sys.stderr,
                  flush=True)
    text = page(results, info, start, args.quick, args.max_load, command)
    with atomic_output(args.out) as t:
        t.write_text(text)
    doc = {"machine": info, "start_uptime": start[0], "quick": args.quick, "max_load": args.max_load,
           "results": [{"name": r.name, "command": r.command, "error": r.error, "load": r.load.__dict__,
                        "rows": r.rows} for r in results]}
    with atomic_output(args.json) as t:
        t.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {args.out} and {args.json}; logs in {log_dir}", file=sys.stderr)
    dirty = args.quick or any(r.error or r.load.loaded(args.max_load) for r in results)
    return 1 if dirty else 0


if __name__ == "__main__":
    raise SystemExit(main())

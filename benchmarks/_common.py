"""What the benchmarks share: interleaved medians of a ratio against a baseline measured in the same run,
and the machine-readable rows (``--jsonl``) that ``scripts/performance_table.py`` turns into
docs/PERFORMANCE.md."""

from __future__ import annotations

import argparse
import json
import statistics
from collections.abc import Callable
from pathlib import Path

__all__ = ["ratio", "add_jsonl_arg", "Rows"]


def ratio(fa: Callable[[], float], fb: Callable[[], float], repeats: int) -> tuple[float, float, float]:
    """(median of a, median of b, median of the per-repeat ratios a/b), a and b interleaved so that a
    change of machine load affects both alike; ``fa``/``fb`` return seconds."""
    a, b, r = [], [], []
    for _ in range(repeats):
        ta, tb = fa(), fb()
        a.append(ta)
        b.append(tb)
        r.append(ta / tb)
    return statistics.median(a), statistics.median(b), statistics.median(r)


def add_jsonl_arg(p: argparse.ArgumentParser) -> None:
    """The ``--jsonl PATH`` option: append one JSON object per figure to PATH (see :class:`Rows`)."""
    p.add_argument("--jsonl", type=Path, default=None,
                   help="also append one JSON object per figure to this file (scripts/performance_table.py)")


class Rows:
    """The figures of one benchmark as JSON lines: ``bench``, ``figure``, ``baseline``, ``value`` and
    ``baseline_value`` (in ``unit``), ``ratio`` (value / baseline_value, or the benchmark's own median of
    per-repeat ratios), and the target as ``target_max`` or ``target_min`` on the ratio, if any."""

    def __init__(self, bench: str, path: Path | None) -> None:
        self.bench, self.path = bench, path

    def add(self, figure: str, baseline: str | None, value: float, baseline_value: float | None = None, *,
            unit: str = "s", ratio: float | None = None, target_max: float | None = None,
            target_min: float | None = None, **extra) -> None:
        if ratio is None and baseline_value:
            ratio = value / baseline_value
        row = {"bench": self.bench, "figure": figure, "baseline": baseline, "value": value,
               "baseline_value": baseline_value, "unit": unit, "ratio": ratio,
               "target_max": target_max, "target_min": target_min, **extra}
        if self.path is not None:
            with open(self.path, "a", encoding="utf-8") as fh:
                fh.write(json.dumps(row) + "\n")

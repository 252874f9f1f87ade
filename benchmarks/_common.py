"""What the benchmarks share: interleaved medians of a ratio against a baseline measured in the same run."""

from __future__ import annotations

import statistics
from collections.abc import Callable

__all__ = ["ratio"]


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

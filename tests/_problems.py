"""Cheap stand-in problems with the optimiser's interface, shared by the optimisation tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Bowl"]


@dataclass(frozen=True)
class Bowl:
    """A cheap stand-in problem with the optimiser interface: a shifted quadratic."""

    lower: tuple = (-1.0, -2.0, 0.0)
    upper: tuple = (1.0, 2.0, 3.0)
    kind: str = "bowl"

    @property
    def names(self):
        return ["a", "b", "c"]

    @property
    def x0(self):
        return np.array([0.9, -1.5, 2.5])

    def cost(self, x):
        return float(np.sum((np.asarray(x) - [0.2, 0.5, 1.0]) ** 2 * [1.0, 3.0, 0.5]))

    def to_result(self, x):
        return {"x": list(map(float, x))}

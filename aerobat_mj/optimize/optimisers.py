"""The optimisers, as a registry: name → adaptor, with the admissible range of every search setting.

Every optimiser searches the unit cube: the driver maps u ∈ [0, 1]ⁿ onto the problem's
bounds (x = lo + u·(hi − lo)), so an adaptor never sees units or bounds.  An adaptor is
``run(search, u0, settings)``: it asks ``search.evaluate(us)`` for the costs of a list of
points (one population, or one finite-difference stencil: evaluated as one batch, logged,
cached on resume), calls ``search.end_iteration()`` after each of its iterations (the driver
then writes the checkpoint and the progress line), and returns when it stops (at the latest
after ``settings.max_iter`` iterations).  Adaptors must be deterministic given the settings:
a resume replays the logged costs into the same adaptor, which must then ask for the same
points again.

The command line (``aerobat optimize --method``) reads its choices and their help from
:data:`OPTIMISERS`, and its option checks and ``--help`` ranges from :data:`BOUNDS`, so adding
an optimiser is one function and one :func:`register` call here.

Imports only the standard library and numpy at load time (``cma`` and ``scipy.optimize`` are
loaded by the adaptor that needs them), so the command line can read the registry before
anything slow.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = ["Bound", "BOUNDS", "SearchSettings", "Search", "Optimiser", "OPTIMISERS", "register"]


# --------------------------------------------------------------------------
# the search settings and their ranges
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class Bound:
    """The admissible values of one search setting (an integer or a finite number in a range).

    Attributes:
        name: the argument of :func:`aerobat_mj.optimize.optimize` it checks.
        kind: ``int`` or ``float``.
        low, high: the range (``high`` None: no upper end).
        low_open: ``low`` itself is excluded.
        why: the reason for the range, appended to messages and ``--help``.
        none_means: what ``None`` means where it is allowed ("" : not allowed).
    """

    name: str
    kind: type
    low: float
    high: float | None = None
    low_open: bool = False
    why: str = ""
    none_means: str = ""

    def range_text(self) -> str:
        """The range alone, e.g. ``≥ 2``, ``1 … 4294967295`` or ``(0, 1]``."""
        if self.high is None:
            return f"{'>' if self.low_open else '≥'} {self.low:g}"
        if self.kind is int:
            return f"{int(self.low)} … {int(self.high)}"
        return f"{'(' if self.low_open else '['}{self.low:g}, {self.high:g}]"

    def describe(self) -> str:
        """The range in words, e.g. ``an integer ≥ 2`` or ``a number in (0, 1]``."""
        noun = "an integer" if self.kind is int else "a number"
        return f"{noun} {self.range_text()}" if self.high is None else f"{noun} in {self.range_text()}"

    def admits(self, value) -> bool:
        """Whether ``value`` (not None) is of the kind and in the range."""
        if isinstance(value, bool):
            return False
        if self.kind is int:
            if not isinstance(value, numbers.Integral):
                return False
        elif not (isinstance(value, numbers.Real) and math.isfinite(value)):
            return False
        above = value > self.low if self.low_open else value >= self.low
        return above and (self.high is None or value <= self.high)

    def check(self, value):
        """``value`` as a plain int/float (None where allowed); ValueError naming the argument otherwise."""
        if value is None and self.none_means:
            return None
        if not self.admits(value):
            alt = f", or None ({self.none_means})" if self.none_means else ""
            why = f" ({self.why})" if self.why else ""
            raise ValueError(f"{self.name} must be {self.describe()}{why}{alt}, got {value!r}")
        return self.kind(value)


BOUNDS: dict[str, Bound] = {b.name: b for b in (
    Bound("max_iter", int, 1, why="optimiser iterations: CMA-ES generations or trust-constr iterations"),
    Bound("sigma0", float, 0.0, 1.0, low_open=True,
          why="the CMA-ES initial step as a fraction of each bound's width; the search box is the unit cube"),
    Bound("popsize", int, 2, why="CMA-ES recombines at least two samples a generation",
          none_means="the library's 4 + 3 ln n"),
    Bound("seed", int, 1, 2**32 - 1,
          why="cma takes 0 as 'seed from the clock', which would make the run unrepeatable and unresumable"),
    Bound("fd_step", float, 0.0, 0.5, low_open=True,
          why="the trust-constr finite-difference step as a fraction of each bound's width; up to 0.5 the "
              "forward or backward step stays inside the bounds"),
)}
"""Every search setting's range, by argument name (the command line's checks and ``--help`` use these)."""


@dataclass(frozen=True)
class SearchSettings:
    """What an optimiser is asked to do (every field checked against :data:`BOUNDS` and the registry).

    Attributes:
        method: a name in :data:`OPTIMISERS`.
        max_iter: iterations at most (CMA-ES generations / trust-constr iterations).
        sigma0: CMA-ES initial step, fraction of each bound's width.
        popsize: CMA-ES population, or None for the library's default (4 + 3 ln n).
        seed: CMA-ES seed (the run is deterministic given it).
        fd_step: trust-constr forward-difference step, fraction of each bound's width.

    Raises:
        ValueError: a value outside its range (the message names the argument, the value and the range).
    """

    method: str = "cmaes"
    max_iter: int = 50
    sigma0: float = 0.1
    popsize: int | None = None
    seed: int = 1
    fd_step: float = 1e-3

    def __post_init__(self) -> None:
        if self.method not in OPTIMISERS:
            raise ValueError(f"method must be one of {', '.join(map(repr, OPTIMISERS))}, got {self.method!r}")
        for name, bound in BOUNDS.items():
            object.__setattr__(self, name, bound.check(getattr(self, name)))

    @property
    def optimiser(self) -> Optimiser:
        return OPTIMISERS[self.method]


class Search(Protocol):
    """What an adaptor drives (the driver implements it)."""

    def evaluate(self, us: Sequence[np.ndarray]) -> np.ndarray:
        """Costs of points of the unit cube, as one batch."""

    def end_iteration(self) -> None:
        """One iteration of the optimiser is complete."""


Adaptor = Callable[[Search, np.ndarray, SearchSettings], None]


@dataclass(frozen=True)
class Optimiser:
    """One entry of the registry: ``run(search, u0, settings)`` and a one-line summary for ``--help``."""

    name: str
    summary: str
    run: Adaptor


OPTIMISERS: dict[str, Optimiser] = {}
"""name → :class:`Optimiser`, in the order ``--help`` lists them (the first is the default)."""


def register(name: str, summary: str) -> Callable[[Adaptor], Adaptor]:
    """Decorator: add the adaptor it decorates to :data:`OPTIMISERS` under ``name``."""

    def add(run: Adaptor) -> Adaptor:
        if name in OPTIMISERS:
            raise ValueError(f"optimiser {name!r} is registered already")
        OPTIMISERS[name] = Optimiser(name, summary, run)
        return run

    return add


# --------------------------------------------------------------------------
# the adaptors
# --------------------------------------------------------------------------

@register("cmaes", "CMA-ES, derivative-free (the cma package): --popsize, --sigma, --seed")
def _run_cmaes(search: Search, u0: np.ndarray, s: SearchSettings) -> None:
    import cma  # lazy: cma loads matplotlib and scipy; only a CMA-ES run needs it

    opts = {"bounds": [0.0, 1.0], "seed": s.seed, "verbose": -9, "maxiter": s.max_iter}
    if s.popsize:
        opts["popsize"] = s.popsize
    es = cma.CMAEvolutionStrategy(list(u0), s.sigma0, opts)
    while not es.stop():
        us = es.ask()
        es.tell(us, search.evaluate(us).tolist())
        search.end_iteration()


@register("trust-constr", "scipy's interior-point/trust-region method, as the paper's interior point, with "
                          "forward-difference gradients evaluated as one batch: --fd-step")
def _run_trust_constr(search: Search, u0: np.ndarray, s: SearchSettings) -> None:
    from scipy.optimize import BFGS, Bounds, minimize  # lazy: slow to load; only trust-constr needs it

    n = len(u0)
    cache: dict = {}

    def fun_and_grad(u):
        key = np.asarray(u, float).tobytes()
        if key not in cache:
            h = s.fd_step
            # forward differences away from the upper bound, as one batch with the centre
            steps = np.where(u + h <= 1.0, h, -h)
            pts = [np.asarray(u, float)] + [np.asarray(u, float) + steps[i] * np.eye(n)[i] for i in range(n)]
            c = search.evaluate(pts)
            cache.clear()
            cache[key] = (c[0], (c[1:] - c[0]) / steps)
        return cache[key]

    minimize(lambda u: fun_and_grad(u)[0], u0, jac=lambda u: fun_and_grad(u)[1], hess=BFGS(),
             method="trust-constr", bounds=Bounds(np.zeros(n), np.ones(n)),
             callback=lambda *a: search.end_iteration(), options={"maxiter": s.max_iter, "verbose": 0})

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

The command line (``aerobat optimize``) reads its ``--method`` choices and their help from
:data:`OPTIMISERS`, and its search options (checks, defaults and ``--help`` ranges) from
:data:`SETTINGS`; :func:`aerobat_mj.optimize.optimize` takes every setting as a keyword.  So adding
an optimiser is one function with a :func:`register` decorator here, and a setting of its own one
:class:`Setting` and one :class:`SearchSettings` field, also here.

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

__all__ = ["Setting", "SETTINGS", "SearchSettings", "Search", "Optimiser", "OPTIMISERS", "register"]


# --------------------------------------------------------------------------
# the search settings and their ranges
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class Setting:
    """One search setting: its argument, its command-line option, its default and its admissible values
    (an integer or a finite number in a range; None where ``none_means`` says what None means).

    Attributes:
        name: the argument of :func:`aerobat_mj.optimize.optimize` (and the :class:`SearchSettings` field).
        option: the command-line option (``aerobat optimize``).
        kind: ``int`` or ``float``.
        default: the default of both.
        label: what it is, for ``--help`` (the range is appended).
        low, high: the range (``high`` None: no upper end).
        low_open: ``low`` itself is excluded.
        why: the reason for the range, in error messages.
        none_means: what ``None`` means where it is allowed ("": not allowed).
        always_recorded: part of every run's recorded settings (hence of its fingerprint).  Settings
            added later are recorded only when they differ from their default, so adding one leaves
            the fingerprint of every existing log, and its resume, unchanged.
    """

    name: str
    option: str
    kind: type
    default: object
    label: str
    low: float
    high: float | None = None
    low_open: bool = False
    why: str = ""
    none_means: str = ""
    always_recorded: bool = False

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


SETTINGS: dict[str, Setting] = {s.name: s for s in (
    Setting("max_iter", "--max-iter", int, 40, "optimiser iterations: CMA-ES generations or trust-constr "
            "iterations", 1, why="the optimiser must be allowed one iteration", always_recorded=True),
    Setting("sigma0", "--sigma", float, 0.1, "CMA-ES initial step, a fraction of each bound's width", 0.0, 1.0,
            low_open=True, why="a fraction of each bound's width: the search box is the unit cube",
            always_recorded=True),
    Setting("popsize", "--popsize", int, None, "CMA-ES population", 2,
            why="CMA-ES recombines at least two samples a generation",
            none_means="the library's 4 + 3 ln n: 11 for the gait, 8 for perching", always_recorded=True),
    Setting("seed", "--seed", int, 1, "CMA-ES random seed (the run is deterministic given it)", 1, 2**32 - 1,
            why="cma takes 0 as 'seed from the clock', which would make the run unrepeatable and unresumable",
            always_recorded=True),
    Setting("fd_step", "--fd-step", float, 1e-3, "trust-constr finite-difference step, a fraction of each "
            "bound's width", 0.0, 0.5, low_open=True,
            why="a fraction of each bound's width; up to 0.5 the forward or backward step stays inside the bounds",
            always_recorded=True),
)}
"""Every search setting, by argument name: the checks of :class:`SearchSettings`, the command line's options
(with their ranges in ``--help``) and the run record are made from these."""


@dataclass(frozen=True)
class SearchSettings:
    """What an optimiser is asked to do: the method and one field per entry of :data:`SETTINGS` (checked).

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
    max_iter: int = SETTINGS["max_iter"].default
    sigma0: float = SETTINGS["sigma0"].default
    popsize: int | None = SETTINGS["popsize"].default
    seed: int = SETTINGS["seed"].default
    fd_step: float = SETTINGS["fd_step"].default

    def __post_init__(self) -> None:
        if self.method not in OPTIMISERS:
            raise ValueError(f"method must be one of {', '.join(map(repr, OPTIMISERS))}, got {self.method!r}")
        for name, setting in SETTINGS.items():
            object.__setattr__(self, name, setting.check(getattr(self, name)))

    def record(self) -> dict:
        """The settings as a run records them (after ``method``; ``max_iter`` first): every
        ``always_recorded`` setting, and the others where they differ from their default."""
        return {n: getattr(self, n) for n, st in SETTINGS.items()
                if st.always_recorded or getattr(self, n) != st.default}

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

"""Modules named like the function they export (``aerobat_mj.validate``, ``aerobat_mj.limit_cycle``).

``aerobat_mj.validate`` names both a submodule and a top-level function (``aerobat_mj/__init__.py``
exports it lazily).  Importing the submodule rebinds the package attribute to the module, so which
one ``aerobat_mj.validate`` is depends on what was imported before.  :func:`make_callable` turns such
a module into one that forwards a call to its function, so ``aerobat_mj.validate(...)`` works either
way, and ``import aerobat_mj.validate as v`` still gives the module.
"""

from __future__ import annotations

import sys
import types
from collections.abc import Callable

__all__ = ["make_callable"]


def make_callable(module_name: str, function: Callable) -> None:
    """Make the module ``module_name`` callable: calling it calls ``function`` with the same arguments."""

    class _NamesakeModule(types.ModuleType):
        __doc__ = sys.modules[module_name].__doc__

        def __call__(self, *args, **kwargs):
            return function(*args, **kwargs)

    sys.modules[module_name].__class__ = _NamesakeModule

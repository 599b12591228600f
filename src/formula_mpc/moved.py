"""Names that moved between modules stay importable from their old module, with a warning.

A module whose public names moved elsewhere sets ``__getattr__ = moved_names(__name__,
{...})`` (PEP 562): an import of a moved name returns the object from its new module and
issues a :class:`DeprecationWarning` that names it; any other unknown name is an
``AttributeError`` as usual.
"""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable, Iterable, Mapping
from typing import Any


def moved_names(module: str, moves: Mapping[str, Iterable[str]]) -> Callable[[str], Any]:
    """The ``__getattr__`` of ``module`` for names moved to other modules.

    Args:
        module: The old module's name (its ``__name__``).
        moves: New module name -> the names that moved there.
    """
    home = {name: new for new, names in moves.items() for name in names}

    def attribute(name: str) -> Any:
        target = home.get(name)
        if target is None:
            raise AttributeError(f"module {module!r} has no attribute {name!r}")
        warnings.warn(
            f"{module}.{name} is {target}.{name}; import it from there",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(importlib.import_module(target), name)

    return attribute

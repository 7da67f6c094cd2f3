"""Package names imported on first use (a module ``__getattr__``, PEP 562).

A package whose light modules the Blender side imports (numpy only) can still offer names from
heavy ones (scipy, torch): those load when first asked for, not when the package does.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_attributes"]


def lazy_attributes(package: str, modules: Mapping[str, str]) -> Callable[[str], Any]:
    """The ``__getattr__`` of ``package`` that imports ``name`` from its submodule
    ``modules[name]`` on first use; AttributeError for any other name."""

    def __getattr__(name: str) -> Any:
        if name in modules:
            return getattr(importlib.import_module(f".{modules[name]}", package), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__

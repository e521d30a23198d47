"""Package `__init__`s whose names load from their modules on first use, so importing one module of a stage loads
no whole stage."""
from __future__ import annotations

import importlib
from typing import Any, Callable


def names_from(package: str, where: dict[str, str]) -> Callable[[str], Any]:
    """A module `__getattr__` for `package`: each name of `where` comes from the module it maps to, named
    relative to the package (".storage.x": a module of the parent package)."""

    def __getattr__(name: str) -> Any:
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(f".{where[name]}", package), name)

    return __getattr__

"""Package faces that load a name from its room on first use, so importing one room loads no whole stage."""
from __future__ import annotations

import importlib
from typing import Any, Callable


def names_from(package: str, where: dict[str, str]) -> Callable[[str], Any]:
    """A module `__getattr__` for `package`: each name of `where` comes from the room it maps to,
    named relative to the package (".storage.x": a room of the parent package)."""

    def __getattr__(name: str) -> Any:
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(f".{where[name]}", package), name)

    return __getattr__

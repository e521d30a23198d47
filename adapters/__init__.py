"""Dataset adapters, found by name: pipeline/ finds an adapter through `get` and `names`, and imports what the
adapters share directly: base.py's interface (frame and sequence types), the readers (files.py, images.py,
texts.py, cameras.py, depth.py, archives.py over archive_formats.py) and recording.py's camera options.

Each adapter is one module in this folder exposing the names of `adapters.base.Adapter` (NAME among them);
adapters never import each other. Adding one means writing its module: the registry finds every module here
that declares a NAME, and the CLI builds `ingest NAME` and its options from the module's own OPTIONS.
"""
from __future__ import annotations

import functools
import importlib
import pkgutil
from types import ModuleType

from ..core.errors import UnknownName

# what the adapters share, not adapters
_SHARED = {"base", "files", "images", "texts", "cameras", "depth", "recording", "archives", "archive_formats",
           "overlay"}


@functools.cache
def _registry() -> dict[str, ModuleType]:
    found: dict[str, ModuleType] = {}
    for info in pkgutil.iter_modules(__path__):
        if info.name in _SHARED or info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        name = getattr(module, "NAME", None)
        if name is None:
            continue
        if name in found:
            raise RuntimeError(f"adapters {found[name].__name__} and {module.__name__} both call themselves {name!r}")
        found[name] = module
    return found


def names() -> list[str]:
    return sorted(_registry())


def get(name: str) -> ModuleType:
    """The adapter module registered as `name`; a clear error listing the known ones otherwise."""
    registry = _registry()
    if name not in registry:
        raise UnknownName(f"unknown dataset {name!r}; known: {', '.join(sorted(registry))}")
    return registry[name]

"""Dataset adapters, found by name. pipeline/ reaches them only through `get` and `names`.

Each adapter is one module in this folder exposing the names of `adapters.base.Adapter`; adapters never
import each other. To add one: write the module and add its name here.
"""
from __future__ import annotations

import importlib
from types import ModuleType

REGISTRY: dict[str, str] = {
    "tum": "adapters.tum",
    "kitti": "adapters.kitti",
    "kitti-odometry": "adapters.kitti_odometry",
    "malaga": "adapters.malaga",
    "scannet": "adapters.scannet",
    "nyu": "adapters.nyu",
    "make3d": "adapters.make3d",
    "7scenes": "adapters.sevenscenes",
    "video": "adapters.video",
    "folder": "adapters.folder",
}


def names() -> list[str]:
    return sorted(REGISTRY)


def get(name: str) -> ModuleType:
    """The adapter module registered as `name`; a clear error listing the known ones otherwise."""
    if name not in REGISTRY:
        raise KeyError(f"unknown dataset {name!r}; known: {', '.join(names())}")
    return importlib.import_module(REGISTRY[name])

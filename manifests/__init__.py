"""Data shipped with the package: standard split lists (splits/) and mix recipes (recipes/)."""
from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parent


def split_file(*parts: str) -> Path:
    """Path of a shipped split list, e.g. split_file("eigen", "test_files.txt")."""
    path = ROOT.joinpath("splits", *parts)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such split list shipped with simvodis-data")
    return path

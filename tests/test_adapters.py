"""The adapter interface: every adapter implements it, and a new adapter is one file (its options included)."""
from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from simvodis_data import adapters
from simvodis_data.adapters.base import Adapter
from conftest import cli

PLUGIN = '''
"""A dataset this project does not know: one module, nothing else edited."""
from pathlib import Path

from simvodis_data.adapters.base import InputError, Option

NAME = "toy"
VERSION = "1"
ENVIRONMENT = "outdoor"
DEFAULT_TRIPLET_DT = 0.25
READS = "toy folders"
DEPTH_COST = "none"
OPTIONS = (Option("toy_level", "how toy the toy is", float),)


def default_triplet_dt(options):
    return DEFAULT_TRIPLET_DT


def discover(paths, options):
    raise InputError(paths[0], f"toy level {options.get('toy_level')!r} seen")
'''


def test_every_adapter_implements_the_interface():
    fields = [n for n in Adapter.__annotations__]
    for name in adapters.names():
        a = adapters.get(name)
        assert a.NAME == name and all(hasattr(a, f) for f in fields), name
        assert callable(a.discover) and a.default_triplet_dt({}) > 0, name
        assert all(o.kind in (str, int, float, Path) for o in a.OPTIONS), name


@pytest.fixture
def toy(tmp_path, monkeypatch):
    (tmp_path / "toy.py").write_text(textwrap.dedent(PLUGIN))
    monkeypatch.setattr(adapters, "__path__", [*adapters.__path__, str(tmp_path)])
    adapters._registry.cache_clear()
    yield
    adapters._registry.cache_clear()


def test_a_new_adapter_module_brings_its_command_and_options(toy, tmp_path):
    assert "toy" in adapters.names()
    listed = cli("ingest", "--list")
    assert "toy" in listed.stdout and "--toy-level" in listed.stdout
    helped = cli("ingest", "toy", "--help")
    assert helped.exit_code == 0 and "--toy-level" in helped.stdout and "how toy the toy is" in helped.stdout
    res = cli("ingest", "toy", tmp_path, "--out", tmp_path / "data", "--toy-level", "2.5", "--quiet")
    assert res.exit_code == 2 and "toy level 2.5 seen" in res.stderr  # parsed as its kind and handed to discover
    other = cli("ingest", "tum", tmp_path, "--toy-level", "1")
    assert other.exit_code == 2 and "tum takes no --toy-level (it takes: --intrinsics)" in other.stderr


def test_unknown_dataset_is_one_line():
    res = cli("ingest", "nope", ".")
    assert res.exit_code == 2 and res.stderr.strip().splitlines() == [
        f"error: unknown dataset 'nope'; known: {', '.join(adapters.names())}"]


@pytest.mark.slow  # two ingests
def test_folder_skips_an_unreadable_image_with_on_error_skip_as_tum_does(tmp_path):
    import json

    import cv2
    import numpy as np

    raw = tmp_path / "walk"
    raw.mkdir()
    rng = np.random.default_rng(0)
    for k in range(12):
        cv2.imwrite(str(raw / f"frame_{k:02d}.png"), rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    bad = raw / "frame_05.png"
    bad.write_bytes(bad.read_bytes()[:40])  # truncated: its header cannot be read
    args = ("ingest", "folder", raw, "--out", tmp_path / "data", "--fps", "10", "--fov", "60", "--size", "32x16",
            "--triplet-dt", "0.1", "--scheduler", "threads", "--quiet")
    res = cli(*args)
    assert res.exit_code == 2 and "frame_05.png" in res.stderr, res.output
    res = cli(*args, "--on-error", "skip")
    assert res.exit_code == 0, res.output
    info = json.loads((tmp_path / "data" / "folder" / "ingest.json").read_text())
    assert info["counts"]["skipped_frames"] == 1 and info["counts"]["frames"] == 11

"""--overwrite replaces a complete store or mix only once the new one is complete (pipeline/storage/swap.py):
a bad input, a damaged frame or a failed shard leaves the old output as it was."""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from conftest import cli
from simvodis_data.pipeline.fixtures.tum import write_tum
from simvodis_data.pipeline.storage import swap
from simvodis_data.pipeline.storage.location import Folder


def _digest(folder: Path) -> str:
    """Every file's path and bytes: the same digest is the same output."""
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(folder)).encode() + p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def small_tum(tmp_path_factory) -> Path:
    return write_tum(tmp_path_factory.mktemp("raw"), frames=12, freiburg=3, name="seq")


def _ingest(raw: Path, data: Path, *more: str):
    return cli("ingest", "tum", raw, "--out", data, "--size", "64x32", "--triplet-dt", "0.1", "--scheduler",
               "threads", "--quiet", *more)


@pytest.mark.slow
def test_ingest_overwrite_keeps_the_old_store_until_the_new_is_complete(small_tum, tmp_path):
    data = tmp_path / "data"
    assert _ingest(small_tum, data).exit_code == 0
    before = _digest(data / "tum")
    res = _ingest(tmp_path / "nonexistent", data, "--overwrite")
    assert res.exit_code == 2 and "nonexistent" in res.stderr
    assert _digest(data / "tum") == before and sorted(p.name for p in data.iterdir()) == ["tum"]

    bad = tmp_path / "bad" / small_tum.name  # the same sequence name: the same store
    shutil.copytree(small_tum, bad)
    png = sorted((bad / "rgb").glob("*.png"))[5]
    png.write_bytes(png.read_bytes()[:60])  # truncated: --on-error fail (the default) stops the run
    res = _ingest(bad, data, "--overwrite")
    assert res.exit_code == 2 and png.name in res.stderr, res.output
    assert _digest(data / "tum") == before  # the complete store is still the old one, whole

    res = _ingest(small_tum, data, "--overwrite", "--size", "32x16")
    assert res.exit_code == 0, res.output
    info = json.loads((data / "tum" / "ingest.json").read_text())
    assert info["dataset"] == "tum" and info["options"]["size"] == [32, 16]
    assert sorted(p.name for p in data.iterdir()) == ["tum"]  # no sibling left behind
    assert cli("verify", data / "tum").exit_code == 0


def test_recover_mends_a_replacement_killed_between_its_renames(tmp_path):
    folder = Folder(tmp_path / "tum")
    old, new = swap.sibling(folder, "old"), swap.sibling(folder, "new")
    Path(old.path).mkdir()
    Path(old.path, "ingest.json").write_text("{}")
    Path(new.path).mkdir()
    Path(new.path, "ingest.json").write_text("{}")  # complete, not yet in place: the old one stays
    swap.recover(folder, "ingest.json")
    assert (tmp_path / "tum" / "ingest.json").is_file() and sorted(p.name for p in tmp_path.iterdir()) == ["tum"]


def test_publish_exchanges_in_one_step(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "mix.json").write_text("old")
    folder = Folder(tmp_path / "out")
    new = swap.sibling(folder, "new")
    Path(new.path).mkdir()
    Path(new.path, "mix.json").write_text("new")
    swap.publish(new, folder)
    assert (tmp_path / "out" / "mix.json").read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


@pytest.mark.slow
def test_mix_overwrite_keeps_the_old_mix_until_the_new_is_complete(tmp_path):
    import synthetic_sources as synth

    data, recipe = synth.sources_with_recipe(tmp_path)
    out = tmp_path / "mixes" / "m"
    args = ("mix", "--recipe", recipe, "--data", data, "--out", out, "--shard-triplets", "8", "--size", "32x16",
            "--scheduler", "threads", "--quiet")
    assert cli(*args).exit_code == 0
    before = _digest(out)
    shard = next(p for p in (data / "tum" / "store.zarr").rglob("*") if p.is_file() and "/c/" in str(p))
    good = shard.read_bytes()
    shard.write_bytes(good[:40])  # a damaged source shard: the new mix fails after planning
    res = cli(*args, "--overwrite", "--seed", "1")
    assert res.exit_code == 2, res.output
    assert _digest(out) == before and not (out.parent / ".m.new" / "mix.json").exists()  # kept to resume, unfinished
    shard.write_bytes(good)
    res = cli(*args, "--overwrite", "--seed", "1")
    assert res.exit_code == 0, res.output
    assert json.loads((out / "mix.json").read_text())["seed"] == 1 and _digest(out) != before
    assert sorted(p.name for p in out.parent.iterdir()) == ["m"] and cli("verify", out).exit_code == 0

"""The mix's own shard path: the same mixes as before, read by Zarr, damage in a source named, resume after a kill.

Sources are random frames written with plain Zarr (tests/synthetic_sources.py); tests/data/mix_before.json is
what pipeline/mix.py made of them before it read and wrote shards itself (through Zarr then).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr

import kill_at
import synthetic_sources as synth
from conftest import cli
from simvodis_data.pipeline.storage import shards
from simvodis_data.core.errors import InputError
from simvodis_data.pipeline.mix import mix
from simvodis_data.pipeline.ingest.normalize import make_plan, transform_K

pytestmark = pytest.mark.slow  # builds mixes of every codec chain (the two-minute tier is `-m "not slow"`)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def sources(tmp_path_factory) -> Path:
    return synth.write_sources(tmp_path_factory.mktemp("synthetic") / "data")


@pytest.fixture(scope="session")
def recipe(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("recipe") / "before.toml"
    path.write_text(synth.RECIPE)
    return path


@pytest.fixture(scope="session")
def reference() -> dict:
    return json.loads(synth.REFERENCE.read_text())


def run(recipe, data, out, **kw):
    return mix(recipe, data, out, progress=False, **{"scheduler": "threads", **synth.MIX, **kw})


def same_as_before(out: Path, reference: dict, summary: dict | None = None) -> None:
    summary = summary or json.loads((out / "mix.json").read_text())
    manifest = pq.read_table(out / "manifest.parquet").to_pandas()
    assert {c: manifest[c].tolist() for c in manifest.columns} == reference["manifest"]
    assert summary["checksums"] == reference["checksums"]  # sha256 of every shard's raw frames and K
    assert summary["triplets"] == reference["triplets"] and summary["shards"] == reference["shards"]
    assert not (out / "partial").exists()
    temps = [p for p in out.rglob("*") if p.name.endswith((".tmp", ".partial"))]
    assert not temps, temps


@pytest.fixture(scope="session")
def new_mix(sources, recipe, tmp_path_factory):
    out = tmp_path_factory.mktemp("new") / "mix"
    return out, run(recipe, sources, out)


def test_the_mix_is_the_one_made_before(new_mix, reference):
    out, summary = new_mix
    same_as_before(out, reference, summary)


def test_the_mix_reads_through_zarr_as_the_source_frames(new_mix, sources):
    """Every row, read through Zarr from the mix, is its three source frames read through Zarr (resized with
    OpenCV's area filter where the source is larger), and K is the source's K for the mix's size."""
    out, _ = new_mix
    frames = synth.source_frames(sources)
    group = zarr.open_group(str(out / "triplets.zarr"), mode="r")
    rgb, K = group["rgb"][:], group["K"][:]
    size = synth.MIX["size"]
    manifest = pq.read_table(out / "manifest.parquet").to_pandas()
    assert set(manifest.dataset) == {"tum", "big"}
    for r in manifest.itertuples():
        src = frames[(r.dataset, r.sequence)][[r.prev, r.center, r.next]]
        if src.shape[2] != size[0]:
            src = np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in src])
        np.testing.assert_array_equal(rgb[r.index], src)
        g = zarr.open_group(str(sources / r.dataset / "store.zarr" / r.sequence), mode="r")
        native = tuple(g.attrs["size"])
        want = np.array(g.attrs["K"]) if native == size else transform_K(np.array(g.attrs["K"]), make_plan(native, size, "resize"))
        np.testing.assert_allclose(K[r.index], want.astype(np.float32))
    lay = shards.layout(group["rgb"])
    index = np.frombuffer((out / "triplets.zarr" / "rgb" / lay.key(0)).read_bytes()[-lay.index_bytes:-4], "<u8")
    assert (index != shards.EMPTY).all()  # every chunk stored, as FORMAT.md says


def _flip_chunk_byte(shard_file: Path, lay: shards.Layout, k: int) -> None:
    data = bytearray(shard_file.read_bytes())
    index = np.frombuffer(bytes(data[-lay.index_bytes:-4]), "<u8").reshape(lay.chunks, 2)
    data[int(index[k, 0]) + 20] ^= 0x01
    shard_file.write_bytes(bytes(data))


@pytest.mark.parametrize("damage, why", [("flip", "is corrupt (chunk fails its CRC32C)"),
                                         ("zero", "is corrupt (shard index is 0 bytes"),
                                         ("remove", "is missing")])
def test_a_damaged_source_chunk_fails_the_mix_naming_it(sources, recipe, tmp_path, damage, why):
    """Issue 13's zero-filled triplets: a flipped byte, a zero-byte or a missing source shard stop the mix with
    one line naming the store, array, shard and frame, exit code 2, and no mix.json."""
    data = tmp_path / "data"
    shutil.copytree(sources, data)
    rgb = zarr.open_array(str(data / "tum" / "store.zarr" / "tum_seq1" / "rgb"), mode="r")
    lay = shards.layout(rgb)
    shard_file = data / "tum" / "store.zarr" / "tum_seq1" / "rgb" / lay.key(1)  # frames 32-39
    if damage == "flip":
        _flip_chunk_byte(shard_file, lay, 1)  # frame 33
    elif damage == "zero":
        shard_file.write_bytes(b"")
    else:
        shard_file.unlink()
    res = cli("mix", "--recipe", recipe, "--data", data, "--out", tmp_path / "mix", "--scheduler", "threads",
              "--shard-triplets", "8", "--size", "32x16", "--seed", "3", "--quiet")
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {shard_file}: "), res.stderr
    assert f"store {data / 'tum'}, array tum_seq1/rgb, shard 1 (frames 32-39): frame 3" in lines[0] and why in lines[0]
    if damage == "flip":
        assert ": frame 33 cannot be read" in lines[0]
    assert not (tmp_path / "mix" / "mix.json").exists()


@pytest.mark.slow
def test_a_mix_killed_mid_shard_reruns_to_the_same_mix(sources, recipe, reference, tmp_path):
    out = tmp_path / "mix"
    args = [sys.executable, str(ROOT / "tests" / "kill_at.py"), "3", "mix", "--recipe", recipe, "--data", sources,
            "--out", out, "--scheduler", "threads", "--workers", "1", "--shard-triplets", "8", "--size", "32x16",
            "--seed", "3", "--quiet"]
    res = subprocess.run([str(a) for a in args], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == -9, res.stderr
    assert not (out / "mix.json").exists() and list(out.rglob("*.tmp"))  # killed half way through shard 2's file
    summary = run(recipe, sources, out)
    assert summary["resumed"] and summary["kept_shards"] == 2
    same_as_before(out, reference, summary)


@pytest.mark.slow
def test_a_killed_cluster_worker_changes_nothing(sources, recipe, reference, tmp_path):
    """A Dask worker process killed in the middle of a shard write: its task runs again on the worker the
    nanny starts, and the mix is the same."""
    import cloudpickle
    from distributed import Client, LocalCluster

    cloudpickle.register_pickle_by_value(kill_at)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        before = client.run(lambda: __import__("os").getpid())
        victim = sorted(before)[0]
        client.run(kill_at.install, 2, workers=[victim])
        summary = run(recipe, sources, tmp_path / "mix", scheduler=cluster.scheduler_address)
        after = client.run(lambda: __import__("os").getpid())
    assert before[victim] not in after.values()  # that worker process died (and was replaced)
    same_as_before(tmp_path / "mix", reference, summary)


@pytest.mark.slow
def test_a_source_layout_not_read_here_goes_through_zarr_and_is_checked(sources, recipe, reference, tmp_path):
    """A source array with another codec chain (gzip) is read through Zarr; its mix is the same, and a missing
    shard file there is refused (Zarr would read zeros)."""
    from zarr.codecs import GzipCodec

    data = tmp_path / "data"
    shutil.copytree(sources, data)
    group = zarr.open_group(str(data / "tum" / "store.zarr" / "tum_seq0"), mode="r+")
    frames, attrs = group["rgb"][:], dict(group.attrs)
    del group["rgb"]
    arr = group.create_array("rgb", shape=frames.shape, dtype="uint8", chunks=(1,) + frames.shape[1:],
                             shards=(32,) + frames.shape[1:], compressors=[GzipCodec(level=1)], fill_value=0)
    arr[:] = frames
    group.update_attributes(attrs)
    synth.rerecord(data / "tum")  # the store as an ingest writing this layout would record it
    with pytest.raises(shards.NotNative):
        shards.layout(arr)
    same_as_before(tmp_path / "mix", reference, run(recipe, data, tmp_path / "mix"))
    (data / "tum" / "store.zarr" / "tum_seq0" / "rgb" / "c" / "0" / "0" / "0" / "0").unlink()
    with pytest.raises(InputError, match=r"array tum_seq0/rgb, shard \d+ \(frames \d+-\d+\): frame \d+ cannot be read: the file is missing"):
        run(recipe, data, tmp_path / "mix2")

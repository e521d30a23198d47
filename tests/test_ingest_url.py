"""Ingest straight to any fsspec file system (moto's S3 server on loopback) and resume after a kill -9 mid-shard,
to S3 and locally: the same store as an uninterrupted local ingest, no temp file left."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from conftest import cli
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest
from simvodis_data.pipeline.mix import mix

pytestmark = pytest.mark.slow  # a moto S3 server and ingests through it (the two-minute tier is `-m "not slow"`)

ROOT = Path(__file__).resolve().parents[1]
OPTIONS = dict(size=(64, 32), triplet_dt=0.1, scheduler="threads")
CLI_OPTIONS = ["--size", "64x32", "--triplet-dt", "0.1", "--scheduler", "threads", "--quiet"]


@pytest.fixture(scope="module")
def bucket(s3):
    fs, options = s3
    fs.call_s3("create_bucket", Bucket="ingest")
    return fs, options


@pytest.fixture(scope="module")
def local(tum_sequence, tmp_path_factory) -> Path:
    """The uninterrupted local ingest every other one must equal."""
    out = tmp_path_factory.mktemp("local")
    ingest("tum", [tum_sequence], out, IngestOptions(**OPTIONS), progress=False)
    return out / "tum"


def same_store(info: dict, local: Path, group_url: str, storage_options: dict | None = None) -> None:
    want = json.loads((local / "ingest.json").read_text())
    assert info["sequences"] == want["sequences"] and info["counts"] == want["counts"]
    kw = {"storage_options": storage_options} if storage_options else {}
    got = zarr.open_group(group_url, mode="r", **kw)
    ref = zarr.open_group(str(local / "store.zarr"), mode="r")
    for seq in ref.group_keys():
        for name in ("rgb", "depth", "timestamp", "pose"):
            np.testing.assert_array_equal(got[seq][name][:], ref[seq][name][:])
        assert dict(got[seq].attrs) == dict(ref[seq].attrs)


def test_ingest_to_s3_then_mix_from_and_to_s3(tum_sequence, local, bucket, tmp_path):
    fs, options = bucket
    info = ingest("tum", [tum_sequence], "s3://ingest/data", IngestOptions(**OPTIONS), progress=False,
                  storage_options=options)
    same_store(info, local, "s3://ingest/data/tum/store.zarr", options)
    assert sorted(p.rsplit("/", 1)[-1] for p in fs.ls("ingest/data/tum", refresh=True)) == \
        ["frames.parquet", "ingest.json", "store.zarr", "triplets.parquet"]
    assert fs.cat_file("ingest/data/tum/triplets.parquet") == (local / "triplets.parquet").read_bytes()
    remote = mix("r", "s3://ingest/data", "s3://ingest/mix", seed=1, scheduler="threads", storage_options=options,
                 progress=False)
    here = mix("r", local.parent, tmp_path / "mix", seed=1, scheduler="threads", progress=False)
    assert remote["checksums"] == here["checksums"] and remote["triplets"] == here["triplets"]


def test_an_ingest_to_s3_killed_mid_shard_resumes(tum_sequence, local, bucket):
    fs, options = bucket
    args = [sys.executable, str(ROOT / "tests" / "kill_at.py"), "3", "ingest", "tum", str(tum_sequence), "--out",
            "s3://ingest/killed", "--storage-options", json.dumps(options), *CLI_OPTIONS]
    res = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == -9, res.stderr  # killed at the third shard file: rgb of frames 32-39
    fs.invalidate_cache()
    written = [p for p in fs.find("ingest/killed/tum/store.zarr") if "/c/" in p]
    assert not fs.exists("ingest/killed/tum/ingest.json") and len(written) == 2, written
    res = cli("ingest", "tum", tum_sequence, "--out", "s3://ingest/killed", "--storage-options", json.dumps(options),
              *CLI_OPTIONS)
    assert res.exit_code == 0, res.output
    info = json.loads(fs.cat_file("ingest/killed/tum/ingest.json"))
    same_store(info, local, "s3://ingest/killed/tum/store.zarr", options)
    assert not fs.exists("ingest/killed/tum/partial")


def test_a_local_ingest_killed_mid_shard_resumes_and_leaves_no_temp(tum_sequence, local, tmp_path):
    args = [sys.executable, str(ROOT / "tests" / "kill_at.py"), "3", "ingest", "tum", str(tum_sequence), "--out",
            str(tmp_path), *CLI_OPTIONS]
    res = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == -9, res.stderr
    assert list((tmp_path / "tum" / "store.zarr").rglob("*.tmp"))  # half a shard file, as a kill leaves it
    info = ingest("tum", [tum_sequence], tmp_path, IngestOptions(**OPTIONS), progress=False)
    same_store(info, local, str(tmp_path / "tum" / "store.zarr"))
    assert not [p for p in (tmp_path / "tum").rglob("*") if p.name.endswith((".tmp", ".partial"))]
    assert sorted(p.name for p in (tmp_path / "tum").iterdir()) == \
        ["frames.parquet", "ingest.json", "store.zarr", "triplets.parquet"]


def test_a_url_target_holding_other_files_is_refused_and_kept(tum_sequence, bucket):
    """As for folders: ingest removes only what it wrote, also with --overwrite, and names what it found."""
    fs, options = bucket
    fs.pipe_file("ingest/mine/tum/notes.txt", b"mine")
    res = cli("ingest", "tum", tum_sequence, "--out", "s3://ingest/mine", "--storage-options", json.dumps(options),
              "--overwrite", *CLI_OPTIONS)
    assert res.exit_code == 2 and "notes.txt" in res.stderr and "did not write" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert fs.cat_file("ingest/mine/tum/notes.txt") == b"mine"
    res = cli("ingest", "tum", tum_sequence, "--out", "s3://ingest/mine", "--storage-options", "[1]", *CLI_OPTIONS)
    assert res.exit_code == 2 and "JSON object" in res.stderr

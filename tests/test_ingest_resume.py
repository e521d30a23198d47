"""Ingest always resumes (issue 13 items 5-9, issue 16): every file durable before it counts, each sequence
finished as its last shard lands, done shards kept across a crash, unreadable partial files redone, edited
listing files redone, unusable names and useless runs refused with one line."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr

import simvodis_data.adapters.tum as tum
from simvodis_data.adapters import base, texts
from conftest import cli
from simvodis_data.pipeline.ingest import run as ingest_mod
from simvodis_data.pipeline.ingest import write as ingest_shards
from simvodis_data.core.errors import InputError
from simvodis_data.pipeline.ingest.run import IngestOptions, ingest

OPTIONS = dict(size=(64, 32), triplet_dt=0.1, scheduler="threads", workers=1)
NAMES = ("rgbd_dataset_freiburg1_a", "rgbd_dataset_freiburg1_b")


@pytest.fixture(scope="module")
def two(tum_sequence, tmp_path_factory) -> Path:
    """Two 40-frame sequences (two shards each) in one folder."""
    raw = tmp_path_factory.mktemp("two")
    for name in NAMES:
        shutil.copytree(tum_sequence, raw / name)
    return raw


@pytest.fixture(scope="module")
def clean(two, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean")
    ingest("tum", [two], out, IngestOptions(**OPTIONS), progress=False)
    return out / "tum"


def same_as(got: Path, want: Path) -> None:
    """Byte-equal manifests, the same ingest.json but for its timing, equal arrays and attributes, nothing left over."""
    for name in ("frames.parquet", "triplets.parquet"):
        assert (got / name).read_bytes() == (want / name).read_bytes(), name
    a, b = (json.loads((p / "ingest.json").read_text()) for p in (got, want))
    assert {k: v for k, v in a.items() if k != "seconds"} == {k: v for k, v in b.items() if k != "seconds"}
    g, w = (zarr.open_group(str(p / "store.zarr"), mode="r") for p in (got, want))
    assert sorted(g.group_keys()) == sorted(w.group_keys())
    for seq in w.group_keys():
        assert dict(g[seq].attrs) == dict(w[seq].attrs)
        for arr in w[seq].array_keys():
            np.testing.assert_array_equal(g[seq][arr][:], w[seq][arr][:])
    assert sorted(p.name for p in got.iterdir()) == ["frames.parquet", "ingest.json", "store.zarr", "triplets.parquet"]
    assert not [p for p in got.rglob("*") if p.name.endswith((".tmp", ".partial"))]


def count_shard_tasks(monkeypatch) -> list:
    started = []
    real = ingest_shards.write_ingest_shard

    def counting(task):
        started.append((task.src.name, task.start))
        return real(task)

    monkeypatch.setattr(ingest_shards, "write_ingest_shard", counting)
    return started


def crash_reading(monkeypatch, sequence: str, frame: int) -> None:
    """The TUM reader of `sequence` raises KeyboardInterrupt (as a kill would stop it) at frame `frame`."""
    real_load = tum.load_sequence

    def load(folder, intrinsics=None):
        src = real_load(folder, intrinsics)
        if folder.name == sequence:
            read, victim = src.read, src.frames[frame]

            def read_until(ref):
                if ref is victim:
                    raise KeyboardInterrupt
                return read(ref)

            src.read = read_until
        return src

    monkeypatch.setattr(tum, "load_sequence", load)


@pytest.mark.slow
def test_every_kind_of_file_is_fsynced(tum_sequence, tmp_path, monkeypatch):
    """Item 5: ingest.json, the manifests, the partial files, Zarr's metadata and the shard files reach the disk
    (fsync) before they count, and the folder before ingest.json."""
    synced = []
    real = os.fsync

    def fsync(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}").removesuffix(" (deleted)"))
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    ingest("tum", [tum_sequence], tmp_path, IngestOptions(**OPTIONS), progress=False)
    target, seq = str(tmp_path / "tum"), tum_sequence.name
    names = [Path(p).name for p in synced]
    wanted = {
        "ingest.json": lambda p, n: p.startswith(target + "/.ingest.json."),
        "frames.parquet": lambda p, n: p.startswith(target + "/.frames.parquet."),
        "triplets.parquet": lambda p, n: p.startswith(target + "/.triplets.parquet."),
        "partial report": lambda p, n: p.startswith(f"{target}/partial/.{seq}.report.json."),
        "partial frames": lambda p, n: p.startswith(f"{target}/partial/.{seq}.frames.parquet."),
        "partial triplets": lambda p, n: p.startswith(f"{target}/partial/.{seq}.triplets.parquet."),
        "store zarr.json": lambda p, n: p == f"{target}/store.zarr/zarr.json",
        "sequence zarr.json": lambda p, n: p == f"{target}/store.zarr/{seq}/zarr.json",
        "array zarr.json": lambda p, n: p == f"{target}/store.zarr/{seq}/rgb/zarr.json",
        "rgb shard": lambda p, n: p.startswith(f"{target}/store.zarr/{seq}/rgb/c/"),
        "depth shard": lambda p, n: p.startswith(f"{target}/store.zarr/{seq}/depth/c/"),
        "pose shard": lambda p, n: p.startswith(f"{target}/store.zarr/{seq}/pose/c/"),
        "dataset folder": lambda p, n: p == target,
        "store folder": lambda p, n: p == f"{target}/store.zarr",
    }
    missing = [kind for kind, test in wanted.items() if not any(test(p, n) for p, n in zip(synced, names))]
    assert not missing, missing
    last_folder = max(i for i, p in enumerate(synced) if p == target)
    first_json = min(i for i, p in enumerate(synced) if p.startswith(target + "/.ingest.json."))
    store_root = max(i for i, p in enumerate(synced) if p == f"{target}/store.zarr/zarr.json")
    assert store_root < first_json and any(p == target for p in synced[:first_json]), "folder synced before ingest.json"
    assert last_folder > first_json  # and after its rename


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["report-truncated", "report-empty", "frames-truncated", "triplets-garbage"])
def test_an_unreadable_partial_file_is_unfinished_work(two, clean, tmp_path, monkeypatch, damage):
    """Item 6: a run stopped after both sequences were finished, one partial file then damaged (as a kill while
    it was written could leave it without the temp + rename): the rerun redoes that sequence's finishing only
    (its shards were kept) and completes, equal to a clean run."""
    out = tmp_path / "out"

    def stop(*args, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(ingest_mod, "_complete_store", stop)
    with pytest.raises(KeyboardInterrupt):
        ingest("tum", [two], out, IngestOptions(**OPTIONS), progress=False)
    monkeypatch.undo()
    kind, how = damage.split("-")
    suffix = {"report": "report.json", "frames": "frames.parquet", "triplets": "triplets.parquet"}[kind]
    path = out / "tum" / "partial" / f"{NAMES[1]}.{suffix}"
    data = path.read_bytes()
    path.write_bytes({"truncated": data[:len(data) // 2], "empty": b"", "garbage": b"PAR1 not parquet"}[how])
    started = count_shard_tasks(monkeypatch)
    ingest("tum", [two], out, IngestOptions(**OPTIONS), progress=False)
    assert started == []  # every shard was marked done and whole
    same_as(out / "tum", clean)


@pytest.mark.slow
def test_each_sequence_finishes_when_its_last_shard_lands_and_shards_survive(two, clean, tmp_path, monkeypatch):
    """Item 7: a crash in the second sequence's second shard finds the first sequence finished and the second
    one's first shard marked done; the rerun does only the one shard missing."""
    out = tmp_path / "out"
    crash_reading(monkeypatch, NAMES[1], 35)
    with pytest.raises(KeyboardInterrupt):
        ingest("tum", [two], out, IngestOptions(**OPTIONS), progress=False)
    partial = out / "tum" / "partial"
    assert sorted(p.name for p in partial.iterdir() if p.name.startswith(NAMES[0])) == \
        [f"{NAMES[0]}.{kind}" for kind in ("frames.parquet", "report.json", "shards", "triplets.parquet")]
    assert not list(partial.glob(f"{NAMES[1]}.*.parquet"))
    assert [p.name for p in (partial / f"{NAMES[1]}.shards").iterdir()] == ["000000000.json"]
    monkeypatch.undo()
    started = count_shard_tasks(monkeypatch)
    ingest("tum", [two], out, IngestOptions(**OPTIONS), progress=False)
    assert started == [(NAMES[1], 32)]
    same_as(out / "tum", clean)


@pytest.mark.slow
def test_a_damaged_shard_or_mark_is_redone(two, clean, tmp_path, monkeypatch):
    """A marked shard whose file is gone or cut short (a power loss before it was synced) and a marker that is
    not JSON are both redone, not believed."""
    out = tmp_path / "out"
    crash_reading(monkeypatch, NAMES[1], 35)
    with pytest.raises(KeyboardInterrupt):
        ingest("tum", [two], out, IngestOptions(**OPTIONS), progress=False)
    monkeypatch.undo()
    (out / "tum" / "partial" / f"{NAMES[0]}.report.json").unlink()  # so that sequence a is looked at again
    shard = out / "tum" / "store.zarr" / NAMES[0] / "depth" / "c" / "1" / "0" / "0"
    shard.write_bytes(shard.read_bytes()[:100])
    (out / "tum" / "partial" / f"{NAMES[1]}.shards" / "000000000.json").write_text('{"fingerprint": ')
    started = count_shard_tasks(monkeypatch)
    ingest("tum", [two], out, IngestOptions(**OPTIONS), progress=False)
    assert sorted(started) == [(NAMES[0], 32), (NAMES[1], 0), (NAMES[1], 32)]
    same_as(out / "tum", clean)


@pytest.mark.slow
def test_an_edited_listing_redoes_its_sequence(two, tmp_path, monkeypatch):
    """Item 8: rgb.txt edited after a crash (the same frame count: one timestamp moved) redoes that sequence;
    the other one's shards are kept."""
    raw = shutil.copytree(two, tmp_path / "raw")
    out = tmp_path / "out"
    crash_reading(monkeypatch, NAMES[1], 35)
    with pytest.raises(KeyboardInterrupt):
        ingest("tum", [raw], out, IngestOptions(**OPTIONS), progress=False)
    monkeypatch.undo()
    listing = raw / NAMES[0] / "rgb.txt"
    lines = listing.read_text().splitlines()
    rows = [i for i, line in enumerate(lines) if line and not line.startswith("#")]
    stamp, name = lines[rows[5]].split()
    moved = float(stamp) + 0.002  # still between its neighbours (~33 ms apart)
    lines[rows[5]] = f"{moved:.6f} {name}"
    listing.write_text("\n".join(lines) + "\n")
    started = count_shard_tasks(monkeypatch)
    ingest("tum", [raw], out, IngestOptions(**OPTIONS), progress=False)
    assert sorted(started) == [(NAMES[0], 0), (NAMES[0], 32), (NAMES[1], 32)]
    stamps = zarr.open_group(str(out / "tum" / "store.zarr"), mode="r")[NAMES[0]]["timestamp"][:]
    assert stamps[5] == pytest.approx(moved, abs=1e-6)


def test_listing_files_count_for_their_own_sequence_and_shared_ones_for_all(tmp_path):
    a, b, calib = tmp_path / "a", tmp_path / "b", tmp_path / "calib.txt"
    for folder in (a, b):
        folder.mkdir()
        (folder / "rgb.txt").write_text(f"{folder.name}\n")
    calib.write_text("K\n")
    with texts.recording_texts() as read:
        for path in (a / "rgb.txt", b / "rgb.txt", calib):
            texts.read_text(path)
    src = lambda folder: base.SequenceSource(folder.name, str(folder), None, "indoor", 30.0, [], None)
    got = base.listings([src(a), src(b)], read)
    assert sorted(got["a"]) == sorted([str(a / "rgb.txt"), str(calib)])
    assert sorted(got["b"]) == sorted([str(b / "rgb.txt"), str(calib)])
    assert len(set(got["a"].values())) == 2 and got["a"][str(calib)] == got["b"][str(calib)]


# --- names and useless work ---------------------------------------------------------------------------------


def one_line_error(res, *says: str) -> str:
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert all(s in lines[0] for s in says), lines[0]
    return lines[0]


def test_a_sequence_without_a_usable_name_is_refused(tum_sequence, tmp_path, monkeypatch):
    """Item 9: `ingest tum .` inside a sequence folder would make a sequence "" at the store root."""
    raw = shutil.copytree(tum_sequence, tmp_path / "raw" / "my_sequence")
    monkeypatch.chdir(raw)
    res = cli("ingest", "tum", ".", "--out", tmp_path / "out", "--intrinsics", "500,500,320,240", "--quiet")
    one_line_error(res, "error: .: sequence name ''", "not usable")
    assert not (tmp_path / "out" / "tum" / "store.zarr").exists()


def test_two_sequences_of_one_name_are_refused(tum_sequence, tmp_path):
    other = shutil.copytree(tum_sequence, tmp_path / "elsewhere" / tum_sequence.name)
    res = cli("ingest", "tum", tum_sequence, other, "--out", tmp_path / "out", "--quiet")
    one_line_error(res, str(other), f"gives sequence {tum_sequence.name}", str(tum_sequence))


@pytest.mark.parametrize("flag, value, says", [("--triplet-dt", "-1", "--triplet-dt must be a positive"),
                                                ("--triplet-dt", "nan", "--triplet-dt must be a positive"),
                                                ("--triplet-dt", "0", "--triplet-dt must be a positive"),
                                                ("--max-skipped", "1.5", "--max-skipped must be a fraction"),
                                                ("--min-motion", "0.01", "--min-motion wants METRES,DEGREES")])
def test_unusable_options_are_refused_before_any_work(tum_sequence, tmp_path, flag, value, says):
    res = cli("ingest", "tum", tum_sequence, "--out", tmp_path, "--quiet", flag, value)
    one_line_error(res, says)
    assert not (tmp_path / "tum").exists()


@pytest.mark.slow
def test_too_many_skipped_frames_are_not_a_success(tum_sequence, tmp_path):
    """Issue 16: every frame (or more than --max-skipped of them) unreadable under --on-error skip exits 2."""
    raw = shutil.copytree(tum_sequence, tmp_path / "raw" / tum_sequence.name)
    images = sorted((raw / "rgb").iterdir())
    for png in images[:24]:  # 24 of 40: more than half
        png.write_bytes(b"")
    args = ["ingest", "tum", raw, "--out", tmp_path / "out", "--triplet-dt", "0.1", "--size", "64x32", "--quiet",
            "--on-error", "skip"]
    one_line_error(cli(*args), str(raw), "24 of 40 frames could not be read", "--max-skipped 0.5", "file is empty")
    assert not (tmp_path / "out" / "tum" / "ingest.json").exists()
    res = cli(*args, "--max-skipped", "0.6")  # allowed: the shards written before are kept
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "out" / "tum" / "ingest.json").read_text())["counts"]["skipped_frames"] == 24
    for png in images[24:]:
        png.write_bytes(b"")
    one_line_error(cli(*args, "--max-skipped", "1", "--overwrite"), str(raw), "gives no triplets: 40 frames")


@pytest.mark.slow
def test_a_key_error_inside_ingest_keeps_its_traceback(tum_sequence, tmp_path, monkeypatch):
    """Issue 16: only input errors become one line; a KeyError is a bug, never printed as its bare key."""
    def broken(*args, **kw):
        raise KeyError("rgb")

    monkeypatch.setattr(ingest_mod, "_complete_store", broken)
    res = cli("ingest", "tum", tum_sequence, "--out", tmp_path, "--triplet-dt", "0.1", "--size", "64x32", "--quiet")
    assert res.exit_code == 1 and isinstance(res.exception, KeyError), res.output
    assert "error: rgb" not in res.stderr

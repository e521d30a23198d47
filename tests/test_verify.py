"""Every byte checked (issue 13 items 3 and 4): `verify` names each damaged, missing or extra file of a store or a
mix; `mix --verify` and plain `mix` refuse damaged sources; no read path returns zeros for a frame a store holds;
every array carries a CRC32C; the stream refuses a mix row whose K is not its sequence's."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr
from zarr.codecs import Crc32cCodec, ShardingCodec

import synthetic_sources as synth
from conftest import cli
from simvodis_data.pipeline.storage import checked, shards, verify
from simvodis_data.core.errors import InputError
from simvodis_data.pipeline.mix import mix
from simvodis_data.pipeline.stream.loader import TripletStream

MIX_ARGS = ["--scheduler", "threads", "--workers", "1", "--shard-triplets", "8", "--size", "32x16", "--quiet"]


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> tuple[Path, Path]:
    return synth.sources_with_recipe(tmp_path_factory.mktemp("verify"))


@pytest.fixture(scope="module")
def a_mix(sources, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("verify_mix") / "mix"
    mix(sources[1], sources[0], out, scheduler="threads", progress=False, **synth.MIX)
    return out


def flip(path: Path, at: int | None = None) -> None:
    """Flip one bit in the middle of a file (or at byte `at`)."""
    data = bytearray(path.read_bytes())
    data[len(data) // 2 if at is None else at] ^= 0x01
    path.write_bytes(bytes(data))


def damage(path: Path, how: str) -> None:
    if how == "remove":
        path.unlink()
    elif how == "zero":
        path.write_bytes(b"")
    else:
        flip(path)


def verify_cli(path: Path):
    res = cli("verify", path, "--quiet")
    problems = res.stderr.strip().splitlines()
    return res, problems


def test_an_intact_store_and_mix_verify(tum_store, a_mix):
    for path, kind in ((tum_store, "store"), (a_mix, "mix")):
        res, problems = verify_cli(path)
        assert res.exit_code == 0 and not problems, res.output
        assert res.stdout.startswith(f"{path}: {kind} ok; ") and " MB checked in " in res.stdout


@pytest.mark.parametrize("how, why", [("remove", "the file is missing"), ("zero", "the file is corrupt (shard index"),
                                      ("flip", "fails its CRC32C")])
@pytest.mark.parametrize("array", ["rgb", "depth", "pose", "timestamp"])
def test_verify_names_a_damaged_store_shard(tum_store, tmp_path, array, how, why):
    store = tmp_path / "tum"
    shutil.copytree(tum_store, store)
    seq = json.loads((store / "ingest.json").read_text())["sequences"]
    name = sorted(seq)[0]
    arr = zarr.open_array(str(store / "store.zarr" / name / array), mode="r")
    shard = store / "store.zarr" / name / array / shards.layout(arr).key(arr.shape[0] // 32 if array != "pose" else 0)
    damage(shard, how)
    res, problems = verify_cli(store)
    assert res.exit_code == 2, res.output
    assert len(problems) == 1 and problems[0].startswith(f"{shard}: array ") and why in problems[0], problems
    assert "1 problem(s)" in res.stdout


@pytest.mark.slow
def test_verify_names_extra_files_and_a_replaced_shard(tum_store, tmp_path):
    store = tmp_path / "tum"
    shutil.copytree(tum_store, store)
    name = sorted(json.loads((store / "ingest.json").read_text())["sequences"])[0]
    rgb_dir = store / "store.zarr" / name / "rgb"
    extra = rgb_dir / "c" / "9" / "0" / "0" / "0"
    extra.parent.mkdir(parents=True)
    extra.write_bytes(b"x")
    arr = zarr.open_array(str(rgb_dir), mode="r")
    lay = shards.layout(arr)
    frames = checked.Reader(str(rgb_dir), arr=arr).shard(0)
    shards.write_shard(shards.location.fs_of(str(rgb_dir))[0], str(rgb_dir), lay, 0, frames[::-1].copy())  # whole, other order
    res, problems = verify_cli(store)
    assert res.exit_code == 2
    # the record names the replaced file itself (its bytes are not the ones ingest.json records)
    assert sorted(problems) == sorted([f"{extra}: extra file (ingest.json does not record it)",
                                       next(p for p in problems if p.startswith(f"{rgb_dir / lay.key(0)}: changed: "))])


@pytest.mark.slow
@pytest.mark.parametrize("array, how", [("rgb", "remove"), ("rgb", "flip"), ("K", "zero"), ("K", "flip")])
def test_verify_names_a_damaged_mix_file(a_mix, tmp_path, array, how):
    out = tmp_path / "mix"
    shutil.copytree(a_mix, out)
    shard = out / "triplets.zarr" / array / "c" / "2" / "0" / "0"
    shard = shard / "0" / "0" if array == "rgb" else shard
    damage(shard, how)
    res, problems = verify_cli(out)
    assert res.exit_code == 2 and len(problems) == 1 and problems[0].startswith(f"{shard}: array "), problems


@pytest.mark.slow
def test_verify_refuses_a_mix_json_claiming_2_36_triplets_before_allocating(a_mix, tmp_path):
    """mix.json sizes verify's manifest check: it is read through the stream's bounded reader."""
    out = tmp_path / "mix"
    shutil.copytree(a_mix, out)
    info = json.loads((out / "mix.json").read_text())
    (out / "mix.json").write_text(json.dumps({**info, "triplets": 2 ** 36}))
    res, problems = verify_cli(out)
    assert res.exit_code == 2 and len(problems) == 1, problems
    assert problems[0].startswith(f"error: {out / 'mix.json'}: triplets is 68719476736"), problems


@pytest.mark.slow
@pytest.mark.parametrize("how", ["remove", "zero", "flip"])
def test_mix_verify_and_plain_mix_refuse_a_damaged_source(sources, tmp_path, how):
    data = tmp_path / "data"
    shutil.copytree(sources[0], data)
    shard = data / "tum" / "store.zarr" / "tum_seq1" / "rgb" / "c" / "1" / "0" / "0" / "0"
    damage(shard, how)
    base = ["mix", "--recipe", sources[1], "--data", data, "--out", tmp_path / "mix", "--seed", "3", *MIX_ARGS]
    res = cli(*base, "--verify")
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith(f"{shard}: array ") and lines[1].startswith("error: "), lines
    assert not (tmp_path / "mix").exists()  # refused before anything is written
    res = cli(*base)  # without --verify the mix reads the damaged frames itself and refuses them
    assert res.exit_code == 2 and res.stderr.startswith(f"error: {shard}: "), res.output
    assert not (tmp_path / "mix" / "mix.json").exists()


def test_store_read_paths_never_return_zeros_for_a_missing_shard(tum_store, tmp_path):
    from simvodis_data.pipeline.infer.source import open_source
    from simvodis_data.pipeline.cli.inspect import preview
    from simvodis_data.pipeline.storage.store import read_depth

    store = tmp_path / "tum"
    shutil.copytree(tum_store, store)
    name = sorted(json.loads((store / "ingest.json").read_text())["sequences"])[0]
    group = zarr.open_group(str(store / "store.zarr" / name), mode="r")
    for array in ("rgb", "depth"):
        (store / "store.zarr" / name / array / shards.layout(group[array]).key(1)).unlink()  # frames 32..39
    assert group["rgb"][33].max() == 0  # what Zarr itself reads: a black frame
    src = open_source(store)
    with pytest.raises(InputError, match=r"rgb/c/1/0/0/0: array .*rgb, shard 1 \(items 32-39\): item 3\d cannot be "
                                         r"read: the file is missing"):
        list(src.read(np.arange(40)))
    with pytest.raises(InputError, match="depth/c/1/0/0: .*is missing"):
        read_depth(group, 35)
    assert read_depth(group, 3).shape == group["depth"].shape[1:]  # the frames that are there still read
    with pytest.raises(InputError, match="is missing"):
        preview(store, count=40)


def _crc_in(arr: zarr.Array) -> bool:
    codecs = arr.metadata.codecs
    inner = codecs[0].codecs if isinstance(codecs[0], ShardingCodec) else codecs
    return any(isinstance(c, Crc32cCodec) for c in inner)


def test_every_array_of_a_store_and_a_mix_carries_a_crc32c(tum_store, a_mix):
    store_arrays = list(zarr.open_group(str(tum_store / "store.zarr"), mode="r").arrays()) + [
        (f"{seq}/{name}", a) for seq, g in zarr.open_group(str(tum_store / "store.zarr"), mode="r").groups()
        for name, a in g.arrays()]
    mix_arrays = list(zarr.open_group(str(a_mix / "triplets.zarr"), mode="r").arrays())
    names = {n for n, _ in store_arrays} | {n for n, _ in mix_arrays}
    assert {"rgb", "K"} <= names and any(n.endswith("/pose") for n in names) and any(n.endswith("/depth") for n in names)
    assert [n for n, a in store_arrays + mix_arrays if not _crc_in(a)] == []


@pytest.mark.slow
def test_the_stream_refuses_a_flipped_byte_in_the_mix_K(a_mix, tmp_path):
    out = tmp_path / "mix"
    shutil.copytree(a_mix, out)
    K_file = out / "triplets.zarr" / "K" / "c" / "1" / "0" / "0"
    flip(K_file, 5)
    with pytest.raises(InputError) as err:
        list(TripletStream(out, shuffle=False))
    assert str(err.value).startswith(f"{K_file}: K of rows 8-15 cannot be read") and "\n" not in str(err.value)


@pytest.mark.slow
def test_the_stream_refuses_a_K_that_is_not_its_sequences(a_mix, tmp_path):
    """A K that passes its CRC (rewritten whole, or a mix from before the CRC) but is not what mix.json records."""
    out = tmp_path / "mix"
    shutil.copytree(a_mix, out)
    K = zarr.open_array(str(out / "triplets.zarr" / "K"), mode="r+")
    rows = K[8:16]
    rows[3, 0, 2] = -0.019  # issue 13's damaged cx
    K[8:16] = rows
    with pytest.raises(InputError, match=r"K/c/1/0/0: row 11 holds K \[\[.*-0.019.*not the K mix.json records for "):
        list(TripletStream(out, shuffle=False))
    res, problems = verify_cli(out)  # verify sees it too, naming the rewritten chunk file (mix.json's `files`)
    assert res.exit_code == 2 and problems == [next(p for p in problems if p.startswith(
        f"{out / 'triplets.zarr' / 'K' / 'c' / '1' / '0' / '0'}: changed: "))]


# --- issue 24 item 1: every file a store or mix consists of is recorded (size, sha256) and checked -------------


@pytest.mark.slow
def test_a_flipped_bit_in_a_store_table_is_named_by_verify_and_the_mix(tum_store, tmp_path):
    """Issue 24: byte 234 of triplets.parquet flipped turned triplet (1, 11, 21) into (0, 11, 21), `store ok`."""
    for table in ("triplets.parquet", "frames.parquet"):
        data = tmp_path / table / "data"
        shutil.copytree(tum_store, data / "tum")
        flip(data / "tum" / table, 234)
        res, problems = verify_cli(data / "tum")
        assert res.exit_code == 2 and problems == [next(p for p in problems if p.startswith(
            f"{data / 'tum' / table}: changed: "))], problems
        res = cli("mix", "--variant", "r", "--data", data, "--out", tmp_path / table / "mix", *MIX_ARGS)
        assert res.exit_code == 2 and res.stderr.startswith(f"error: {data / 'tum' / table}: changed: "), res.output
        assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / table / "mix").exists()


@pytest.mark.slow
def test_a_damaged_manifest_and_an_edited_zarr_json_of_a_mix_are_named(a_mix, tmp_path):
    out = tmp_path / "mix"
    shutil.copytree(a_mix, out)
    flip(out / "manifest.parquet", 40)
    zj = out / "triplets.zarr" / "rgb" / "zarr.json"
    zj.write_text(zj.read_text().replace('"uint8"', '"int8"'))  # the sed: int8 frames in -128..127
    res, problems = verify_cli(out)
    assert res.exit_code == 2, res.output
    assert any(p.startswith(f"{out / 'manifest.parquet'}: ") for p in problems), problems
    assert any(p.startswith(f"{zj}: changed: ") for p in problems), problems
    with pytest.raises(InputError) as err:  # the stream checks the small files at open
        TripletStream(out, shuffle=False)
    assert str(err.value).startswith(f"{out / 'manifest.parquet'}: changed: ") and "\n" not in str(err.value)
    shutil.copy(a_mix / "manifest.parquet", out / "manifest.parquet")
    with pytest.raises(InputError, match=r"rgb/zarr.json: changed: .*`simvodis-data verify "):
        TripletStream(out, shuffle=False)


@pytest.mark.slow
def test_extra_files_beside_the_arrays_are_named_not_fatal(tum_store, tmp_path):
    store = tmp_path / "tum"
    shutil.copytree(tum_store, store)
    (store / "notes.txt").write_text("mine")
    res, problems = verify_cli(store)
    assert res.exit_code == 0 and problems == [f"{store / 'notes.txt'}: extra file (not part of the store; left as "
                                               "it is)"], res.output
    (store / "store.zarr" / "notes.txt").write_text("mine")  # inside the arrays: a reader may take it for data
    res, problems = verify_cli(store)
    assert res.exit_code == 2 and f"{store / 'store.zarr' / 'notes.txt'}: extra file (ingest.json does not " \
                                  "record it)" in problems


@pytest.mark.slow
def test_an_edited_ingest_json_gives_no_spurious_extra_file(tum_store, tmp_path):
    """Issue 24 item 6: a sequence's entry edited; verify names that, and no zarr.json as an extra file."""
    store = tmp_path / "tum"
    shutil.copytree(tum_store, store)
    info = json.loads((store / "ingest.json").read_text())
    name = sorted(info["sequences"])[0]
    info["sequences"][name]["frames"] += 1
    (store / "ingest.json").write_text(json.dumps(info))
    res, problems = verify_cli(store)
    assert res.exit_code == 2 and problems and not [p for p in problems if "extra file" in p], problems
    assert all("ingest.json says" in p for p in problems), problems


def test_every_file_of_a_store_and_a_mix_is_recorded(tum_store, a_mix):
    """The record is the folder: every file under the arrays and every table, nothing else, sizes and hashes."""
    import hashlib

    for folder, record, tops in ((tum_store, "ingest.json", ("frames.parquet", "triplets.parquet", "store.zarr")),
                                 (a_mix, "mix.json", ("manifest.parquet", "triplets.zarr"))):
        files = json.loads((folder / record).read_text())["files"]
        found = sorted(p.relative_to(folder).as_posix() for top in tops for p in
                       ([folder / top] if (folder / top).is_file() else (folder / top).rglob("*")) if p.is_file())
        assert sorted(files) == found
        for rel, want in files.items():
            data = (folder / rel).read_bytes()
            assert want == {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}, rel

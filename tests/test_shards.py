"""pipeline/storage/shards.py: the bytes are Zarr's own (so a change of Zarr's shard format fails here), and checked
reads refuse every kind of damage instead of returning fill values."""
from __future__ import annotations

import os

import numpy as np
import pytest
import zarr
from fsspec.implementations.local import LocalFileSystem

from simvodis_data.pipeline.storage import shards


def _array(path, n: int, item: tuple, dtype: str, codecs, per_shard: int) -> zarr.Array:
    return zarr.create_array(str(path), shape=(n,) + item, dtype=dtype, chunks=(1,) + item,
                             shards=(per_shard,) + item, compressors=codecs, fill_value=0)


@pytest.mark.parametrize("codecs, item, dtype", [
    (shards.STORE_CODEC, (8, 16, 3), "uint8"),  # a store's rgb
    (shards.STORE_CODEC, (8, 16), "uint16"),  # a store's depth
    (shards.STORE_CODEC, (4, 4), "float64"),  # a store's pose
    (shards.MIX_CODEC, (3, 8, 16, 3), "uint8"),  # a mix's rgb
    ([], (8, 16, 3), "uint8"),  # no compressor, no checksum
])
def test_zarr_writes_the_bytes_written_here_and_reads_them(tmp_path, codecs, item, dtype):
    """The contract with Zarr: for the same items Zarr's sharding codec writes byte for byte the shard files
    shards.encode writes, under the key shards.Layout.key names, and reads ours back. If Zarr's format (index
    place, order, codecs, keys) changes, this fails."""
    rng = np.random.default_rng(1)
    values = (rng.integers(1, 200, (45,) + item) if dtype != "float64" else rng.normal(size=(45,) + item)).astype(dtype)
    theirs = _array(tmp_path / "zarr", 45, item, dtype, codecs, 16)
    theirs[:] = values  # 3 shards, the last one holding 13 items
    lay = shards.layout(theirs)
    assert lay.chunks == 16 and lay.chunk_shape == item
    fs = LocalFileSystem()
    ours = _array(tmp_path / "ours", 45, item, dtype, codecs, 16)
    for s in range(3):
        shards.write_shard(fs, str(tmp_path / "ours"), lay, s, values[16 * s:16 * (s + 1)])
        assert lay.key(s) == shards.shard_key(theirs, s) == f"c/{s}" + "/0" * len(item)
        assert (tmp_path / "ours" / lay.key(s)).read_bytes() == (tmp_path / "zarr" / lay.key(s)).read_bytes()
    np.testing.assert_array_equal(zarr.open_array(str(tmp_path / "ours"), mode="r")[:], values)
    reader = shards.ShardReader(fs, str(tmp_path / "zarr"), lay, 45)
    order = np.array([44, 3, 17, 16, 0, 40])
    np.testing.assert_array_equal(reader.read_many(order, np.empty((6,) + item, dtype)), values[order])
    np.testing.assert_array_equal(reader.read(31), values[31])
    assert sorted(os.listdir(tmp_path / "ours" / "c")) == ["0", "1", "2"]  # no temp file left
    del ours


def test_zarr_writes_the_chunks_write_chunk_writes(tmp_path):
    """The mix's K (unsharded, S items a chunk, zstd + CRC32C): write_chunk writes Zarr's bytes under Zarr's key,
    the edge chunk padded with the fill value as Zarr pads it, and Zarr reads them back."""
    K = np.random.default_rng(4).normal(size=(45, 3, 3)).astype(np.float32)
    make = lambda path: zarr.create_array(str(path), shape=(45, 3, 3), dtype="float32", chunks=(16, 3, 3),
                                          fill_value=0, compressors=shards.MIX_K_CODEC)
    theirs, ours = make(tmp_path / "zarr"), make(tmp_path / "ours")
    theirs[:] = K
    lay = shards.chunk_layout(ours)
    assert lay.chunks == 16 and not lay.sharded
    for c in range(3):  # the last chunk holds 13 items
        shards.write_chunk(LocalFileSystem(), str(tmp_path / "ours"), lay, c, K[16 * c:16 * (c + 1)])
        assert (tmp_path / "ours" / lay.key(c)).read_bytes() == (tmp_path / "zarr" / lay.key(c)).read_bytes()
    np.testing.assert_array_equal(zarr.open_array(str(tmp_path / "ours"), mode="r")[:], K)
    with pytest.raises(ValueError, match="does not fit"):
        shards.write_chunk(LocalFileSystem(), str(tmp_path / "ours"), lay, 0, K[:17])
    with pytest.raises(shards.NotNative):
        shards.chunk_layout(_array(tmp_path / "sharded", 4, (3, 3), "float32", shards.MIX_K_CODEC, 2))


@pytest.fixture()
def stored(tmp_path):
    """Two shards of 8 frames (the second holds 4) written here, and a reader over them."""
    arr = _array(tmp_path / "a", 12, (4, 6, 3), "uint8", shards.STORE_CODEC, 8)
    frames = np.random.default_rng(2).integers(0, 256, (12, 4, 6, 3), dtype=np.uint8)
    lay, fs = shards.layout(arr), LocalFileSystem()
    for s in range(2):
        shards.write_shard(fs, str(tmp_path / "a"), lay, s, frames[8 * s:8 * (s + 1)])
    return shards.ShardReader(fs, str(tmp_path / "a"), lay, 12), frames, tmp_path / "a" / lay.key(1)


def _damage(path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "flip":
        data[40] ^= 0x01  # inside the first chunk's compressed bytes
    elif how == "zero":
        data = bytearray()
    elif how == "truncate":
        data = data[:len(data) // 2]
    elif how == "index":
        data[-10] ^= 0x80
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("how, why", [("flip", r"is corrupt \(chunk fails its CRC32C\)"),
                                      ("zero", r"is corrupt \(shard index is 0 bytes"),
                                      ("truncate", "is corrupt"), ("index", "index fails its CRC32C"),
                                      ("remove", "is missing")])
def test_damage_is_refused_naming_shard_and_item(stored, how, why):
    reader, frames, path = stored
    np.testing.assert_array_equal(reader.read(3), frames[3])  # the other shard is untouched
    path.unlink() if how == "remove" else _damage(path, how)
    with pytest.raises(shards.Damaged, match=why) as err:
        reader.read_many(np.array([2, 8, 9]), np.empty((3, 4, 6, 3), np.uint8))
    assert err.value.shard == 1 and err.value.item == 8


def test_a_chunk_the_index_marks_absent_is_not_read_as_fill(tmp_path):
    """Zarr leaves out a chunk equal to the fill value, and reads it back as zeros: a store never does that
    (every frame is written), so such a chunk is an error, unless the caller reads Zarr-written arrays."""
    arr = _array(tmp_path / "z", 8, (4, 6, 3), "uint8", shards.STORE_CODEC, 8)
    frames = np.full((8, 4, 6, 3), 9, np.uint8)
    frames[5] = 0
    arr[:] = frames
    lay, fs = shards.layout(arr), LocalFileSystem()
    with pytest.raises(shards.Damaged, match="marks the chunk absent") as err:
        shards.ShardReader(fs, str(tmp_path / "z"), lay, 8).read(5)
    assert err.value.item == 5
    lenient = shards.ShardReader(fs, str(tmp_path / "z"), lay, 8, allow_empty=True)
    np.testing.assert_array_equal(lenient.read_many(np.arange(8), np.empty_like(frames)), frames)


def test_a_chunk_of_another_size_is_refused(tmp_path):
    """A chunk that is intact (its CRC holds) but decodes to fewer bytes than an item would leave part of the
    frame as whatever the buffer held: refused by the size Blosc's header states."""
    big = _array(tmp_path / "big", 2, (4, 6, 3), "uint8", shards.STORE_CODEC, 2)
    small = _array(tmp_path / "small", 2, (4, 5, 3), "uint8", shards.STORE_CODEC, 2)
    lay_big, lay_small = shards.layout(big), shards.layout(small)
    data = shards.encode(lay_small, np.ones((2, 4, 5, 3), np.uint8))
    index = np.frombuffer(data[-lay_small.index_bytes:-4], "<u8").reshape(2, 2)
    chunk = data[int(index[0, 0]):int(index[0, 0] + index[0, 1])]
    with pytest.raises(ValueError, match="does not decode to the 72 bytes"):
        shards.decode_chunk(lay_big, chunk, np.empty((4, 6, 3), np.uint8))


def test_a_failed_encode_writes_nothing(tmp_path):
    arr = _array(tmp_path / "a", 8, (4, 6, 3), "uint8", shards.STORE_CODEC, 8)
    lay = shards.layout(arr)

    def items():
        yield np.zeros((4, 6, 3), np.uint8)
        raise RuntimeError("the source failed mid-shard")

    with pytest.raises(RuntimeError):
        shards.write_shard(LocalFileSystem(), str(tmp_path / "a"), lay, 0, items())
    assert [p.name for p in (tmp_path / "a").rglob("*") if p.is_file()] == ["zarr.json"]
    with pytest.raises(ValueError, match="does not fit"):
        shards.encode(lay, [np.zeros((4, 5, 3), np.uint8)])


def test_layouts_not_written_here_are_left_to_zarr(tmp_path):
    from zarr.codecs import GzipCodec

    with pytest.raises(shards.NotNative):
        shards.layout(_array(tmp_path / "g", 4, (2, 2), "uint8", [GzipCodec()], 4))
    plain = zarr.create_array(str(tmp_path / "p"), shape=(4, 2, 2), dtype="uint8", chunks=(1, 2, 2))
    with pytest.raises(shards.NotNative):
        shards.layout(plain)

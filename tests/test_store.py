"""The store's own shard writer must produce files that Zarr reads back exactly."""
import tempfile

import numpy as np
import pytest
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st

from simvodis_data.pipeline.storage import shards, store


def test_shards_written_here_read_back_through_zarr(tmp_path):
    root = zarr.open_group(str(tmp_path / "s.zarr"), mode="w")
    group = store.create_sequence(root, "seq", 70, (24, 8), True, 1 / 5000, full_size=(10, 5))
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (70, 8, 24, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (70, 8, 24), dtype=np.uint16)
    rgb[3] = 0  # a frame equal to the fill value is stored like any other
    for start in range(0, 70, shards.STORE_SHARD):  # the last shard holds 6 frames
        store.write_slab(group, start, {"rgb": rgb[start:start + 32], "depth": depth[start:start + 32]})
    times = np.linspace(0, 7, 70)
    store.finish_sequence(group, times, np.tile(np.eye(4), (70, 1, 1)), [], {"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]})
    back = zarr.open_group(str(tmp_path / "s.zarr" / "seq"), mode="r")
    np.testing.assert_array_equal(back["rgb"][:], rgb)
    np.testing.assert_array_equal(back["depth"][:], depth)
    np.testing.assert_array_equal(back["timestamp"][:], times)
    np.testing.assert_array_equal(back["pose"][:], np.tile(np.eye(4), (70, 1, 1)))
    assert back["depth_full"].shape == (70, 5, 10) and not back["depth_full"][:].any()  # never written: fill 0
    np.testing.assert_array_equal(back["rgb"][[65, 2, 40]], rgb[[65, 2, 40]])  # single chunks from the index


def test_a_damaged_shard_is_detected_by_zarrs_checksum(tmp_path):
    root = zarr.open_group(str(tmp_path / "s.zarr"), mode="w")
    group = store.create_sequence(root, "seq", 32, (16, 8), False, 1 / 5000)
    store.write_slab(group, 0, {"rgb": np.full((32, 8, 16, 3), 7, np.uint8)})
    (shard,) = (tmp_path / "s.zarr" / "seq" / "rgb").rglob("c/*/0/0/0")
    data = bytearray(shard.read_bytes())
    data[10] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="checksum"):
        zarr.open_group(str(tmp_path / "s.zarr" / "seq"), mode="r")["rgb"][0]


def test_writes_that_are_not_one_shard_are_refused(tmp_path):
    root = zarr.open_group(str(tmp_path / "s.zarr"), mode="w")
    group = store.create_sequence(root, "seq", 40, (16, 8), False, 1 / 5000)
    with pytest.raises(ValueError, match="not one shard"):
        store.write_slab(group, 5, {"rgb": np.zeros((4, 8, 16, 3), np.uint8)})
    with pytest.raises(ValueError, match="not one shard"):
        store.write_slab(group, 32, {"rgb": np.zeros((16, 8, 16, 3), np.uint8)})  # past the 40 frames


@pytest.mark.slow
@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 70), seed=st.integers(0, 2**16), zero=st.sets(st.integers(0, 69), max_size=5))
def test_any_sequence_length_and_content_reads_back(n, seed, zero):
    """Whatever the length (partial last shards) and content (fill-value frames), Zarr reads what was written."""
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (n, 4, 6, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (n, 4, 6), dtype=np.uint16)
    for k in zero:
        if k < n:
            rgb[k], depth[k] = 0, 0
    times = np.cumsum(rng.uniform(0.01, 0.1, n))
    poses = rng.normal(size=(n, 4, 4))
    with tempfile.TemporaryDirectory() as tmp:
        root = zarr.open_group(tmp, mode="w")
        group = store.create_sequence(root, "s", n, (6, 4), True, 1 / 5000)
        digests = [store.write_slab(group, a, {"rgb": rgb[a:a + 32], "depth": depth[a:a + 32]})
                   for a in range(0, n, shards.STORE_SHARD)]
        checksums = store.finish_sequence(group, times, poses, digests, {})
        back = zarr.open_group(f"{tmp}/s", mode="r")
        np.testing.assert_array_equal(back["rgb"][:], rgb)
        np.testing.assert_array_equal(back["depth"][:], depth)
        np.testing.assert_array_equal(back["timestamp"][:], times)
        np.testing.assert_array_equal(back["pose"][:], poses)
        assert back.attrs["checksums"] == checksums

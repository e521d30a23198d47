"""The frame store (docs/FORMAT.md): one Zarr v3 group per sequence under DATA/<dataset>/store.zarr/.

Every per-frame array is chunked one frame per chunk and grouped into shards of `SHARD_FRAMES` frames. Ingest
writes one whole shard per task, so a shard file is written once (no read-modify-write), tasks never touch
the same file, and memory stays bounded by a shard per worker whatever the sequence length.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec

from pipeline import shards

FORMAT_VERSION = 1
SHARD_FRAMES = 32
# Lossless Blosc LZ4 on bit planes, then a CRC32C per chunk: on real frames 0.80 of the raw bytes (zstd 1: 0.93)
# at half zstd 1's encode time; the CRC lets a reader tell a damaged chunk. benchmarks/RESULTS.md has the figures.
CODEC = [BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle"), Crc32cCodec()]
DEPTH_SCALE = {"indoor": 1 / 5000, "outdoor": 1 / 256}  # metres per uint16 step: TUM's and KITTI's own


def depth_scale(environment: str) -> float:
    return DEPTH_SCALE[environment]


def create_sequence(root: zarr.Group, name: str, capacity: int, size: tuple[int, int], has_depth: bool,
                    depth_scale: float, full_size: tuple[int, int] | None = None,
                    extra_sizes: dict[str, tuple[int, int]] | None = None) -> zarr.Group:
    """An empty sequence group with per-frame arrays for `capacity` frames (cut to size by finish_sequence)."""
    W, H = size
    group = root.create_group(name, overwrite=True)
    cap = max(capacity, 1)
    _create(group, "rgb", (cap, H, W, 3), "uint8")
    if has_depth:
        _create(group, "depth", (cap, H, W), "uint16", {"scale": depth_scale, "unit": "m"})
    if full_size is not None:
        fw, fh = full_size
        _create(group, "depth_full", (cap, fh, fw), "uint16", {"scale": depth_scale, "unit": "m", "size": [fw, fh]})
    for extra, (fw, fh) in (extra_sizes or {}).items():  # further native ground truths, laid out as depth_full
        _create(group, extra, (cap, fh, fw), "uint16", {"scale": depth_scale, "unit": "m", "size": [fw, fh]})
    return group


def frame_arrays(group: zarr.Group) -> list[str]:
    """Names of the per-frame image arrays of a sequence group (rgb, depth, depth_full and any extra ones)."""
    return [name for name in group.array_keys() if name not in ("timestamp", "pose")]


def _create(group: zarr.Group, name: str, shape: tuple, dtype: str, attrs: dict | None = None) -> zarr.Array:
    return group.create_array(name, shape=shape, dtype=dtype, chunks=(1,) + shape[1:],
                              shards=(SHARD_FRAMES,) + shape[1:], compressors=CODEC, fill_value=0,
                              attributes=attrs or {}, overwrite=True)


def quantize(depth: np.ndarray | None, shape: tuple[int, int], scale: float) -> np.ndarray:
    """Metres -> uint16 steps of `scale`; missing, non-finite or out-of-range depth becomes 0 (unknown)."""
    if depth is None:
        return np.zeros(shape, np.uint16)
    # float32 is exact here: 65535 steps need 16 of its 24 mantissa bits
    steps = np.rint(np.asarray(depth, np.float32) * np.float32(1.0 / scale))
    steps[~((steps >= 0) & (steps <= 65535))] = 0  # also catches NaN and inf
    return steps.astype(np.uint16)


def write_slab(group: zarr.Group, start: int, slabs: dict[str, np.ndarray]) -> dict[str, str]:
    """Write whole shards of frames from position `start` (a multiple of SHARD_FRAMES); sha256 of each slab."""
    digests = {}
    for name, slab in slabs.items():
        slab = np.ascontiguousarray(slab)
        _write_shard(group[name], start, slab)
        digests[name] = hashlib.sha256(slab).hexdigest()
    return digests


def _write_shard(arr: zarr.Array, start: int, slab: np.ndarray) -> None:
    """One whole shard file, encoded by pipeline/shards.py (Zarr's own write holds the GIL ~3.5 ms a frame)."""
    if start % SHARD_FRAMES or len(slab) > SHARD_FRAMES or start + len(slab) > arr.shape[0]:
        raise ValueError(f"{arr.path}: write of {len(slab)} frames at {start} is not one shard")
    path = Path(arr.store.root) / shards.shard_key(arr, start // SHARD_FRAMES)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(shards.encode(shards.layout(arr), slab))
    os.replace(tmp, path)  # a shard file is never seen half written


def move_frames(group: zarr.Group, keep: np.ndarray) -> None:
    """Compact the per-frame arrays to the frames at positions `keep` (increasing), one shard at a time."""
    for name in frame_arrays(group):
        if name not in group:
            continue
        arr = group[name]
        for out in range(0, len(keep), SHARD_FRAMES):
            src = keep[out:out + SHARD_FRAMES]
            _write_shard(arr, out, arr.get_orthogonal_selection((src,)))
        arr.resize((len(keep),) + arr.shape[1:])


def finish_sequence(group: zarr.Group, timestamps: np.ndarray, poses: np.ndarray | None,
                    shard_digests: list[dict[str, str]], attrs: dict) -> dict[str, str]:
    """Cut the arrays to the stored frames, write timestamp (and pose), the attributes and checksums.

    A per-frame array's checksum is sha256 over the concatenated sha256 digests of its shards, in order;
    timestamp's and pose's are sha256 of their bytes.
    """
    n = len(timestamps)
    for name in frame_arrays(group):
        if name in group and group[name].shape[0] != n:
            group[name].resize((n,) + group[name].shape[1:])
    _write_frames(_create(group, "timestamp", (max(n, 1),), "float64"), np.asarray(timestamps, np.float64))
    checksums = {}
    for name in frame_arrays(group):
        if name in group:
            joined = "".join(d[name] for d in shard_digests)
            checksums[name] = "sha256:" + hashlib.sha256(joined.encode()).hexdigest()
    checksums["timestamp"] = "sha256:" + hashlib.sha256(np.asarray(timestamps, np.float64).tobytes()).hexdigest()
    if poses is not None:
        _write_frames(_create(group, "pose", (max(n, 1), 4, 4), "float64"), np.asarray(poses, np.float64))
        checksums["pose"] = "sha256:" + hashlib.sha256(np.asarray(poses, np.float64).tobytes()).hexdigest()
    group.update_attributes({**attrs, "frames": n, "checksums": checksums})  # one metadata write, not one per key
    return checksums


def _write_frames(arr: zarr.Array, values: np.ndarray) -> None:
    """Fill a freshly created per-frame array with `values`, shard by shard (Zarr's own write: ~1 ms a frame)."""
    arr.resize((len(values),) + arr.shape[1:])
    for start in range(0, len(values), SHARD_FRAMES):
        _write_shard(arr, start, np.ascontiguousarray(values[start:start + SHARD_FRAMES]))


def open_store(dataset_dir: str | Path) -> zarr.Group:
    """The store.zarr group of an ingested dataset folder, refusing one whose ingest did not complete."""
    dataset_dir = Path(dataset_dir)
    if not (dataset_dir / "ingest.json").is_file():
        raise FileNotFoundError(f"{dataset_dir}: no ingest.json, so no complete store here (run or rerun ingest)")
    return zarr.open_group(str(dataset_dir / "store.zarr"), mode="r")


def read_ingest_json(dataset_dir: str | Path) -> dict:
    return json.loads((Path(dataset_dir) / "ingest.json").read_text())


def read_depth(group: zarr.Group, index, name: str = "depth") -> np.ndarray:
    """Depth in metres (float32) from a sequence group; 0 = unknown."""
    arr = group[name]
    return (arr[index].astype(np.float32) * np.float32(arr.attrs["scale"])).astype(np.float32)

"""The frame store (docs/FORMAT.md): one Zarr v3 group per sequence under DATA/<dataset>/store.zarr/.

Every per-frame array is chunked one frame per chunk and grouped into shards of `shards.STORE_SHARD` frames.
Ingest writes one whole shard per task, so a shard file is written once (no read-modify-write), tasks never
touch the same file, and memory stays bounded by a shard per worker whatever the sequence length. Zarr writes
the metadata; the shard files are written (and read back) by pipeline/storage/shards.py, on any fsspec file system.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
import zarr

from . import checked, contents, location, shards
from .checked import store_url  # noqa: F401 (where a group's files are; used here and by the stages)
from ...core.errors import MissingInput

FORMAT_VERSION = 1
DEPTH_SCALE = {"indoor": 1 / 5000, "outdoor": 1 / 256}  # metres per uint16 step: TUM's and KITTI's own


def depth_scale(environment: str) -> float:
    return DEPTH_SCALE[environment]


def create_sequence(root: zarr.Group, name: str, capacity: int, size: tuple[int, int], has_depth: bool,
                    depth_scale: float, full_size: tuple[int, int] | None = None,
                    extra_sizes: dict[str, tuple[int, int]] | None = None, exact: Iterable[str] = ()) -> zarr.Group:
    """An empty sequence group with per-frame arrays for `capacity` frames (cut to size by finish_sequence);
    the extra arrays named in `exact` hold float32 metres (no `scale`), the others uint16 steps."""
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
        if extra in exact:
            _create(group, extra, (cap, fh, fw), "float32", {"unit": "m", "size": [fw, fh]})
        else:
            _create(group, extra, (cap, fh, fw), "uint16", {"scale": depth_scale, "unit": "m", "size": [fw, fh]})
    return group


def frame_arrays(group: zarr.Group) -> list[str]:
    """Names of the per-frame image arrays of a sequence group (rgb, depth, depth_full and any extra ones)."""
    return [name for name in group.array_keys() if name not in ("timestamp", "pose")]


def _create(group: zarr.Group, name: str, shape: tuple, dtype: str, attrs: dict | None = None) -> zarr.Array:
    return group.create_array(name, shape=shape, dtype=dtype, chunks=(1,) + shape[1:],
                              shards=(shards.STORE_SHARD,) + shape[1:], compressors=shards.STORE_CODEC, fill_value=0,
                              attributes=attrs or {}, overwrite=True)


def quantize(depth: np.ndarray | None, shape: tuple[int, int], scale: float) -> np.ndarray:
    """Metres -> uint16 steps of `scale`; missing, non-finite or out-of-range depth becomes 0 (unknown)."""
    if depth is None:
        return np.zeros(shape, np.uint16)
    # float32 is exact here: 65535 steps need 16 of its 24 mantissa bits
    steps = np.rint(np.asarray(depth, np.float32) * np.float32(1.0 / scale))
    steps[~((steps >= 0) & (steps <= 65535))] = 0  # also catches NaN and inf
    return steps.astype(np.uint16)


def exact(depth: np.ndarray | None, shape: tuple[int, int]) -> np.ndarray:
    """Metres as float32, unrounded; missing, non-finite or negative depth becomes 0 (unknown)."""
    if depth is None:
        return np.zeros(shape, np.float32)
    out = np.array(depth, np.float32)
    out[~(out >= 0) | ~np.isfinite(out)] = 0
    return out


@dataclass
class ArrayFiles:
    """Where one per-frame array keeps its shard files and how they are laid out: all a task needs to write or
    read them, without opening Zarr (which would cost a metadata read per task on an object store)."""
    url: str  # the array's folder: a local path or an fsspec URL
    layout: shards.Layout
    length: int  # frames the array holds
    options: dict = field(default_factory=dict)  # fsspec storage options

    def _fs(self):
        return location.fs_of(self.url, self.options)

    def write(self, start: int, slab: np.ndarray, files: dict | None = None) -> str:
        """Write frames [start, start + len(slab)) as one whole shard file; the sha256 of their bytes. `files`
        (key in the array's folder -> size and sha256 of the file) gets the file's record entry."""
        S = self.layout.chunks
        if start % S or len(slab) > S or start + len(slab) > self.length:
            raise ValueError(f"{self.url}: write of {len(slab)} frames at {start} is not one shard")
        slab = np.ascontiguousarray(slab)
        fs, root = self._fs()
        key = self.layout.key(start // S)
        # shards.write_shard's write, with the file's bytes hashed as they go out (contents.py's record)
        parts = contents.Hashed(shards.encode_parts(self.layout, slab))
        location.write_whole(fs, f"{root.rstrip('/')}/{key}", parts, sync=False)
        if files is not None:
            files[key] = parts.entry()
        return hashlib.sha256(slab).hexdigest()

    def reader(self) -> shards.ShardReader:
        """Checked reads of the stored frames (every chunk must be present: ingest writes them all)."""
        fs, root = self._fs()
        return shards.ShardReader(fs, root, self.layout, self.length)


def array_files(group: zarr.Group, names: Iterable[str] | None = None) -> dict[str, ArrayFiles]:
    """ArrayFiles of the named arrays of a sequence group (default: its per-frame image arrays)."""
    root, options = store_url(group.store)
    base = location.join(root, group.path) if group.path else root
    out = {}
    for name in (frame_arrays(group) if names is None else names):
        arr = group[name]
        out[name] = ArrayFiles(location.join(base, name), shards.layout(arr), arr.shape[0], options)
    return out


def write_slab(where: zarr.Group | dict[str, ArrayFiles], start: int, slabs: dict[str, np.ndarray],
               written: dict | None = None) -> dict[str, str]:
    """Write whole shards of frames from position `start` (a multiple of the shard size); sha256 of each slab.
    `written` gets each file's record entry, keyed `<array>/<shard key>`."""
    files = array_files(where, slabs) if isinstance(where, zarr.Group) else where
    digests = {}
    for name, slab in slabs.items():
        mine: dict = {}
        digests[name] = files[name].write(start, slab, mine)
        if written is not None:
            written.update({f"{name}/{k}": v for k, v in mine.items()})
    return digests


def move_frames(group: zarr.Group, keep: np.ndarray, written: dict | None = None) -> list[dict[str, str]]:
    """Compact the per-frame arrays to the frames at positions `keep` (increasing), one shard at a time; the
    digests of the new shards (`written`, as write_slab's, gets their files' record entries and loses those of
    the shards now past the end). In place is safe: output shard j reads only frames at positions >= 32 j."""
    digests = [{} for _ in range(0, len(keep), shards.STORE_SHARD)]
    for name, files in array_files(group).items():
        reader = files.reader()
        if written is not None:
            for key in [k for k in written if k.startswith(f"{name}/")]:
                del written[key]
        for j, out in enumerate(range(0, len(keep), shards.STORE_SHARD)):
            src = keep[out:out + shards.STORE_SHARD]
            slab = reader.read_many(src, np.empty((len(src),) + files.layout.chunk_shape, files.layout.dtype))
            mine: dict = {}
            digests[j][name] = files.write(out, slab, mine)
            if written is not None:
                written.update({f"{name}/{k}": v for k, v in mine.items()})
            reader.indexes.pop(out // shards.STORE_SHARD, None)  # rewritten
        group[name].resize((len(keep),) + group[name].shape[1:])
    return digests


def finish_sequence(group: zarr.Group, timestamps: np.ndarray, poses: np.ndarray | None,
                    shard_digests: list[dict[str, str]], attrs: dict, written: dict | None = None) -> dict[str, str]:
    """Cut the arrays to the stored frames, write timestamp (and pose), the attributes and checksums; `written`
    (as write_slab's) gets the record entries of the timestamp and pose files.

    A per-frame array's checksum is sha256 over the concatenated sha256 digests of its shards, in order;
    timestamp's and pose's are sha256 of their bytes.
    """
    n = len(timestamps)
    for name in frame_arrays(group):
        if name in group and group[name].shape[0] != n:
            group[name].resize((n,) + group[name].shape[1:])
    _write_frames(group, "timestamp", np.asarray(timestamps, np.float64), (), written)
    checksums = {}
    for name in frame_arrays(group):
        if name in group:
            joined = "".join(d[name] for d in shard_digests)
            checksums[name] = "sha256:" + hashlib.sha256(joined.encode()).hexdigest()
    checksums["timestamp"] = "sha256:" + hashlib.sha256(np.asarray(timestamps, np.float64).tobytes()).hexdigest()
    if poses is not None:
        _write_frames(group, "pose", np.asarray(poses, np.float64), (4, 4), written)
        checksums["pose"] = "sha256:" + hashlib.sha256(np.asarray(poses, np.float64).tobytes()).hexdigest()
    # keys sorted: the array listing's order varies between runs, and zarr.json's bytes are recorded (contents.py)
    checksums = dict(sorted(checksums.items()))
    group.update_attributes({**attrs, "frames": n, "checksums": checksums})  # one metadata write, not one per key
    return checksums


def _write_frames(group: zarr.Group, name: str, values: np.ndarray, item: tuple, written: dict | None) -> None:
    """A per-frame array holding `values`, written shard by shard (Zarr's own write: ~1 ms a frame)."""
    _create(group, name, (max(len(values), 1),) + item, "float64")
    group[name].resize((len(values),) + item)
    files = array_files(group, [name])[name]
    for start in range(0, len(values), shards.STORE_SHARD):
        write_slab({name: files}, start, {name: values[start:start + shards.STORE_SHARD]}, written)


def open_store(dataset_dir: str | Path) -> zarr.Group:
    """The store.zarr group of an ingested dataset folder, refusing one whose ingest did not complete."""
    dataset_dir = Path(dataset_dir)
    if not (dataset_dir / "ingest.json").is_file():
        raise MissingInput(dataset_dir, "no ingest.json, so no complete store here (run or rerun ingest)")
    return zarr.open_group(str(dataset_dir / "store.zarr"), mode="r")


def read_ingest_json(dataset_dir: str | Path) -> dict:
    """A local store's ingest.json; one line naming the folder or the file when it is missing or not JSON."""
    path = Path(dataset_dir) / "ingest.json"
    if not path.is_file():
        raise MissingInput(dataset_dir, "neither a store (ingest.json) nor a mix (mix.json)")
    return location.json_object(path.read_bytes(), str(path))


def read_depth(group: zarr.Group, index, name: str = "depth") -> np.ndarray:
    """Depth in metres (float32) from a sequence group; 0 = unknown."""

    arr = group[name]
    if arr.dtype == np.float32:  # stored in metres (`exact`)
        return checked.read(group, name, index)
    return (checked.read(group, name, index).astype(np.float32) * np.float32(arr.attrs["scale"])).astype(np.float32)

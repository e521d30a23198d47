"""One mix task: build one output shard from its triplets' source frames (or keep the one a killed run
finished), with a done marker holding the shard's checksums. Imported by every worker process, so it carries
none of planning's pandas and Dask."""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np
import zarr

from ..storage import contents, location, shards
from ..storage.location import Folder
from .frames import source_frames
from .sources import SourceArray, sha


@dataclass(frozen=True)
class MixShardTask:
    """One output shard to build: rows start .. start + len(refs) of the mix at `out`."""

    out: str
    storage_options: dict
    shard: int
    start: int
    refs: np.ndarray  # (n, 4) int64 of (sequence id, prev, center, next)
    K: np.ndarray  # (n, 3, 3) of those rows
    arrays: dict[int, SourceArray]  # sequence id -> its rgb array, for the ids in refs
    size: tuple[int, int]  # (W, H) of the mix
    lay: shards.Layout  # of the output rgb array
    K_lay: shards.Layout  # of the output K array (one chunk a shard)
    fingerprint: str


def build_mix_shard(task: MixShardTask) -> dict:
    """Build (or verify and keep) one output shard. Returns the sha256 of the shard's rgb and K bytes."""
    folder = Folder(task.out, task.storage_options)
    marker = ("partial", "done", f"{task.shard:07d}.json")
    rgb_root = folder.path_of("triplets.zarr", "rgb")
    stop = task.start + len(task.refs)
    if folder.exists(*marker):
        done = _marker(folder, marker)
        K_out = zarr.open_array(folder.url_of("triplets.zarr", "K"), mode="r", **location.zarr_options(task.out, task.storage_options))
        reader = shards.ShardReader(folder.fs, rgb_root, task.lay, K_out.shape[0])
        if _verified(done, task.fingerprint, reader, K_out, task.start, stop):
            return {"rgb": done["rgb"], "K": done["K"], "files": done["files"], "kept": True}
    digest = hashlib.sha256()
    rgb_key, K_key = task.lay.key(task.shard), task.K_lay.key(task.shard)
    # shards.write_shard's write, the file hashed as it goes out (its entry in mix.json's `files`)
    parts = contents.Hashed(shards.encode_parts(task.lay, _triplets(task, digest)))
    location.write_whole(folder.fs, f"{rgb_root.rstrip('/')}/{rgb_key}", parts, sync=False)
    K = np.ascontiguousarray(task.K, np.float32)
    # Written whole, as the shard (not through Zarr: ~5 ms a task of its event loop, and no merging with a
    # left-over chunk of a killed run); a few hundred bytes, read back for its entry.
    K_path = folder.path_of("triplets.zarr", "K", K_key)
    shards.write_chunk(folder.fs, folder.path_of("triplets.zarr", "K"), task.K_lay, task.shard, K)
    files = {f"triplets.zarr/rgb/{rgb_key}": parts.entry(), f"triplets.zarr/K/{K_key}": contents.entry(folder.fs.cat_file(K_path))}
    result = {"fingerprint": task.fingerprint, "rgb": digest.hexdigest(), "K": sha(K.tobytes()), "files": files}
    # Synced behind, as the shard: a marker lost or emptied by a power loss only means the shard is rebuilt.
    location.write_whole(folder.fs, folder.path_of(*marker), json.dumps(result).encode(), sync=False)
    return {"rgb": result["rgb"], "K": result["K"], "files": files, "kept": False}


def _triplets(task: MixShardTask, digest):
    """The shard's triplets, assembled one at a time as the encoder takes them: the raw shard is never whole."""
    refs, (W, H) = task.refs, task.size
    frames = {int(sid): source_frames(task.arrays[int(sid)], np.unique(refs[refs[:, 0] == sid, 1:]), task.size, task.storage_options)
              for sid in np.unique(refs[:, 0])}
    triplet = np.empty((3, H, W, 3), np.uint8)
    for sid, *positions in refs:
        want, decoded = frames[int(sid)]
        for j, k in enumerate(np.searchsorted(want, positions)):
            triplet[j] = decoded[k]  # a frame at a time: 4x cheaper than np.take's fancy copy
        digest.update(triplet)
        yield triplet


def _marker(folder: Folder, marker: tuple[str, ...]) -> dict:
    try:
        done = json.loads(folder.read(*marker))
    except (OSError, ValueError):  # unreadable (a crash while it was written): the shard is redone
        return {}
    return done if isinstance(done, dict) else {}


def _verified(done: dict, fp: str, rgb: shards.ShardReader, K: zarr.Array, start: int, stop: int) -> bool:
    """A finished shard is kept only if it reads back whole and hashes to what its marker says."""
    if done.get("fingerprint") != fp or not isinstance(done.get("files"), dict):
        return False
    digest = hashlib.sha256()
    triplet = np.empty(rgb.lay.chunk_shape, np.uint8)
    try:
        for row in range(start, stop):
            digest.update(rgb.read(row, triplet))
        return done.get("rgb") == digest.hexdigest() and done.get("K") == sha(np.ascontiguousarray(K[start:stop]).tobytes())
    except Exception:  # whatever a damaged shard raises on decode (checksum, truncation): rebuild it
        return False

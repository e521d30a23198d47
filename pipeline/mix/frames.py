"""Source frames for a mix shard: ranged chunk reads of a DATA/ store's rgb array, resized to the mix's size."""
from __future__ import annotations

import cv2
import numpy as np
import zarr

from simvodis_data.pipeline import location, shards
from simvodis_data.pipeline.errors import InputError
from simvodis_data.pipeline.mix.sources import SourceArray


def source_frames(src: SourceArray, want: np.ndarray, size: tuple[int, int], so: dict) -> tuple[np.ndarray, list]:
    """(want, frames): the source frames at positions `want` (sorted, unique), resized to `size` if needed.

    Read with ranged chunk reads (pipeline/shards.py: each shard's index once, the reads grouped by shard, every
    chunk checked for presence, size and CRC), or through Zarr for a layout it does not read. A damaged chunk is
    an InputError naming the store, array, shard and frame."""
    W, H = src.size
    # A buffer a frame: one for all (~35 MB) would be a fresh mmap, faulted in page by page, every task.
    frames = [np.empty((H, W, 3), np.uint8) for _ in want]
    if src.layout is None:
        _zarr_frames(src, want, frames, so)
    else:
        fs, root = location.fs_of(src.url, so)
        reader = shards.ShardReader(fs, root, src.layout, src.frames)
        try:
            reader.read_many(want, frames)
        except shards.Damaged as e:
            raise _damaged(src, e, reader.path(e.shard)) from None
    if src.size != tuple(size):
        frames = [_resize(f, size) for f in frames]
    return want, frames


def _damaged(src: SourceArray, e: shards.Damaged, path: str) -> InputError:
    S = src.layout.chunks
    lo, hi = e.shard * S, min((e.shard + 1) * S, src.frames) - 1
    return InputError(path, f"store {src.store}, array {src.name}, shard {e.shard} (frames {lo}-{hi}): frame {e.item} "
                            f"cannot be read: the shard {e.why}")


def _zarr_frames(src: SourceArray, want: np.ndarray, out: list[np.ndarray], so: dict) -> None:
    """Frames of a layout pipeline/shards.py does not read, through Zarr, refusing the shard or chunk files that
    are missing (Zarr would read them as zeros)."""
    arr = zarr.open_array(src.url, mode="r", **location.zarr_options(src.url, so))
    fs, root = location.fs_of(src.url, so)
    step = (arr.shards or arr.chunks)[0]
    for shard in np.unique(want // step):
        key = shards.shard_key(arr, int(shard))
        if not fs.exists(location.join(root, key)):
            raise InputError(location.join(src.url, key), f"store {src.store}, array {src.name}: the file holding "
                                                          f"frame {int(want[want >= shard * step][0])} is missing")
    try:
        for frame, value in zip(out, arr.get_orthogonal_selection((want,))):
            frame[...] = value
    except Exception as exc:  # whatever Zarr's codecs raise on damaged bytes
        raise InputError(src.url, f"store {src.store}, array {src.name}: frames cannot be read "
                                  f"({type(exc).__name__}: {' '.join(str(exc).split())})") from None


def _resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    shrink = img.shape[1] > size[0]
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)

"""Source frames for a mix shard: checked reads of a DATA/ store's rgb array, resized to the mix's size."""
from __future__ import annotations

import numpy as np

from ...core.resize import resize_rgb
from ..storage.checked import Reader
from .sources import SourceArray


class SourceReader(Reader):
    """A source sequence's rgb array; its messages name the store and say frames."""

    unit = "frame"

    def __init__(self, src: SourceArray, storage_options: dict):
        self.store = src.store
        super().__init__(src.url, storage_options, layout=src.layout, length=src.frames, name=src.name)

    def where(self) -> str:
        return f"store {self.store}, array {self.name}"


def source_frames(src: SourceArray, want: np.ndarray, size: tuple[int, int], storage_options: dict) -> tuple[np.ndarray, list]:
    """(want, frames): the source frames at positions `want` (sorted, unique), resized to `size` if needed.

    Each shard's index is read once and the reads grouped by shard (pipeline/storage/shards.py); a damaged or
    missing chunk is an InputError naming the store, array, shard and frame."""
    W, H = src.size
    # A buffer a frame: one for all (~35 MB) would be a fresh mmap, faulted in page by page, every task.
    frames = [np.empty((H, W, 3), np.uint8) for _ in want]
    SourceReader(src, storage_options).read(want, frames)
    if src.size != tuple(size):
        frames = [resize_rgb(f, size) for f in frames]
    return want, frames


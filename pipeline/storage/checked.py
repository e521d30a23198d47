"""Checked reads of stored arrays: the one read path of frames, depth, poses and mix rows.

Zarr reads a missing shard or chunk file as the fill value (zeros): a complete-looking hole. A `Reader` reads
an array sharded (or chunked) along axis 0 through shards.ShardReader (each chunk present, of its size and
passing its CRC32C) or, for a layout that module does not read, through Zarr after checking that the shard's
file is there. Damage is one error naming the file, the shard with its range and the position that failed.
Each use says what one position is called (`unit`), where the array sits (`where`) and which error it raises
(`error`); the reading is the same for all.
"""
from __future__ import annotations

import numpy as np
import zarr
from zarr.storage import FsspecStore, LocalStore

from ...core.errors import InputError
from . import location, shards


class Reader:
    """One array, read a shard's items at a time, never as fill values."""

    unit = "item"  # what one position along axis 0 is, in messages

    def __init__(self, url: str, options: dict | None = None, *, arr: zarr.Array | None = None,
                 layout: shards.Layout | None = None, length: int | None = None, name: str | None = None,
                 allow_empty: bool = False):
        """`url` is the array's folder. Give `arr` (an open array) or `layout` and `length` (a task that already
        read the metadata): without either the array is opened here. `allow_empty`: a chunk an index marks
        absent reads as the fill value (arrays Zarr wrote leave such chunks out)."""
        self.url, self.options = url.rstrip("/"), options or {}
        self.fs, self.root = location.fs_of(self.url, options)
        if arr is None and layout is None:
            arr = zarr.open_array(self.url, mode="r", **location.zarr_options(self.url, options))
        if layout is None:
            try:
                layout = shards.layout(arr)
            except shards.NotNative:
                layout = None
        self.arr, self.layout = arr, layout
        self.length = arr.shape[0] if length is None else length
        self.step = layout.chunks if layout is not None else (arr.shards or arr.chunks)[0]
        self.name = name or (arr.path if arr is not None and arr.path else self.url)
        self.native = None if layout is None else shards.ShardReader(self.fs, self.root, layout, self.length,
                                                                      allow_empty=allow_empty)
        self._present: set[int] = set()

    @property
    def shards(self) -> int:
        return -(-self.length // self.step)

    def key(self, shard: int) -> str:
        return self.layout.key(shard) if self.layout is not None else shards.shard_key(self._zarr(), shard)

    def file(self, shard: int) -> str:
        return location.join(self.url, self.key(shard))

    def where(self) -> str:
        return f"array {self.name}"

    def error(self, file: str, message: str) -> Exception:
        return InputError(file, message)

    def fail(self, shard: int, item: int | None, why: str) -> Exception:
        lo, hi = shard * self.step, min((shard + 1) * self.step, self.length) - 1
        at = "" if item is None else f": {self.unit} {item} cannot be read"
        where = f"{self.where()}, " if self.where() else ""
        return self.error(self.file(shard), f"{where}shard {shard} ({self.unit}s {lo}-{hi}){at}: the file {why}")

    def read(self, items, out: np.ndarray | list[np.ndarray] | None = None) -> np.ndarray | list[np.ndarray]:
        """Items at the positions `items` (ints), checked; into `out` where given (an array or a list of them)."""
        items = np.asarray(items, np.int64).reshape(-1)
        if self.native is not None:
            if out is None:
                out = np.empty((len(items),) + self.native.lay.chunk_shape, self.native.lay.dtype)
            try:
                return self.native.read_many(items, out)
            except shards.Damaged as e:
                raise self.fail(e.shard, e.item, e.why) from None
        for shard in np.unique(items // self.step):
            self._check_present(int(shard), int(items[items // self.step == shard][0]))
        try:
            values = self._zarr().get_orthogonal_selection((items,))
        except Exception as exc:  # whatever Zarr's codecs raise on damaged bytes (CRC32C, decompression)
            shard = int(items[0] // self.step) if len(items) else 0
            raise self.fail(shard, None, f"cannot be decoded ({type(exc).__name__}: {' '.join(str(exc).split())})") \
                from None
        if out is None:
            return values
        for frame, value in zip(out, values):
            frame[...] = value
        return out

    def read_one(self, item: int) -> np.ndarray:
        """One item, checked (the stream reads rows one at a time, from threads)."""
        if self.native is not None:
            try:
                return self.native.read(item)
            except shards.Damaged as e:
                raise self.fail(e.shard, e.item, e.why) from None
        return self.read([item])[0]

    def shard(self, shard: int) -> np.ndarray:
        return self.read(np.arange(shard * self.step, min((shard + 1) * self.step, self.length)))

    def _check_present(self, shard: int, item: int) -> None:
        if shard not in self._present:
            if not self.fs.exists(location.join(self.root, self.key(shard))):
                raise self.fail(shard, item, "is missing")
            self._present.add(shard)

    def _zarr(self) -> zarr.Array:
        if self.arr is None:
            self.arr = zarr.open_array(self.url, mode="r", **location.zarr_options(self.url, self.options))
        return self.arr


def store_url(store) -> tuple[str, dict]:
    """URL (or local path) of a Zarr store's root and the storage options its file system was opened with."""
    if isinstance(store, LocalStore):
        return str(store.root), {}
    if isinstance(store, FsspecStore):
        protocol = store.fs.protocol if isinstance(store.fs.protocol, str) else store.fs.protocol[0]
        options = {k: v for k, v in store.fs.storage_options.items() if k != "asynchronous"}
        return f"{protocol}://{store.path.strip('/')}", options
    raise TypeError(f"no shard files for a {type(store).__name__}")


_READERS: dict[tuple[int, str], tuple[zarr.Group, Reader]] = {}


def reader(group: zarr.Group, name: str) -> Reader:
    """The reader of group[name], kept while the group is in use (its shard indexes are read once); the entry
    holds the group, so its id is not reused for another group meanwhile."""
    key = (id(group), name)
    if key not in _READERS or _READERS[key][0] is not group:
        root, options = store_url(group.store)
        base = location.join(root, group.path) if group.path else root
        if len(_READERS) > 64:
            _READERS.clear()
        _READERS[key] = (group, Reader(location.join(base, name), options, arr=group[name]))
    return _READERS[key][1]


def read(group: zarr.Group, name: str, index) -> np.ndarray:
    """group[name][index] for an int, a slice or an int array along axis 0, every chunk checked: never fill
    values for a frame the store holds. An InputError naming the shard file otherwise."""
    arr = reader(group, name)
    if isinstance(index, slice):
        return arr.read(np.arange(arr.length)[index])
    if np.ndim(index) == 0:
        i = int(index)
        return arr.read(np.array([i + arr.length if i < 0 else i]))[0]
    return arr.read(np.asarray(index))

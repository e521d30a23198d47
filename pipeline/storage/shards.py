"""The shard files of every hop, encoded and decoded here: ingest writes a store's, the mix reads those and
writes its own, the stream reads the mix's. Zarr writes the metadata (zarr.json) and stays the format.

Zarr's sharding codec spends milliseconds of Python per chunk and holds the GIL meanwhile (benchmarks/RESULTS.md,
"Figures behind the code's settings"); the compressors themselves release it. The bytes are Zarr's own
layout: the chunks one after another, then an index of (offset, nbytes) uint64 pairs, one per chunk in C order
(2**64 - 1 twice for a chunk not stored), then the index's CRC32C. Zarr writes the very same bytes for the same
frames (tests/test_shards.py, which fails if Zarr's shard format changes; pyproject pins Zarr's major version).
Only codec chains this project writes are handled (`layout` raises NotNative for any other: read those through
Zarr).
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

import google_crc32c
import numcodecs
import numpy as np
import zarr
from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, ShardingCodec, ZstdCodec
from zarr.core.metadata import ArrayV3Metadata

from . import location
from ...core.errors import InputError

# Items per shard file, one constant per kind of array.
STORE_SHARD = 32  # frames, for every per-frame array of a store (docs/FORMAT.md)
MIX_SHARD = 32  # triplets, the default of `mix --shard-triplets`
# Lossless Blosc LZ4 on bit planes, then a CRC32C per chunk: on real frames 0.80 of the raw bytes (zstd 1: 0.93)
# at half zstd 1's encode time; the CRC lets a reader tell a damaged chunk (benchmarks/RESULTS.md, Ingest).
STORE_CODEC = [BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle"), Crc32cCodec()]
# Blosc zstd level 1 on bit planes stores real frames ~20 % smaller than plain zstd 1 at about the same write and
# read speed; crc32c lets a reader tell a damaged chunk (benchmarks/RESULTS.md, Mix, codec).
MIX_CODEC = [BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle", typesize=1), Crc32cCodec()]
MIX_CODEC_NAME = "blosc zstd level 1 bitshuffle + crc32c (lossless)"
# The mix's K: Zarr's default compressor for numbers (zstd level 0), then a CRC32C per chunk, as every other
# array of a store or mix has (docs/FORMAT.md): a flipped byte in K is an error, not a wrong principal point.
MIX_K_CODEC = [ZstdCodec(level=0), Crc32cCodec()]

EMPTY = np.iinfo(np.uint64).max
_SHUFFLE = {"noshuffle": numcodecs.Blosc.NOSHUFFLE, "shuffle": numcodecs.Blosc.SHUFFLE,
            "bitshuffle": numcodecs.Blosc.BITSHUFFLE}


class NotNative(ValueError):
    """An array whose codecs are not a chain this module encodes (use Zarr for it)."""


class Damaged(InputError, ValueError):
    """A shard or chunk that is not what its array says it holds. `why` completes a sentence about the shard
    ("is missing", "is corrupt (...)"); `item` is the item being read (None: the shard file itself). Readers
    catch it to name the store; one that escapes is still a one-line input error."""

    def __init__(self, shard: int, item: int | None, why: str):
        self.shard, self.item, self.why = shard, item, why
        super().__init__("", f"shard {shard} {why}" + ("" if item is None else f" (reading item {item})"))

    def __reduce__(self):  # survive pickling across Dask worker processes
        return Damaged, (self.shard, self.item, self.why)


@dataclass
class Layout:
    """How one array's shards are laid out: chunks per shard along axis 0 (one item each), the compressor, the
    key of each shard file."""
    name: str  # the array's path, for messages
    chunks: int
    chunk_shape: tuple[int, ...]
    dtype: np.dtype
    compressor: numcodecs.abc.Codec | None
    crc: bool
    key_encoding: object  # Zarr's chunk key encoding of the array
    ndim: int
    fill: object = 0
    sharded: bool = True  # False: each file is one chunk of `chunks` items, encoded together (`write_chunk`)

    @property
    def index_bytes(self) -> int:
        return self.chunks * 16 + 4

    @property
    def item_nbytes(self) -> int:
        return int(np.prod(self.chunk_shape)) * self.dtype.itemsize

    def key(self, shard: int) -> str:
        """Path of shard file `shard` relative to the array's folder."""
        return _key(self.key_encoding, self.ndim, shard)


def _key(encoding, ndim: int, shard: int) -> str:
    return encoding.encode_chunk_key((shard,) + (0,) * (ndim - 1))


def shard_key(arr: zarr.Array, shard: int) -> str:
    """Path of the file holding the items from `shard` x (items per file) on, relative to the array's folder, for
    any array sharded or chunked along axis 0 only (also one this module does not encode)."""
    return _key(arr.metadata.chunk_key_encoding, arr.ndim, shard)


def layout(arr: zarr.Array | ArrayV3Metadata, name: str | None = None) -> Layout:
    """The layout of an array (or its metadata) sharded along axis 0 into one-item chunks with Bytes [+ Blosc or
    Zstd] [+ CRC32C] inside and a CRC32C-checked index at the end; NotNative otherwise."""
    meta = arr.metadata if isinstance(arr, zarr.Array) else arr
    name = name if name is not None else (arr.path if isinstance(arr, zarr.Array) else "array")
    if not isinstance(meta, ArrayV3Metadata):
        raise NotNative(f"{name}: not a Zarr v3 array")
    codecs = meta.codecs
    sharding = codecs[0] if len(codecs) == 1 else None
    if not isinstance(sharding, ShardingCodec) or sharding.index_location.value != "end" \
            or [type(c) for c in sharding.index_codecs] != [BytesCodec, Crc32cCodec]:
        raise NotNative(f"{name}: not a sharded array with its index at the end")
    shape, dtype = tuple(meta.shape), np.dtype(meta.data_type.to_native_dtype())
    chunk, shard = tuple(sharding.chunk_shape), tuple(meta.chunk_grid.chunk_shape)
    if chunk[0] != 1 or chunk[1:] != shape[1:] or shard[1:] != chunk[1:]:
        raise NotNative(f"{name}: chunks {chunk} are not one item of shape {shape[1:]}")
    compressor, crc = _chain(list(sharding.codecs), dtype, name)
    return Layout(name, shard[0], chunk[1:], dtype, compressor, crc, meta.chunk_key_encoding, len(shape),
                  meta.fill_value)


def chunk_layout(arr: zarr.Array) -> Layout:
    """The layout of an unsharded array chunked along axis 0 only (the mix's K): each file one chunk of
    `chunks` items, Bytes [+ Blosc or Zstd] [+ CRC32C]; NotNative otherwise."""
    meta, name = arr.metadata, arr.path
    if not isinstance(meta, ArrayV3Metadata) or arr.shards is not None:
        raise NotNative(f"{name}: not an unsharded Zarr v3 array")
    shape, chunk = tuple(meta.shape), tuple(meta.chunk_grid.chunk_shape)
    if chunk[1:] != shape[1:]:
        raise NotNative(f"{name}: chunks {chunk} split more than axis 0 of {shape}")
    dtype = np.dtype(meta.data_type.to_native_dtype())
    compressor, crc = _chain(list(meta.codecs), dtype, name)
    return Layout(name, chunk[0], chunk[1:], dtype, compressor, crc, meta.chunk_key_encoding, len(shape),
                  meta.fill_value, sharded=False)


def _chain(codecs: list, dtype: np.dtype, name: str) -> tuple[numcodecs.abc.Codec | None, bool]:
    """(compressor, crc) of a codec chain Bytes [+ one compressor] [+ CRC32C]; NotNative for any other."""
    if not codecs or not isinstance(codecs[0], BytesCodec) or (dtype.itemsize > 1 and codecs[0].endian.value != "little"):
        raise NotNative(f"{name}: codecs do not start with little-endian bytes")
    crc = isinstance(codecs[-1], Crc32cCodec)
    middle = codecs[1:len(codecs) - crc]
    if len(middle) > 1:
        raise NotNative(f"{name}: more than one compressor")
    return (_compressor(middle[0], dtype, name) if middle else None), crc


def compressor(codecs: list, dtype=np.uint8) -> numcodecs.abc.Codec | None:
    """The numcodecs compressor that a chunk's codec chain (e.g. STORE_CODEC, MIX_CODEC) runs on items of
    `dtype`: what a benchmark's floor must run to be this format's floor."""
    return _chain([BytesCodec(), *codecs], np.dtype(dtype), "codec chain")[0]


def _compressor(codec, dtype: np.dtype, name: str) -> numcodecs.abc.Codec:
    if isinstance(codec, BloscCodec):
        return numcodecs.Blosc(cname=codec.cname.value, clevel=codec.clevel, shuffle=_SHUFFLE[codec.shuffle.value],
                               blocksize=codec.blocksize, typesize=dtype.itemsize)
    if isinstance(codec, ZstdCodec):
        return numcodecs.Zstd(level=codec.level, checksum=codec.checksum)
    raise NotNative(f"{name}: compressor {type(codec).__name__} is not handled here")


def crc(data) -> bytes:
    return np.uint32(google_crc32c.value(data)).tobytes()


# --- encoding and decoding --------------------------------------------------------------------------------------


def encode(lay: Layout, items: Iterable[np.ndarray]) -> bytes:
    """The shard file holding `items` (at most lay.chunks of them, from the shard's first chunk)."""
    return b"".join(encode_parts(lay, items))


def encode_parts(lay: Layout, items: Iterable[np.ndarray]) -> Iterator[bytes]:
    """The shard file of `items` as the buffers it is made of, in order, each made when it is asked for: items
    may come from a generator, and a writer that writes each buffer as it comes holds one chunk at a time (the
    raw shard, or the encoded one, never exists whole)."""
    index = np.full((lay.chunks, 2), EMPTY, dtype="<u8")
    offset = 0
    for k, item in enumerate(items):
        if k >= lay.chunks or tuple(item.shape) != lay.chunk_shape or item.dtype != lay.dtype:
            raise ValueError(f"{lay.name}: item {k} ({item.shape} {item.dtype}) does not fit a shard of "
                             f"{lay.chunks} x {lay.chunk_shape} {lay.dtype}")
        item = np.ascontiguousarray(item.astype(item.dtype.newbyteorder("<"), copy=False))
        chunk = lay.compressor.encode(item) if lay.compressor else item.tobytes()
        n = len(chunk) + 4 * lay.crc
        yield chunk
        if lay.crc:
            yield crc(chunk)
        del chunk  # freed before the next one is made
        index[k] = (offset, n)
        offset += n
    yield index.tobytes()
    yield crc(index)


def decode_index(lay: Layout, tail: bytes, file_size: int) -> np.ndarray:
    """(chunks, 2) offsets and sizes from the last lay.index_bytes bytes of a shard file of `file_size` bytes;
    ValueError if damaged."""
    if len(tail) != lay.index_bytes:
        raise ValueError(f"shard index is {len(tail)} bytes, expected {lay.index_bytes}")
    body = memoryview(tail)[:-4]
    if crc(body) != tail[-4:]:
        raise ValueError("shard index fails its CRC32C")
    index = np.frombuffer(body, "<u8").reshape(lay.chunks, 2)
    stored = index[:, 0] != EMPTY
    if (index[stored, 0] + index[stored, 1] > file_size - lay.index_bytes).any():
        raise ValueError("shard index points past the chunks")
    return index


def decode_chunk(lay: Layout, data: bytes, out: np.ndarray) -> np.ndarray:
    """Decode one stored chunk into `out` (an item's shape and dtype); ValueError if damaged or of another size."""
    view = memoryview(data)
    if lay.crc:
        if len(data) < 4 or crc(view[:-4]) != data[-4:]:
            raise ValueError("chunk fails its CRC32C")
        view = view[:-4]
    if lay.compressor is None:
        if len(view) != out.nbytes:
            raise ValueError(f"chunk is {len(view)} bytes, expected {out.nbytes}")
        out.reshape(-1).view(np.uint8)[:] = np.frombuffer(view, np.uint8)
    elif isinstance(lay.compressor, numcodecs.Blosc):
        # Blosc fills a larger buffer without complaint: check the sizes its header (16 bytes) states first.
        if len(view) < 16 or int.from_bytes(view[4:8], "little") != out.nbytes \
                or int.from_bytes(view[12:16], "little") != len(view):
            raise ValueError(f"chunk does not decode to the {out.nbytes} bytes of an item")
        lay.compressor.decode(view, out=out)
    else:
        raw = lay.compressor.decode(view)
        if len(raw) != out.nbytes:
            raise ValueError(f"chunk decodes to {len(raw)} bytes, expected {out.nbytes}")
        out.reshape(-1).view(np.uint8)[:] = np.frombuffer(raw, np.uint8)
    return out


# --- files --------------------------------------------------------------------------------------------------------


def write_shard(fs, root: str, lay: Layout, shard: int, items: Iterable[np.ndarray]) -> int:
    """Encode `items` as shard `shard` of the array in folder `root` of `fs` and write the file whole: a temp
    file and a rename locally, one PUT on object stores, so no reader ever sees it half written. Locally it is
    synced behind the writer: location.sync_tree before declaring it complete. Bytes written."""
    return location.write_whole(fs, f"{root.rstrip('/')}/{lay.key(shard)}", encode_parts(lay, items), sync=False)


def write_chunk(fs, root: str, lay: Layout, chunk: int, items: np.ndarray) -> int:
    """Chunk `chunk` of an unsharded array (`chunk_layout`) holding `items` (at most lay.chunks; the rest is the
    fill value, as Zarr pads an edge chunk), written whole like a shard: the bytes Zarr writes. Bytes written."""
    if lay.sharded or len(items) > lay.chunks or tuple(items.shape[1:]) != lay.chunk_shape:
        raise ValueError(f"{lay.name}: {items.shape} does not fit a chunk of {lay.chunks} x {lay.chunk_shape}")
    full = np.full((lay.chunks,) + lay.chunk_shape, lay.fill, lay.dtype.newbyteorder("<"))
    full[:len(items)] = items
    data = lay.compressor.encode(full) if lay.compressor else full.tobytes()
    parts = [data, crc(data)] if lay.crc else [data]
    return location.write_whole(fs, f"{root.rstrip('/')}/{lay.key(chunk)}", parts, sync=False)


class ShardReader:
    """Ranged reads of one array's shard files (any fsspec file system): each shard's index read once and kept
    (up to `cache_bytes` of indexes), then each chunk with one read, checked for presence, size and checksum.

    A chunk the index marks absent is an error (Damaged), since every writer here stores every chunk; with
    `allow_empty` it reads as the fill value, as Zarr reads it (for arrays Zarr wrote, which leaves such chunks out).
    """

    def __init__(self, fs, root: str, lay: Layout, length: int, allow_empty: bool = False,
                 cache_bytes: int = 16 << 20):
        self.fs, self.root, self.lay, self.length, self.allow_empty = fs, root.rstrip("/"), lay, length, allow_empty
        self.local = location.is_local(fs)
        self.indexes: dict[int, np.ndarray] = {}
        self.max_indexes = max(1, cache_bytes // lay.index_bytes)

    def path(self, shard: int) -> str:
        return f"{self.root}/{self.lay.key(shard)}"

    def index(self, shard: int) -> np.ndarray:
        index = self.indexes.get(shard)  # one lookup: read threads may clear the cache meanwhile
        if index is None:
            if len(self.indexes) >= self.max_indexes:
                self.indexes.clear()
            index = self.indexes[shard] = self._read_index(shard)
        return index

    def _read_index(self, shard: int) -> np.ndarray:
        path, n = self.path(shard), self.lay.index_bytes
        try:
            if self.local:
                fd = os.open(path, os.O_RDONLY)
                try:
                    size = os.fstat(fd).st_size
                    tail = os.pread(fd, n, max(0, size - n))
                finally:
                    os.close(fd)
            else:
                size = self.fs.size(path)
                tail = self.fs.cat_file(path, start=max(0, size - n), end=size)
        except FileNotFoundError:
            raise Damaged(shard, None, "is missing") from None
        try:
            return decode_index(self.lay, tail, size)
        except ValueError as e:
            raise Damaged(shard, None, f"is corrupt ({e})") from None

    def _prefetch(self, shard: int) -> None:
        try:
            self.index(shard)
        except Damaged:  # raised again, naming the item, when it is read
            pass

    def _where(self, item: int) -> tuple[int, int, int] | None:
        """(shard, offset, nbytes) of an item's chunk; None for an absent chunk that may read as the fill value."""
        if not 0 <= item < self.length:
            raise IndexError(f"{self.lay.name}: item {item} outside 0..{self.length - 1}")
        shard, k = divmod(item, self.lay.chunks)
        try:
            index = self.index(shard)
        except Damaged as e:
            raise Damaged(shard, item, e.why) from None  # name the item that needed the shard
        offset, nbytes = (int(v) for v in index[k])
        if offset == EMPTY:
            if self.allow_empty:
                return None
            raise Damaged(shard, item, "does not hold it (its index marks the chunk absent)")
        return shard, offset, nbytes

    def _decode(self, where: tuple[int, int, int] | None, item: int, data: bytes | None, out: np.ndarray) -> np.ndarray:
        if where is None:
            out[...] = self.lay.fill
            return out
        if len(data) != where[2]:
            raise Damaged(where[0], item, f"is truncated (read {len(data)} of {where[2]} bytes)")
        try:
            return decode_chunk(self.lay, data, out)
        except ValueError as e:
            raise Damaged(where[0], item, f"is corrupt ({e})") from None

    def read(self, item: int, out: np.ndarray | None = None) -> np.ndarray:
        """Item `item`, decoded (into `out` if given)."""
        out = np.empty(self.lay.chunk_shape, self.lay.dtype) if out is None else out
        where = self._where(item)
        data = None if where is None else self._read_ranges(where[0], [where[1:]])[0]
        return self._decode(where, item, data, out)

    def read_many(self, items: Sequence[int], out: np.ndarray | list[np.ndarray]) -> np.ndarray | list[np.ndarray]:
        """items[i] decoded into out[i] (an array of items, or a list of item arrays), the reads grouped by shard
        (one open file, or one batch of requests)."""
        # Items of a 1-D array are scalars: out[i] would be a copy, so decode into (1,)-shaped views instead.
        into = out.reshape(-1, 1) if isinstance(out, np.ndarray) and out.ndim == 1 else out
        if not self.local:  # the indexes first, concurrently: each is a request or two to an object store
            missing = sorted({int(i) // self.lay.chunks for i in items} - set(self.indexes))
            if len(missing) > 1:
                with ThreadPoolExecutor(min(8, len(missing))) as pool:
                    list(pool.map(self._prefetch, missing))
        wheres = [self._where(int(i)) for i in items]
        by_shard: dict[int, list[int]] = {}
        for i, w in enumerate(wheres):
            if w is not None:
                by_shard.setdefault(w[0], []).append(i)
        for shard, positions in by_shard.items():
            datas = self._read_ranges(shard, [wheres[i][1:] for i in positions])
            for i, data in zip(positions, datas):
                self._decode(wheres[i], int(items[i]), data, into[i])
        for i, w in enumerate(wheres):
            if w is None:
                into[i][...] = self.lay.fill
        return out

    def _read_ranges(self, shard: int, ranges: list[tuple[int, int]]) -> list[bytes]:
        path = self.path(shard)
        try:
            if self.local:
                fd = os.open(path, os.O_RDONLY)
                try:
                    return [os.pread(fd, nbytes, offset) for offset, nbytes in ranges]
                finally:
                    os.close(fd)
            if len(ranges) == 1:
                offset, nbytes = ranges[0]
                return [self.fs.cat_file(path, start=offset, end=offset + nbytes)]
            return self.fs.cat_ranges([path] * len(ranges), [o for o, _ in ranges], [o + n for o, n in ranges])
        except FileNotFoundError:
            raise Damaged(shard, None, "is missing") from None

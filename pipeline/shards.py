"""Zarr v3 shard files encoded and decoded here, for the hot paths (ingest writes, stream reads).

Zarr's sharding codec spends milliseconds of Python per chunk (~3.5 ms to write a 640x192 frame, ~2.2 ms to
read a triplet) and holds the GIL while it does; the compressors themselves release it. The bytes are the
standard layout that Zarr reads and writes: the chunks one after another, then an index of (offset, nbytes)
uint64 pairs, one per chunk in C order (2**64 - 1 twice for a chunk not stored), and the index's CRC32C.
Only the codec chains this project writes are handled (`layout` refuses any other); anything else stays
with Zarr.
"""
from __future__ import annotations

from dataclasses import dataclass

import google_crc32c
import numcodecs
import numpy as np
import zarr
from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, ShardingCodec, ZstdCodec

EMPTY = np.iinfo(np.uint64).max
_SHUFFLE = {"noshuffle": numcodecs.Blosc.NOSHUFFLE, "shuffle": numcodecs.Blosc.SHUFFLE,
            "bitshuffle": numcodecs.Blosc.BITSHUFFLE}


class NotNative(ValueError):
    """An array whose codecs are not a chain this module encodes (use Zarr for it)."""


@dataclass
class Layout:
    """How one array's shards are laid out: chunks per shard along axis 0 (one item each), the compressor."""
    chunks: int
    chunk_shape: tuple[int, ...]
    dtype: np.dtype
    compressor: numcodecs.abc.Codec | None
    crc: bool

    @property
    def index_bytes(self) -> int:
        return self.chunks * 16 + 4


def layout(arr: zarr.Array) -> Layout:
    """The layout of `arr`, if it is sharded along axis 0 into one-item chunks with Bytes [+ Blosc or Zstd]
    [+ CRC32C] inside and a CRC32C-checked index at the end; NotNative otherwise."""
    codecs = arr.metadata.codecs
    sharding = codecs[0] if len(codecs) == 1 else None
    if not isinstance(sharding, ShardingCodec) or sharding.index_location.value != "end" \
            or [type(c) for c in sharding.index_codecs] != [BytesCodec, Crc32cCodec]:
        raise NotNative(f"{arr.path}: not a sharded array with its index at the end")
    chunk, shard = tuple(sharding.chunk_shape), tuple(arr.shards)
    if chunk[0] != 1 or chunk[1:] != tuple(arr.shape[1:]) or shard[1:] != chunk[1:]:
        raise NotNative(f"{arr.path}: chunks {chunk} are not one item of shape {arr.shape[1:]}")
    inner = list(sharding.codecs)
    if not inner or not isinstance(inner[0], BytesCodec) or (arr.dtype.itemsize > 1 and inner[0].endian.value != "little"):
        raise NotNative(f"{arr.path}: inner codecs do not start with little-endian bytes")
    crc = bool(inner) and isinstance(inner[-1], Crc32cCodec)
    middle = inner[1:len(inner) - crc]
    if len(middle) > 1:
        raise NotNative(f"{arr.path}: more than one compressor")
    return Layout(shard[0], chunk[1:], np.dtype(arr.dtype), _compressor(middle[0], arr) if middle else None, crc)


def _compressor(codec, arr: zarr.Array) -> numcodecs.abc.Codec:
    if isinstance(codec, BloscCodec):
        return numcodecs.Blosc(cname=codec.cname.value, clevel=codec.clevel, shuffle=_SHUFFLE[codec.shuffle.value],
                               blocksize=codec.blocksize, typesize=arr.dtype.itemsize)
    if isinstance(codec, ZstdCodec):
        return numcodecs.Zstd(level=codec.level)
    raise NotNative(f"{arr.path}: compressor {type(codec).__name__} is not handled here")


def shard_key(arr: zarr.Array, shard: int) -> str:
    """Path of shard `shard` relative to the array's store root."""
    key = arr.metadata.encode_chunk_key((shard,) + (0,) * (arr.ndim - 1))
    return f"{arr.path}/{key}" if arr.path else key


def crc(data) -> bytes:
    return np.uint32(google_crc32c.value(data)).tobytes()


def encode(lay: Layout, items: np.ndarray) -> bytes:
    """The shard file holding `items` (at most lay.chunks of them, from the shard's first chunk)."""
    if len(items) > lay.chunks or tuple(items.shape[1:]) != lay.chunk_shape or items.dtype != lay.dtype:
        raise ValueError(f"{items.shape} {items.dtype} does not fit a shard of {lay.chunks} x {lay.chunk_shape} {lay.dtype}")
    items = np.ascontiguousarray(items.astype(items.dtype.newbyteorder("<"), copy=False))
    index = np.full((lay.chunks, 2), EMPTY, dtype="<u8")
    parts, offset = [], 0
    for k, item in enumerate(items):
        chunk = lay.compressor.encode(item) if lay.compressor else item.tobytes()
        parts.append(chunk)
        n = len(chunk)
        if lay.crc:
            parts.append(crc(chunk))
            n += 4
        index[k] = (offset, n)
        offset += n
    parts += [index.tobytes(), crc(index)]
    return b"".join(parts)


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
    """Decode one stored chunk into `out` (an item's shape and dtype); ValueError if damaged."""
    view = memoryview(data)
    if lay.crc:
        if len(data) < 4 or crc(view[:-4]) != data[-4:]:
            raise ValueError("chunk fails its CRC32C")
        view = view[:-4]
    if lay.compressor is None:
        if len(view) != out.nbytes:
            raise ValueError(f"chunk is {len(view)} bytes, expected {out.nbytes}")
        out.reshape(-1).view(np.uint8)[:] = np.frombuffer(view, np.uint8)
    else:
        lay.compressor.decode(view, out=out)
    return out

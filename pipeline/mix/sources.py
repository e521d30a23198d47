"""What a mix reads of its sources, DATA/<dataset>/ folders of complete ingests: their per-frame splits and
scene facts (read once at the client, for planning) and their sequences' metadata (checked before anything is
allocated from it)."""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import fsspec
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from zarr.core.metadata import ArrayV3Metadata

from ..storage import contents, location, shards
from ...core.errors import InputError, MissingInput
from ..ingest.options import FRAME_SPLITS

SPLIT_CODES = {name: code for code, name in enumerate(FRAME_SPLITS)}  # int8 per frame, for planning


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@dataclass
class SourceInfo:
    """What planning needs of one DATA/<dataset>/ folder, read once at the client."""

    dataset: str
    url: str
    ingest: dict
    ingest_sha: str
    offsets: dict[str, int]  # sequence -> start in `splits`
    lengths: dict[str, int]  # sequence -> frames
    splits: np.ndarray  # int8 split code per frame, sequences concatenated
    test_scenes: dict[str, str]  # sequence -> why it is a test scene (its adapter's facts, or its test frames)

    @property
    def sequences(self) -> list[str]:
        return sorted(self.lengths)


def read_source_info(data: str, dataset: str, storage_options: dict, needed_by: str) -> SourceInfo:
    """DATA/<dataset>/ of a complete ingest, with its per-frame splits; a clear error naming what to ingest."""
    url = location.join(data, dataset)
    fs, path = location.fs_of(url, storage_options)
    if not fs.exists(location.join(path, "ingest.json")):
        state = "holds an unfinished ingest (no ingest.json)" if fs.exists(path) else "does not exist"
        raise MissingInput(data, f"{needed_by} needs {url}, which {state}: run `simvodis-data ingest {dataset} ... "
                                 f"--out {data}`")
    raw = fs.cat_file(location.join(path, "ingest.json"))
    ingest = location.json_object(raw, location.join(url, "ingest.json"))
    contents.require(location.Folder(url, storage_options), contents.STORE, ingest)  # its tables and metadata as ingest wrote them
    frames = _frames(fs, path, url)
    lengths = frames.groupby("sequence", sort=True).size()
    offsets = np.concatenate([[0], np.cumsum(lengths.to_numpy())[:-1]]).astype(np.int64)
    expected = np.arange(len(frames)) - np.repeat(offsets, lengths.to_numpy())
    if not np.array_equal(frames["frame"].to_numpy(), expected):
        raise InputError(location.join(url, "frames.parquet"), "frame column is not 0..N-1 in every sequence")
    with_test_frames = set(frames.loc[frames["split"] == "test", "sequence"].unique())
    test = {q: why for q in lengths.index if (why := _test_reason(ingest, url, data, dataset, q, with_test_frames))}
    return SourceInfo(dataset, url, ingest, "sha256:" + sha(raw), dict(zip(lengths.index, offsets.tolist())),
                      {k: int(v) for k, v in lengths.items()}, frames["split"].map(SPLIT_CODES).to_numpy(np.int8), test)


def _frames(fs, path: str, url: str):
    """frames.parquet's sequence, frame and split columns, sorted, every split a known one."""
    frames_url = location.join(url, "frames.parquet")
    try:
        frames = pq.read_table(location.join(path, "frames.parquet"), columns=["sequence", "frame", "split"],
                               filesystem=fs).to_pandas()
    except (OSError, pa.ArrowInvalid, KeyError) as exc:
        raise InputError(frames_url, f"cannot read sequence/frame/split: {exc}") from None
    bad = ~frames["split"].isin(list(SPLIT_CODES))
    if bad.any():
        raise InputError(frames_url, f"unknown split {frames['split'][bad].iloc[0]!r} (row {int(np.argmax(bad))})")
    return frames.sort_values(["sequence", "frame"], kind="stable")


def _test_reason(ingest: dict, url: str, data: str, dataset: str, sequence: str, with_test_frames: set) -> str | None:
    """Why a sequence is a test scene, or None. Scene level: one test frame taints the whole sequence."""
    entry = (ingest.get("sequences") or {}).get(sequence)
    if not isinstance(entry, dict) or "test_scene" not in entry:  # a store from before scene facts: fail closed
        raise InputError(location.join(url, "ingest.json"), f"sequence {sequence!r} has no test_scene: the store "
                         f"predates scene facts; re-ingest it (`simvodis-data ingest {dataset} ... --out {data} "
                         "--overwrite`)")
    if entry["test_scene"]:
        return str(entry.get("test_scene_reason") or "its adapter marks it a test scene")
    return "has test frames in frames.parquet" if sequence in with_test_frames else None


@dataclass
class SourceArray:
    """A source sequence's rgb array, as a mix task reads it."""

    url: str  # the array's folder
    store: str  # DATA/<dataset> it belongs to, and the array's name there: for messages
    name: str
    frames: int
    size: tuple[int, int]  # (W, H)
    layout: shards.Layout | None  # None: not a layout pipeline/storage/shards.py reads (read through Zarr)


def layout_of(rgb: dict, group_url: str) -> shards.Layout | None:
    """The shard layout of a source rgb array from its zarr.json; None for one pipeline/storage/shards.py does not read."""
    try:
        return shards.layout(ArrayV3Metadata.from_dict(rgb), location.join(group_url, "rgb"))
    except shards.NotNative:
        return None
    except (TypeError, ValueError, KeyError) as exc:
        raise InputError(location.join(group_url, "rgb", "zarr.json"), f"not valid Zarr v3 array metadata ({exc})") from None


def sequence_metas(urls: list[str], storage_options: dict, frames: list[int]) -> tuple[list[dict], list[dict]]:
    """Attributes of source sequences and the metadata of their rgb arrays, checked against each other before
    anything is allocated.

    Reads the Zarr v3 metadata documents (zarr.json) themselves, all in one fsspec `cat`: thousands of
    sequences (ScanNet) cost one batch of small reads, concurrent on object stores.
    """
    if not urls:
        return [], []
    fs, _ = location.fs_of(urls[0], storage_options)
    paths = [fsspec.core.strip_protocol(p) for u in urls for p in (location.join(u, "zarr.json"), location.join(u, "rgb", "zarr.json"))]
    blobs = fs.cat(paths, on_error="return")
    out, rgbs = [], []
    for url, n, i in zip(urls, frames, range(0, len(paths), 2)):
        group, rgb = (_metadata(url, blobs.get(paths[i + k])) for k in (0, 1))
        attrs = group.get("attributes") or {}
        _check_sequence(url, attrs, rgb, n)
        out.append(attrs)
        rgbs.append(rgb)
    return out, rgbs


def _check_sequence(url: str, attrs: dict, rgb: dict, n: int) -> None:
    size = attrs.get("size")
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and 16 <= v <= 8192 for v in size)):
        raise InputError(url, f"attribute size {size!r} is not [W, H] within 16..8192")
    try:
        K = np.array(attrs.get("K"), dtype=np.float64)
    except (TypeError, ValueError):
        K = np.zeros(0)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise InputError(url, "attribute K is not a finite 3x3 matrix")
    want = [n, size[1], size[0], 3]
    if rgb.get("data_type") != "uint8" or rgb.get("shape") != want:
        raise InputError(location.join(url, "rgb"), f"is {rgb.get('data_type')} {rgb.get('shape')}, expected uint8 {want} "
                                                    "(frames.parquet and attribute size)")


def _metadata(url: str, blob) -> dict:
    if not isinstance(blob, bytes):
        raise InputError(url, f"not a readable Zarr v3 node ({blob!r})")
    try:
        doc = json.loads(blob)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise InputError(url, "zarr.json is not valid JSON") from None
    if not isinstance(doc, dict) or doc.get("zarr_format") != 3:
        raise InputError(url, "not a Zarr v3 node")
    return doc

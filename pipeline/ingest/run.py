"""Ingest: dataset files -> DATA/<dataset>/ (store.zarr, frames.parquet, triplets.parquet, ingest.json).

The work is one task per shard of frames (read, undistort, crop/resize, quantize, write one shard file),
run on Dask across and within sequences. Each landed shard leaves a done marker (partial/<seq>.shards/, its
digests); a sequence is finished (partial/<seq>.*) as soon as its last shard lands. ingest.json is written
last: until it exists the folder is not a store, and a rerun keeps the finished sequences and the marked shards
made with the same options and listing files, and redoes the rest. An unreadable partial file is unfinished work.

OUT may be a local folder or an fsspec URL (s3://..., with `storage_options`): every file is written whole
(pipeline/storage/location.py), shard files by pipeline/storage/shards.py, so a task needs no shared file system.
The shard tasks and their markers are in ingest_shards.py; what ingest may write or remove at DATA/<dataset>/
in ingest_target.py.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from ... import adapters
from ...adapters import archives, base
from ...adapters.base import InputError, SequenceSource
from ...adapters.files import check_inputs, confined
from ...adapters.texts import recording_texts
from ..storage import contents, location, lock, store, swap
from . import motion
from ..storage.location import is_name
from ..storage.location import Folder
from .triplets import select_triplets, static_mask
from ...core.errors import UsageError
from .options import IngestOptions, check_dt, check_ingest_options
from .write import Pending, normalizer, thumbs_dir, write_sequences
from .target import StoreExistsError, prepare_target, sync_store_root, tidy  # noqa: F401 (StoreExistsError: API)

def dataset_dir(out: str | os.PathLike, dataset: str) -> str:
    """DATA/<dataset> of a local DATA folder (with ~ expanded) or a URL."""
    return location.join(out if location.is_url(out) else os.path.expanduser(str(out)), dataset)


def ingest(dataset: str, paths: list[str | Path], out: str | os.PathLike, options: IngestOptions | None = None,
           progress: bool = True, storage_options: dict | None = None) -> dict:
    """Ingest `paths` with adapter `dataset` into out/<dataset>/ (a folder or an fsspec URL opened with
    `storage_options`); returns the ingest.json content."""
    options = options or IngestOptions()
    check_ingest_options(adapters.get(dataset), options)
    if not is_name(dataset):
        raise UsageError(f"dataset name {dataset!r} is not a folder name ([A-Za-z0-9._-]+, not . or ..)")
    # before the lock (which makes --out): a missing input or a mistyped URL leaves nothing under --out
    check_inputs([archives.mount(Path(p).expanduser()) for p in paths])
    return _ingest_locked(dataset, paths, out, options, progress, storage_options)


@lock.exclusive("ingest", lambda a: Folder(dataset_dir(a["out"], a["dataset"]), a["storage_options"]))
def _ingest_locked(dataset: str, paths: list[str | Path], out: str | os.PathLike, options: IngestOptions,
                   progress: bool, storage_options: dict | None) -> dict:
    adapter = adapters.get(dataset)
    target = Folder(dataset_dir(out, dataset), storage_options)
    inputs = [archives.mount(Path(p).expanduser()) for p in paths]  # an archive is read as the folder it holds
    if target.local:
        swap.recover(target, "ingest.json")
    prepare_target(target, options.overwrite, inputs)
    with swap.building(target, "ingest.json", options.overwrite) as work:
        if work is not target:
            prepare_target(work, False, inputs)  # the sibling the new store is built in (a killed run's: resumed)
        return _ingest_into(work, dataset, adapter, inputs, options, progress)


def _ingest_into(target: Folder, dataset: str, adapter, inputs: list[Path], options: IngestOptions,
                 progress: bool) -> dict:
    with recording_texts() as texts, confined(inputs):  # no file read through a link out of them
        sources = adapter.discover(inputs, options.extra)
    sources = _select(sources, options.sequences)
    _check_sources(sources)
    listed = getattr(adapter, "listings", base.listings)(sources, texts)
    dt = options.triplet_dt if options.triplet_dt is not None else adapter.default_triplet_dt(options.extra)
    check_dt(dt)
    root = zarr.open_group(target.url_of("store.zarr"), mode="a", **location.zarr_options(target.url, target.options))
    target.makedirs("partial")
    todo = []
    for src in sources:
        fingerprint = _fingerprint(adapter, src, options, dt, listed.get(src.name, {}))
        if not _ingested_before(root, target, src.name, fingerprint):
            todo.append(Pending(src, fingerprint))
    t0 = time.time()
    try:
        write_sequences(root, target, todo, options, dataset, progress,
                        lambda job: _complete_sequence(root, target, job, options, dataset, dt, adapter), inputs)
        return _complete_store(root, target, sources, adapter, options, dataset, dt, time.time() - t0, inputs)
    except OSError as exc:
        raise location.fault_of(exc, target.url, _needs(sources, todo)) or exc from None


def _needs(sources: list[SequenceSource], todo: list[Pending]) -> int | None:
    """The bytes the whole store will take, from the shards landed so far (None before any landed)."""
    landed = [r for job in todo for r in job.results.values()]
    frames = sum(len(r["kept"]) + len(r["errors"]) for r in landed)
    if not frames:
        return None
    written = sum(e["size"] for r in landed for e in r["files"].values())
    return int(written / frames * sum(len(s.frames) for s in sources))


def _check_sources(sources: list[SequenceSource]) -> None:
    """Each sequence becomes a folder DATA/<dataset>/store.zarr/<name>: a plain, unique name, and some frames."""
    seen: dict[str, str] = {}
    for src in sources:
        if not is_name(src.name):
            raise InputError(src.source, f"sequence name {src.name!r} (from the folder or file name) is not usable: "
                                         "[A-Za-z0-9._-]+, not . or ..; give the folder by its name")
        if src.name in seen:
            raise InputError(src.source, f"gives sequence {src.name}, as {seen[src.name]} does: give only one")
        seen[src.name] = src.source
        if not src.frames:
            raise InputError(src.source, "holds no frames: nothing to ingest")


def _select(sources: list[SequenceSource], names: list[str] | None) -> list[SequenceSource]:
    if not names:
        return sources
    have = {s.name for s in sources}
    missing = [n for n in names if n not in have]
    if missing:
        raise UsageError(f"--sequences names {', '.join(missing)}, not found; found: {', '.join(sorted(have))}")
    return [s for s in sources if s.name in names]


def _fingerprint(adapter, src: SequenceSource, options: IngestOptions, dt: float, listings: dict[str, str]) -> str:
    """What a finished sequence or a done shard was made from: a rerun keeps it only when this is unchanged.
    `listings` (path -> sha256) are the listing files the adapter read: an edited rgb.txt redoes its sequence."""
    key = {"adapter": adapter.NAME, "version": adapter.VERSION, "source": src.source, "frames": len(src.frames),
           "size": list(options.size), "fit": options.fit, "dt": dt, "split": options.split,
           "min_motion": list(options.min_motion), "on_error": options.on_error,
           "extra": {k: str(v) for k, v in sorted(options.extra.items())}, "format": store.FORMAT_VERSION,
           "listings": sorted(listings.items())}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _ingested_before(root: zarr.Group, target: Folder, name: str, fingerprint: str) -> bool:
    """The sequence was finished with this fingerprint and its partial files read back whole."""
    if name not in root or root[name].attrs.get("fingerprint") != fingerprint:
        return False
    try:
        for kind in ("frames", "triplets"):
            _read_parquet(target, "partial", f"{name}.{kind}.parquet")
        _read_report(target, name)
    except (OSError, ValueError, KeyError, TypeError, pa.ArrowException):  # missing, truncated, not ours: redo
        return False
    return True


def _read_report(target: Folder, name: str) -> dict:
    report = json.loads(target.read("partial", f"{name}.report.json"))
    if not (isinstance(report.get("errors"), list) and isinstance(report.get("dropped"), dict)
            and isinstance(report.get("files"), dict)):
        raise ValueError(f"partial/{name}.report.json: not a report")
    return report


# --- per-sequence bookkeeping ----------------------------------------------------------------------


def _complete_sequence(root: zarr.Group, target: Folder, job: Pending, options: IngestOptions, dataset: str, dt: float,
                       adapter) -> None:
    """A sequence whose shards all landed: compact skipped frames away, write its timestamps, poses, attributes
    and checksums, then its partial files (frames, triplets, report), the report last."""
    src, fingerprint = job.src, job.fingerprint
    shard_results = sorted(job.results.items())
    kept = np.array([p for _, r in shard_results for p in r["kept"]], dtype=np.int64)
    errors = [e for _, r in shard_results for e in r["errors"]]
    _check_skipped(src, errors, options.max_skipped)
    group = root[src.name]
    digests = [r["digests"] for _, r in shard_results]
    written = {k: v for _, r in shard_results for k, v in r["files"].items()}
    if len(kept) < len(src.frames):
        target.remove("partial", f"{src.name}.shards")  # the shards are rewritten in place: their marks no longer hold
        digests = store.move_frames(group, kept, written)
    refs = [src.frames[i] for i in kept]
    timestamps = np.array([r.timestamp for r in refs], np.float64)
    poses = np.stack([r.pose if r.pose is not None else np.full((4, 4), np.nan) for r in refs]) if src.has_pose and refs else (
        np.zeros((0, 4, 4)) if src.has_pose else None)
    norm = normalizer(src, options, tables=False)  # K and crop only
    splits = [src.splits.get(int(i), src.default_split or options.split) for i in kept]
    # Stills have made-up timestamps: no two of them are neighbours in time, whatever the step.
    triplets, dropped = _triplets(timestamps[:0] if src.stills else timestamps, poses, splits, dt, options)
    motion_columns, motion_attrs = {}, {}
    if src.min_flow is not None:  # no poses: static and frozen stretches are told from the stored images
        triplets, motion_columns, more, motion_attrs = _motion(group, target, src, triplets, shard_results,
                                                               len(kept) == len(src.frames), options.workers)
        dropped = {**dropped, "static": dropped["static"] + more["static"], "duplicate": more["duplicate"]}
    attrs = {
        "K": norm.K.tolist(), "native_K": np.asarray(src.camera.K).tolist(), "native_size": list(src.camera.size),
        "size": list(options.size), "fit": options.fit, "crop": list(norm.native_crop), "decode_scale": norm.reduce,
        "distortion": None if src.camera.dist is None else np.asarray(src.camera.dist).tolist(),
        "intrinsics_known": src.camera.known, "intrinsics_approximate": src.camera.approximate,
        "environment": src.environment, "fps": src.fps, "source": src.source,
        "adapter": adapter.NAME, "adapter_version": adapter.VERSION, "triplet_dt": dt,
        "fingerprint": fingerprint, "skipped_frames": len(errors), **src.extra_attrs, **motion_attrs,
        "test_scene": src.test_scene is not None, "test_scene_reason": src.test_scene, "derived_from": list(src.derived_from),
    }
    store.finish_sequence(group, timestamps, poses, digests, attrs, written)
    frames_table = _table({
        "dataset": [dataset] * len(refs), "sequence": [src.name] * len(refs),
        "frame": np.arange(len(refs), dtype=np.int64), "timestamp": timestamps,
        "source_rgb": [r.source_rgb for r in refs], "split": splits,
    })
    empty = np.zeros(0)
    triplet_table = _table({
        "dataset": [dataset] * len(triplets), "sequence": [src.name] * len(triplets),
        "prev": triplets[:, 0], "center": triplets[:, 1], "next": triplets[:, 2],
        "dt_prev": timestamps[triplets[:, 1]] - timestamps[triplets[:, 0]] if len(triplets) else empty,
        "dt_next": timestamps[triplets[:, 2]] - timestamps[triplets[:, 1]] if len(triplets) else empty,
        "split": [splits[c] for c in triplets[:, 1]], "environment": [src.environment] * len(triplets),
        **{name: np.asarray(values, np.float64) for name, values in motion_columns.items()},
    })
    location.sync_tree(target.fs, target.path_of("store.zarr", src.name))  # durable before declared finished
    target.remove("partial", f"{src.name}.report.json")  # a report is written last, only over new frames/triplets
    target.write(_parquet_bytes(frames_table), "partial", f"{src.name}.frames.parquet")
    target.write(_parquet_bytes(triplet_table), "partial", f"{src.name}.triplets.parquet")
    files = {f"store.zarr/{src.name}/{k}": v for k, v in sorted(written.items())}
    target.write(json.dumps({"errors": errors, "dropped": dropped, "files": files}).encode(), "partial",
                 f"{src.name}.report.json")


def _check_skipped(src: SequenceSource, errors: list[str], max_skipped: float) -> None:
    """A sequence mostly skipped under --on-error skip is not a success: say so, with the first reason."""
    if len(errors) > max_skipped * len(src.frames):
        raise InputError(src.source, f"{len(errors)} of {len(src.frames)} frames could not be read, more than "
                                     f"--max-skipped {max_skipped:g} allows; the first: {errors[0]}")


def _motion(group: zarr.Group, target: Folder, src: SequenceSource, triplets: np.ndarray, shard_results: list,
            aligned: bool, workers: int) -> tuple:
    """motion.filter_triplets on the stored frames, with the thumbnails the shard tasks saved when they line up
    with the stored frames (no frame skipped); those of a URL target are fetched to a local temp folder first."""
    if not aligned:
        return motion.filter_triplets(group["rgb"], triplets, src.min_flow, workers, None)
    mad = {start: r["mad"] for start, r in shard_results}
    url, _ = thumbs_dir(target, src)
    if target.local:
        return motion.filter_triplets(group["rgb"], triplets, src.min_flow, workers,
                                      motion.SavedShards(group["rgb"], Path(location.local_path(url)), mad))
    with tempfile.TemporaryDirectory(prefix="simvodis-thumbs-") as tmp:
        for name in target.names("partial", f"{src.name}.thumbs"):
            Path(tmp, name).write_bytes(target.read("partial", f"{src.name}.thumbs", name))
        return motion.filter_triplets(group["rgb"], triplets, src.min_flow, workers,
                                      motion.SavedShards(group["rgb"], Path(tmp), mad))


def _triplets(timestamps: np.ndarray, poses: np.ndarray | None, splits: list[str], dt: float,
              options: IngestOptions) -> tuple[np.ndarray, dict]:
    """Triplets by time, without static ones and without ones straddling two splits; counts of what was dropped."""
    trip = select_triplets(timestamps, dt)
    dropped = {"static": 0, "split_boundary": 0}
    if poses is not None and len(trip):
        static = static_mask(poses, trip, *options.min_motion)
        dropped["static"] = int(static.sum())
        trip = trip[~static]
    if len(trip):
        s = np.array(splits)
        same = (s[trip[:, 0]] == s[trip[:, 1]]) & (s[trip[:, 2]] == s[trip[:, 1]])
        dropped["split_boundary"] = int((~same).sum())
        trip = trip[same]
    return trip.reshape(-1, 3), dropped


def _table(columns: dict[str, np.ndarray | list[str]]) -> pa.Table:
    """An Arrow table of numpy columns and lists of strings (typed even when empty, so that a sequence without
    triplets concatenates with the others). Built from buffers: pa.array and pa.table import pandas to check
    what they were given, 0.3 s of every ingest's serial end."""
    return pa.Table.from_arrays([_column(v) for v in columns.values()], names=list(columns))


def _column(values: np.ndarray | list[str]) -> pa.Array:
    if isinstance(values, np.ndarray):
        v = np.ascontiguousarray(values)
        if v.dtype.kind not in "iuf":  # Arrow packs booleans in bits: not a numpy buffer
            raise TypeError(f"no Arrow column from a {v.dtype} array")
        return pa.Array.from_buffers(pa.from_numpy_dtype(v.dtype), len(v), [None, pa.py_buffer(v)])
    data = [s.encode() for s in values]
    offsets = np.zeros(len(data) + 1, np.int32)
    np.cumsum([len(d) for d in data], out=offsets[1:])
    return pa.Array.from_buffers(pa.string(), len(data), [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(data))])


def _parquet_bytes(table: pa.Table) -> bytes:
    buf = pa.BufferOutputStream()
    pq.write_table(table, buf)
    return buf.getvalue().to_pybytes()


def _read_parquet(target: Folder, *parts: str) -> pa.Table:
    return pq.ParquetFile(pa.BufferReader(target.read(*parts))).read()  # read_table's dataset path imports pandas


def _complete_store(root: zarr.Group, target: Folder, sources: list[SequenceSource], adapter, options: IngestOptions,
                    dataset: str, dt: float, seconds: float, inputs: list[Path] = ()) -> dict:
    """Every sequence complete: stale groups dropped, the store's frames and triplets tables, then ingest.json
    (its presence marks the store complete)."""
    names = [s.name for s in sources]
    for stale in set(root.group_keys()) - set(names):
        del root[stale]
    if not names:
        raise InputError(target, "no sequences to ingest")
    frames = pa.concat_tables([_read_parquet(target, "partial", f"{n}.frames.parquet") for n in names])
    trips = pa.concat_tables([_read_parquet(target, "partial", f"{n}.triplets.parquet") for n in names])
    reports = {n: _read_report(target, n) for n in names}
    written = {k: v for r in reports.values() for k, v in r["files"].items()}
    for name, table in (("frames.parquet", frames), ("triplets.parquet", trips)):
        data = _parquet_bytes(table)
        target.write(data, name)
        written[name] = contents.entry(data)
    if not options.allow_no_triplets:
        _refuse_no_triplets(trips.num_rows, sources, reports, dt)
    summary = {
        "format_version": store.FORMAT_VERSION, "dataset": dataset,
        "adapter": adapter.NAME, "adapter_version": adapter.VERSION,
        "options": {**{k: v for k, v in asdict(options).items()
                       if k not in ("extra", "scheduler", "workers", "overwrite", "max_skipped", "allow_no_triplets")},
                    "triplet_dt": dt, "extra": {k: v for k, v in options.extra.items() if v not in (None, False)}},
        "counts": {"sequences": len(names), "frames": frames.num_rows, "triplets": trips.num_rows,
                   "skipped_frames": sum(len(r["errors"]) for r in reports.values()),
                   "dropped_static": sum(r["dropped"]["static"] for r in reports.values()),
                   "dropped_split_boundary": sum(r["dropped"]["split_boundary"] for r in reports.values()),
                   "dropped_duplicate": sum(r["dropped"].get("duplicate", 0) for r in reports.values())},
        "sequences": {n: {"frames": root[n].attrs["frames"], "checksums": root[n].attrs["checksums"],
                          "skipped": reports[n]["errors"][:20],
                          **{k: root[n].attrs.get(k) for k in ("test_scene", "test_scene_reason", "derived_from")}}
                      for n in names},
        # archives read in place of folders, each with a fingerprint of its member index (adapters/archives.py)
        "archives": _archives(inputs),
        "seconds": round(seconds, 2),
        "files": contents.record(target, contents.STORE, {n: sorted(root[n].array_keys()) for n in names}, written),
    }
    text = json.dumps(summary, indent=1, default=str)  # option values may be Paths (--labeled, --calib)
    sync_store_root(target)
    lock.confirm(target)  # still this run's lock: else no ingest.json
    target.write(text.encode(), "ingest.json")
    tidy(target)  # after: a kill before ingest.json lands keeps every finished sequence
    return summary


def _archives(inputs: list[Path]) -> dict[str, str]:
    """Location -> fingerprint of each archive given as an input (a drive's zip, a date's calibration zip)."""
    used = {parts[0] for p in inputs for parts in [archives.split(p)] if parts}
    return {where: archives.archive(where).fingerprint for where in sorted(used)}


def _refuse_no_triplets(count: int, sources: list[SequenceSource], reports: dict, dt: float) -> None:
    """A store of frames without a single triplet trains nothing: not a success. Stills (Make3D, NYU labeled)
    never form triplets: a store holding them is for evaluation and needs none."""
    if count or any(s.stills for s in sources):
        return
    where = sources[0].source if len(sources) == 1 else os.path.commonpath([s.source for s in sources])
    static = sum(r["dropped"]["static"] for r in reports.values())
    boundary = sum(r["dropped"]["split_boundary"] for r in reports.values())
    frames = sum(len(s.frames) for s in sources)
    raise InputError(where, f"gives no triplets: {frames} frames, triplet step {dt:g} s, dropped {static} as static "
                            f"(too little motion) and {boundary} across a split boundary; --allow-no-triplets to keep "
                            "such a store")



"""Ingest's parallel part: one task per shard of frames (read, normalize, quantize, write one shard file of
each array), run on Dask across and within sequences; each landed shard leaves a done marker, and a rerun keeps
the marked shards whose files read back whole."""
from __future__ import annotations

import contextlib
import io
import json
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import zarr

from ...adapters.base import FrameData, FrameRef, InputError, SequenceSource
from ...adapters.files import SEQUENCE, confined
from ..storage import location, shards, store
from . import motion
from ..cluster import dask_client, run_tasks
from ..storage.location import Folder
from .normalize import Normalizer, reduction
from .options import IngestOptions


@dataclass
class Pending:
    """A sequence to write: its source, fingerprint, and the results of its shards landed so far (by first frame)."""
    src: SequenceSource
    fingerprint: str
    results: dict[int, dict] = field(default_factory=dict)
    missing: int = 0  # shards still to land


@dataclass
class IngestShardTask:
    """One shard task's arguments: where to write, the source without its frames, this shard's frames."""
    files: dict[str, store.ArrayFiles]
    src: SequenceSource  # its `frames` left out: each task carries only its own refs
    norm: Normalizer
    start: int
    refs: list[FrameRef]
    scale: float
    on_error: str
    thumbs: tuple[str, dict] | None  # where the motion filter's thumbnails go (sources without poses)
    roots: tuple[str, ...] = ()  # the sequence's folders every frame file read must resolve inside (files.confined)


def write_sequences(root: zarr.Group, target: Folder, todo: list[Pending], options: IngestOptions, dataset: str,
                     progress: bool, finish, inputs: list[Path] = ()) -> None:
    """Write the shards each sequence still lacks; `finish(job)` runs for a sequence once its last shard landed
    (at once for one whose shards all survived a kill)."""
    tasks, owners = [], []
    for job in todo:
        # a frame file must lie in its own sequence's folders, not merely in the inputs: a link from one sequence
        # to a sibling's frame is refused too
        roots = job.src.confinement if inputs else ()
        mine = [replace(t, roots=roots) for t in _plan_sequence(root, target, job, options)]
        tasks += mine
        owners += [job] * len(mine)
    for job in todo:
        if not job.missing:
            finish(job)

    def landed(i: int, result: dict) -> None:
        job, start = owners[i], tasks[i].start
        _mark(target, job, start, result)
        job.results[start] = result
        job.missing -= 1
        if not job.missing:
            finish(job)

    if not tasks:
        return
    check_room(target, tasks)
    many = len({id(job) for job in owners}) > 1
    readers = {getattr(getattr(job.src.read, "func", job.src.read), "__module__", None) for job in todo} - {None}
    with dask_client(options.scheduler, options.workers, many=many, preload=[__name__, *sorted(readers)]) as client:
        run_tasks(client, write_ingest_shard, [(t,) for t in tasks], weights=[len(t.refs) for t in tasks],
                  total=sum(len(t.refs) for t in tasks), desc=f"ingest {dataset}", progress=progress,
                  workers=options.workers, done=landed)


SAMPLES = 12  # frames read ahead to size an ingest: a sequence's frames compress alike, so a few suffice


def check_room(target: Folder, tasks: list[IngestShardTask]) -> None:
    """Refuse at once, before any work, an ingest whose files the local disk has no room for (one line naming
    the folder, what it needs and what is free); an object store is not checked."""
    free = location.free_bytes(target)
    if free is None:
        return
    needs = needed_bytes(tasks)
    if needs is not None and needs > free:
        raise location.MachineFault(target.url, f"{location.FULL} (needs about {needs / 1e6:.0f} MB, "
                                                f"{free / 1e6:.1f} MB free); free some space and run the same "
                                                "command again")


def needed_bytes(tasks: list[IngestShardTask]) -> int | None:
    """The bytes the shard files of `tasks` will take: every frame's arrays at the compression each array shows
    on a few frames read and encoded ahead (one a shard, at most SAMPLES, spread evenly over the frames; of a
    source read in order only its first), plus each shard's index. None when no sample frame could be read."""
    raw: dict[str, int] = {}
    packed: dict[str, int] = {}
    for task, ref in _samples(tasks):
        with confined(task.roots, SEQUENCE) if task.roots else contextlib.nullcontext():
            item = (next(iter(task.src.read_iter([ref])), None) if task.src.sequential
                    else _read_or_error(task.src, ref, task.norm.reduce))
        if not isinstance(item, FrameData):
            continue  # a bad frame: the work itself reports it
        for name, arr in stored_frame(item, task.src, task.norm, task.scale).items():
            lay = task.files[name].layout
            item_bytes = np.ascontiguousarray(arr.astype(lay.dtype.newbyteorder("<"), copy=False))
            raw[name] = raw.get(name, 0) + item_bytes.nbytes
            packed[name] = packed.get(name, 0) + 4 * lay.crc + len(
                lay.compressor.encode(item_bytes) if lay.compressor else item_bytes.tobytes())
    if not raw:
        return None
    total = 0.0
    for task in tasks:
        for name, files in task.files.items():
            ratio = packed[name] / raw[name] if raw.get(name) else 1.0
            total += len(task.refs) * files.layout.item_nbytes * ratio + files.layout.index_bytes
    return int(total)


def _samples(tasks: list[IngestShardTask]) -> list[tuple[IngestShardTask, FrameRef]]:
    """needed_bytes' sample frames: evenly spread over the frames of tasks that can read any frame, and the
    first frame of a sequence read in order (reaching a later one would decode all before it)."""
    first = [(t, t.refs[0]) for t in tasks if t.src.sequential and t.start == 0 and t.refs]
    anywhere = [(t, r) for t in tasks if not t.src.sequential for r in t.refs]
    n = min(SAMPLES, math.ceil(len(anywhere) / shards.STORE_SHARD))
    return first[:SAMPLES] + [anywhere[int((k + 0.5) * len(anywhere) / n)] for k in range(n)]


def _plan_sequence(root: zarr.Group, target: Folder, job: Pending, options: IngestOptions) -> list[IngestShardTask]:
    """The shard tasks of a sequence, less the shards a killed run of the same fingerprint left marked done."""
    src = job.src
    norm = normalizer(src, options)
    scale = store.depth_scale(src.environment)
    group, job.results = _resume_or_create(root, target, job, norm, scale, options)
    files = _array_files(group, target, src.name)
    light, thumbs = replace(src, frames=[]), thumbs_dir(target, src)
    tasks = [IngestShardTask(files, light, norm, start, src.frames[start:start + shards.STORE_SHARD], scale,
                       options.on_error, thumbs)
             for start in range(0, len(src.frames), shards.STORE_SHARD) if start not in job.results]
    job.missing = len(tasks)
    return tasks


def normalizer(src: SequenceSource, options: IngestOptions, tables: bool = True) -> Normalizer:
    """How the sequence's frames become stored ones, decoded at the reduced scale the stored size allows where
    the adapter can (`read_reduced`: a 1296x968 JPEG stored at 640x192 is decoded at 648x484)."""
    camera = src.camera
    s = reduction(camera.size, options.size, options.fit, src.read_reduced is not None and not src.sequential)
    return Normalizer(camera.K, camera.size, camera.dist, options.size, options.fit, reduce=s, tables=tables)


def _resume_or_create(root: zarr.Group, target: Folder, job: Pending, norm: Normalizer, scale: float,
                      options: IngestOptions) -> tuple[zarr.Group, dict[int, dict]]:
    """The sequence's group and its shards already done: those marked with this fingerprint whose files are whole,
    in a group of the expected arrays; otherwise a fresh group (its old marks removed first, so a mark is only
    ever found beside shards written under the same fingerprint)."""
    src = job.src
    marks = _read_marks(target, src.name, job.fingerprint)
    if marks and src.name in root:
        group = root[src.name]
        want = {name: (max(len(src.frames), 1),) + shape for name, (shape, _) in _frame_shapes(src, norm).items()}
        if {name: tuple(group[name].shape) for name in store.frame_arrays(group)} == want:
            files = _array_files(group, target, src.name)
            return group, {start: r for start, r in marks.items() if _whole(files, start, len(r["kept"]) + len(r["errors"]))}
    for folder in (f"{src.name}.shards", f"{src.name}.thumbs"):
        target.remove("partial", folder)
    if src.name in root:
        del root[src.name]
    group = store.create_sequence(root, src.name, len(src.frames), options.size, src.has_depth, scale,
                                  src.depth_full_size, src.extra_depth_sizes, src.exact_depth)
    return group, {}


def _mark(target: Folder, job: Pending, start: int, result: dict) -> None:
    """The done marker of a landed shard: its digests and what the shard task returned. Written behind (no
    fsync): a marker is believed only where its shard files read back whole (`_whole`), and a lost one is redone."""
    mark = {"fingerprint": job.fingerprint, "start": start, **result}
    if "mad" in mark:
        mark["mad"] = [float(v) for v in mark["mad"]]
    path = target.path_of("partial", f"{job.src.name}.shards", f"{start:09d}.json")
    location.write_whole(target.fs, path, json.dumps(mark).encode(), sync=False)


_MARK = re.compile(r"^\d{9}\.json$")


def _read_marks(target: Folder, name: str, fingerprint: str) -> dict[int, dict]:
    """The readable done markers of a sequence made under `fingerprint`; any other is unfinished work."""
    marks = {}
    for entry in target.names("partial", f"{name}.shards"):
        if not _MARK.match(entry):
            continue
        try:
            mark = json.loads(target.read("partial", f"{name}.shards", entry))
            start, result = int(mark.pop("start")), mark
            if mark.pop("fingerprint") != fingerprint or start != int(entry[:9]) or start % shards.STORE_SHARD:
                continue
            result = {"digests": dict(mark["digests"]), "kept": [int(k) for k in mark["kept"]],
                      "errors": [str(e) for e in mark["errors"]], "files": _file_entries(mark["files"]),
                      **({"mad": np.array(mark["mad"], np.float64)} if "mad" in mark else {})}
        except (OSError, ValueError, KeyError, TypeError):
            continue
        marks[start] = result
    return marks


def _file_entries(files) -> dict[str, dict]:
    """A marker's record entries of its shard files (a marker from before they were kept has none: redone)."""
    if not isinstance(files, dict):
        raise TypeError("no record entries")
    return {str(k): {"size": int(v["size"]), "sha256": str(v["sha256"])} for k, v in files.items()}


def _whole(files: dict[str, store.ArrayFiles], start: int, count: int) -> bool:
    """Every array's shard file from frame `start` is there and its index (CRC-checked) holds its `count` frames."""
    for arr in files.values():
        try:
            index = arr.reader().index(start // arr.layout.chunks)
        except shards.Damaged:
            return False
        if count != min(arr.layout.chunks, arr.length - start) or (index[:count, 0] == shards.EMPTY).any():
            return False
    return True


def _array_files(group: zarr.Group, target: Folder, name: str) -> dict[str, store.ArrayFiles]:
    """Where the shard tasks write a sequence's arrays: the target's URL and options (a task opens no Zarr)."""
    base = target.url_of("store.zarr", name)
    return {a: store.ArrayFiles(location.join(base, a), shards.layout(group[a]), group[a].shape[0], target.options)
            for a in store.frame_arrays(group)}


def thumbs_dir(target: Folder, src: SequenceSource) -> tuple[str, dict] | None:
    """Where shard tasks leave the motion filter's thumbnails (sources without poses only): URL and options."""
    return (target.url_of("partial", f"{src.name}.thumbs"), target.options) if src.min_flow is not None else None


def write_ingest_shard(task: IngestShardTask) -> dict:
    """Read and normalize one shard of frames and write it. Returns digests and the positions kept; with
    `task.thumbs`, saves the motion filter's thumbnails of the shard there and returns its frame differences."""
    shapes = _frame_shapes(task.src, task.norm)
    with confined(task.roots, SEQUENCE) if task.roots else contextlib.nullcontext():
        return _shard(task, shapes)


def _shard(task: IngestShardTask, shapes: dict) -> dict:
    files, src, norm, start, refs, scale = task.files, task.src, task.norm, task.start, task.refs, task.scale
    on_error, thumbs_at = task.on_error, task.thumbs
    slabs = {name: [] for name in shapes}
    kept, errors = [], []
    frames = src.read_iter(refs) if src.sequential else (_read_or_error(src, r, norm.reduce) for r in refs)
    for k, item in enumerate(frames):
        if isinstance(item, InputError):
            if on_error != "skip":
                raise item
            errors.append(str(item))
            item = None
        if item is None:  # keeps the shard aligned; _complete_sequence compacts skipped frames away
            stored = {name: np.zeros(shape, dtype) for name, (shape, dtype) in shapes.items()}
        else:
            kept.append(start + k)
            stored = stored_frame(item, src, norm, scale)
        for name, arr in stored.items():
            slabs[name].append(arr)
    slabs = {name: np.stack(frames) for name, frames in slabs.items()}
    written: dict = {}
    result = {"digests": store.write_slab(files, start, slabs, written), "kept": kept, "errors": errors,
              "files": written}
    if thumbs_at is not None:
        thumbs, result["mad"] = motion.thumbnails(slabs["rgb"])
        buf = io.BytesIO()
        np.save(buf, thumbs)
        folder = Folder(*thumbs_at)  # read by this run's _complete_sequence only (a rerun redoes the sequence): no fsync
        location.write_whole(folder.fs, folder.path_of(motion.SavedShards.path(Path(), start).name), buf.getvalue(),
                             sync=False)
    return result


def _frame_shapes(src: SequenceSource, norm: Normalizer) -> dict[str, tuple[tuple, type]]:
    """Per stored array of the sequence: the shape and dtype of one frame."""
    W, H = norm.plan.size
    shapes = {"rgb": ((H, W, 3), np.uint8)}
    if src.has_depth:
        shapes["depth"] = ((H, W), np.uint16)
    native = {"depth_full": src.depth_full_size} if src.depth_full_size is not None else {}
    for name, (w, h) in {**native, **src.extra_depth_sizes}.items():
        shapes[name] = ((h, w), np.float32 if name in src.exact_depth else np.uint16)
    return shapes


def stored_frame(item: FrameData, src: SequenceSource, norm: Normalizer, scale: float) -> dict[str, np.ndarray]:
    """One decoded frame as the arrays the store holds: normalized rgb and depth, native ground truths as they are."""
    out = {"rgb": item.rgb_order(norm.rgb(item.image))}
    if src.has_depth:
        depth = None if item.depth is None else norm.depth(item.depth, item.depth_affine)
        out["depth"] = store.quantize(depth, norm.plan.size[::-1], scale)
    native = {"depth_full": (src.depth_full_size, item.depth_full)} if src.depth_full_size is not None else {}
    native.update({name: (size, item.extra_depth.get(name)) for name, size in src.extra_depth_sizes.items()})
    for name, (size, depth) in native.items():
        out[name] = (store.exact(depth, size[::-1]) if name in src.exact_depth else
                     store.quantize(depth, size[::-1], scale))
    return out


def _read_or_error(src: SequenceSource, ref: FrameRef, reduce: int):
    try:
        return src.read(ref) if reduce == 1 else src.read_reduced(ref, reduce)
    except InputError as exc:
        return exc

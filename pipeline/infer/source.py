"""What `infer` reads: a video file, an image folder, or an ingested sequence, as frames at the stored size.

Videos and folders go through their adapters (the registry) and pipeline/ingest/normalize.py exactly as `ingest video`
and `ingest folder` do: the same options, camera, messages, and K exact after crop and resize. An ingested
sequence is read from its store as stored. Frames are taken one triplet step apart by time
(pipeline/ingest/triplets.py's sample_frames) and decoded lazily, a few at a time, so memory does not grow with the length.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator

import numpy as np

from ... import adapters
from ...core.errors import InputError, UsageError, flag
from ..ingest.normalize import Normalizer
from ..ingest.options import SIZE
from ..ingest.triplets import sample_frames

if TYPE_CHECKING:  # zarr (and store, the checked reads) are imported where a store is read: a usage error never waits on them
    import zarr

MIN_FRAMES = 3  # a triplet
DECODE_AHEAD_BYTES = 64 << 20  # native frames a video read holds at once (the adapter decodes a call ahead)


@dataclass
class Source:
    """A sequence to run the network on: every source frame's time, and a reader of frames at the stored size."""

    kind: str  # "video" | "folder" | "sequence"
    path: Path
    name: str
    timestamps: np.ndarray  # (M,) seconds, every frame of the source
    labels: list[str]  # (M,) where each frame came from (file, file#index, store#index)
    K: np.ndarray  # 3x3, stored pixels
    size: tuple[int, int]  # stored W, H
    environment: str
    default_dt: float
    read: Callable[[np.ndarray], Iterator[np.ndarray]]  # frame indices (increasing) -> RGB uint8 (H, W, 3)
    info: dict = field(default_factory=dict)  # what summary.json says about the source

    def sample(self, dt: float) -> np.ndarray:
        """Indices of the frames one triplet step apart; an InputError when fewer than three are left."""
        if not (np.isfinite(dt) and dt > 0):
            raise UsageError(f"--triplet-dt must be a positive number of seconds, got {dt}")
        rows = sample_frames(self.timestamps, dt)
        if len(rows) < MIN_FRAMES:
            span = float(self.timestamps[-1] - self.timestamps[0])
            raise InputError(self.path, f"a triplet step of {dt:g} s leaves {len(rows)} frame(s) of {span:.3f} s "
                                        f"of recording; infer needs at least {MIN_FRAMES} (a shorter --triplet-dt)")
        return rows


def open_source(path: str | Path, sequence: str | None = None, size: tuple[int, int] | None = None,
                fit: str = "crop", options: dict | None = None) -> Source:
    """SOURCE of `infer`: a video file, an image folder, or DATA/<dataset> (with `sequence` when it holds more
    than one). `options` are the camera options of `ingest video|folder` (intrinsics, calib, fov, fps,
    environment); `size` (W, H) and `fit` as ingest's (default 640x192, crop)."""
    path = Path(path).expanduser()
    options = {k: v for k, v in (options or {}).items() if v is not None}
    if (path / "ingest.json").is_file() or (path / "store.zarr").exists():
        refused = [flag(k) for k in options] + (["--size"] if size is not None else [])
        if refused:
            raise UsageError(f"{path}: {', '.join(refused)}: not for an ingested sequence, which has its own camera, "
                             "size and triplet step")
        return _store_source(path, sequence)
    if sequence is not None:
        raise UsageError(f"{path}: --sequence names a sequence of an ingested DATA/<dataset> folder; this is not one")
    if path.is_dir():
        return _recording("folder", path, size or SIZE, fit, options)
    if path.is_file():
        return _recording("video", path, size or SIZE, fit, options)
    raise InputError(path, "no such video file, image folder or ingested dataset")


def _recording(kind: str, path: Path, size: tuple[int, int], fit: str, options: dict) -> Source:
    """A video or image folder through its adapter, as `ingest video|folder` reads it."""
    from ..ingest.options import check_adapter_options  # ingest's check: the same messages

    adapter = adapters.get(kind)
    check_adapter_options(adapter, options)
    found = adapter.discover([path], options)
    if len(found) != 1:
        raise InputError(path, f"holds {len(found)} image folders ({', '.join(s.name for s in found[:4])}"
                               f"{', ...' if len(found) > 4 else ''}); give one of them")
    src = found[0]
    if len(src.frames) < MIN_FRAMES:
        raise InputError(path, f"{len(src.frames)} frame(s); infer needs at least {MIN_FRAMES}")
    norm = Normalizer(src.camera.K, src.camera.size, src.camera.dist, size, fit)
    info = {"adapter": adapter.NAME, "native_size": list(src.camera.size), "native_K": np.asarray(src.camera.K).tolist(),
            "crop": list(norm.plan.crop), "fit": fit, "fps": src.fps,
            "intrinsics_approximate": src.camera.approximate}
    return Source(kind, path, src.name, np.array([r.timestamp for r in src.frames], np.float64),
                  [r.source_rgb for r in src.frames], norm.K, tuple(size), src.environment,
                  adapter.default_triplet_dt(options), lambda rows: _read_recording(src, norm, rows), info)


def _read_recording(src, norm: Normalizer, rows: np.ndarray) -> Iterator[np.ndarray]:
    """Decode and normalize the frames at `rows`. A video is decoded in order, in calls of a few frames each;
    each call also asks for the frame just before the next call's first, so that the adapter parks its decoder
    there and the next call goes on decoding instead of seeking (that frame is dropped here)."""
    refs = [src.frames[int(r)] for r in rows]
    if not src.sequential:
        for ref in refs:
            yield _normalized(norm, src.read(ref))
        return
    W, H = src.camera.size
    per_call = int(np.clip(DECODE_AHEAD_BYTES // (W * H * 3), 1, 32))
    for start in range(0, len(rows), per_call):
        want = list(rows[start:start + per_call])
        extra = start + per_call < len(rows) and rows[start + per_call] - 1 > want[-1]
        asked = [src.frames[int(r)] for r in want] + ([src.frames[int(rows[start + per_call]) - 1]] if extra else [])
        for k, item in enumerate(src.read_iter(asked)):
            if isinstance(item, InputError):
                raise item
            if k < len(want):
                yield _normalized(norm, item)


def _normalized(norm: Normalizer, item) -> np.ndarray:
    return item.rgb_order(norm.rgb(item.image))


def _store_source(path: Path, sequence: str | None) -> Source:
    if not (path / "ingest.json").is_file():
        raise InputError(path, "an unfinished ingest (no ingest.json): rerun the ingest that wrote it")
    from ..storage import checked, store

    root = store.open_store(path)
    names = sorted(root.group_keys())
    if sequence is None:
        if len(names) != 1:
            raise UsageError(f"{path}: holds {len(names)} sequences; pick one with --sequence ({', '.join(names[:6])}"
                             f"{', ...' if len(names) > 6 else ''})")
        sequence = names[0]
    if sequence not in names:
        raise InputError(path, f"no sequence {sequence!r} (it holds {', '.join(names[:6])}{', ...' if len(names) > 6 else ''})")
    group = root[sequence]
    attrs = dict(group.attrs)
    timestamps = np.asarray(checked.read(group, "timestamp", slice(None)), np.float64)
    if len(timestamps) < MIN_FRAMES:
        raise InputError(path, f"sequence {sequence!r} has {len(timestamps)} frame(s); infer needs at least {MIN_FRAMES}")
    info = {"dataset": path.name, "sequence": sequence, "adapter": attrs.get("adapter"), "fps": attrs.get("fps"),
            "fit": attrs.get("fit"), "crop": attrs.get("crop"), "native_size": attrs.get("native_size"),
            "intrinsics_approximate": attrs.get("intrinsics_approximate", False),
            "intrinsics_known": attrs.get("intrinsics_known", True)}
    labels = [f"{path / 'store.zarr' / sequence}#{k}" for k in range(len(timestamps))]
    return Source("sequence", path, sequence, timestamps, labels, np.asarray(attrs["K"], np.float64),
                  tuple(attrs["size"]), attrs.get("environment", "outdoor"), float(attrs["triplet_dt"]),
                  lambda rows: _read_store(group, rows), info)


def _read_store(group: zarr.Group, rows: np.ndarray) -> Iterator[np.ndarray]:
    """Stored frames at `rows`, one shard's worth of reads at a time, every chunk checked (never fill values)."""
    from ..storage import checked, shards

    for start in range(0, len(rows), shards.STORE_SHARD):
        block = checked.read(group, "rgb", np.asarray(rows[start:start + shards.STORE_SHARD]))
        yield from block


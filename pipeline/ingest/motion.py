"""Image motion of triplets, for sources without poses: tells a moving camera from a standing or frozen one.

Measured on the stored frames (any dataset can use it), at low resolution: the median displacement of
corners (cv2.goodFeaturesToTrack) tracked from the centre into each neighbour (pyramidal Lucas-Kanade),
reported in pixels of the stored size. A median ignores the few points on a moving object or a bad track,
so it follows the camera. A triplet moves when both of its flows reach `min_flow`; SfMLearner's rule of
one pixel of mean flow is the same idea.

A frozen recording (a hung camera or encoder) repeats one picture while the timestamps go on: such frames are
near-copies of their predecessor, below any sensor noise, and their timestamps lie about what they show,
so every triplet with one among its three frames is dropped as `duplicate`, whatever its flow. (Frames
between them do not matter: a triplet is its three images and their times.)
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from ..storage.shards import STORE_SHARD as SHARD  # thumbnails come a store shard at a time
from ...core.errors import UsageError

THUMB_WIDTH = 160  # flow is measured at about this width: fast, and a few tenths of a stored pixel precise
# Mean absolute grey difference (levels, stored frames) to the previous frame below which a frame repeats it.
# Generated MPEG-4 clips (tests): a repeated picture decodes to 0.0-0.11 (the encoder refines its first copy), moving
# frames differ by 10-45. A camera standing still under a lossy codec falls in between (0.03-0.15, as the
# codec discards the sensor noise; 1-2 at keyframes) and so mostly counts as repeated too: dropped either way,
# only the reason differs. Uncompressed frames of a standing camera keep their noise (2+ levels): static.
DUPLICATE_MAD = 0.3
MAX_CORNERS = 32  # enough for a stable median; LK's cost grows with them (benchmarks/RESULTS.md, Video ingest)
MIN_TRACKS = 8  # fewer tracked corners than this: motion unknown (NaN), and the triplet is not called static
FLOW_EDGES = np.concatenate([[0.0], np.geomspace(0.05, 500.0, 41)])  # histogram bins, pixels (log-spaced)


def _factor(width: int) -> int:
    return max(1, round(width / THUMB_WIDTH))


def thumbnails(frames: np.ndarray, before: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Grey thumbnails (n, h, w) of stored RGB frames (n, H, W, 3), and each frame's mean absolute grey
    difference (stored pixels) to the frame before it: `before` (RGB) for the first, NaN without it."""
    W = frames.shape[2]
    factor = _factor(W)
    size = (max(1, W // factor), max(1, frames.shape[1] // factor))
    last = None if before is None else cv2.cvtColor(before, cv2.COLOR_RGB2GRAY)
    thumbs, mad = [], np.full(len(frames), np.nan)
    for k, img in enumerate(frames):
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        if last is not None:
            mad[k] = cv2.norm(grey, last, cv2.NORM_L1) / grey.size
        last = grey
        thumbs.append(grey if factor == 1 else cv2.resize(grey, size, interpolation=cv2.INTER_AREA))
    return np.stack(thumbs) if thumbs else np.zeros((0, size[1], size[0]), np.uint8), mad


class StoredShards:
    """Thumbnails and frame differences of a shard, computed from the stored frames (read back)."""

    def __init__(self, rgb):
        self.rgb = rgb

    def load(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        slab = np.asarray(self.rgb[max(0, start - 1):stop])  # one frame early: `start` is compared with it
        return thumbnails(slab[1:], slab[0]) if start > 0 else thumbnails(slab)


class SavedShards:
    """Thumbnails that ingest's shard tasks saved while they had the frames (`thumbnails` of each shard, in
    folder/<start>.npy, and its differences in `mad`); only the difference across each shard's first frame is
    left to compute, from two stored frames. Saves reading back and converting every frame."""

    def __init__(self, rgb, folder, mad: dict[int, np.ndarray]):
        self.rgb, self.folder, self.mad = rgb, folder, mad

    @staticmethod
    def path(folder, start: int):
        return folder / f"{start:09d}.npy"

    def load(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        thumbs = np.load(self.path(self.folder, start), allow_pickle=False)
        mad = self.mad[start].copy()
        if len(thumbs) != stop - start or len(mad) != stop - start:
            raise UsageError(f"{self.path(self.folder, start)}: {len(thumbs)} thumbnails for frames {start}-{stop - 1}")
        if start > 0:
            mad[0] = thumbnails(np.asarray(self.rgb[start:start + 1]), np.asarray(self.rgb[start - 1]))[1][0]
        return thumbs, mad


class _Frames:
    """Thumbnails of the frames a run of triplets needs, loaded a shard at a time and forgotten once passed."""

    def __init__(self, shards, n: int, first: int):
        self.shards, self.n = shards, n
        self.thumbs: dict[int, np.ndarray] = {}
        self.mad: dict[int, float] = {}  # frame -> mean abs grey difference to frame - 1
        start = max(0, first - 1)  # one frame early: `first` is then compared with its predecessor
        self.loaded = start - start % SHARD

    def upto(self, last: int) -> None:
        """Make frames up to `last` available."""
        while self.loaded <= min(last, self.n - 1):
            start = self.loaded
            stop = min(self.n, start + SHARD)
            thumbs, mad = self.shards.load(start, stop)
            for k in range(start, stop):
                self.thumbs[k] = thumbs[k - start]
                if np.isfinite(mad[k - start]):
                    self.mad[k] = float(mad[k - start])
            self.loaded = stop

    def forget_before(self, first: int) -> None:
        for k in [k for k in self.thumbs if k < first]:
            del self.thumbs[k]


def _flow(centre: np.ndarray, other: np.ndarray, points: np.ndarray) -> float:
    """Median displacement (thumbnail pixels) of `points` tracked from `centre` into `other`."""
    if points is None or len(points) < MIN_TRACKS:
        return float("nan")
    moved, status, _ = cv2.calcOpticalFlowPyrLK(centre, other, points, None, winSize=(9, 9), maxLevel=3,
                                                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.02))
    ok = status.ravel() == 1
    if ok.sum() < MIN_TRACKS:
        return float("nan")
    return float(np.median(np.linalg.norm((moved - points).reshape(-1, 2)[ok], axis=1)))


def _measure(shards, n: int, scale: float, triplets: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[int, float]]:
    """Flows to prev and next (stored pixels) of each triplet, and the frame differences it read."""
    flows = np.full((len(triplets), 2), np.nan)
    if len(triplets) == 0:
        return flows[:, 0], flows[:, 1], {}
    frames = _Frames(shards, n, int(triplets[0, 0]))
    for j, (p, c, nx) in enumerate(triplets):
        frames.forget_before(int(p))
        frames.upto(int(nx))
        centre = frames.thumbs[c]
        points = cv2.goodFeaturesToTrack(centre, maxCorners=MAX_CORNERS, qualityLevel=0.01, minDistance=4, blockSize=5)
        flows[j] = _flow(centre, frames.thumbs[p], points), _flow(centre, frames.thumbs[nx], points)
    return flows[:, 0] * scale, flows[:, 1] * scale, frames.mad


def measure(rgb, triplets: np.ndarray, workers: int = 2,
            shards: StoredShards | SavedShards | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """flow_prev, flow_next (M,) in stored pixels (NaN: too little texture to tell), and duplicate (N,) bool.

    `rgb` is the stored (N, H, W, 3) array (zarr or numpy). Thumbnails come from `shards` (default: read back
    from `rgb` shard by shard), in `workers` threads over contiguous runs of triplets (OpenCV and the
    decompressor release the GIL).
    """
    n, W = rgb.shape[0], rgb.shape[2]
    shards = shards or StoredShards(rgb)
    scale = W / max(1, W // _factor(W))  # stored pixels per thumbnail pixel
    triplets = np.asarray(triplets, dtype=np.int64).reshape(-1, 3)
    parts = [p for p in np.array_split(np.arange(len(triplets)), max(1, workers)) if len(p)] or [np.arange(0)]
    with ThreadPoolExecutor(max_workers=len(parts)) as pool:
        results = list(pool.map(lambda idx: _measure(shards, n, scale, triplets[idx]), parts))
    flow_prev = np.concatenate([r[0] for r in results])
    flow_next = np.concatenate([r[1] for r in results])
    mad = {k: v for r in results for k, v in r[2].items()}
    duplicate = np.zeros(n, dtype=bool)
    for k, v in mad.items():
        duplicate[k] = v < DUPLICATE_MAD
    return flow_prev, flow_next, duplicate


def filter_triplets(rgb, triplets: np.ndarray, min_flow: float, workers: int = 2,
                    shards: StoredShards | SavedShards | None = None) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, int], dict]:
    """Drop triplets touching a frozen frame, then those moving less than `min_flow` to either neighbour.

    Returns the kept triplets, their extra triplets.parquet columns (flow_prev, flow_next, stored pixels),
    the dropped counts {"duplicate", "static"} and sequence attributes (the threshold and a histogram of
    every candidate's smaller flow, for `inspect`).
    """
    if min_flow < 0:
        raise UsageError(f"--min-flow must be at least 0 pixels, got {min_flow}")
    triplets = np.asarray(triplets, dtype=np.int64).reshape(-1, 3)
    flow_prev, flow_next, duplicate = measure(rgb, triplets, workers, shards)
    dup = duplicate[triplets].any(axis=1)
    smaller = np.fmin(flow_prev, flow_next)
    # fmin: a side whose motion is unknown (NaN) does not count; both unknown compares False, so not static.
    static = ~dup & (smaller < min_flow)
    keep = ~dup & ~static
    counts, _ = np.histogram(np.clip(smaller[~dup & np.isfinite(smaller)], 0, FLOW_EDGES[-1]), FLOW_EDGES)
    attrs = {"min_flow": float(min_flow), "duplicate_frames": int(duplicate.sum()),
             "flow_histogram": {"edges": FLOW_EDGES.round(4).tolist(), "counts": counts.tolist()}}
    columns = {"flow_prev": flow_prev[keep], "flow_next": flow_next[keep]}
    return triplets[keep], columns, {"duplicate": int(dup.sum()), "static": int(static.sum())}, attrs

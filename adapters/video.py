"""Video files a user brings (phone, robot, dash cam): one sequence per file, decoded by OpenCV (FFmpeg).

Listing is one pass over the container in OpenCV's raw-stream mode (CAP_PROP_FORMAT = -1), where grab()
reads packets without decoding them; CAP_PROP_POS_MSEC is each packet's presentation time. Packets come in
decode order, so the times are sorted; frame k is the k-th in presentation order, as CAP_PROP_POS_FRAMES
counts. The pass costs almost nothing next to decoding (benchmarks/RESULTS.md, Video ingest).

Decoding is streamed a shard (32 frames) at a time; the whole file is never in memory. A shard task takes
the capture the previous shard's task parked where it stopped (waiting for it if that task runs in this
process), decodes its shard ahead and parks the capture again, so one file is decoded once, in order, while
normalizing and writing run in parallel. Otherwise it seeks with CAP_PROP_POS_FRAMES: OpenCV goes back 16
frames and FFmpeg to the keyframe before that, then decodes forward, so a seek costs about 16 frames plus
half a GOP of extra decoding (benchmarks/RESULTS.md, Video ingest). Every decoded frame's time is checked against
the listing, which makes a wrong seek visible: one that lands past its frame is redone by decoding from the
start (correct, and slow, but only for files whose index misleads the seek), and a listed frame the decoder
never produces is an InputError for that frame (`--on-error skip` skips it).

The camera comes from --intrinsics, --calib or --fov (adapters.recording.user_camera). There are no poses, so
static and frozen stretches are found from the images (pipeline/ingest/motion.py, --min-flow).
"""
from __future__ import annotations

import os
import struct
import threading
import time
from functools import partial
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .base import FrameData, FrameRef, InputError, SequenceSource
from .files import confine
from .images import MAX_PIXELS
from .recording import DEFAULT_MIN_FLOW, default_triplet_dt, environment_of, min_flow_of, natural_key, recording_options, safe_name, sequence_names, user_camera  # noqa: F401

NAME = "video"
VERSION = "1"
ENVIRONMENT = "outdoor"
DEFAULT_TRIPLET_DT = 0.1  # outdoor; indoor takes 1/3 s (default_triplet_dt)
READS = "video files (.mp4 .mov .mkv .avi .webm ...), or folders of them; one sequence per file"
LICENCE = "the recording's own: whoever made the video holds it"  # shown on the QA page (inspect --html)
CITATION = "none: the user's own recording"
DEPTH_COST = "none"
OPTIONS = recording_options()
EXTENSIONS = {".mp4", ".m4v", ".mov", ".mkv", ".avi", ".webm", ".mpg", ".mpeg", ".ts", ".mts", ".m2ts", ".wmv",
              ".flv", ".3gp", ".ogv"}
TIME_TOLERANCE = 1e-4  # seconds: listed and decoded times come from the same container timestamps
AHEAD_BYTES = 256 << 20  # a shard of decoded frames up to this size is decoded ahead (1080p: 200 MB)
TRIPLET_FRAMES = 3  # a recording is for triplets (t - k, t, t + k): fewer frames make none
ISO_BMFF = {".mp4", ".m4v", ".mov", ".3gp"}  # boxes at the top level, the index in a `moov` box
# FFmpeg writes its own complaints ("moov atom not found") straight to stderr; our errors say it in one line.
# OpenCV reads this when its FFmpeg backend starts, so it is set before the first capture opens; a user may
# set it to debug.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET


def _open(path: str, raw: bool = False) -> cv2.VideoCapture:
    params = [cv2.CAP_PROP_FORMAT, -1] if raw else []
    return cv2.VideoCapture(confine(path), cv2.CAP_FFMPEG, params)


def _seconds(cap: cv2.VideoCapture) -> float:
    return cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0


def why_unreadable(path: Path) -> str:
    """What keeps FFmpeg from opening `path`, as far as the file shows it."""
    try:
        size = path.stat().st_size
    except OSError as exc:
        return f"cannot read: {exc.strerror}"
    if size == 0:
        return "file is empty (0 bytes)"
    if path.suffix.lower() in ISO_BMFF:
        boxes, cut = top_level_boxes(path)
        if boxes[:1] == ["ftyp"] and cut:
            return f"file is truncated (its {cut} box runs past the end)"
        if boxes[:1] == ["ftyp"] and "moov" not in boxes:
            return "no moov atom (the index FFmpeg needs): the recording was cut off before it was finished"
    return "cannot open as a video (not a video, truncated, or a codec FFmpeg lacks)"


def top_level_boxes(path: Path, limit: int = 64) -> tuple[list[str], str | None]:
    """Types of the first top-level boxes of an MP4/MOV file (each box: 32-bit size, 4-letter type), and the
    type of a box that runs past the end of the file, if one does."""
    types = []
    with open(confine(path), "rb") as f:
        size, pos = os.fstat(f.fileno()).st_size, 0
        while pos + 8 <= size and len(types) < limit:
            f.seek(pos)
            head = f.read(16)
            n, kind = struct.unpack(">I4s", head[:8])
            if n == 1 and len(head) == 16:
                n = struct.unpack(">Q", head[8:])[0]  # a 64-bit size follows
            elif n == 0:
                n = size - pos  # the last box runs to the end of the file
            if n < 8:
                break
            types.append(kind.decode("latin-1"))
            if pos + n > size:
                return types, types[-1]
            pos += n
    return types, None


def probe(path: Path) -> tuple[list[float], tuple[int, int], float]:
    """Presentation times (s) of every frame, the decoded frame size (W, H) and the container's frame rate."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)  # our own error says it in one line
    try:
        cap = _open(str(path), raw=True) if path.stat().st_size else None
        if cap is None or not cap.isOpened():
            raise InputError(path, why_unreadable(path))
    finally:
        cv2.utils.logging.setLogLevel(level)
    try:
        W, H = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if W * H > MAX_PIXELS:
            raise InputError(path, f"frames of {W}x{H} are larger than allowed")
        fps = cap.get(cv2.CAP_PROP_FPS)
        stamps = []
        while cap.grab():
            stamps.append(_seconds(cap))
    finally:
        cap.release()
    if not stamps:
        raise InputError(path, "no video frames in it")
    stamps.sort()
    gaps = np.diff(stamps)
    if np.any(gaps <= 0):
        k = int(np.argmax(gaps <= 0)) + 1
        raise InputError(path, f"frames {k - 1} and {k} have the same time ({stamps[k]:.6f} s)")
    size = _first_frame_size(path)
    if not (fps > 0 and np.isfinite(fps)):
        fps = 1.0 / float(np.median(gaps)) if len(gaps) else 0.0
    return stamps, size, float(fps)


def _first_frame_size(path: Path) -> tuple[int, int]:
    """Size of a decoded frame, which K must describe: OpenCV turns frames a container marks as rotated
    (phone videos shot upright), so the header's size can be the other way round."""
    cap = _open(str(path))
    try:
        ok, bgr = cap.read()
    finally:
        cap.release()
    if not ok or bgr is None:
        raise InputError(path, "cannot decode its first frame")
    return bgr.shape[1], bgr.shape[0]


class _Parked:
    """Captures left open where a shard ended, so the task for the next shard of that file goes on decoding
    instead of seeking (a seek re-decodes ~16 frames plus part of a GOP: half a shard more work).

    A task whose first frame is where a running task (in this process) will stop waits for that capture;
    one in another Dask process cannot be waited for, and seeks. At most LIMIT parked captures, each for at
    most MAX_AGE seconds.
    """

    LIMIT, MAX_AGE, MAX_WAIT = 2, 30.0, 60.0

    def __init__(self):
        self.cond = threading.Condition()
        self.parked: dict[tuple[str, int], tuple[cv2.VideoCapture, float]] = {}
        self.running: set[tuple[str, int]] = set()  # (path, frame index its capture will stop at)

    def take(self, path: str, index: int) -> cv2.VideoCapture | None:
        deadline = time.monotonic() + self.MAX_WAIT
        with self.cond:
            while (path, index) not in self.parked and (path, index) in self.running:
                if not self.cond.wait(max(0.0, deadline - time.monotonic())):
                    break
            cap = self.parked.pop((path, index), (None, 0.0))[0]
            return cap

    def start(self, path: str, end: int) -> None:
        with self.cond:
            self.running.add((path, end))

    def stop(self, path: str, end: int, cap: cv2.VideoCapture | None) -> None:
        """The task ended; `cap` (positioned before frame `end`) is parked, or None when it is not reusable."""
        with self.cond:
            self.running.discard((path, end))
            now = time.monotonic()
            if cap is not None:
                self.parked[(path, end)] = (cap, now)
            stale = [k for k, (_, t) in self.parked.items() if now - t > self.MAX_AGE]
            stale += [k for k in list(self.parked)[:-self.LIMIT] if k not in stale]
            for k in stale:
                self.parked.pop(k)[0].release()
            self.cond.notify_all()


PARKED = _Parked()


def _seek(path: str, index: int, t0: float) -> tuple[cv2.VideoCapture, bool]:
    """A capture whose next grab is frame `index` (time t0) or an earlier frame; and whether it has grabbed
    frame `index` already (a verified seek)."""
    cap = _open(path)
    if index == 0:
        return cap, False
    cap.set(cv2.CAP_PROP_POS_FRAMES, index)
    if cap.grab() and _seconds(cap) <= t0 + TIME_TOLERANCE:  # on it, or short of it: decoding on reaches it
        return cap, True
    cap.release()  # past it: the index misled the seek, decode from the start instead
    return _open(path), False


def _grabbed(cap: cv2.VideoCapture, holds_one: bool) -> Iterator[float]:
    """Times of the frames grabbed one by one (the one already grabbed first, if any)."""
    if holds_one:
        yield _seconds(cap)
    while cap.grab():
        yield _seconds(cap)


def _decode(cap: cv2.VideoCapture, holds_one: bool, pending: list[FrameRef], size: tuple[int, int],
            status: dict) -> Iterator[FrameData | InputError]:
    """One item per ref of `pending`, matched to the decoded frames by time. Sets status["reusable"] when the
    capture stops right after the last ref's frame (so the next shard can go on from there)."""
    for t in _grabbed(cap, holds_one):
        while pending and t > pending[0].timestamp + TIME_TOLERANCE:  # the decoder skipped a listed frame
            yield InputError(pending.pop(0).source_rgb, "the decoder produced no picture for this frame")
        if not pending:
            return
        if t < pending[0].timestamp - TIME_TOLERANCE:  # before this shard
            continue
        ref = pending.pop(0)
        status["reusable"] = not pending
        ok, bgr = cap.retrieve()
        if not ok or bgr is None:
            yield InputError(ref.source_rgb, "cannot decode this frame")
        elif bgr.shape[1::-1] != size:
            yield InputError(ref.source_rgb, f"frame of {bgr.shape[1]}x{bgr.shape[0]}, the video's are "
                                             f"{size[0]}x{size[1]}")
        else:
            yield FrameData(bgr, bgr=True)
        if not pending:
            return
    for ref in pending:  # the file ended early
        yield InputError(ref.source_rgb, "the video ends before this frame")


def read_frames(path: str, size: tuple[int, int], refs: list[FrameRef]) -> Iterator[FrameData | InputError]:
    """The frames of `refs` (consecutive, in order): FrameData, or an InputError for one that cannot be had.

    A shard that fits in AHEAD_BYTES is decoded whole before its first frame is handed on, so the capture is
    parked for the next shard's task while this one normalizes and writes; a larger one is streamed.
    """
    if not refs:
        return
    first, end = refs[0], refs[-1].key + 1
    cap = PARKED.take(path, first.key)
    holds_one = False
    if cap is None:
        cap, holds_one = _seek(path, first.key, first.timestamp)
    PARKED.start(path, end)
    status = {"reusable": False}
    items = _decode(cap, holds_one, list(refs), size, status)
    done = False
    try:
        if len(refs) * size[0] * size[1] * 3 <= AHEAD_BYTES:
            ahead = list(items)
            done = True
            _hand_on(path, end, cap, status["reusable"])
            yield from ahead
        else:
            yield from items
    finally:
        if not done:
            _hand_on(path, end, cap, status["reusable"])


def _hand_on(path: str, end: int, cap: cv2.VideoCapture, reusable: bool) -> None:
    if not reusable:
        cap.release()
    PARKED.stop(path, end, cap if reusable else None)


def read_frame(path: str, size: tuple[int, int], ref: FrameRef) -> FrameData:
    item = next(read_frames(path, size, [ref]))
    if isinstance(item, InputError):
        raise item
    return item


def load_video(path: Path, name: str, options: dict) -> SequenceSource:
    stamps, size, fps = probe(path)
    if len(stamps) < TRIPLET_FRAMES:
        raise InputError(path, f"{len(stamps)} video frame{'s' * (len(stamps) != 1)} in it: too few for a triplet "
                               f"({TRIPLET_FRAMES})")
    camera = user_camera(size, options, path)
    frames = [FrameRef(t, f"{path}#{k}", key=k) for k, t in enumerate(stamps)]
    return SequenceSource(name=name, source=str(path), camera=camera, environment=environment_of(options), fps=fps,
                          frames=frames, read=partial(read_frame, str(path), size), sequential=True,
                          read_iter=partial(read_frames, str(path), size), min_flow=min_flow_of(options))


def find_videos(paths: list[Path]) -> list[Path]:
    """Each path is a video file, or a folder whose video files (by extension) are taken in natural order."""
    found = []
    for path in paths:
        path = Path(path).expanduser()
        if path.is_file():
            found.append(path)
        elif path.is_dir():
            videos = sorted((p for p in path.iterdir() if p.is_file() and p.suffix.lower() in EXTENSIONS),
                            key=lambda p: natural_key(p.name))
            if not videos:
                raise InputError(path, f"no video files here ({' '.join(sorted(EXTENSIONS))})")
            found.extend(videos)
        else:
            raise InputError(path, "no such file")
    return found


def discover(paths: list[Path], options: dict) -> list[SequenceSource]:
    videos = find_videos(paths)
    # File stems; files sharing a stem keep their extension too.
    names = sequence_names(videos, lambda p: safe_name(p.stem, "video"),
                           lambda p, stem: f"{stem}_{p.suffix.lstrip('.').lower()}")
    return [load_video(p, n, options) for p, n in zip(videos, names)]

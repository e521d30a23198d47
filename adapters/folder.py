"""A folder of images a user brings (drone, robot, exported video frames): one sequence per folder.

Images (.png .jpg .jpeg .bmp .tif .tiff .webp .ppm) are ordered by name, naturally (frame_2 before frame_10).
Timestamps:
- `--fps F`: frame k (in name order) is at k / F seconds, whatever the names say;
- else, when every name (without its extension) is a plain number that reads as a unix time in one unit,
  it is that time: seconds (1e8 to 4.2e9, i.e. 1973 to 2103), milliseconds (1e11 to 4.2e12), microseconds
  (1e14 to 4.2e15) or nanoseconds (1e17 to 4.2e18). `1700000000123.png` is ms, `1305031102.175304.png` s.
  Frames are then ordered by time, and two images at one time are an error;
- else (`frame_0001.png`, `0000000042.png`) there is no time to be had: an error asks for --fps.
Every image must have the first one's size: the first one that differs is named in the error (sizes are read
from the file headers before any decoding, so a mixed folder fails before the ingest starts).

The camera comes from --intrinsics, --calib or --fov (adapters.recording.user_camera); static and frozen
stretches are found from the images (pipeline/ingest/motion.py, --min-flow), as there are no poses.
"""
from __future__ import annotations

import re
from functools import partial
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from .base import FrameData, FrameRef, InputError, Option, SequenceSource
from .files import confine, input_folders
from .images import MAX_PIXELS, read_image
from .recording import DEFAULT_MIN_FLOW, default_triplet_dt, environment_of, min_flow_of, natural_key, recording_options, safe_name, sequence_names, user_camera  # noqa: F401
from ..core.errors import UsageError

NAME = "folder"
VERSION = "1"
ENVIRONMENT = "outdoor"
DEFAULT_TRIPLET_DT = 0.1  # outdoor; indoor takes 1/3 s (default_triplet_dt)
READS = "folders of images (.png .jpg .tif ...), sorted by name; times from the names or --fps"
LICENCE = "the images' own: whoever made them holds it"  # shown on the QA page (inspect --html)
CITATION = "none: the user's own images"
DEPTH_COST = "none"
OPTIONS = recording_options(
    Option("fps", "frame rate: frame k is at k / fps seconds (needed when names are not times)", float),
)
EXTENSIONS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm"}
NUMBER = re.compile(r"^\d+(\.\d+)?$")
# Unit (seconds per count) -> the counts that are unix times between 1973 and 2103 in that unit.
TIME_UNITS = ((1.0, 1e8, 4.2e9), (1e-3, 1e11, 4.2e12), (1e-6, 1e14, 4.2e15), (1e-9, 1e17, 4.2e18))
TRIPLET_FRAMES = 3  # a recording is for triplets (t - k, t, t + k): fewer frames make none
EXIF_ORIENTATION = 274  # values 5 to 8 turn the picture by 90 degrees, and OpenCV's decoder applies them


def name_times(stems: list[str]) -> np.ndarray | None:
    """Unix seconds from names that are all times in one unit (see the module notes), else None."""
    if not stems or not all(NUMBER.match(s) for s in stems):
        return None
    values = [float(s) for s in stems]
    for unit, lo, hi in TIME_UNITS:
        if all(lo <= v < hi for v in values):
            return np.array(values) * unit
    return None


def image_size(path: Path) -> tuple[int, int]:
    """(W, H) as decoded, from the header only."""
    try:
        with Image.open(confine(path)) as img:
            W, H = img.size
            turned = img.getexif().get(EXIF_ORIENTATION, 1) in (5, 6, 7, 8)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise InputError(path, f"cannot read as an image: {exc}") from None
    if W * H > MAX_PIXELS:
        raise InputError(path, f"image of {W}x{H} is larger than allowed")
    return (H, W) if turned else (W, H)


def list_images(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in EXTENSIONS),
                  key=lambda p: natural_key(p.name))


def timestamps(folder: Path, images: list[Path], fps: float | None) -> tuple[list[Path], np.ndarray, float]:
    """The images in time order, their times (s) and the frame rate."""
    if fps is not None:
        fps = float(fps)
        if not (np.isfinite(fps) and fps > 0):
            raise UsageError(f"--fps must be a positive frame rate, got {fps}")
        return images, np.arange(len(images)) / fps, fps
    times = name_times([p.stem for p in images])
    if times is None:
        raise InputError(folder, f"image names such as {images[0].name!r} are not times (unix s, ms, us or ns), "
                                 "so the frame times are unknown: pass --fps")
    order = np.argsort(times, kind="stable")
    images, times = [images[i] for i in order], times[order]
    same = np.flatnonzero(np.diff(times) <= 0)
    if len(same):
        raise InputError(images[same[0] + 1], f"has the same time as {images[same[0]].name}")
    rate = 1.0 / float(np.median(np.diff(times))) if len(times) > 1 else 0.0
    return images, times, rate


def read_frame(size: tuple[int, int], ref: FrameRef) -> FrameData:
    bgr = read_image(ref.source_rgb, cv2.IMREAD_COLOR)
    if bgr.shape[1::-1] != size:
        raise InputError(ref.source_rgb, f"image of {bgr.shape[1]}x{bgr.shape[0]}, the folder's are {size[0]}x{size[1]}")
    return FrameData(bgr, bgr=True)


def load_folder(folder: Path, name: str, images: list[Path], options: dict) -> SequenceSource:
    if len(images) < TRIPLET_FRAMES:
        raise InputError(folder, f"holds {len(images)} image{'s' * (len(images) != 1)}: too few frames for a "
                                 f"triplet ({TRIPLET_FRAMES})")
    images, times, fps = timestamps(folder, images, options.get("fps"))
    sizes, unreadable = {}, []
    for path in images:
        try:
            sizes[path] = image_size(path)
        except InputError as exc:  # left to the frame's read, where --on-error decides, as for every adapter
            unreadable.append(exc)
    if not sizes:
        raise unreadable[0]
    first, size = next(iter(sizes.items()))
    for path, other in sizes.items():
        if other != size:
            raise InputError(path, f"image of {other[0]}x{other[1]}, but {first.name} is {size[0]}x{size[1]}: "
                                   "a sequence has one camera, so one size")
    camera = user_camera(size, options, folder)
    frames = [FrameRef(float(t), str(p)) for t, p in zip(times, images)]
    return SequenceSource(name=name, source=str(folder), camera=camera, environment=environment_of(options), fps=fps,
                          frames=frames, read=partial(read_frame, size), min_flow=min_flow_of(options))


def find_folders(paths: list[Path]) -> list[tuple[Path, list[Path]]]:
    """Each path is a folder of images, or a folder of such folders (each one sequence)."""
    found = []
    for path in input_folders(paths):
        images = list_images(path)
        if images:
            found.append((path, images))
            continue
        subs = [(p, list_images(p)) for p in sorted(path.iterdir(), key=lambda p: natural_key(p.name)) if p.is_dir()]
        subs = [(p, imgs) for p, imgs in subs if imgs]
        if not subs:
            raise InputError(path, f"no images here or in its subfolders ({' '.join(sorted(EXTENSIONS))})")
        found.extend(subs)
    return found


def discover(paths: list[Path], options: dict) -> list[SequenceSource]:
    found = find_folders(paths)
    # Folder names; folders sharing a name take their parent's too.
    names = sequence_names([f for f, _ in found], lambda p: safe_name(p.name, "frames"),
                           lambda p, name: safe_name(f"{p.parent.name}_{name}", "frames"))
    return [load_folder(folder, name, images, options) for (folder, images), name in zip(found, names)]

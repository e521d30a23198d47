"""The one interface every adapter implements, and the checked readers they share.

An adapter turns a dataset folder, exactly as downloaded, into `SequenceSource`s: a camera, a list of
`FrameRef`s (timestamp, source file, optional camera-to-world pose) and a `read(ref)` that decodes one frame
at native resolution. Everything after that (undistortion, crop/resize, K transform, triplets, the store) is
done once, in `pipeline/`, the same way for every dataset.

Conventions (also in docs/FORMAT.md): camera frame x right, y down, z forward; poses camera-to-world in
metres; K in pixels with pixel centres at integer coordinates; depth is z-depth in metres, 0 = unknown.
"""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Protocol

import cv2
import numpy as np

from pipeline.errors import InputError  # noqa: F401  (re-exported: adapters raise it)

# Decoded frames larger than this are refused before allocation (untrusted headers).
MAX_PIXELS = 64_000_000
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"


@dataclass(frozen=True)
class Camera:
    """Native pinhole camera of a sequence: K (3x3) for an image of `size` = (W, H)."""

    K: np.ndarray
    size: tuple[int, int]
    dist: np.ndarray | None = None  # OpenCV order k1 k2 p1 p2 [k3]; None = already rectified
    approximate: bool = False  # True when K is a guess (e.g. from a field of view)
    known: bool = True  # False for datasets without intrinsics (Make3D); K is then a placeholder


@dataclass(frozen=True)
class FrameRef:
    """One frame as listed by the dataset, before decoding."""

    timestamp: float  # seconds
    source_rgb: str  # path of the colour file (or `file#index` inside a container)
    pose: np.ndarray | None = None  # 4x4 camera-to-world, metres; NaN-filled when unknown
    key: object = None  # adapter-private handle used by `read`


@dataclass
class FrameData:
    """A decoded frame at native resolution."""

    rgb: np.ndarray  # uint8 (H, W, 3), RGB; BGR where `bgr` is set
    depth: np.ndarray | None = None  # float32 (H, W), metres, 0 = unknown, registered to rgb
    depth_full: np.ndarray | None = None  # float32 native ground truth kept unresized (e.g. KITTI velodyne)
    extra_depth: dict[str, np.ndarray] = field(default_factory=dict)  # further native ground truths, by array name
    # A decoder's own channel order, left for ingest to swap after resizing: a 1080p frame has 17x the pixels.
    bgr: bool = False

    def as_rgb(self) -> np.ndarray:
        return cv2.cvtColor(self.rgb, cv2.COLOR_BGR2RGB) if self.bgr else self.rgb


@dataclass
class SequenceSource:
    """Everything pipeline/ needs to ingest one sequence."""

    name: str
    source: str  # folder or file it was read from
    camera: Camera
    environment: str  # "indoor" | "outdoor"
    fps: float  # native frame rate
    frames: list[FrameRef]
    read: Callable[[FrameRef], FrameData]  # thread-safe, one frame
    has_depth: bool = False
    has_pose: bool = False
    splits: dict[int, str] = field(default_factory=dict)  # frame position -> split, where a standard list says
    default_split: str | None = None  # split of every frame no list names (None: the user's --split)
    depth_full_size: tuple[int, int] | None = None  # (W, H) when frames carry native `depth_full`
    extra_depth_sizes: dict[str, tuple[int, int]] = field(default_factory=dict)  # name -> (W, H), as depth_full_size
    sequential: bool = False  # True: frames must be read in order through `read_iter` (video)
    stills: bool = False  # True: unrelated still images (Make3D, NYU labeled); no triplets are formed
    read_iter: Callable[[list[FrameRef]], Iterator[FrameData]] | None = None
    extra_attrs: dict = field(default_factory=dict)
    min_flow: float | None = None  # set: drop triplets whose image motion (stored pixels) is less (pipeline/motion.py)


@dataclass(frozen=True)
class Option:
    """An adapter-specific CLI option: its name (as in `--name`) and its help line."""

    name: str
    help: str


class Adapter(Protocol):
    """What every module in adapters/ exposes (as module-level names)."""

    NAME: str
    VERSION: str
    ENVIRONMENT: str  # default environment of the dataset
    DEFAULT_TRIPLET_DT: float  # seconds
    READS: str  # one line: what files it reads
    OPTIONS: tuple[Option, ...]  # extra options it accepts (beyond the common ones)

    def discover(self, paths: list[Path], options: dict) -> list[SequenceSource]: ...


# --- checked readers shared by adapters -------------------------------------------------------------


def input_folders(paths: list[Path]) -> Iterator[Path]:
    """The input paths, expanded, each of which must be a folder: an InputError names the first that is not."""
    for path in paths:
        path = Path(path).expanduser()
        if not path.is_dir():
            raise InputError(path, "no such folder")
        yield path


def find_folders(paths: list[Path], holds: Callable[[Path], bool], none_here: str) -> list[Path]:
    """Each path is a folder that `holds` says is one of the dataset's, or a folder of them (sorted by name);
    `none_here` is the error for a folder that is neither."""
    found = []
    for path in paths:
        path = Path(path).expanduser()
        if holds(path):
            found.append(path)
        elif path.is_dir():
            subs = sorted(p for p in path.iterdir() if holds(p))
            if not subs:
                raise InputError(path, none_here)
            found.extend(subs)
        else:
            raise InputError(path, "no such folder")
    return found


def read_image(path: str | os.PathLike, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Decode an image file with OpenCV, turning every failure into an InputError naming the file."""
    path = str(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise InputError(path, "file is missing") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    if data.size == 0:
        raise InputError(path, "file is empty")
    # Caught here, not by the decoder: libpng would print its own complaint to stderr before failing.
    if data[:8].tobytes() == PNG_MAGIC and data[-12:].tobytes() != PNG_END:
        raise InputError(path, "truncated PNG (no IEND chunk at the end)")
    img = cv2.imdecode(data, flags)
    if img is None:
        raise InputError(path, "cannot decode image (truncated or not an image)")
    if img.shape[0] * img.shape[1] > MAX_PIXELS:
        raise InputError(path, f"image of {img.shape[1]}x{img.shape[0]} is larger than allowed")
    return img


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """An 8-bit colour image as RGB uint8 (H, W, 3)."""
    img = read_image(path, cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_uint16(path: str | os.PathLike, size: tuple[int, int] | None = None) -> np.ndarray:
    """A single-channel 16-bit image (depth PNGs); refuses 8-bit or colour files and wrong sizes."""
    img = read_image(path, cv2.IMREAD_UNCHANGED)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise InputError(path, f"expected a 16-bit single-channel image, got {img.dtype} with shape {img.shape}")
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise InputError(path, f"size {img.shape[1]}x{img.shape[0]} differs from the expected {size[0]}x{size[1]}")
    return img


def read_number_rows(path: str | os.PathLike, width: int | tuple[int, ...]) -> list[tuple[int, list[str]]]:
    """Rows of whitespace-separated fields, skipping blank and `#` lines; each row must have `width` fields.

    Returns (line number, fields). Handles CRLF and tabs, as real dataset files have them.
    """
    widths = (width,) if isinstance(width, int) else width
    try:
        text = Path(path).read_text(encoding="utf-8", errors="strict")
    except FileNotFoundError:
        raise InputError(path, "file is missing") from None
    except UnicodeDecodeError:
        raise InputError(path, "not a text file") from None
    rows = []
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) not in widths:
            want = " or ".join(str(w) for w in widths)
            raise InputError(path, f"expected {want} fields, found {len(fields)}", line=n)
        rows.append((n, fields))
    return rows


def parse_float(path: str | os.PathLike, line: int, text: str) -> float:
    """float(text), or an InputError naming the file and line."""
    try:
        value = float(text)
    except ValueError:
        raise InputError(path, f"not a number: {text!r}", line=line) from None
    if not np.isfinite(value):
        raise InputError(path, f"not a finite number: {text!r}", line=line)
    return value


def check_increasing(path: str | os.PathLike, lines: list[int], stamps: list[float]) -> None:
    """Timestamps must be strictly increasing; the error names the first offending line."""
    for i in range(1, len(stamps)):
        if stamps[i] <= stamps[i - 1]:
            raise InputError(path, f"timestamps out of order ({stamps[i]:.6f} after {stamps[i - 1]:.6f})", line=lines[i])


def parse_intrinsics(text: str) -> tuple[float, float, float, float]:
    """`fx,fy,cx,cy` as given on the command line."""
    parts = text.split(",")
    if len(parts) != 4:
        raise ValueError(f"--intrinsics wants fx,fy,cx,cy (4 numbers), got {text!r}")
    try:
        fx, fy, cx, cy = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"--intrinsics wants numbers, got {text!r}") from None
    return fx, fy, cx, cy


def parse_cameras(value) -> list[int]:
    """KITTI's --cameras `2,3` (or a list of ints) -> [2, 3]: the colour cameras only (raw and odometry)."""
    if value is None:
        return [2]
    items = value.split(",") if isinstance(value, str) else list(value)
    try:
        cams = sorted({int(c) for c in items})
    except ValueError:
        raise ValueError(f"--cameras wants a list of 2 and 3, e.g. 2,3; got {value!r}") from None
    if not cams or any(c not in (2, 3) for c in cams):
        raise ValueError(f"--cameras takes the colour cameras 2 and 3, got {value!r}")
    return cams


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@functools.lru_cache(maxsize=4)
def _undistorted_rays(K: bytes, dist: bytes, shape: tuple[int, int]) -> np.ndarray:
    """(H, W, 2) normalized ray coordinates of every pixel of a distorted camera; the same for every frame."""
    H, W = shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
    rays = cv2.undistortPoints(pix, np.frombuffer(K).reshape(3, 3), np.frombuffer(dist))
    return rays.reshape(H, W, 2)


def register_depth(depth: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray, color_size: tuple[int, int],
                   depth_to_color: np.ndarray | None = None, depth_dist: np.ndarray | None = None,
                   color_dist: np.ndarray | None = None) -> np.ndarray:
    """Depth seen by a depth camera (metres, 0 = none) re-sampled onto a colour camera's pixels (W, H = color_size).

    Back-project each valid depth pixel with K_depth (undoing `depth_dist`), move it by `depth_to_color` (4x4),
    project it with K_color (applying `color_dist`, so the result sits on the colour camera's raw pixels),
    and keep the nearest z per colour pixel. Where the colour grid is finer than the depth grid, pixels no point
    landed on take the nearest z of their neighbours within half the point spacing. The result is colour-frame z.
    """
    W, H = color_size
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    if depth_dist is not None:
        rays = _undistorted_rays(np.asarray(K_depth, float).tobytes(), np.asarray(depth_dist, float).tobytes(),
                                 depth.shape)
        x, y = rays[v, u, 0] * z, rays[v, u, 1] * z
    else:
        x, y = (u - K_depth[0, 2]) / K_depth[0, 0] * z, (v - K_depth[1, 2]) / K_depth[1, 1] * z
    if depth_to_color is not None and not np.array_equal(depth_to_color, np.eye(4)):
        # Written out per row: a (N, 3) @ (3, 3) matmul is many times slower for N ~ 300k on a busy machine.
        R, t = depth_to_color[:3, :3], depth_to_color[:3, 3]
        x, y, z = (R[i, 0] * x + R[i, 1] * y + R[i, 2] * z + t[i] for i in range(3))
    front = z > 1e-6
    x, y, z = x[front], y[front], z[front]
    xn, yn = x / z, y / z
    if color_dist is not None:
        # OpenCV's lens model (k1 k2 p1 p2 [k3]) written out: cv2.projectPoints is ~10x slower here.
        k1, k2, p1, p2, k3 = (list(np.asarray(color_dist, float)) + [0.0])[:5]
        r2 = xn * xn + yn * yn
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xn, yn = (xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn),
                  yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn)
    uv = np.stack([xn * K_color[0, 0] + K_color[0, 2], yn * K_color[1, 1] + K_color[1, 2]], axis=-1)
    ui, vi = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    zbuf = np.full(H * W, np.inf)
    np.minimum.at(zbuf, vi[inside] * W + ui[inside], z[inside])
    zbuf = zbuf.reshape(H, W).astype(np.float32)
    spacing = max(K_color[0, 0] / K_depth[0, 0], K_color[1, 1] / K_depth[1, 1])
    radius = max(1, int(round(spacing / 2)))
    holes = np.isinf(zbuf)
    nearest = cv2.erode(zbuf, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8), borderType=cv2.BORDER_REPLICATE)
    zbuf[holes] = nearest[holes]
    zbuf[np.isinf(zbuf)] = 0.0
    return zbuf

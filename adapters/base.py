"""The one interface every adapter implements, and the checked readers they share.

An adapter turns a dataset folder, exactly as downloaded, into `SequenceSource`s: a camera, a list of
`FrameRef`s (timestamp, source file, optional camera-to-world pose) and a `read(ref)` that decodes one frame
at native resolution. Everything after that (undistortion, crop/resize, K transform, triplets, the store) is
done once, in `pipeline/`, the same way for every dataset.

Conventions (also in docs/FORMAT.md): camera frame x right, y down, z forward; poses camera-to-world in
metres; K in pixels with pixel centres at integer coordinates; depth is z-depth in metres, 0 = unknown.
"""
from __future__ import annotations

import contextlib
import contextvars
import functools
import hashlib
import io
import math
import os
import re
import sys
import threading
import warnings
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Protocol

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from .. import manifests
from ..core.errors import InputError, UsageError  # noqa: F401  (InputError re-exported: adapters raise it)

# Untrusted headers size allocations: everything below is checked before anything is allocated from it.
MAX_PIXELS = 64_000_000  # a decoded image (a 48-megapixel photo fits; 8K video is 33)
MAX_IMAGE_BYTES = 256 << 20  # an image file; a compressed one is never larger than its raw pixels
MAX_TEXT_BYTES = 32 << 20  # a listing, pose or calibration text file (the longest real one is ~2 MB)
ROTATION_TOLERANCE = 1e-3  # max |R^T R - I| of a pose file's 3x3 part: TUM's quaternion norms have the same
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"
HEADER_ERRORS = (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError, IndexError, TypeError,
                 Image.DecompressionBombError)
# Our own pixel limit is below Pillow's, so every image Pillow would warn about is refused here in one line;
# its warning would print a second.
warnings.filterwarnings("ignore", category=Image.DecompressionBombWarning)


@dataclass(frozen=True)
class Camera:
    """Native pinhole camera of a sequence: K (3x3) for an image of `size` = (W, H)."""

    K: np.ndarray
    size: tuple[int, int]
    dist: np.ndarray | None = None  # OpenCV order k1 k2 p1 p2 [k3]; None = already rectified
    approximate: bool = False  # True when K is a guess (e.g. from a field of view)
    known: bool = True  # False for datasets without intrinsics (Make3D); K is then a placeholder


@dataclass(frozen=True, slots=True)  # slots: a long sequence holds one per frame
class FrameRef:
    """One frame as listed by the dataset, before decoding."""

    timestamp: float  # seconds
    source_rgb: str  # path of the colour file (or `file#index` inside a container)
    pose: np.ndarray | None = None  # 4x4 camera-to-world, metres; NaN-filled when unknown
    key: object = None  # adapter-private handle used by `read`


@dataclass
class FrameData:
    """A decoded frame at native resolution."""

    image: np.ndarray  # uint8 (H, W, 3) colour, in RGB order, or in BGR where `bgr` is set
    depth: np.ndarray | None = None  # float32, metres, 0 = unknown: registered to rgb, unless depth_affine is set
    depth_full: np.ndarray | None = None  # float32 native ground truth kept unresized (e.g. KITTI velodyne)
    extra_depth: dict[str, np.ndarray] = field(default_factory=dict)  # further native ground truths, by array name
    # A decoder's own channel order, left for ingest to swap after resizing: a 1080p frame has 17x the pixels.
    bgr: bool = False
    # Set: `depth` is still on the depth camera's pixels, and this 2x3 takes an rgb pixel to the depth pixel it
    # sees (cameras sharing centre and axes: `resampling`). Left for ingest to compose with its crop and resize,
    # so each stored pixel is sampled once; `registered_depth` gives it on rgb's pixels.
    depth_affine: np.ndarray | None = None

    def rgb_order(self, pixels: np.ndarray) -> np.ndarray:
        """`pixels` of this frame's image (or of a crop or resize of it) in RGB order."""
        return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB) if self.bgr else pixels

    def registered_depth(self) -> np.ndarray | None:
        if self.depth is None or self.depth_affine is None:
            return self.depth
        return resample(self.depth, self.depth_affine, self.image.shape[1::-1])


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
    # Where colour is JPEG: read_reduced(ref, s) is the frame decoded at 1/s of its size (s = 2, 4 or 8; the DCT
    # skips the detail a smaller stored frame drops), its depth as `read` gives it but for that grid
    # (`reduced_camera`): registered onto it, or with a depth_affine that takes its pixels to the depth camera's.
    read_reduced: Callable[[FrameRef, int], FrameData] | None = None
    has_depth: bool = False
    has_pose: bool = False
    splits: dict[int, str] = field(default_factory=dict)  # frame position -> split, where a standard list says
    default_split: str | None = None  # split of every frame no list names (None: the user's --split)
    depth_full_size: tuple[int, int] | None = None  # (W, H) when frames carry native `depth_full`
    extra_depth_sizes: dict[str, tuple[int, int]] = field(default_factory=dict)  # name -> (W, H), as depth_full_size
    # extra_depth arrays stored as float32 metres, not uint16 steps: a protocol's ground truth that rounding to the
    # steps would change (the Eigen split's: velodyne distances rounded to 1/256 m flip pixels at δ thresholds)
    exact_depth: frozenset[str] = frozenset()
    sequential: bool = False  # True: frames must be read in order through `read_iter` (video)
    stills: bool = False  # True: unrelated still images (Make3D, NYU labeled); no triplets are formed
    read_iter: Callable[[list[FrameRef]], Iterator[FrameData]] | None = None
    extra_attrs: dict = field(default_factory=dict)
    # The scene facts a mix's leakage guard reads (ingest writes them; docs/FORMAT.md, "Scene facts"): why the
    # sequence is a test scene of a published benchmark, as a whole (None: its dataset says not; test frames in
    # `splits` still make it one), and the "adapter/scene" ids of other datasets' recordings it was cut from.
    test_scene: str | None = None
    derived_from: tuple[str, ...] = ()
    min_flow: float | None = None  # set: drop triplets whose image motion (stored pixels) is less (pipeline/ingest/motion.py)
    # Where its frames' files lie (a frame file must resolve inside one, `confined`): empty, `source` (a folder or
    # a file); an adapter whose frames lie in several folders names them all
    folders: tuple[str, ...] = ()

    @property
    def confinement(self) -> tuple[str, ...]:
        return self.folders or (self.source,)


@dataclass(frozen=True)
class Option:
    """An adapter-specific CLI option: its name (as in `--name`), its help line and the type of its value
    (str, int, float or Path): `ingest NAME` parses it as that type."""

    name: str
    help: str
    kind: type = str


def fixed_triplet_dt(dt: float) -> Callable[[dict], float]:
    """`default_triplet_dt` of an adapter whose step does not depend on its options."""
    return lambda options: dt


class Adapter(Protocol):
    """What every module in adapters/ exposes (as module-level names)."""

    NAME: str
    VERSION: str
    ENVIRONMENT: str  # default environment of the dataset
    DEFAULT_TRIPLET_DT: float  # seconds
    READS: str  # one line: what files it reads
    OPTIONS: tuple[Option, ...]  # extra options it accepts (beyond the common ones)
    DEPTH_COST: str  # one line for `ingest --list`: what reading its depth costs a frame
    LICENCE: str  # the dataset's licence or terms, and CITATION its paper: the QA page's dataset card
    CITATION: str
    def default_triplet_dt(self, options: dict) -> float: ...  # the step when --triplet-dt is not given

    def discover(self, paths: list[Path], options: dict) -> list[SequenceSource]: ...

    # Optional, `listings(sources, texts) -> {sequence: {listing file: sha256}}` for the fingerprint: without it,
    # ingest applies this module's `listings` (the text files inside each sequence's source, and the shared ones).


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


_MANIFESTS = os.path.realpath(manifests.ROOT)
_CONFINED: contextvars.ContextVar[tuple[tuple[str, ...], str] | None] = contextvars.ContextVar("confined", default=None)
INPUTS, SEQUENCE = "the dataset folders given", "its sequence's folder"  # what `confined` roots are, for messages


@contextlib.contextmanager
def confined(roots: Iterable[str | os.PathLike], what: str = INPUTS) -> Iterator[None]:
    """Within the block, every dataset file read through `confine` must resolve (symlinks followed) inside one
    of `roots`, themselves resolved: a symlinked dataset folder given on the command line is fine, a link inside
    it to a file elsewhere is not. Ingest sets the input folders around discovery (listings, calibration and
    poses may lie above a sequence), and each sequence's own folders (`SequenceSource.confinement`) around its
    shard tasks, so a frame linked to a sibling sequence's file is refused too."""
    token = _CONFINED.set((tuple(os.path.realpath(r) for r in roots), what))
    try:
        yield
    finally:
        _CONFINED.reset(token)


def confine(path: str | os.PathLike) -> str:
    """`path`, refused (InputError) where it resolves outside the `confined` roots."""
    held = _CONFINED.get()
    if held is not None:
        roots, what = held
        real = os.path.realpath(path)
        # the project's own split lists (manifests/) are read inside the block too, and are no dataset file
        if not any(real == r or real.startswith(r.rstrip(os.sep) + os.sep) for r in (*roots, _MANIFESTS)):
            raise InputError(path, f"resolves to {real}, outside {what} ({', '.join(roots)}): a link out of it is "
                                   "refused")
    return str(path)


def read_bytes(path: str, limit: int) -> bytes:
    """The whole file, refused before reading when it is larger than `limit` bytes (or lies outside the
    `confined` folders)."""
    try:
        confine(path)
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size > limit:
                raise InputError(path, f"{size} bytes is larger than any such file may be ({limit})")
            return f.read(limit + 1)
    except FileNotFoundError:
        raise InputError(path, "file is missing") from None
    except IsADirectoryError:
        raise InputError(path, "is a folder, not a file") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    except ValueError:  # a NUL byte in the name
        raise InputError(path, "not a usable file name") from None


def image_header(path: str | os.PathLike, data: bytes | None = None) -> tuple[int, int, str]:
    """(W, H, Pillow mode) from an image's header alone (of `data`, or of the file), checked against MAX_PIXELS.

    Pillow reads only the header here; decoding is OpenCV's, after this check, so a small file that claims
    a huge image is refused before its pixels are allocated."""
    try:
        with Image.open(io.BytesIO(data) if data is not None else path) as img:
            (W, H), mode = img.size, img.mode
    except FileNotFoundError:
        raise InputError(path, "file is missing") from None
    except Image.DecompressionBombError as exc:  # Pillow's own limit, far above ours: it says the pixel count
        count = re.search(r"\((\d+) pixels\)", str(exc))
        raise InputError(path, f"image of {count.group(1) if count else 'too many'} pixels is larger than allowed "
                               f"({MAX_PIXELS})") from None
    except HEADER_ERRORS:
        raise InputError(path, "cannot read as an image (PNG, JPEG, PPM/PGM, BMP, TIFF or WebP)") from None
    if not (W > 0 and H > 0):
        raise InputError(path, f"image of {W}x{H} pixels")
    if W * H > MAX_PIXELS:
        raise InputError(path, f"image of {W}x{H} is larger than allowed ({MAX_PIXELS} pixels)")
    return W, H, mode


def decode_image(path: str | os.PathLike, data: bytes, flags: int = cv2.IMREAD_UNCHANGED,
                 header: tuple[int, int, str] | None = None) -> np.ndarray:
    """Decode image bytes with OpenCV once their header passed `image_header`; failures name `path`."""
    if header is None:
        image_header(path, data)
    # Caught here, not by the decoder: libpng would print its own complaint to stderr before failing.
    if data[:8] == PNG_MAGIC and data[-12:] != PNG_END:
        raise InputError(path, "truncated PNG (no IEND chunk at the end)")
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as exc:  # OpenCV's own limits and allocation failures
        raise InputError(path, f"cannot decode image: {exc.err or exc}") from None
    if img is None:
        raise InputError(path, "cannot decode image (truncated or not an image)")
    return img


# cv2.imdecode's flag for colour decoded at 1/s (JPEG: by its DCT scaling, to ceil(W / s) x ceil(H / s)).
REDUCED_COLOR = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}


def reduced_camera(K: np.ndarray, size: tuple[int, int], s: int) -> tuple[np.ndarray, tuple[int, int]]:
    """3x3 K and (W, H) of an image decoded at 1/s: its pixel u covers native pixels s u .. s u + s - 1, centred
    at s u + (s - 1) / 2, which is a resize by 1/s (fx / s, (cx + 0.5) / s - 0.5; docs/FORMAT.md)."""
    K = np.array(np.asarray(K, np.float64)[:3, :3], copy=True)
    K[:2] /= s
    K[0, 2] += 0.5 / s - 0.5
    K[1, 2] += 0.5 / s - 0.5
    return K, reduced_size(size, s)


def reduced_size(size: tuple[int, int], s: int) -> tuple[int, int]:
    """(W, H) of an image decoded at 1/s: libjpeg rounds up."""
    return -(-size[0] // s), -(-size[1] // s)


def decode_color(path: str | os.PathLike, data: bytes, size: tuple[int, int], s: int = 1) -> np.ndarray:
    """A colour image of native `size` (its header checked first) as BGR, decoded at 1/s (REDUCED_COLOR)."""
    W, H, _ = image_header(path, data)
    if (W, H) != tuple(size):
        raise InputError(path, f"colour is a {W}x{H} image, expected {size[0]}x{size[1]}")
    img = decode_image(path, data, REDUCED_COLOR[s], (W, H, ""))
    want = reduced_size(size, s)
    if img.shape[1::-1] != want:  # a decoder that cannot scale (not a JPEG) shrinks by its own rounding
        raise InputError(path, f"decoded at 1/{s} to {img.shape[1]}x{img.shape[0]}, expected {want[0]}x{want[1]}")
    return img


def read_image(path: str | os.PathLike, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Decode an image file with OpenCV, its size checked from the header first; every failure is an
    InputError naming the file."""
    path = str(path)
    data = read_bytes(path, MAX_IMAGE_BYTES)
    if not data:
        raise InputError(path, "file is empty")
    return decode_image(path, data, flags)


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """An 8-bit colour image as RGB uint8 (H, W, 3)."""
    img = read_image(path, cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_uint16(path: str | os.PathLike, size: tuple[int, int] | None = None) -> np.ndarray:
    """A single-channel 16-bit image (depth PNGs); refuses 8-bit or colour files and wrong sizes, from the
    header where it can (before decoding)."""
    path = str(path)
    data = read_bytes(path, MAX_IMAGE_BYTES)
    if not data:
        raise InputError(path, "file is empty")
    header = W, H, mode = image_header(path, data)
    if mode in ("P", "1", "L", "LA", "PA", "RGB", "RGBA", "CMYK", "YCbCr"):
        raise InputError(path, f"expected a 16-bit single-channel image, got a {mode} image")
    if size is not None and (W, H) != tuple(size):
        raise InputError(path, f"size {W}x{H} differs from the expected {size[0]}x{size[1]}")
    img = decode_image(path, data, cv2.IMREAD_UNCHANGED, header)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise InputError(path, f"expected a 16-bit single-channel image, got {img.dtype} with shape {img.shape}")
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise InputError(path, f"size {img.shape[1]}x{img.shape[0]} differs from the expected {size[0]}x{size[1]}")
    return img


_READ_TEXTS: list[dict[str, str]] = []  # the open `recording_texts` blocks (any thread's reads count)
_READ_LOCK = threading.Lock()
_SHIPPED = Path(__file__).resolve().parents[1] / "manifests"  # lists the project ships: versioned with the adapters


@contextlib.contextmanager
def recording_texts() -> Iterator[dict[str, str]]:
    """Within the block, every text file read through `read_text` (listings, poses, timestamps, calibration),
    as absolute path -> sha256 of its bytes: what a sequence is made of besides its images."""
    record: dict[str, str] = {}
    with _READ_LOCK:
        _READ_TEXTS.append(record)
    try:
        yield record
    finally:
        with _READ_LOCK:
            _READ_TEXTS.remove(record)


def listings(sources: list[SequenceSource], texts: dict[str, str]) -> dict[str, dict[str, str]]:
    """The default adapter hook: per sequence, the text files its discovery read (`recording_texts`) that define
    it: those inside its source, and those inside no sequence's source (shared ones, e.g. a date folder's
    calibration), which then count for every sequence. An adapter module that needs another rule defines its own."""
    roots = {s.name: Path(s.source).resolve() for s in sources}
    out: dict[str, dict[str, str]] = {name: {} for name in roots}
    for path, digest in texts.items():
        owners = [name for name, root in roots.items() if Path(path).is_relative_to(root)] or list(roots)
        for name in owners:
            out[name][path] = digest
    return out


def read_text(path: str | os.PathLike) -> str:
    """A UTF-8 text file of at most MAX_TEXT_BYTES (a BOM is dropped)."""
    data = read_bytes(str(path), MAX_TEXT_BYTES)
    if _READ_TEXTS:
        where = Path(path).resolve()
        if not where.is_relative_to(_SHIPPED):
            with _READ_LOCK:
                for record in _READ_TEXTS:
                    record[str(where)] = hashlib.sha256(data).hexdigest()
    try:
        return data.decode("utf-8-sig", errors="strict")
    except UnicodeDecodeError:
        raise InputError(path, "not a text file") from None


def text_lines(path: str | os.PathLike) -> Iterator[tuple[int, str]]:
    """(line number, line) of a text file, counting lines as editors do (at \\n; a trailing \\r dropped)."""
    for n, line in enumerate(read_text(path).split("\n"), start=1):
        yield n, line.removesuffix("\r")


def number_rows(path: str | os.PathLike, width: int | tuple[int, ...],
                commas: bool = False) -> Iterator[tuple[int, list[str]]]:
    """Rows of whitespace-separated fields, skipping blank and `#` lines; each row must have `width` fields.

    Yields (line number, fields). Handles CRLF and tabs, as real dataset files have them; with `commas`, a comma
    separates fields too (the TUM tools read their files so)."""
    widths = (width,) if isinstance(width, int) else width
    for n, line in text_lines(path):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = (line.replace(",", " ") if commas else line).split()
        if len(fields) not in widths:
            want = " or ".join(str(w) for w in widths)
            raise InputError(path, f"expected {want} fields, found {len(fields)}", line=n)
        yield n, fields


def read_number_rows(path: str | os.PathLike, width: int | tuple[int, ...]) -> list[tuple[int, list[str]]]:
    """All of `number_rows` as a list (for short files: calibration, one pose)."""
    return list(number_rows(path, width))


def read_table(path: str | os.PathLike, width: int, commas: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A file of rows of `width` finite numbers: (line numbers (N,), values (N, width) float64).

    Kept in flat arrays while parsing: a long file is its numbers (8 bytes each), not a list per row."""
    lines, values = array("q"), array("d")
    for n, fields in number_rows(path, width, commas):
        lines.append(n)
        values.extend(parse_float(path, n, v) for v in fields)
    return np.frombuffer(lines, np.int64), np.frombuffer(values, np.float64).reshape(-1, width)


def read_split_list(path: str | os.PathLike) -> list[tuple[str, int, str]]:
    """A standard split list (`folder frame side`, e.g. `2011_09_26/..._sync 0000000069 l`) as
    (folder, frame index, side) rows."""
    rows = []
    for n, (folder, frame, side) in number_rows(path, 3):
        if not (frame.isascii() and frame.isdigit()):
            raise InputError(path, f"frame {frame!r} is not a frame number", line=n)
        if side not in ("l", "r"):
            raise InputError(path, f"side {side!r} is neither l nor r", line=n)
        rows.append((folder, int(frame), side))
    return rows


def check_frame_count(listing: Path, count: int, images: Path, suffix: str) -> None:
    """A timestamp file lists every image of its folder, no more and no fewer (a folder not unpacked at all
    is left to the frame reads, which name each missing file)."""
    if not count:
        raise InputError(listing, "lists no frames")
    if not images.is_dir():
        return
    have = sum(1 for p in os.scandir(images) if p.name.endswith(suffix))
    if have != count:
        raise InputError(listing, f"lists {count} frames, but {images} holds {have} {suffix} images")


def inside(folder: Path, name: str, listing: str | os.PathLike, line: int | None = None) -> str:
    """`folder / name` for a file name a listing gives, which must stay inside `folder` (no absolute path,
    no `..` out of it); the error names the listing and line."""
    norm = os.path.normpath(name) if name else ""
    if not norm or "\x00" in name or os.path.isabs(name) or norm == "." or norm == ".." or norm.startswith("../"):
        raise InputError(listing, f"file name {name!r} does not lie inside {folder}", line=line)
    return str(folder / norm)


def nearest(stamps: np.ndarray, queries: np.ndarray, max_dt: float) -> np.ndarray:
    """Index into sorted `stamps` of the one nearest each query time, -1 where none lies within max_dt."""
    stamps, queries = np.asarray(stamps, np.float64), np.asarray(queries, np.float64)
    if len(stamps) == 0:
        return np.full(len(queries), -1)
    j = np.clip(np.searchsorted(stamps, queries), 1, max(len(stamps) - 1, 1))
    cand = np.stack([j - 1, np.minimum(j, len(stamps) - 1)])
    best = cand[np.argmin(np.abs(stamps[cand] - queries), axis=0), np.arange(len(queries))]
    return np.where(np.abs(stamps[best] - queries) <= max_dt, best, -1)


def parse_float(path: str | os.PathLike, line: int, text: str) -> float:
    """float(text), or an InputError naming the file and line."""
    try:
        value = float(text)
    except ValueError:
        raise InputError(path, f"not a number: {text!r}", line=line) from None
    if not math.isfinite(value):
        raise InputError(path, f"not a finite number: {text!r}", line=line)
    return value


def warn(path: str | os.PathLike, message: str, line: int | None = None) -> None:
    """One `warning: file[:line]: message` line on stderr: input that is read, but not as it stands."""
    where = f"{path}:{line}" if line is not None else str(path)
    print(f"warning: {where}: {message}", file=sys.stderr)


def latest_per_stamp(path: str | os.PathLike, lines, stamps) -> np.ndarray:
    """Which rows to keep, in time order, reading a timestamped file as the TUM tools do (associate.py puts the
    rows in a dict by timestamp, then sorts): of rows sharing a timestamp the later one wins, and an unsorted file
    is sorted. Repeats are reported in one warning line (their count, the first repeating line); not an error:
    the benchmark's own fr2/desk groundtruth.txt repeats a stamp."""
    stamps = np.asarray(stamps, np.float64)
    _, last = np.unique(stamps[::-1], return_index=True)  # unique sorts: `keep` is in time order
    keep = len(stamps) - 1 - last
    if len(keep) < len(stamps):
        repeats = np.ones(len(stamps), bool)
        repeats[np.unique(stamps, return_index=True)[1]] = False
        first = int(np.flatnonzero(repeats)[0])
        count = len(stamps) - len(keep)
        warn(path, f"{count} line{'s' if count > 1 else ''} repeat{'' if count > 1 else 's'} an earlier timestamp "
                   f"(first {stamps[first]:.6f}): the later line of each is kept, as the TUM tools read them",
             line=int(lines[first]))
    return keep


def check_rotations(path: str | Path, lines, R: np.ndarray) -> None:
    """Each (3, 3) of R (N, 3, 3) must be a rotation: max |R^T R - I| within ROTATION_TOLERANCE (KITTI's
    files carry 7 to 9 digits) and det R > 0, the rule TUM quaternions follow; the error names the first line that is not."""
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries fail the test, as they must
        error = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(R)
    bad = np.flatnonzero(~(error <= ROTATION_TOLERANCE) | ~(det > 0))
    if len(bad):
        k = int(bad[0])
        raise InputError(path, f"the 3x3 part is not a rotation (max |R^T R - I| = {error[k]:.3g}, det R = "
                               f"{det[k]:.3g})", line=int(lines[k]))


def check_increasing(path: str | os.PathLike, lines, stamps) -> None:
    """Timestamps must be strictly increasing; the error names the first offending line."""
    stamps = np.asarray(stamps, np.float64)
    bad = np.flatnonzero(np.diff(stamps) <= 0)
    if len(bad):
        i = int(bad[0]) + 1
        what = "repeats the previous timestamp" if stamps[i] == stamps[i - 1] else "timestamps out of order"
        raise InputError(path, f"{what} ({stamps[i]:.6f} after {stamps[i - 1]:.6f})", line=int(lines[i]))


def parse_intrinsics(text: str) -> tuple[float, float, float, float]:
    """`fx,fy,cx,cy` as given on the command line."""
    parts = text.split(",")
    if len(parts) != 4:
        raise UsageError(f"--intrinsics wants fx,fy,cx,cy (4 numbers), got {text!r}")
    try:
        fx, fy, cx, cy = (float(p) for p in parts)
    except ValueError:
        raise UsageError(f"--intrinsics wants numbers, got {text!r}") from None
    return fx, fy, cx, cy


def parse_cameras(value) -> list[int]:
    """KITTI's --cameras `2,3` (or a list of ints) -> [2, 3]: the colour cameras only (raw and odometry)."""
    if value is None:
        return [2]
    items = value.split(",") if isinstance(value, str) else list(value)
    try:
        cams = sorted({int(c) for c in items})
    except ValueError:
        raise UsageError(f"--cameras wants a list of 2 and 3, e.g. 2,3; got {value!r}") from None
    if not cams or any(c not in (2, 3) for c in cams):
        raise UsageError(f"--cameras takes the colour cameras 2 and 3, got {value!r}")
    return cams


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@functools.lru_cache(maxsize=8)
def _rays(K: bytes, dist: bytes | None, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 x/z and y/z of every pixel's ray, lens distortion undone; the same for every frame."""
    H, W = shape
    K = np.frombuffer(K).reshape(3, 3)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    if dist is None:
        y = (v - K[1, 2]) / K[1, 1]
        return ((u - K[0, 2] - K[0, 1] * y) / K[0, 0]).astype(np.float32), y.astype(np.float32)
    pix = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
    rays = cv2.undistortPoints(pix, K, np.frombuffer(dist)).reshape(H, W, 2)
    return np.ascontiguousarray(rays[..., 0], np.float32), np.ascontiguousarray(rays[..., 1], np.float32)


def register_depth(depth: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray, color_size: tuple[int, int],
                   depth_to_color: np.ndarray | None = None, depth_dist: np.ndarray | None = None,
                   color_dist: np.ndarray | None = None) -> np.ndarray:
    """Depth seen by a depth camera (metres, 0 = none) re-sampled onto a colour camera's pixels (W, H = color_size).

    The result is colour-frame z on the colour camera's raw pixels (with `color_dist`, distorted as they are).
    Cameras that share their centre and axes (no `depth_to_color` motion, no distortion: ScanNet's) see each
    ray alike, so each colour pixel takes the depth sample nearest its ray (`resampling`, ~1 ms). Otherwise
    every depth pixel is moved into the colour camera and z-buffered (`_project_depth`)."""
    affine = resampling(K_depth, K_color, depth_to_color, depth_dist, color_dist)
    if affine is not None:
        return resample(depth, affine, color_size)
    return _project_depth(depth, K_depth, K_color, color_size, depth_to_color if _moves(depth_to_color) else None,
                          depth_dist, color_dist)


def resampling(K_depth: np.ndarray, K_color: np.ndarray, depth_to_color: np.ndarray | None = None,
               depth_dist: np.ndarray | None = None, color_dist: np.ndarray | None = None) -> np.ndarray | None:
    """Where the cameras share centre and axes and neither is distorted: colour pixel p sees the ray
    K_color^-1 p, which the depth camera images at K_depth K_color^-1 p, an affine map (2x3, returned). None
    where registration needs parallax (`_project_depth`)."""
    if _moves(depth_to_color) or depth_dist is not None or color_dist is not None:
        return None
    Kd, Kc = np.asarray(K_depth, np.float64)[:3, :3], np.asarray(K_color, np.float64)[:3, :3]
    return (Kd @ np.linalg.inv(Kc))[:2]


def _moves(depth_to_color: np.ndarray | None) -> bool:
    return depth_to_color is not None and not np.array_equal(depth_to_color, np.eye(4))


def resample(depth: np.ndarray, affine: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Depth at each pixel p of a (W, H) = size grid: the sample nearest affine @ (p, 1) (rounded, as OpenCV's
    nearest does; 0 outside), never averaged across an edge."""
    return cv2.warpAffine(np.asarray(depth, np.float32), np.asarray(affine, np.float64), tuple(size),
                          flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _project_depth(depth: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray, color_size: tuple[int, int],
                   depth_to_color: np.ndarray | None, depth_dist: np.ndarray | None,
                   color_dist: np.ndarray | None) -> np.ndarray:
    """Back-project each valid depth pixel with K_depth (undoing `depth_dist`), move it by `depth_to_color`,
    project it with K_color (applying `color_dist`) and keep the nearest z per colour pixel. Where the colour
    grid is finer than the depth grid, pixels no point landed on take the nearest z of their neighbours within
    half the point spacing. In float32: depth is known to a millimetre, float32 carries 7 digits."""
    W, H = color_size
    rx, ry = _rays(np.ascontiguousarray(np.asarray(K_depth, np.float64)[:3, :3]).tobytes(),
                   None if depth_dist is None else np.asarray(depth_dist, np.float64).tobytes(), depth.shape)
    valid = depth > 0
    z = np.asarray(depth, np.float32)[valid]
    x, y = rx[valid] * z, ry[valid] * z
    if depth_to_color is not None:
        # Written out per row: a (N, 3) @ (3, 3) matmul is many times slower for N ~ 300k on a busy machine.
        R, t = np.asarray(depth_to_color[:3, :3], np.float32), np.asarray(depth_to_color[:3, 3], np.float32)
        x, y, z = (R[i, 0] * x + R[i, 1] * y + R[i, 2] * z + t[i] for i in range(3))
    front = z > 1e-6
    x, y, z = x[front], y[front], z[front]
    xn, yn = x / z, y / z
    if color_dist is not None:
        # OpenCV's lens model (k1 k2 p1 p2 [k3]) written out: cv2.projectPoints is ~10x slower here.
        k1, k2, p1, p2, k3 = (np.float32(v) for v in (list(np.asarray(color_dist, float)) + [0.0])[:5])
        r2 = xn * xn + yn * yn
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xn, yn = (xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn),
                  yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn)
    Kc = np.asarray(K_color, np.float64)[:3, :3]
    ui = np.rint(xn * np.float32(Kc[0, 0]) + yn * np.float32(Kc[0, 1]) + np.float32(Kc[0, 2])).astype(np.int32)
    vi = np.rint(yn * np.float32(Kc[1, 1]) + np.float32(Kc[1, 2])).astype(np.int32)
    inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    zbuf = np.full(H * W, np.inf, np.float32)
    np.minimum.at(zbuf, vi[inside] * W + ui[inside], z[inside])
    zbuf = zbuf.reshape(H, W)
    spacing = max(Kc[0, 0] / K_depth[0, 0], Kc[1, 1] / K_depth[1, 1])
    radius = max(1, int(round(spacing / 2)))
    holes = np.isinf(zbuf)
    nearest = cv2.erode(zbuf, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8), borderType=cv2.BORDER_REPLICATE)
    zbuf[holes] = nearest[holes]
    zbuf[np.isinf(zbuf)] = 0.0
    return zbuf

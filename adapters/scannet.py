"""ScanNet: `scans/sceneXXXX_YY/sceneXXXX_YY.sens`, read directly and streamed, or the exporter's folders.

A .sens file (ScanNet's SensorData, version 4, little-endian) is a header (sensor name, colour and depth
intrinsics/extrinsics as 4x4 float32, compression types, image sizes, depth shift, frame count) followed by
frames: a 4x4 float32 camera-to-world pose, colour and depth timestamps (uint64 microseconds), colour and
depth byte counts (uint64) and the two blobs (JPEG colour, zlib-compressed uint16 depth in millimetres).
A scene is gigabytes, so `discover` only walks the frame headers, seeking past the blobs, and `read` pulls one
frame with os.pread. Depth comes on the depth camera's own pixels (640x480) and is registered to colour here.

The exporter's folders (`color/<i>.jpg`, `depth/<i>.png`, `pose/<i>.txt`, `intrinsic/*.txt`, matrices written
with numpy's `%f`) are read too. They keep no timestamps: frame i is at i / 30 s, i being the .sens frame number
the exporter names each file by, so an export made with `--frame_skip N` (files 0, N, 2N, ...) keeps its real
spacing. Poses holding -inf (tracking lost, which `%f` writes as `-inf`) are unknown (NaN).
"""
from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from .base import Camera, FrameData, FrameRef, InputError, Option, SequenceSource, fixed_triplet_dt
from .depth import register_depth, resampling
from .files import confine, read_bytes
from .images import MAX_IMAGE_BYTES, decode_color, image_header, read_uint16, reduced_camera
from .texts import read_number_rows
from ..core.errors import UsageError

NAME = "scannet"
VERSION = "2"  # 2: colour decoded at the reduced scale the stored size allows (K and crop follow)
ENVIRONMENT = "indoor"
DEFAULT_TRIPLET_DT = 1 / 3  # 10 frames at 30 Hz, as for TUM
default_triplet_dt = fixed_triplet_dt(DEFAULT_TRIPLET_DT)
READS = "scans/scene*/scene*.sens (streamed), or exported color/ depth/ pose/ intrinsic/ folders"
LICENCE = 'the ScanNet Terms of Use (non-commercial research; each user signs them to download)'  # shown on the QA page (inspect --html)
CITATION = 'A. Dai, A. X. Chang, M. Savva, M. Halber, T. Funkhouser, M. Niessner: ScanNet: Richly-annotated 3D Reconstructions of Indoor Scenes. CVPR 2017'
DEPTH_COST = "zlib inflate (~1 ms a frame), sampled once onto the stored grid (~0.1 ms); --depth none skips both"
OPTIONS = (Option("depth", "registered (default): depth registered to the colour pixels; none: no depth "
                          "(training only, and faster)"),)
DEPTH_MODES = ("registered", "none")

FPS = 30.0
SENS_VERSION = 4
COLOR_JPEG, DEPTH_ZLIB = 2, 1
FRAME_HEADER = struct.Struct("<16f4Q")  # pose, colour/depth timestamps, colour/depth byte counts
FRAME_FIELDS = np.dtype([("pose", "<f4", (16,)), ("t_color", "<u8"), ("t_depth", "<u8"), ("c_bytes", "<u8"),
                         ("d_bytes", "<u8")])
MAX_NAME = 4096
# Header sizes bound every allocation of a frame (ScanNet: colour 1296x968, depth 640x480).
MAX_COLOR_PIXELS = 4096 * 3072
MAX_DEPTH_PIXELS = 1280 * 1024
MAX_DEFLATE_RATIO = 1032  # deflate's limit: no zlib stream of n bytes inflates to more than ~1032 n
WINDOW = 1 << 16  # bytes read at a time while walking frame headers


@dataclass(frozen=True)
class SensHeader:
    K_color: np.ndarray
    E_color: np.ndarray
    K_depth: np.ndarray
    E_depth: np.ndarray
    color_size: tuple[int, int]
    depth_size: tuple[int, int]
    depth_shift: float
    frames: int


def _take(f: BinaryIO, path: Path, n: int, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise InputError(path, f"file is truncated (in the {what})")
    return data


def read_sens_header(f: BinaryIO, path: Path) -> SensHeader:
    version, = struct.unpack("<I", _take(f, path, 4, "header"))
    if version != SENS_VERSION:
        raise InputError(path, f"not a ScanNet .sens file of version {SENS_VERSION} (version field is {version})")
    name_len, = struct.unpack("<Q", _take(f, path, 8, "header"))
    if name_len > MAX_NAME:
        raise InputError(path, f"sensor name of {name_len} bytes: not a .sens header")
    _take(f, path, name_len, "header")
    mats = np.frombuffer(_take(f, path, 4 * 64, "header"), "<f4").reshape(4, 4, 4).astype(np.float64)
    c_comp, d_comp, cw, ch, dw, dh, shift, n = struct.unpack("<iiIIIIfQ", _take(f, path, 36, "header"))
    if c_comp != COLOR_JPEG or d_comp != DEPTH_ZLIB:
        raise InputError(path, f"colour/depth compression {c_comp}/{d_comp}; only JPEG colour (2) with zlib depth (1) is read")
    if not (0 < cw * ch <= MAX_COLOR_PIXELS and 0 < dw * dh <= MAX_DEPTH_PIXELS) or not 0 < shift < np.inf:
        raise InputError(path, f"implausible header: colour {cw}x{ch}, depth {dw}x{dh}, depth shift {shift} "
                               f"(at most {MAX_COLOR_PIXELS} colour and {MAX_DEPTH_PIXELS} depth pixels)")
    if not np.all(np.isfinite(mats)):
        raise InputError(path, "intrinsics or extrinsics in the header are not finite")
    return SensHeader(mats[0], mats[1], mats[2], mats[3], (cw, ch), (dw, dh), float(shift), n)


def min_frame_bytes(header: SensHeader) -> int:
    """The fewest bytes a frame holding a colour image and a depth image of the header's sizes can take: a JPEG
    codes every 8x8 luma block's DC term (1 bit at least, in any mode), deflate shrinks 1032:1 at most."""
    (cw, ch), (dw, dh) = header.color_size, header.depth_size
    return FRAME_HEADER.size + cw * ch // 512 + dw * dh * 2 // MAX_DEFLATE_RATIO


def index_sens(path: Path) -> tuple[SensHeader, np.ndarray, np.ndarray]:
    """The header, the frame headers (FRAME_FIELDS, one row a frame) and each frame's colour offset.

    A scene is gigabytes: only the 96-byte frame headers are read (a window at a time), the blobs skipped."""
    try:
        size = path.stat().st_size
        f = open(confine(path), "rb")
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    with f:
        header = read_sens_header(f, path)
        first = f.tell()
        if header.frames == 0:
            raise InputError(path, "holds no frames")
        if header.frames * min_frame_bytes(header) > size - first:
            raise InputError(path, f"header promises {header.frames} frames, more than its {size} bytes can hold "
                                   f"(a frame takes at least {min_frame_bytes(header)}); truncated?")
        headers, offsets = _walk_frames(f.fileno(), path, first, size, header.frames)
    return header, np.frombuffer(headers, FRAME_FIELDS), offsets


def _walk_frames(fd: int, path: Path, pos: int, size: int, count: int) -> tuple[bytearray, np.ndarray]:
    headers, offsets = bytearray(), np.empty(count, np.int64)
    window, at = b"", pos
    for i in range(count):
        if pos + FRAME_HEADER.size > at + len(window):
            window, at = os.pread(fd, WINDOW, pos), pos
            if len(window) < FRAME_HEADER.size:
                raise InputError(path, f"file is truncated (in the header of frame {i})")
        start = pos - at
        c_bytes, d_bytes = struct.unpack_from("<2Q", window, start + 80)
        pos += FRAME_HEADER.size
        offsets[i] = pos
        pos += c_bytes + d_bytes
        if pos > size:
            raise InputError(path, f"file is truncated (frame {i} of {count} ends past the end)")
        headers += window[start:start + FRAME_HEADER.size]
    return headers, offsets


def _pose(matrix: np.ndarray) -> np.ndarray:
    # ScanNet marks frames whose tracking was lost with -inf entries: the pose is unknown, not infinite.
    return matrix if np.all(np.isfinite(matrix)) else np.full((4, 4), np.nan)


def _timestamps(path: Path, micros: np.ndarray) -> np.ndarray:
    if len(micros) and np.all(micros > 0):
        t = micros.astype(np.float64) * 1e-6
        bad = np.nonzero(np.diff(t) <= 0)[0]
        if len(bad):
            raise InputError(path, f"colour timestamps out of order at frame {bad[0] + 1}")
        return t
    return np.arange(len(micros)) / FPS  # unset timestamps: the sensor's nominal rate


def _decode_depth(blob: bytes, where: str, size: tuple[int, int], shift: float) -> np.ndarray:
    want = size[0] * size[1] * 2
    if not blob:
        raise InputError(where, "depth image is empty (0 bytes)")
    try:
        raw = zlib.decompressobj().decompress(blob, want + 1)  # never inflate more than one frame's worth
    except zlib.error:
        raise InputError(where, "depth is not valid zlib data") from None
    if len(raw) != want:
        raise InputError(where, f"depth holds {len(raw)} bytes, {size[0]}x{size[1]} uint16 needs {want}")
    return np.frombuffer(raw, "<u2").reshape(size[1], size[0]).astype(np.float32) / np.float32(shift)


def _with_depth(bgr: np.ndarray, depth: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray,
                color_size: tuple[int, int], depth_to_color: np.ndarray) -> FrameData:
    """The frame with its depth: left on the depth camera's pixels with the affine that registers it where the
    cameras share a centre (ingest samples it once, straight onto the stored grid), registered here otherwise."""
    affine = resampling(K_depth, K_color, depth_to_color)
    if affine is not None:
        return FrameData(bgr, depth, bgr=True, depth_affine=affine)
    return FrameData(bgr, register_depth(depth, K_depth, K_color, color_size, depth_to_color), bgr=True)


def depth_mode(options: dict) -> str:
    mode = options.get("depth") or DEPTH_MODES[0]
    if mode not in DEPTH_MODES:
        raise UsageError(f"--depth must be one of {', '.join(DEPTH_MODES)}, got {mode!r}")
    return mode


def load_sens(path: Path, name: str, depth: str = "registered") -> SequenceSource:
    header, index, offsets = index_sens(path)
    stamps = _timestamps(path, index["t_color"]).tolist()
    poses = index["pose"].reshape(-1, 4, 4).astype(np.float64)
    poses[~np.isfinite(poses).all(axis=(1, 2))] = np.nan  # -inf entries: tracking lost, the pose is unknown
    keys = zip(offsets.tolist(), index["c_bytes"].tolist(), index["d_bytes"].tolist())
    frames = [FrameRef(t, f"{path}#{i}", pose, key=(c_off, c_bytes, c_off + c_bytes, d_bytes))
              for i, (t, pose, (c_off, c_bytes, d_bytes)) in enumerate(zip(stamps, poses, keys))]
    depth_to_color = np.linalg.inv(header.E_color) @ header.E_depth
    with_depth = depth == "registered"
    # A JPEG is never much larger than its raw pixels, nor a zlib stream than its data: larger blobs are refused
    # before they are read.
    max_color = header.color_size[0] * header.color_size[1] * 3 * 2 + (1 << 16)
    max_depth = header.depth_size[0] * header.depth_size[1] * 2 * 2 + (1 << 16)

    def read(ref: FrameRef, s: int = 1) -> FrameData:
        c_off, c_bytes, d_off, d_bytes = ref.key
        if c_bytes > max_color or d_bytes > max_depth:
            raise InputError(ref.source_rgb, f"colour/depth blobs of {c_bytes}/{d_bytes} bytes are larger than "
                                             f"images of the header's sizes can be")
        fd = os.open(confine(path), os.O_RDONLY)  # one descriptor per read: threads and processes never share a file offset
        try:
            c_blob = os.pread(fd, c_bytes, c_off)
            d_blob = os.pread(fd, d_bytes, d_off) if with_depth else b""
        finally:
            os.close(fd)
        if len(c_blob) != c_bytes or len(d_blob) != (d_bytes if with_depth else 0):
            raise InputError(ref.source_rgb, "file is truncated")
        if not c_blob:
            raise InputError(ref.source_rgb, "colour image is empty (0 bytes)")
        bgr = decode_color(ref.source_rgb, c_blob, header.color_size, s)
        if not with_depth:
            return FrameData(bgr, bgr=True)
        raw = _decode_depth(d_blob, ref.source_rgb, header.depth_size, header.depth_shift)
        return _with_depth(bgr, raw, header.K_depth, *reduced_camera(header.K_color, header.color_size, s),
                           depth_to_color)

    return SequenceSource(name=name, source=str(path), camera=Camera(header.K_color[:3, :3], header.color_size),
                          environment=ENVIRONMENT, fps=FPS, frames=frames, read=read, read_reduced=read,
                          has_depth=with_depth, has_pose=True, extra_attrs={"depth": depth})


def read_matrix(path: Path, allow_inf: bool = False) -> np.ndarray:
    """A 4x4 matrix written as 4 rows of 4 numbers (exporter's pose/ and intrinsic/ files)."""
    rows = read_number_rows(path, 4)
    if len(rows) != 4:
        raise InputError(path, f"expected a 4x4 matrix (4 rows of 4 numbers), found {len(rows)} rows")
    out = np.empty((4, 4))
    for r, (n, fields) in enumerate(rows):
        for c, text in enumerate(fields):
            try:
                out[r, c] = float(text)
            except ValueError:
                raise InputError(path, f"not a number: {text!r}", line=n) from None
            if np.isnan(out[r, c]) or (np.isinf(out[r, c]) and not allow_inf):
                raise InputError(path, f"not a finite number: {text!r}", line=n)
    return out


def _numbered(folder: Path, suffix: str) -> dict[int, Path]:
    found = {}
    for p in folder.glob(f"*{suffix}"):
        if p.name[:-len(suffix)].isdigit():
            found[int(p.name[:-len(suffix)])] = p
    return found


def load_export(folder: Path, depth: str = "registered") -> SequenceSource:
    intr = folder / "intrinsic"
    K_color, K_depth = read_matrix(intr / "intrinsic_color.txt"), read_matrix(intr / "intrinsic_depth.txt")
    E_color = read_matrix(intr / "extrinsic_color.txt") if (intr / "extrinsic_color.txt").is_file() else np.eye(4)
    E_depth = read_matrix(intr / "extrinsic_depth.txt") if (intr / "extrinsic_depth.txt").is_file() else np.eye(4)
    colors = _numbered(folder / "color", ".jpg")
    if not colors:
        raise InputError(folder / "color", "no <i>.jpg frames")
    depths, poses = _numbered(folder / "depth", ".png"), _numbered(folder / "pose", ".txt")
    for i in sorted(colors):
        for kind, have in (("depth", depths), ("pose", poses)):
            if i not in have:
                raise InputError(folder / kind, f"frame {i} has colour but no {kind} file")
    color_size = image_header(colors[min(colors)])[:2]
    with_depth = depth == "registered"
    depth_to_color = np.linalg.inv(E_color) @ E_depth
    frames = [FrameRef(i / FPS, str(colors[i]), _pose(read_matrix(poses[i], allow_inf=True)), key=str(depths[i]))
              for i in sorted(colors)]

    def read(ref: FrameRef, s: int = 1) -> FrameData:
        data = read_bytes(ref.source_rgb, MAX_IMAGE_BYTES)
        if not data:
            raise InputError(ref.source_rgb, "file is empty")
        bgr = decode_color(ref.source_rgb, data, color_size, s)
        if not with_depth:
            return FrameData(bgr, bgr=True)
        depth = read_uint16(ref.key).astype(np.float32) / np.float32(1000.0)  # the exporter writes millimetres
        return _with_depth(bgr, depth, K_depth, *reduced_camera(K_color, color_size, s), depth_to_color)

    return SequenceSource(name=folder.name, source=str(folder), camera=Camera(K_color[:3, :3], color_size),
                          environment=ENVIRONMENT, fps=FPS, frames=frames, read=read, read_reduced=read,
                          has_depth=with_depth, has_pose=True, extra_attrs={"depth": depth})


def _scene(path: Path, depth: str) -> SequenceSource | None:
    """The scene at `path` (a .sens file, or a scene folder holding one or the exporter's folders), else None."""
    if path.is_file() and path.suffix == ".sens":
        return load_sens(path, path.stem, depth)
    if path.is_dir():
        sens = path / f"{path.name}.sens"
        if not sens.is_file():
            found = sorted(path.glob("*.sens"))
            sens = found[0] if len(found) == 1 else sens
        if sens.is_file():
            return load_sens(sens, path.name, depth)
        if (path / "color").is_dir() and (path / "intrinsic").is_dir():
            return load_export(path, depth)
    return None


def discover(paths: list[Path], options: dict) -> list[SequenceSource]:
    """Each path is a .sens file, a scene folder, or a folder of scene folders (`scans/`)."""
    depth, out = depth_mode(options), []
    for path in paths:
        path = Path(path).expanduser()
        if not path.exists():
            raise InputError(path, "no such file or folder")
        scene = _scene(path, depth)
        if scene is not None:
            out.append(scene)
            continue
        subs = [s for s in (_scene(p, depth) for p in sorted(path.iterdir()) if p.is_dir()) if s is not None] \
            if path.is_dir() else []
        if not subs:
            raise InputError(path, "no ScanNet scene here (no .sens file, no exported color/ + intrinsic/ folders)")
        out.extend(subs)
    return out

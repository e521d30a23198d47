"""ScanNet: `scans/sceneXXXX_YY/sceneXXXX_YY.sens`, read directly and streamed, or the exporter's folders.

A .sens file (ScanNet's SensorData, version 4, little-endian) is a header (sensor name, colour and depth
intrinsics/extrinsics as 4x4 float32, compression types, image sizes, depth shift, frame count) followed by
frames: a 4x4 float32 camera-to-world pose, colour and depth timestamps (uint64 microseconds), colour and
depth byte counts (uint64) and the two blobs (JPEG colour, zlib-compressed uint16 depth in millimetres).
A scene is gigabytes, so `discover` only walks the frame headers, seeking past the blobs, and `read` pulls one
frame with os.pread. Depth comes on the depth camera's own pixels (640x480) and is registered to colour here.

The exporter's folders (`color/<i>.jpg`, `depth/<i>.png`, `pose/<i>.txt`, `intrinsic/*.txt`) are read too;
they keep no timestamps, so frames are i / 30 s apart. Poses holding -inf (tracking lost) are unknown (NaN).
"""
from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np

from adapters.base import (MAX_PIXELS, Camera, FrameData, FrameRef, InputError, SequenceSource, read_image,
                           read_number_rows, read_rgb, read_uint16, register_depth)

NAME = "scannet"
VERSION = "1"
ENVIRONMENT = "indoor"
DEFAULT_TRIPLET_DT = 1 / 3  # 10 frames at 30 Hz, as for TUM
READS = "scans/scene*/scene*.sens (streamed), or exported color/ depth/ pose/ intrinsic/ folders"
OPTIONS = ()

FPS = 30.0
SENS_VERSION = 4
COLOR_JPEG, DEPTH_ZLIB = 2, 1
FRAME_HEADER = struct.Struct("<16f4Q")  # pose, colour/depth timestamps, colour/depth byte counts
MAX_NAME = 4096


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
    if not (0 < cw * ch <= MAX_PIXELS and 0 < dw * dh <= MAX_PIXELS) or not shift > 0:
        raise InputError(path, f"implausible header: colour {cw}x{ch}, depth {dw}x{dh}, depth shift {shift}")
    return SensHeader(mats[0], mats[1], mats[2], mats[3], (cw, ch), (dw, dh), float(shift), n)


def index_sens(path: Path) -> tuple[SensHeader, list[tuple[np.ndarray, int, int, int, int, int]]]:
    """The header and, per frame, (pose, colour timestamp, colour offset, colour bytes, depth offset, depth bytes)."""
    try:
        size = path.stat().st_size
        f = open(path, "rb")
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    with f:
        header = read_sens_header(f, path)
        if header.frames * FRAME_HEADER.size > size:
            raise InputError(path, f"header promises {header.frames} frames, more than the file can hold (truncated?)")
        frames = []
        for i in range(header.frames):
            values = FRAME_HEADER.unpack(_take(f, path, FRAME_HEADER.size, f"header of frame {i}"))
            c_bytes, d_bytes = values[18], values[19]
            c_off = f.tell()
            if c_off + c_bytes + d_bytes > size:
                raise InputError(path, f"file is truncated (frame {i} of {header.frames} ends past the end)")
            frames.append((np.array(values[:16]).reshape(4, 4), values[16], c_off, c_bytes, c_off + c_bytes, d_bytes))
            f.seek(c_bytes + d_bytes, os.SEEK_CUR)
    return header, frames


def _pose(matrix: np.ndarray) -> np.ndarray:
    # ScanNet marks frames whose tracking was lost with -inf entries: the pose is unknown, not infinite.
    return matrix if np.all(np.isfinite(matrix)) else np.full((4, 4), np.nan)


def _timestamps(path: Path, micros: list[int]) -> np.ndarray:
    if micros and all(m > 0 for m in micros):
        t = np.array(micros, np.float64) * 1e-6
        bad = np.nonzero(np.diff(t) <= 0)[0]
        if len(bad):
            raise InputError(path, f"colour timestamps out of order at frame {bad[0] + 1}")
        return t
    return np.arange(len(micros)) / FPS  # unset timestamps: the sensor's nominal rate


def _decode_depth(blob: bytes, where: str, size: tuple[int, int], shift: float) -> np.ndarray:
    want = size[0] * size[1] * 2
    try:
        raw = zlib.decompressobj().decompress(blob, want + 1)  # never inflate more than one frame's worth
    except zlib.error:
        raise InputError(where, "depth is not valid zlib data") from None
    if len(raw) != want:
        raise InputError(where, f"depth holds {len(raw)} bytes, {size[0]}x{size[1]} uint16 needs {want}")
    return np.frombuffer(raw, "<u2").reshape(size[1], size[0]).astype(np.float32) / np.float32(shift)


def load_sens(path: Path, name: str) -> SequenceSource:
    header, index = index_sens(path)
    stamps = _timestamps(path, [e[1] for e in index])
    frames = [FrameRef(float(t), f"{path}#{i}", _pose(e[0]), key=e[2:]) for i, (t, e) in enumerate(zip(stamps, index))]
    depth_to_color = np.linalg.inv(header.E_color) @ header.E_depth

    def read(ref: FrameRef) -> FrameData:
        c_off, c_bytes, d_off, d_bytes = ref.key
        fd = os.open(path, os.O_RDONLY)  # one descriptor per read: threads and processes never share a file offset
        try:
            c_blob, d_blob = os.pread(fd, c_bytes, c_off), os.pread(fd, d_bytes, d_off)
        finally:
            os.close(fd)
        if len(c_blob) != c_bytes or len(d_blob) != d_bytes:
            raise InputError(ref.source_rgb, "file is truncated")
        bgr = cv2.imdecode(np.frombuffer(c_blob, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None or bgr.shape[1::-1] != header.color_size:
            raise InputError(ref.source_rgb, f"colour is not a {header.color_size[0]}x{header.color_size[1]} JPEG")
        depth = _decode_depth(d_blob, ref.source_rgb, header.depth_size, header.depth_shift)
        registered = register_depth(depth, header.K_depth, header.K_color, header.color_size, depth_to_color)
        return FrameData(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), registered)

    return SequenceSource(name=name, source=str(path), camera=Camera(header.K_color[:3, :3], header.color_size),
                          environment=ENVIRONMENT, fps=FPS, frames=frames, read=read, has_depth=True, has_pose=True)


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


def load_export(folder: Path) -> SequenceSource:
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
    first = read_image(colors[min(colors)], cv2.IMREAD_COLOR)
    color_size = first.shape[1::-1]
    depth_to_color = np.linalg.inv(E_color) @ E_depth
    frames = [FrameRef(k / FPS, str(colors[i]), _pose(read_matrix(poses[i], allow_inf=True)), key=str(depths[i]))
              for k, i in enumerate(sorted(colors))]

    def read(ref: FrameRef) -> FrameData:
        rgb = read_rgb(ref.source_rgb)
        if rgb.shape[1::-1] != color_size:
            raise InputError(ref.source_rgb, f"size {rgb.shape[1]}x{rgb.shape[0]}, the scene's colour is "
                                             f"{color_size[0]}x{color_size[1]}")
        depth = read_uint16(ref.key).astype(np.float32) / np.float32(1000.0)  # the exporter writes millimetres
        return FrameData(rgb, register_depth(depth, K_depth, K_color, color_size, depth_to_color))

    return SequenceSource(name=folder.name, source=str(folder), camera=Camera(K_color[:3, :3], color_size),
                          environment=ENVIRONMENT, fps=FPS, frames=frames, read=read, has_depth=True, has_pose=True)


def _scene(path: Path) -> SequenceSource | None:
    """The scene at `path` (a .sens file, or a scene folder holding one or the exporter's folders), else None."""
    if path.is_file() and path.suffix == ".sens":
        return load_sens(path, path.stem)
    if path.is_dir():
        sens = path / f"{path.name}.sens"
        if not sens.is_file():
            found = sorted(path.glob("*.sens"))
            sens = found[0] if len(found) == 1 else sens
        if sens.is_file():
            return load_sens(sens, path.name)
        if (path / "color").is_dir() and (path / "intrinsic").is_dir():
            return load_export(path)
    return None


def discover(paths: list[Path], options: dict) -> list[SequenceSource]:
    """Each path is a .sens file, a scene folder, or a folder of scene folders (`scans/`)."""
    out = []
    for path in paths:
        path = Path(path).expanduser()
        if not path.exists():
            raise InputError(path, "no such file or folder")
        scene = _scene(path)
        if scene is not None:
            out.append(scene)
            continue
        subs = [s for s in (_scene(p) for p in sorted(path.iterdir()) if p.is_dir()) if s is not None] if path.is_dir() else []
        if not subs:
            raise InputError(path, "no ScanNet scene here (no .sens file, no exported color/ + intrinsic/ folders)")
        out.extend(subs)
    return out

"""KITTI raw, synced and rectified: date folders as unpacked from the raw-data zips.

`<date>/calib_cam_to_cam.txt` (`key: numbers` lines; `calib_time:` is a date whose value holds colons),
`<date>/calib_velo_to_cam.txt` (R, T: velodyne -> unrectified camera 0), and per drive
`<date>_drive_XXXX_sync/image_0X/timestamps.txt` (`YYYY-MM-DD HH:MM:SS.nnnnnnnnn`, one line per frame; stored as
seconds since midnight of the drive's day, which keeps every nanosecond) with
`image_0X/data/%010d.png`, and `velodyne_points/data/%010d.bin` (float32 x y z reflectance). The images are
rectified already: the camera of image_0X is `P_rect_0X` (K = its left 3x3) at size `S_rect_0X`.

One sequence per drive and camera. No poses. For the frames of the Eigen test split, native-resolution depth
projected from the velodyne scan goes to `depth_full` (camera z, the geometry) and, for camera 2, to
`depth_eigen` (the Eigen protocol's ground truth, made as monodepth2's export_gt_depth.py makes it, so that
published numbers are comparable); where KITTI's annotated depth maps
(`proj_depth/groundtruth/image_0X/%010d.png`, uint16, metres = value / 256) were unpacked into the drive
folder, they go to `depth_annotated`.
"""
from __future__ import annotations

import re
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path

import numpy as np

from .. import manifests
from .base import Camera, FrameData, FrameRef, InputError, Option, SequenceSource, fixed_triplet_dt
from .cameras import parse_cameras
from .files import check_frame_count, confine, file_size, input_folders, is_dir, is_file, listdir, read_bytes
from .images import read_rgb, read_uint16
from .texts import check_increasing, number_rows, parse_float, read_split_list, text_lines

NAME = "kitti"
VERSION = "4"  # 2: depth_eigen; 3: scene facts (test_scene); 4: depth_eigen float32 (lossless)
ENVIRONMENT = "outdoor"
DEFAULT_TRIPLET_DT = 0.1  # neighbouring frames at 10 Hz, as monodepth2 trains
default_triplet_dt = fixed_triplet_dt(DEFAULT_TRIPLET_DT)
READS = ("<date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt, <date>_drive_*_sync/image_0X/timestamps.txt + "
         "data/*.png, velodyne_points/data/*.bin, proj_depth/groundtruth/image_0X/*.png")
LICENCE = "CC BY-NC-SA 3.0 (KITTI's licence: non-commercial)"  # shown on the QA page (inspect --html)
CITATION = 'A. Geiger, P. Lenz, C. Stiller, R. Urtasun: Vision meets Robotics: The KITTI Dataset. IJRR 2013'
DEPTH_COST = "none for training; velodyne projection (Eigen test frames) and annotated PNGs where unpacked"
OPTIONS = (Option("cameras", "KITTI cameras to ingest, e.g. 2,3 (default 2)"),)

FPS = 10.0
DRIVE = re.compile(r"^\d{4}_\d\d_\d\d_drive_\d{4}_sync$")
TIME = re.compile(r"^(\d{4})-(\d\d)-(\d\d) (\d\d):(\d\d):(\d\d)(\.\d{1,9})?$")
SIDE = {"l": 2, "r": 3}  # split lists name the colour cameras by side
TEXT_KEYS = {"calib_time"}  # the only calibration values that are not numbers
MAX_VELO_BYTES = 64 << 20  # a real scan is ~2 MB; refuse absurd files before reading them
ANNOTATED_SCALE = 256.0


# --- calibration -------------------------------------------------------------------------------------


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """`key: v1 v2 ...` lines as float arrays (calib_time and other text keys left out)."""
    calib = {}
    for n, line in text_lines(path):
        if not line.strip():
            continue
        key, sep, value = line.partition(":")  # only the first colon: calib_time's value has more
        if not sep:
            raise InputError(path, f"expected `key: values`, found {line.strip()[:40]!r}", line=n)
        key = key.strip()
        if key not in TEXT_KEYS:
            calib[key] = np.array([parse_float(path, n, v) for v in value.split()])
    return calib


def calib_value(calib: dict[str, np.ndarray], path: Path, key: str, count: int) -> np.ndarray:
    """calib[key], which must hold `count` numbers."""
    if key not in calib:
        raise InputError(path, f"no {key} in the calibration")
    if calib[key].size != count:
        raise InputError(path, f"{key} has {calib[key].size} numbers, expected {count}")
    return calib[key]


def camera_of(date_dir: Path, cam: int) -> tuple[np.ndarray, tuple[int, int]]:
    """P_rect_0X (3x4) and the rectified image size (W, H) of camera `cam`."""
    path = date_dir / "calib_cam_to_cam.txt"
    calib = read_calib(path)
    P = calib_value(calib, path, f"P_rect_0{cam}", 12).reshape(3, 4)
    w, h = calib_value(calib, path, f"S_rect_0{cam}", 2)
    if w != int(w) or h != int(h) or not (0 < w * h <= 64_000_000):
        raise InputError(path, f"S_rect_0{cam} is not an image size: {w} {h}")
    return P, (int(w), int(h))


def velo_to_image(date_dir: Path, P_rect: np.ndarray) -> np.ndarray:
    """3x4 matrix taking homogeneous velodyne points to image pixels x depth: P_rect · R_rect_00 · [R|T]."""
    cam_path, velo_path = date_dir / "calib_cam_to_cam.txt", date_dir / "calib_velo_to_cam.txt"
    R_rect = np.eye(4)
    R_rect[:3, :3] = calib_value(read_calib(cam_path), cam_path, "R_rect_00", 9).reshape(3, 3)
    velo = read_calib(velo_path)
    velo_to_cam = np.eye(4)
    velo_to_cam[:3, :3] = calib_value(velo, velo_path, "R", 9).reshape(3, 3)
    velo_to_cam[:3, 3] = calib_value(velo, velo_path, "T", 3)
    return P_rect @ R_rect @ velo_to_cam


# --- frames --------------------------------------------------------------------------------------------


def read_timestamps(path: Path) -> np.ndarray:
    """timestamps.txt as seconds since midnight of the first line's day (float64), strictly increasing.

    The lines are nanosecond clock readings; since the Unix epoch a float64 keeps only ~0.2 µs of them, since
    midnight 7e-12 s, so every nanosecond and every frame interval is kept exactly (the sum is made in integer
    nanoseconds, rounded once). Drives of one day keep one clock, which KITTI's timestamps are (taken as UTC).
    """
    lines, nanos, day0 = [], [], None
    for n, (day, clock) in number_rows(path, 2):
        match = TIME.match(f"{day} {clock}")
        try:
            whole = datetime(*map(int, match.groups()[:6]), tzinfo=timezone.utc) if match else None
        except ValueError:
            whole = None
        if whole is None:
            raise InputError(path, f"not a time of the form YYYY-MM-DD HH:MM:SS.fraction: {day} {clock}", line=n)
        if day0 is None:
            day0 = whole.replace(hour=0, minute=0, second=0)
        fraction = (match.group(7) or ".")[1:]
        lines.append(n)
        nanos.append(int((whole - day0).total_seconds()) * 10 ** 9 + int(fraction.ljust(9, "0")))
    stamps = np.array(nanos, np.float64) / 1e9  # nanoseconds in a day < 2^53: exact before the one division
    check_increasing(path, lines, stamps)
    return stamps


def read_velodyne(path: Path) -> np.ndarray:
    """A scan as (N, 4) float32 x y z reflectance, little-endian as KITTI writes it."""
    size = file_size(path)
    if size % 16:
        raise InputError(path, f"size {size} bytes is not a whole number of points (16 bytes each)")
    if size > MAX_VELO_BYTES:
        raise InputError(path, f"size {size} bytes is larger than any velodyne scan")
    if str(path).find(":/") >= 0:  # an archive member: no file to map
        return np.frombuffer(read_bytes(str(path), MAX_VELO_BYTES), dtype="<f4").reshape(-1, 4)
    return np.fromfile(confine(path), dtype="<f4").reshape(-1, 4)


def project_depth(points: np.ndarray, P: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Sparse z-depth (H, W) float32 of velodyne points seen through P (3x4); 0 where no point lands.

    Points behind the camera are dropped, pixels are the rounded projections (pixel centres at integer
    coordinates), and where several points land on one pixel the nearest is kept.
    """
    W, H = size
    proj = np.c_[points[:, :3].astype(np.float64), np.ones(len(points))] @ P.T
    z = proj[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):  # NaN and inf points fail every test below
        u, v = proj[:, 0] / z, proj[:, 1] / z
        keep = (z > 0) & (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)
    u, v, z = np.round(u[keep]).astype(np.int64), np.round(v[keep]).astype(np.int64), z[keep]
    pixel = v * W + u
    order = np.lexsort((z, pixel))  # by pixel, nearest first within a pixel
    pixel, z = pixel[order], z[order]
    first = np.r_[True, pixel[1:] != pixel[:-1]]
    depth = np.zeros(H * W, np.float32)
    depth[pixel[first]] = z[first]
    return depth.reshape(H, W)


def eigen_depth(points: np.ndarray, P: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The Eigen protocol's ground truth (H, W) float32 of a scan: monodepth2's generate_depth_map with
    vel_depth=True, reproduced rule for rule (docs/FORMAT.md says how it differs from `depth_full`).

    The value is the point's velodyne x (forward), not its camera z; points with x < 0 are dropped (and
    nothing else: a point with x >= 0 behind the image plane still projects); the pixel is numpy's
    round-half-to-even of the projection minus 1 on both axes (KITTI's MATLAB devkit is 1-based); where several
    points share a key the smallest value goes to the pixel of the first of them. The key is monodepth2's
    sub2ind, v * (W - 1) + u - 1, which also pairs pixel (v, W - 1) with (v + 1, 0): two pixels outside the
    Garg crop, so no metric sees it, but kept for equality with published ground truth.
    """
    W, H = size
    pts = points[points[:, 0] >= 0].astype(np.float64)  # NaN x fails the test too
    proj = np.c_[pts[:, :3], np.ones(len(pts))] @ P.T
    with np.errstate(divide="ignore", invalid="ignore"):  # NaN and inf fail every bounds test below
        u, v = np.round(proj[:, 0] / proj[:, 2]) - 1, np.round(proj[:, 1] / proj[:, 2]) - 1
        keep = (u >= 0) & (v >= 0) & (u < W) & (v < H)
    u, v, value = u[keep].astype(np.int64), v[keep].astype(np.int64), pts[keep, 0]
    depth = np.zeros(H * W)
    pixel = v * W + u
    last = np.unique(pixel[::-1], return_index=True)[1]  # plain assignment: the last point on a pixel wins
    depth[pixel[::-1][last]] = value[::-1][last]
    key = v * (W - 1) + u - 1
    order = np.argsort(key, kind="stable")
    starts = np.flatnonzero(np.r_[True, key[order][1:] != key[order][:-1]])
    shared = np.diff(np.r_[starts, len(order)]) > 1
    if shared.any():
        smallest = np.minimum.reduceat(value[order], starts)
        depth[pixel[order[starts]][shared]] = smallest[shared]
    return np.maximum(depth, 0).astype(np.float32).reshape(H, W)


# --- standard splits ---------------------------------------------------------------------------------


def _split_rows(*parts: str) -> list[tuple[str, int, str]]:
    return read_split_list(manifests.split_file(*parts))


@lru_cache(maxsize=1)
def eigen_test() -> dict[str, set[int]]:
    """Drive folder name -> frame indices of camera 2 in the Eigen test split."""
    out: dict[str, set[int]] = {}
    for folder, frame, side in _split_rows("eigen", "test_files.txt"):
        if SIDE[side] == 2:
            out.setdefault(folder.rsplit("/", 1)[-1], set()).add(frame)
    return out


@lru_cache(maxsize=1)
def eigen_zhou() -> dict[tuple[str, int], dict[int, str]]:
    """(drive folder name, camera) -> {frame index: "train" | "val"} of the Eigen-Zhou split."""
    out: dict[tuple[str, int], dict[int, str]] = {}
    for split in ("train", "val"):
        for folder, frame, side in _split_rows("eigen_zhou", f"{split}_files.txt"):
            out.setdefault((folder.rsplit("/", 1)[-1], SIDE[side]), {})[frame] = split
    return out


# KITTI odometry's test sequences 09 and 10 are these raw drives (odometry devkit readme): the same scenes.
ODOMETRY_TEST_DRIVES = {"2011_09_30_drive_0033_sync": "09", "2011_09_30_drive_0034_sync": "10"}


def held_out(drive: str) -> str | None:
    """Why a drive is a test scene (of the Eigen depth split or, as a raw drive, of the odometry benchmark)."""
    if drive in eigen_test():
        return f"Eigen test drive {drive.removesuffix('_sync')}"
    if drive in ODOMETRY_TEST_DRIVES:
        return f"raw drive of KITTI odometry test sequence {ODOMETRY_TEST_DRIVES[drive]}"
    return None


# --- sequences -----------------------------------------------------------------------------------------


def load_sequence(drive: Path, cam: int, date_dir: Path | None = None) -> SequenceSource:
    date_dir = date_dir or drive.parent
    P, size = camera_of(date_dir, cam)
    image_dir = drive / f"image_0{cam}"
    stamps = read_timestamps(image_dir / "timestamps.txt")
    check_frame_count(image_dir / "timestamps.txt", len(stamps), image_dir / "data", ".png")
    frames = [FrameRef(float(t), str(image_dir / "data" / f"{i:010d}.png"), key=i) for i, t in enumerate(stamps)]
    test = eigen_test().get(drive.name, set()) if cam == 2 else set()
    test = {i for i in test if i < len(frames)}
    velo_P = velo_to_image(date_dir, P) if test else None
    annotated = drive / "proj_depth" / "groundtruth" / f"image_0{cam}"
    has_annotated = is_dir(annotated)

    def read(ref: FrameRef) -> FrameData:
        rgb = read_rgb(ref.source_rgb)
        if rgb.shape[1::-1] != size:
            raise InputError(ref.source_rgb, f"size {rgb.shape[1]}x{rgb.shape[0]}, S_rect_0{cam} says {size[0]}x{size[1]}")
        data = FrameData(rgb)
        if velo_P is not None:
            data.depth_full = np.zeros(size[::-1], np.float32)
            data.extra_depth["depth_eigen"] = np.zeros(size[::-1], np.float32)
            if ref.key in test:
                scan = read_velodyne(drive / "velodyne_points" / "data" / f"{ref.key:010d}.bin")
                data.depth_full = project_depth(scan, velo_P, size)
                data.extra_depth["depth_eigen"] = eigen_depth(scan, velo_P, size)
        if has_annotated:
            png = annotated / f"{ref.key:010d}.png"  # KITTI leaves out each drive's first and last 5 frames
            data.extra_depth["depth_annotated"] = (read_uint16(png, size).astype(np.float32) / ANNOTATED_SCALE
                                                   if is_file(png) else np.zeros(size[::-1], np.float32))
        return data

    # A drive of the Eigen test split is test as a whole (both cameras, every frame): no test scene in train.
    is_test = drive.name in eigen_test()
    return SequenceSource(
        name=f"{drive.name}_image_0{cam}", source=str(image_dir), camera=Camera(P[:, :3].copy(), size),
        environment=ENVIRONMENT, fps=FPS, frames=frames, read=read,
        splits={} if is_test else {i: s for i, s in eigen_zhou().get((drive.name, cam), {}).items() if i < len(frames)},
        default_split="test" if is_test else None,
        depth_full_size=size if velo_P is not None else None,
        extra_depth_sizes={**({"depth_eigen": size} if velo_P is not None else {}),
                           **({"depth_annotated": size} if has_annotated else {})},
        exact_depth=frozenset({"depth_eigen"}),
        extra_attrs={"kitti_drive": drive.name, "kitti_camera": cam}, test_scene=held_out(drive.name),
        folders=(str(drive),))  # images, velodyne and annotated depth: all the drive's


def _below(path: Path) -> list[Path]:
    """Folders one and two levels below `path` (an archive's top counts as a folder)."""
    first = [p for p in listdir(path) if is_dir(p)]
    return first + [q for p in first for q in listdir(p) if is_dir(q)]


def find_drives(paths: list[Path]) -> tuple[list[Path], dict[str, Path]]:
    """The drive folders and the date folders holding calibration (date -> folder) of the inputs: each path is a
    drive folder, a date folder, a root holding date folders, or an archive of any of them (KITTI publishes
    one zip per drive and one `<date>_calib.zip` per date, each holding `<date>/…`)."""
    found, calib = [], {}
    for path in input_folders(paths):
        if DRIVE.match(path.name):
            found.append(path)
            continue
        below = [path, *_below(path)]
        drives = [p for p in below if DRIVE.match(p.name)]
        dates = {p.name: p for p in below if is_file(p / "calib_cam_to_cam.txt")}
        if not drives and not dates:
            raise InputError(path, "no KITTI raw drive here (no <date>_drive_XXXX_sync folder in it or its subfolders)")
        found.extend(drives)
        for name, folder in dates.items():
            calib.setdefault(name, folder)
    if not found:
        raise InputError(paths[0], "no KITTI raw drive here (only calibration): give the drives' folders or zips too")
    return sorted(set(found), key=lambda p: p.name), calib


def date_folder(drive: Path, calib: dict[str, Path]) -> Path:
    """Where a drive's calibration lies: its own parent (an unpacked date folder), else the inputs' folder of
    that date (the date's calibration zip beside the drive's)."""
    if is_file(drive.parent / "calib_cam_to_cam.txt") or drive.parent.name not in calib:
        return drive.parent
    return calib[drive.parent.name]


def discover(paths: list[Path], options: dict) -> list[SequenceSource]:
    cams = parse_cameras(options.get("cameras"))
    drives, calib = find_drives(paths)
    return [load_sequence(drive, cam, date_folder(drive, calib)) for drive in drives for cam in cams]

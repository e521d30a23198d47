"""TUM RGB-D: sequence folders as unpacked from the benchmark's .tgz.

`rgb/<t>.png`, `depth/<t>.png` (16-bit, metres = value / 5000, 0 = missing), `rgb.txt` and `depth.txt`
(`timestamp filename`), `groundtruth.txt` (`timestamp tx ty tz qx qy qz qw`, camera-to-world, ~100 Hz), each
with `#` header lines. Depth is already registered to colour by the sensor driver.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .base import Camera, FrameData, FrameRef, InputError, Option, SequenceSource, fixed_triplet_dt
from .cameras import intrinsics_matrix, parse_intrinsics
from .files import find_folders, inside, is_file
from .images import read_rgb, read_uint16
from ..core.trajectory import latest_per_stamp
from .texts import nearest, number_rows, parse_float, read_table

NAME = "tum"
VERSION = "1"
ENVIRONMENT = "indoor"
DEFAULT_TRIPLET_DT = 1 / 3  # the original's 10 frames at 30 Hz
default_triplet_dt = fixed_triplet_dt(DEFAULT_TRIPLET_DT)
READS = "rgbd_dataset_freiburg*/ folders: rgb.txt, depth.txt, groundtruth.txt, rgb/*.png, depth/*.png"
LICENCE = "CC BY 4.0 (the TUM RGB-D benchmark's data licence)"  # shown on the QA page (inspect --html)
CITATION = 'J. Sturm, N. Engelhard, F. Endres, W. Burgard, D. Cremers: A Benchmark for the Evaluation of RGB-D SLAM Systems. IROS 2012'
DEPTH_COST = "16-bit PNG decode (~5 ms a frame), already registered by the sensor driver"
OPTIONS = (Option("intrinsics", "fx,fy,cx,cy for a sequence whose folder name names no freiburg camera"),)

NATIVE_SIZE = (640, 480)
DEPTH_SCALE = 5000.0
ASSOCIATE_MAX_DT = 0.02
GT_MAX_GAP = 0.05
QUATERNION_TOLERANCE = 0.01  # the files carry 4 decimals: real lengths are 1 within ~2e-4

# The benchmark's published calibrations (ROS default K for fr3, whose images are rectified already).
CALIBRATION = {
    "freiburg1": ((517.306408, 516.469215, 318.643040, 255.313989), (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)),
    "freiburg2": ((520.908620, 521.007327, 325.141442, 249.701764), (0.231222, -0.784899, -0.003257, -0.000105, 0.917205)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), None),
}


def camera_for(folder: Path, intrinsics: str | None) -> Camera:
    """The freiburg camera named by the folder, or --intrinsics; neither is an error."""
    if intrinsics:
        return Camera(intrinsics_matrix(*parse_intrinsics(intrinsics)), NATIVE_SIZE)
    match = re.search(r"freiburg([123])", folder.name)
    if not match:
        raise InputError(folder, "no freiburg1/2/3 in the folder name, so the camera is unknown: "
                                 "pass --intrinsics fx,fy,cx,cy")
    k, dist = CALIBRATION[f"freiburg{match.group(1)}"]
    return Camera(intrinsics_matrix(*k), NATIVE_SIZE, None if dist is None else np.array(dist))


def read_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """rgb.txt / depth.txt: timestamps and the files they name, which must lie inside the sequence folder (the
    listing's own folder), in time order; a repeated timestamp keeps its later line (`latest_per_stamp`)."""
    lines, stamps, files = [], [], []
    for n, (stamp, name) in number_rows(path, 2, commas=True):
        lines.append(n)
        stamps.append(parse_float(path, n, stamp))
        files.append(inside(path.parent, name, path, n))
    keep = latest_per_stamp(path, lines, stamps)
    return np.array(stamps, np.float64)[keep], [files[k] for k in keep]


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """groundtruth.txt: timestamps (N,) and rows tx ty tz qx qy qz qw (N, 7), each quaternion of unit length, in
    time order; a repeated timestamp keeps its later line (`latest_per_stamp`)."""
    lines, values = read_table(path, 8, commas=True)
    with np.errstate(over="ignore", invalid="ignore"):  # a norm that overflows is refused just below
        norms = np.sqrt(np.sum(values[:, 4:] ** 2, axis=1))
    bad = np.flatnonzero(~(np.abs(norms - 1) <= QUATERNION_TOLERANCE))
    if len(bad):
        q = " ".join(f"{v:g}" for v in values[bad[0], 4:])
        raise InputError(path, f"quaternion {q} is not of unit length (length {norms[bad[0]]:g})", line=int(lines[bad[0]]))
    values = values[latest_per_stamp(path, lines, values[:, 0])]
    return values[:, 0], values[:, 1:]


def interpolate_poses(gt_t: np.ndarray, gt: np.ndarray, t: np.ndarray, max_gap: float = GT_MAX_GAP) -> np.ndarray:
    """Camera-to-world (N, 4, 4) at times t: linear in translation, slerp in rotation; NaN across gaps."""
    out = np.full((len(t), 4, 4), np.nan)
    if len(gt_t) < 2:
        return out
    j = np.clip(np.searchsorted(gt_t, t, side="right"), 1, len(gt_t) - 1)
    i = j - 1
    ok = (t >= gt_t[0]) & (t <= gt_t[-1]) & (gt_t[j] - gt_t[i] <= max_gap)
    i, j, ts = i[ok], j[ok], t[ok]
    alpha = ((ts - gt_t[i]) / (gt_t[j] - gt_t[i]))[:, None]
    from scipy.spatial.transform import Rotation  # here: 0.15 s that every ingest paid (the registry imports all)

    r0, r1 = Rotation.from_quat(gt[i, 3:]), Rotation.from_quat(gt[j, 3:])
    rot = r0 * Rotation.from_rotvec((r0.inv() * r1).as_rotvec() * alpha)
    poses = np.tile(np.eye(4), (len(ts), 1, 1))
    poses[:, :3, :3] = rot.as_matrix()
    poses[:, :3, 3] = (1 - alpha) * gt[i, :3] + alpha * gt[j, :3]
    out[ok] = poses
    return out


def associate(t_rgb: np.ndarray, t_depth: np.ndarray, max_dt: float = ASSOCIATE_MAX_DT) -> np.ndarray:
    """Index of the nearest depth frame for each rgb frame, -1 where none lies within max_dt."""
    return nearest(t_depth, t_rgb, max_dt)


def load_sequence(folder: Path, intrinsics: str | None = None) -> SequenceSource:
    camera = camera_for(folder, intrinsics)
    t_rgb, rgb_files = read_list(folder / "rgb.txt")
    if not len(t_rgb):
        raise InputError(folder / "rgb.txt", "lists no frames")
    t_depth, depth_files = read_list(folder / "depth.txt")
    gt_t, gt = read_groundtruth(folder / "groundtruth.txt")
    poses = interpolate_poses(gt_t, gt, t_rgb)
    depth_of = associate(t_rgb, t_depth)
    frames = [FrameRef(float(t), f, poses[k], key=None if depth_of[k] < 0 else depth_files[depth_of[k]])
              for k, (t, f) in enumerate(zip(t_rgb, rgb_files))]

    def read(ref: FrameRef) -> FrameData:
        rgb = read_rgb(ref.source_rgb)
        if rgb.shape[1::-1] != NATIVE_SIZE:
            raise InputError(ref.source_rgb, f"size {rgb.shape[1]}x{rgb.shape[0]}, TUM frames are 640x480")
        if ref.key is None:
            return FrameData(rgb, np.zeros(rgb.shape[:2], np.float32))
        depth = read_uint16(ref.key, NATIVE_SIZE).astype(np.float32) / DEPTH_SCALE
        return FrameData(rgb, depth)

    return SequenceSource(name=folder.name, source=str(folder), camera=camera, environment=ENVIRONMENT, fps=30.0,
                          frames=frames, read=read, has_depth=True, has_pose=True)


def find_sequences(paths: list[Path]) -> list[Path]:
    """Each path is a sequence folder (holding rgb.txt) or a folder of them."""
    return find_folders(paths, lambda p: is_file(p / "rgb.txt"),
                        "no TUM sequence here (no rgb.txt in it or in its subfolders)")


def discover(paths: list[Path], options: dict) -> list[SequenceSource]:
    return [load_sequence(folder, options.get("intrinsics")) for folder in find_sequences(paths)]

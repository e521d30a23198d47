"""KITTI odometry: the `dataset/` folder as unpacked from the odometry zips (colour, calibration, poses), or the
zips themselves, given together: each holds its part of dataset/ and they are read as the one tree they unpack
into (adapters/overlay.py).

`sequences/XX/image_2/%06d.png` (and image_3), `sequences/XX/calib.txt` (`P0:` ... `P3:`, `Tr:`: 12 numbers
each, rectified projections of the four cameras in camera 0's frame), `sequences/XX/times.txt` (seconds, one
line per frame), and for sequences 00-10 `poses/XX.txt`: one row per frame, a 3x4 row-major camera-to-world
matrix of camera 0 (the first row is the identity, so the world is camera 0 at frame 0).

The poses are camera 0's but the images are camera 2's (or 3's). P_c = K_c [I | t_c] with t_c = K_c^-1 P_c[:, 3]
(t_x is P_c[0,3]/fx when t_z is 0): a point X in camera 0's frame is X + t_c in camera c's, so camera c's
camera-to-world pose is pose_0 @ [I | -t_c]. Stored poses are those of the stored camera, in camera 0's world.
"""
from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path

import numpy as np

from .. import manifests
from .base import Camera, FrameData, FrameRef, InputError, Option, SequenceSource, fixed_triplet_dt
from .cameras import parse_cameras
from .files import check_frame_count, input_folders, is_dir, listdir
from .images import read_rgb
from .overlay import Overlay
from ..core.trajectory import check_rotations
from .texts import check_increasing, number_rows, parse_float, read_split_list, read_table

NAME = "kitti-odometry"
VERSION = "2"  # 2: scene facts (test_scene, derived_from)
ENVIRONMENT = "outdoor"
DEFAULT_TRIPLET_DT = 0.1  # neighbouring frames at 10 Hz
default_triplet_dt = fixed_triplet_dt(DEFAULT_TRIPLET_DT)
READS = "dataset/sequences/XX/{calib.txt,times.txt,image_2/*.png}, dataset/poses/XX.txt"
LICENCE = "CC BY-NC-SA 3.0 (KITTI's licence: non-commercial)"  # shown on the QA page (inspect --html)
CITATION = 'A. Geiger, P. Lenz, R. Urtasun: Are we ready for Autonomous Driving? The KITTI Vision Benchmark Suite. CVPR 2012'
DEPTH_COST = "none"
OPTIONS = (Option("cameras", "KITTI cameras to ingest, e.g. 2,3 (default 2)"),)

FPS = 10.0
SEQUENCE = re.compile(r"^\d\d$")
TEST_LISTS = {"09": "test_files_09.txt", "10": "test_files_10.txt"}  # the pose table's sequences
# The KITTI raw drive (and its frame range) each posed sequence was cut from, per the odometry devkit. Several
# are Eigen test drives (00, 04, 05, 07): test scenes too, so that a mix keeps them out of depth training.
RAW_DRIVES = {
    "00": ("2011_10_03_drive_0027_sync", 0, 4540), "01": ("2011_10_03_drive_0042_sync", 0, 1100),
    "02": ("2011_10_03_drive_0034_sync", 0, 4660), "03": ("2011_09_26_drive_0067_sync", 0, 800),
    "04": ("2011_09_30_drive_0016_sync", 0, 270), "05": ("2011_09_30_drive_0018_sync", 0, 2760),
    "06": ("2011_09_30_drive_0020_sync", 0, 1100), "07": ("2011_09_30_drive_0027_sync", 0, 1100),
    "08": ("2011_09_30_drive_0028_sync", 1100, 5170), "09": ("2011_09_30_drive_0033_sync", 0, 1590),
    "10": ("2011_09_30_drive_0034_sync", 0, 1200),
}


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """calib.txt: `P0: 12 numbers` ... `Tr: 12 numbers`, as (3, 4) arrays by key."""
    calib = {}
    for n, fields in number_rows(path, 13):
        key = fields[0]
        if not key.endswith(":"):
            raise InputError(path, f"expected `KEY: 12 numbers`, found {key!r} first", line=n)
        calib[key[:-1]] = np.array([parse_float(path, n, v) for v in fields[1:]]).reshape(3, 4)
    return calib


def projection(path: Path, cam: int) -> np.ndarray:
    """P_cam (3x4) from calib.txt, which must be a rectified projection K [I | t]."""
    calib = read_calib(path)
    if f"P{cam}" not in calib:
        raise InputError(path, f"no P{cam}: in the calibration")
    P = calib[f"P{cam}"]
    if not (P[0, 0] > 0 and P[1, 1] > 0 and P[2, 2] == 1 and not P[1, 0] and not P[2, 0] and not P[2, 1]):
        raise InputError(path, f"P{cam} is not a rectified projection K [I | t]: {P.ravel().tolist()}")
    return P


def camera_offset(P: np.ndarray) -> np.ndarray:
    """Camera c's pose in camera 0's frame (4x4, camera-to-camera-0) from its rectified projection P_c."""
    t = np.linalg.solve(P[:, :3], P[:, 3])
    T = np.eye(4)
    T[:3, 3] = -t
    return T


def read_times(path: Path) -> np.ndarray:
    lines, values = read_table(path, 1)
    check_increasing(path, lines, values[:, 0])
    return values[:, 0].copy()


def read_poses(path: Path) -> np.ndarray:
    """poses/XX.txt: (N, 4, 4) camera-to-world of camera 0; every rotation must be one."""
    lines, values = read_table(path, 12)
    poses = np.tile(np.eye(4), (len(values), 1, 1))
    poses[:, :3] = values.reshape(-1, 3, 4)
    check_rotations(path, lines, poses[:, :3, :3])
    return poses


@lru_cache(maxsize=None)
def held_out_frames(seq: str) -> frozenset[int]:
    if seq not in TEST_LISTS:
        return frozenset()
    return frozenset(frame for _, frame, _ in read_split_list(manifests.split_file("odom", TEST_LISTS[seq])))


@lru_cache(maxsize=1)
def eigen_test_drives() -> frozenset[str]:
    """The raw drives of the Eigen depth test split (its list's folder names)."""
    return frozenset(folder.rsplit("/", 1)[-1] for folder, _, _ in read_split_list(manifests.split_file("eigen", "test_files.txt")))


def held_out(seq: str) -> str | None:
    """Why a sequence is a test scene: an odometry test sequence, or cut from an Eigen test drive."""
    if seq in TEST_LISTS:
        return f"KITTI odometry test sequence {seq}"
    raw = RAW_DRIVES.get(seq)
    if raw and raw[0] in eigen_test_drives():
        return f"cut from Eigen test drive {raw[0].removesuffix('_sync')}"
    return None


def load_sequence(seqs: Overlay, poses_dir: Overlay, seq: str, cam: int) -> SequenceSource:
    """Sequence `seq` of the sequences/ folders `seqs` (one, or the zips' parts of it) with its poses from the
    poses/ folders `poses_dir` (none for 11-21)."""
    calib, times = seqs.file(f"{seq}/calib.txt"), seqs.file(f"{seq}/times.txt")
    P = projection(calib, cam)
    offset = camera_offset(P)
    stamps = read_times(times)
    image_dir = seqs.only_folder(f"{seq}/image_{cam}")
    check_frame_count(times, len(stamps), image_dir, ".png")
    files = [str(image_dir / f"{i:06d}.png") for i in range(len(stamps))]
    first = read_rgb(files[0])  # the calibration gives no image size; the first frame does
    size = (first.shape[1], first.shape[0])
    poses = None
    if poses_dir.is_file(f"{seq}.txt"):
        pose_path = poses_dir.file(f"{seq}.txt")
        poses = read_poses(pose_path)
        if len(poses) != len(stamps):
            raise InputError(pose_path, f"{len(poses)} poses for the {len(stamps)} frames of {times}")
        poses = poses @ offset
    frames = [FrameRef(float(t), f, None if poses is None else poses[i]) for i, (t, f) in enumerate(zip(stamps, files))]

    def read(ref: FrameRef) -> FrameData:
        rgb = read_rgb(ref.source_rgb)
        if rgb.shape[1::-1] != size:
            raise InputError(ref.source_rgb, f"size {rgb.shape[1]}x{rgb.shape[0]}, frame 0 is {size[0]}x{size[1]}")
        return FrameData(rgb)

    raw = RAW_DRIVES.get(seq)
    test = held_out_frames(seq)
    return SequenceSource(
        name=f"{seq}_image_{cam}", source=str(image_dir), camera=Camera(P[:, :3].copy(), size),
        environment=ENVIRONMENT, fps=FPS, frames=frames, read=read, has_pose=poses is not None,
        # 09 and 10 are test as a whole: the lists name their frames, the scene rule takes the rest too.
        splits={i: "test" for i in test if i < len(frames)}, default_split="test" if test else None,
        extra_attrs={"kitti_sequence": seq, "kitti_camera": cam,
                     **({"kitti_raw_drive": raw[0], "kitti_raw_frames": list(raw[1:])} if raw else {})},
        test_scene=held_out(seq), derived_from=(f"kitti/{raw[0]}",) if raw else ())


def _parts(path: Path) -> tuple[list[Path], list[Path], set[str] | None]:
    """(sequences/ folders, poses/ folders, the sequences it names or None for all) of one input: the dataset
    folder, a folder holding dataset/ (a published zip's top), its sequences/ folder, or one sequence folder."""
    if SEQUENCE.match(path.name) and path.parent.name == "sequences":
        return [path.parent], [path.parent.parent / "poses"], {path.name}
    if not is_dir(path / "sequences") and not is_dir(path / "poses") and is_dir(path / "dataset"):
        path = path / "dataset"  # the zips hold dataset/
    if is_dir(path / "sequences") or is_dir(path / "poses"):
        return [p for p in (path / "sequences",) if is_dir(p)], [p for p in (path / "poses",) if is_dir(p)], None
    if any(SEQUENCE.match(p.name) and is_dir(p) for p in listdir(path)):  # the sequences/ folder itself
        return [path], [path.parent / "poses"], None
    raise InputError(path, "no KITTI odometry sequence here (no sequences/XX folders)")


def find_sequences(paths: list[Path]) -> tuple[Overlay, Overlay, list[str]]:
    """The sequences/ and poses/ folders of the inputs, each read as one tree (KITTI publishes dataset/ as
    several zips that unpack over one another: colour, grey, calibration, poses), and the sequences to read:
    those named, and those whose images (an image_X folder) an input holds; the calibration zip's folders of
    all 22 add what they hold to those, never a sequence of their own."""
    seq_dirs, pose_dirs, names, bare = [], [], set(), False
    inputs = list(input_folders(paths))
    for path in inputs:
        seqs, poses, only = _parts(path)
        seq_dirs += seqs
        pose_dirs += poses
        for folder in (p for s in seqs for p in listdir(s) if SEQUENCE.match(p.name) and is_dir(p)):
            if only is None or folder.name in only:
                imaged = any(p.name.startswith("image_") and is_dir(p) for p in listdir(folder))
                names |= {folder.name} if imaged or only is not None else set()
                bare |= not imaged
    if not names:
        raise InputError(inputs[0], "no KITTI odometry sequence here (no sequences/XX folders" +
                         (" with images: give the colour or grey zip too)" if bare else ")"))
    return Overlay(seq_dirs), Overlay(pose_dirs), sorted(names)


def discover(paths: list[Path], options: dict) -> list[SequenceSource]:
    cams = parse_cameras(options.get("cameras"))
    seqs, poses, names = find_sequences(paths)
    return [load_sequence(seqs, poses, name, cam) for name in names for cam in cams]

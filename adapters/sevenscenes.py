"""Microsoft 7-Scenes: `<scene>/seq-XX/frame-%06d.{color.png,depth.png,pose.txt}` with `<scene>/TrainSplit.txt`
and `TestSplit.txt` (`sequenceN` a line, CRLF).

Colour 640x480 (`.color.png`; `.color.jpg` is read too), depth 16-bit millimetres (65535 = invalid),
pose.txt a 4x4 camera-to-world matrix (tabs, CRLF, 3-digit exponents). Kinect v1 at 30 Hz; f = 585,
c = (320, 240). The depth is not registered to colour in reality (the two Kinect cameras sit ~2.5 cm apart and
the dataset ships no calibration between them); it is stored as if it were, an approximation of ~2.5 cm
parallax. Splits come from the scene's own lists, by sequence.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .base import Camera, FrameData, FrameRef, InputError, SequenceSource, fixed_triplet_dt
from .cameras import intrinsics_matrix
from .files import input_folders, is_dir, is_file, listdir
from .images import read_rgb, read_uint16
from .texts import parse_float, read_number_rows

NAME = "7scenes"
VERSION = "1"
ENVIRONMENT = "indoor"
DEFAULT_TRIPLET_DT = 1 / 3
default_triplet_dt = fixed_triplet_dt(DEFAULT_TRIPLET_DT)
READS = "<scene>/seq-XX/frame-*.color.png|jpg, .depth.png, .pose.txt; <scene>/TrainSplit.txt, TestSplit.txt"
LICENCE = "Microsoft Research's 7-Scenes licence (non-commercial use)"  # shown on the QA page (inspect --html)
CITATION = 'J. Shotton, B. Glocker, C. Zach, S. Izadi, A. Criminisi, A. Fitzgibbon: Scene Coordinate Regression Forests for Camera Relocalization in RGB-D Images. CVPR 2013'
DEPTH_COST = "16-bit PNG decode (~5 ms a frame), stored as registered (no calibration ships)"
OPTIONS = ()

NATIVE_SIZE = (640, 480)
FPS = 30.0
K = intrinsics_matrix(585.0, 585.0, 320.0, 240.0)
INVALID_DEPTH = 65535
SPLIT_FILES = (("TrainSplit.txt", "train"), ("TestSplit.txt", "test"))
_FRAME = re.compile(r"^frame-(\d{6})\.pose\.txt$")
_SEQ = re.compile(r"^seq-(\d+)$")


def read_pose(path: str | Path) -> np.ndarray:
    """A 7-Scenes pose.txt: 4 rows of 4 numbers, camera-to-world, bottom row 0 0 0 1."""
    rows = read_number_rows(path, 4)
    if len(rows) != 4:
        raise InputError(path, f"expected a 4x4 matrix (4 rows of 4 numbers), found {len(rows)} rows")
    pose = np.array([[parse_float(path, n, v) for v in fields] for n, fields in rows])
    if not np.allclose(pose[3], [0, 0, 0, 1], atol=1e-6):
        raise InputError(path, "bottom row is not 0 0 0 1: not a rigid camera-to-world matrix", line=rows[3][0])
    return pose


def read_split_sequences(path: Path) -> list[int]:
    """TrainSplit.txt / TestSplit.txt: sequence numbers from `sequenceN` lines."""
    out = []
    for n, fields in read_number_rows(path, 1):
        m = re.fullmatch(r"sequence(\d+)", fields[0])
        if not m:
            raise InputError(path, f"expected `sequenceN`, found {fields[0]!r}", line=n)
        out.append(int(m.group(1)))
    return out


def scene_splits(scene: Path) -> dict[int, str]:
    """Sequence number -> split, from the scene's lists (a sequence in both is an error)."""
    splits: dict[int, str] = {}
    for name, split in SPLIT_FILES:
        if is_file(scene / name):
            for seq in read_split_sequences(scene / name):
                if splits.get(seq, split) != split:
                    raise InputError(scene / name, f"sequence{seq} is in both TrainSplit.txt and TestSplit.txt")
                splits[seq] = split
    return splits


def read_depth(path: str | Path) -> np.ndarray:
    mm = read_uint16(path, NATIVE_SIZE)
    return np.where(mm == INVALID_DEPTH, 0, mm).astype(np.float32) / np.float32(1000.0)


def load_sequence(folder: Path, split: str | None, scene: str | None = None) -> SequenceSource:
    """One seq-XX folder; `scene` is its scene's name where the folder is not its child (inside seq-XX.zip)."""
    numbers = sorted(int(m.group(1)) for m in (_FRAME.match(p.name) for p in listdir(folder)) if m)
    if not numbers:
        raise InputError(folder, "no frame-*.pose.txt files")
    frames = []
    for i in numbers:
        stem = folder / f"frame-{i:06d}"
        color = stem.with_name(stem.name + ".color.png")
        if not is_file(color):
            color = stem.with_name(stem.name + ".color.jpg")
        if not is_file(color):
            raise InputError(stem.with_name(stem.name + ".color.png"), "file is missing")
        frames.append(FrameRef(i / FPS, str(color), read_pose(stem.with_name(stem.name + ".pose.txt")),
                               key=str(stem.with_name(stem.name + ".depth.png"))))

    def read(ref: FrameRef) -> FrameData:
        rgb = read_rgb(ref.source_rgb)
        if rgb.shape[1::-1] != NATIVE_SIZE:
            raise InputError(ref.source_rgb, f"size {rgb.shape[1]}x{rgb.shape[0]}, 7-Scenes frames are 640x480")
        return FrameData(rgb, read_depth(ref.key))

    return SequenceSource(name=f"{scene or folder.parent.name}_{folder.name}", source=str(folder),
                          camera=Camera(K, NATIVE_SIZE), environment=ENVIRONMENT, fps=FPS, frames=frames, read=read,
                          has_depth=True, has_pose=True, default_split=split,
                          extra_attrs={"depth_registration": "none (stored as registered)"})


def _seq_folders(scene: Path) -> list[Path]:
    """The scene's seq-XX folders, unpacked or as published: `seq-XX.zip` (mounted, `seq-XX.zip:`) holding
    `seq-XX/`."""
    found = []
    for p in listdir(scene):
        if p.name.endswith(".zip:") and _SEQ.match(p.name[:-5]) and is_dir(p / p.name[:-5]):
            found.append(p / p.name[:-5])
        elif _SEQ.match(p.name) and is_dir(p):
            found.append(p)
    return sorted(found, key=lambda p: int(p.name[4:]))


def load_scene(scene: Path) -> list[SequenceSource]:
    splits = scene_splits(scene)
    return [load_sequence(seq, splits.get(int(seq.name[4:])), scene.name) for seq in _seq_folders(scene)]


def discover(paths: list[Path], options: dict) -> list[SequenceSource]:
    """Each path is a seq-XX folder, a scene folder (holding seq-XX/), or the folder of scenes."""
    out = []
    for path in input_folders(paths):
        if _SEQ.match(path.name):
            out.append(load_sequence(path, scene_splits(path.parent).get(int(path.name[4:]))))
        elif _seq_folders(path):
            out.extend(load_scene(path))
        else:
            scenes = [p for p in listdir(path) if is_dir(p) and _seq_folders(p)]
            # a scene's zip (`office.zip:`) holds the scene folder
            scenes += [q for p in listdir(path) if p.name.endswith(":") for q in listdir(p) if _seq_folders(q)]
            if not scenes:
                raise InputError(path, "no 7-Scenes scene here (no seq-XX folders in it or its subfolders)")
            for scene in scenes:
                out.extend(load_scene(scene))
    return out

"""Málaga Urban Dataset: the extract folders as unpacked from their zips (left camera of the stereo pair).

`malaga-urban-dataset-extract-XX/malaga-urban-dataset-extract-XX_rectified_<W>x<H>_Images/` holds
`img_CAMERA1_<unix time>_left.jpg` and `..._right.jpg` at ~20 Hz; the time is the file name's only record of
it. `camera_params_rectified_a=0_<W>x<H>.txt` beside the folder is an MRPT INI file (`[CAMERA_PARAMS_LEFT]`,
`fx=`, `fy=`, `cx=`, `cy=`, optionally `resolution=[W H]`, `//` comments); the images are rectified, so no
distortion. No depth and no 6-DoF poses (GPS/IMU only).
"""
from __future__ import annotations

import configparser
import re
from functools import lru_cache
from pathlib import Path

import numpy as np

from .. import manifests
from .base import Camera, FrameData, FrameRef, InputError, SequenceSource, fixed_triplet_dt
from .cameras import intrinsics_matrix
from .files import input_folders, is_dir, listdir
from .images import read_rgb
from .texts import parse_float, read_split_list, read_text

NAME = "malaga"
VERSION = "1"
ENVIRONMENT = "outdoor"
DEFAULT_TRIPLET_DT = 0.1  # two frames at 20 Hz: the motion of KITTI's 0.1 s step at the same driving speeds
default_triplet_dt = fixed_triplet_dt(DEFAULT_TRIPLET_DT)
READS = ("malaga-urban-dataset-extract-XX/: *_rectified_<W>x<H>_Images/img_CAMERA1_<t>_left.jpg, "
         "camera_params_rectified_a=0_<W>x<H>.txt")
LICENCE = "the terms on the Malaga Urban Dataset's page (MAPIR group, University of Malaga)"  # shown on the QA page (inspect --html)
CITATION = 'J.-L. Blanco-Claraco, F.-A. Moreno-Duenas, J. Gonzalez-Jimenez: The Malaga Urban Dataset: High-rate Stereo and Lidars in a realistic urban scenario. IJRR 2014'
DEPTH_COST = "none"
OPTIONS = ()

FPS = 20.0
EXTRACT = re.compile(r"^malaga-urban-dataset-extract-\d\d$")
# The zips unpack to `<extract>_rectified_1024x768_Images`; the extracts' README names them
# `<extract>_rectified_a=0_1024x768_Images`, as the camera-params files are named: both are read.
IMAGES = re.compile(r"_rectified_(?:a=0_)?(\d+)x(\d+)_Images$")
LEFT = re.compile(r"^img_CAMERA1_(\d+(?:\.\d+)?)_left\.jpg$")
SECTIONS = ("CAMERA_PARAMS_LEFT", "CAMERA_LEFT")  # MRPT's stereo name, and the one some releases use


def read_params(path: Path, size: tuple[int, int]) -> np.ndarray:
    """K of the left camera from the rectified camera-params INI file, for images of `size`."""
    parser = configparser.ConfigParser(comment_prefixes=("%", "#", ";", "//"), inline_comment_prefixes=("//",),
                                       strict=True, interpolation=None)
    text = read_text(path)
    try:
        parser.read_string(text, source=str(path))
    except configparser.Error as exc:
        raise InputError(path, str(exc).splitlines()[0], line=getattr(exc, "lineno", None)) from None
    section = next((s for s in SECTIONS if parser.has_section(s)), None)
    if section is None:
        raise InputError(path, f"no [{SECTIONS[0]}] section")
    values = {}
    for key in ("fx", "fy", "cx", "cy"):
        if key not in parser[section]:
            raise InputError(path, f"no {key}= in [{section}]")
        values[key] = parse_float(path, _line_of(text, section, key), parser[section][key].strip())
    if "resolution" in parser[section]:
        given = parser[section]["resolution"].strip()
        line = _line_of(text, section, "resolution")
        resolution = tuple(int(parse_float(path, line, v)) for v in given.strip("[]").split())
        if resolution != size:
            raise InputError(path, f"resolution {given} differs from the {size[0]}x{size[1]} images beside it", line=line)
    return intrinsics_matrix(values["fx"], values["fy"], values["cx"], values["cy"])


def _line_of(text: str, section: str, key: str) -> int | None:
    """The line of `key =` (or `key:`) in [section]: configparser keeps no line numbers for values."""
    current = None
    for n, line in enumerate(text.split("\n"), start=1):
        stripped = line.strip()
        if stripped.startswith("[") and "]" in stripped:
            current = stripped[1:stripped.index("]")]
        elif current == section and stripped.split("=", 1)[0].split(":", 1)[0].strip().lower() == key:
            return n
    return None


def image_folder(extract: Path) -> tuple[Path, tuple[int, int]]:
    """The rectified image folder of an extract (the largest, where several resolutions were unpacked)."""
    found = []
    for p in listdir(extract):
        match = IMAGES.search(p.name)
        if match and is_dir(p):
            found.append(((int(match.group(1)), int(match.group(2))), p))
    if not found:
        raise InputError(extract, "no *_rectified_<W>x<H>_Images folder in this extract")
    size, folder = max(found, key=lambda f: f[0][0] * f[0][1])
    return folder, size


def left_frames(folder: Path) -> tuple[list[float], list[str]]:
    """Times (from the names) and paths of the left images, in time order."""
    named = []
    for p in listdir(folder):
        match = LEFT.match(p.name)
        if match:
            named.append((float(match.group(1)), str(p)))
    if not named:
        raise InputError(folder, "no img_CAMERA1_<time>_left.jpg images")
    named.sort()
    stamps = [t for t, _ in named]
    for i in range(1, len(stamps)):
        if stamps[i] <= stamps[i - 1]:
            raise InputError(named[i][1], f"time {stamps[i]:.6f} repeats another image's")
    return stamps, [p for _, p in named]


@lru_cache(maxsize=1)
def simvodis_splits() -> dict[str, dict[int, str]]:
    """Extract folder name -> {frame position: "train" | "val"}, from SimVODIS's lists.

    The lists name `Malaga/<extract>_left <index>`, the index being the position in the extract's time-sorted
    left images (how SimVODIS numbered them when it exported the frames).
    """
    out: dict[str, dict[int, str]] = {}
    for split in ("train", "val"):
        path = manifests.split_file("simvodis", "malaga", f"{split}_files.txt")
        for folder, frame, _ in read_split_list(path):
            out.setdefault(Path(folder).name.removesuffix("_left"), {})[frame] = split
    return out


def load_sequence(extract: Path) -> SequenceSource:
    folder, size = image_folder(extract)
    K = read_params(extract / f"camera_params_rectified_a=0_{size[0]}x{size[1]}.txt", size)
    stamps, files = left_frames(folder)
    frames = [FrameRef(t, f) for t, f in zip(stamps, files)]

    def read(ref: FrameRef) -> FrameData:
        rgb = read_rgb(ref.source_rgb)
        if rgb.shape[1::-1] != size:
            raise InputError(ref.source_rgb, f"size {rgb.shape[1]}x{rgb.shape[0]}, its folder says {size[0]}x{size[1]}")
        return FrameData(rgb)

    splits = {i: s for i, s in simvodis_splits().get(extract.name, {}).items() if i < len(frames)}
    return SequenceSource(name=extract.name, source=str(folder), camera=Camera(K, size), environment=ENVIRONMENT,
                          fps=FPS, frames=frames, read=read, splits=splits)


def find_extracts(paths: list[Path]) -> list[Path]:
    """Each path is an extract folder or a folder of them."""
    found = []
    for path in input_folders(paths):
        if EXTRACT.match(path.name):
            found.append(path)
            continue
        # an extract's zip holds the extract's folder
        entries = [q for p in listdir(path) for q in (listdir(p) if p.name.endswith(":") else [p])]
        extracts = sorted(p for p in entries if EXTRACT.match(p.name) and is_dir(p))
        if not extracts:
            raise InputError(path, "no malaga-urban-dataset-extract-XX folder here")
        found.extend(extracts)
    return sorted(set(found), key=lambda p: p.name)


def discover(paths: list[Path], options: dict) -> list[SequenceSource]:
    return [load_sequence(extract) for extract in find_extracts(paths)]

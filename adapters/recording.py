"""What custom recordings (video files, image folders) share: the camera the user describes, the
environment-dependent triplet step and the motion-filter threshold. Used by the video and folder adapters,
which may not import each other.
"""
from __future__ import annotations

import json
import math
import os
import re
import sys
from pathlib import Path
from typing import Callable
from xml.etree import ElementTree

import numpy as np
import yaml

from .base import Camera, InputError, Option
from .cameras import intrinsics_matrix, parse_intrinsics
from ..core.errors import UsageError
from ..core.inputs import regular

TRIPLET_DT = {"outdoor": 0.1, "indoor": 1 / 3}  # KITTI's and TUM's steps: cars move fast, hands slowly
DEFAULT_MIN_FLOW = 1.0  # stored pixels; measured in benchmarks/RESULTS.md (video)
DEFAULT_ENVIRONMENT = "outdoor"


def recording_options(*own: Option) -> tuple[Option, ...]:
    """The options of a custom-recording adapter: how the camera is described, the adapter's `own`, then the
    environment and the motion-filter threshold."""
    return (
        Option("intrinsics", "fx,fy,cx,cy in source pixels"),
        Option("calib", "OpenCV YAML/XML (camera_matrix, distortion_coefficients) or JSON (K, dist)", Path),
        Option("fov", "horizontal field of view in degrees (approximate K, principal point at the centre)", float),
        *own,
        Option("environment", "indoor | outdoor (default outdoor): depth scale and triplet step"),
        Option("min_flow", f"drop triplets moving fewer pixels than this to a neighbour (default {DEFAULT_MIN_FLOW})",
               float),
    )


def natural_key(text: str) -> list:
    """Sort key putting frame_2 before frame_10."""
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", text)]


def safe_name(text: str, fallback: str) -> str:
    """`text` usable as a store group name ([A-Za-z0-9._-], not starting with . or _)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", text).lstrip("_.") or fallback


def sequence_names(paths: list[Path], name: Callable[[Path], str], longer: Callable[[Path, str], str]) -> list[str]:
    """One sequence name per input: `name(path)`, or `longer(path, name)` where two inputs share a name; an
    InputError where they would still share one."""
    first = [name(p) for p in paths]
    names = [n if first.count(n) == 1 else longer(p, n) for n, p in zip(first, paths)]
    for i, n in enumerate(names):
        if names.count(n) > 1:
            raise InputError(paths[i], f"another input would also be sequence {n!r}; rename one of them")
    return names


def environment_of(options: dict) -> str:
    env = options.get("environment") or DEFAULT_ENVIRONMENT
    if env not in TRIPLET_DT:
        raise UsageError(f"--environment must be indoor or outdoor, got {env!r}")
    return env


def default_triplet_dt(options: dict) -> float:
    """The triplet step when --triplet-dt is not given: it depends on --environment."""
    return TRIPLET_DT[environment_of(options)]


def min_flow_of(options: dict) -> float:
    value = options.get("min_flow")
    value = DEFAULT_MIN_FLOW if value is None else float(value)
    if not np.isfinite(value) or value < 0:
        raise UsageError(f"--min-flow must be 0 or more pixels, got {value}")
    return value


MAX_CALIB_BYTES = 1_000_000
CALIB_KEYS = {  # names OpenCV's calibration sample, ROS camera_info files and plain JSON use
    "K": ("camera_matrix", "K"), "dist": ("distortion_coefficients", "dist", "D"),
    "width": ("image_width", "width"), "height": ("image_height", "height"),
}


def user_camera(size: tuple[int, int], options: dict, source: str | os.PathLike) -> Camera:
    """The camera of frames of `size` (W, H) from exactly one of the options intrinsics, calib, fov."""
    given = [k for k in ("intrinsics", "calib", "fov") if options.get(k) is not None]
    if not given:
        raise InputError(source, "the camera is unknown: pass --intrinsics fx,fy,cx,cy (source pixels), "
                                 "--calib FILE (OpenCV YAML/XML or JSON) or --fov DEGREES (horizontal, approximate)")
    if len(given) > 1:
        raise UsageError(f"give one of --intrinsics, --calib, --fov, not {' and '.join('--' + g for g in given)}")
    if given[0] == "intrinsics":
        K = intrinsics_matrix(*parse_intrinsics(options["intrinsics"]))
        if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
            raise UsageError(f"--intrinsics wants positive focal lengths, got {options['intrinsics']!r}")
        return Camera(K, size)
    if given[0] == "calib":
        K, dist, calib_size = read_calibration(options["calib"])
        if calib_size is not None and calib_size != tuple(size):
            raise InputError(options["calib"], f"calibrated for {calib_size[0]}x{calib_size[1]} images, but "
                                               f"{source} is {size[0]}x{size[1]}")
        return Camera(K, size, dist)
    fov = float(options["fov"])
    if not 1.0 <= fov <= 179.0:
        raise UsageError(f"--fov is the horizontal field of view in degrees (1 to 179), got {fov}")
    W, H = size
    f = (W / 2) / np.tan(np.radians(fov) / 2)  # the image spans W pixels edge to edge
    print(f"warning: {source}: K from --fov {fov:g} is approximate (square pixels, principal point at the "
          f"centre); pass --intrinsics or --calib for exact geometry", file=sys.stderr)
    return Camera(intrinsics_matrix(f, f, (W - 1) / 2, (H - 1) / 2), size, approximate=True)


def read_calibration(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None, tuple[int, int] | None]:
    """K (3x3), distortion (k1 k2 p1 p2 [k3 ...]; None when absent or zero) and the image size, where given.

    Reads OpenCV FileStorage YAML/XML (`camera_matrix`, `distortion_coefficients`, `image_width`,
    `image_height`, as cv::calibrateCamera samples and ROS camera_info files write them) or JSON with the
    same names or `K`, `dist`, `width`, `height`. K may be 3x3 or 9 numbers.
    """
    path = Path(path).expanduser()
    if regular(path, "calibration file").st_size > MAX_CALIB_BYTES:
        raise InputError(path, f"{path.stat().st_size} bytes is too large for a calibration file")
    values = _calib_json(path) if path.suffix.lower() == ".json" else _calib_filestorage(path)
    K = values.get("K")
    if K is None:
        raise InputError(path, "no camera matrix in it (camera_matrix or K)")
    if len(K) != 9:
        raise InputError(path, f"the camera matrix has {len(K)} numbers, not 9")
    K = np.array(K, dtype=np.float64).reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.all(K[1:, 0] == 0) and K[2, 1] == 0 and K[2, 2] == 1):
        raise InputError(path, f"not a camera matrix [[fx s cx] [0 fy cy] [0 0 1]]: {K.ravel().tolist()}")
    dist = values.get("dist")
    if dist is not None and len(dist) not in (4, 5, 8, 12, 14):
        raise InputError(path, f"{len(dist)} distortion coefficients; OpenCV takes 4, 5, 8, 12 or 14")
    dist = None if dist is None or not np.any(dist) else np.array(dist, dtype=np.float64)
    size = None
    if values.get("width") is not None or values.get("height") is not None:
        w, h = (values.get(k) or [0] for k in ("width", "height"))
        if len(w) != 1 or len(h) != 1 or w[0] < 1 or h[0] < 1 or w[0] != int(w[0]) or h[0] != int(h[0]):
            raise InputError(path, "image_width and image_height must be positive whole numbers")
        size = (int(w[0]), int(h[0]))
    return K, dist, size


def _calib_json(path: Path) -> dict[str, list[float]]:
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))  # bytes: line numbers count \n only, as editors do
    except UnicodeDecodeError:
        raise InputError(path, "not a text file") from None
    except json.JSONDecodeError as exc:
        raise InputError(path, f"not valid JSON: {exc.msg}", line=exc.lineno) from None
    except RecursionError:
        raise InputError(path, "not a calibration: JSON nested too deeply") from None
    if not isinstance(data, dict):
        raise InputError(path, "expected a JSON object with K (and dist)")
    return _named_numbers(path, data)


def _calib_filestorage(path: Path) -> dict[str, list[float]]:
    """OpenCV FileStorage YAML or XML, read with PyYAML / ElementTree: OpenCV's own YAML parser never returns on
    some malformed files (e.g. `   cols: 3\\n--1--`), and a calibration file is the user's untrusted input."""
    data = path.read_bytes()
    if path.suffix.lower() == ".xml" or data.lstrip().startswith(b"<"):
        return _calib_xml(path, data)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(path, "not a text file") from None
    # OpenCV's directive (`%YAML:1.0`, or `%YAML 1.2` since OpenCV 5) is not one PyYAML reads: it is skipped.
    directive = re.match(r"%YAML[: ]1\.\d[^\n]*", text)
    skipped = directive.end() if directive else 0
    try:
        doc = yaml.load(text[skipped:], Loader=_OpenCVLoader)  # a SafeLoader: plain data only
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        # Lines counted at \n only, as everywhere else (YAML also breaks lines at \r, NEL, LS and PS).
        line = None if mark is None else text.count("\n", 0, skipped + mark.index) + 1
        raise InputError(path, f"not OpenCV YAML: {exc.problem or exc.context}", line=line) from None
    except (yaml.YAMLError, RecursionError, ValueError, TypeError) as exc:
        raise InputError(path, f"not OpenCV YAML: {type(exc).__name__}") from None
    if not isinstance(doc, dict):
        raise InputError(path, "not a calibration: its top level is not a map of named entries")
    return _named_numbers(path, {k: v.get("data") if isinstance(v, dict) else v for k, v in doc.items()})


class _OpenCVLoader(yaml.SafeLoader):
    """PyYAML's safe loader, taking OpenCV's `!!opencv-matrix` (rows, cols, dt, data) as a plain map."""


_OpenCVLoader.add_constructor("tag:yaml.org,2002:opencv-matrix",
                              lambda loader, node: loader.construct_mapping(node, deep=True))


def _calib_xml(path: Path, data: bytes) -> dict[str, list[float]]:
    """<opencv_storage> with one element per entry: its text, or its <data> child's, is the numbers."""
    try:
        # expat: no external entities, bounded entity expansion. CR as a space: lines counted at \n only, as
        # everywhere else (XML folds CR into LF, so no value changes).
        root = ElementTree.fromstring(data.replace(b"\r", b" "))
    except ElementTree.ParseError as exc:
        raise InputError(path, f"not OpenCV XML: {str(exc).split(':')[0]}", line=exc.position[0]) from None
    if root.tag != "opencv_storage":
        raise InputError(path, f"not OpenCV XML: the root element is <{root.tag[:40]}>, not <opencv_storage>")
    entries = {}
    for elem in root:
        node = elem.find("data") if elem.find("data") is not None else elem
        entries.setdefault(elem.tag, (node.text or "").split())
    return _named_numbers(path, {k: v[0] if len(v) == 1 else v for k, v in entries.items()})


def _named_numbers(path: Path, entries: dict) -> dict[str, list[float]]:
    """The calibration's entries (K, dist, width, height, by any of their names) as lists of finite numbers."""
    out = {}
    for name, keys in CALIB_KEYS.items():
        key = next((k for k in keys if k in entries), None)
        if key is not None:
            values = [_number(v) for v in _flatten(entries[key])]
            if any(v is None for v in values):
                raise InputError(path, f"{key} must hold finite numbers only")
            out[name] = values
    return out


def _flatten(value) -> list:
    """A number, a list of numbers or a list of rows (K as 3x3) as one list; anything deeper stays nested."""
    if not isinstance(value, list):
        return [value]
    return [v for item in value for v in (item if isinstance(item, list) else [item])]


def _number(value) -> float | None:
    """A finite float from a number or a numeric string (YAML 1.1 reads `1e-05` as text), else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        return None
    try:
        number = float(value)
    except (ValueError, OverflowError):  # not a number; an integer beyond float's range
        return None
    return number if math.isfinite(number) else None

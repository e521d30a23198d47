"""NYU Depth v2: the raw scene folders as unpacked, and (with --labeled) the 654 official test frames.

Raw: `<scene>/r-<unix ts>-<n>.ppm` (RGB), `d-<unix ts>-<n>.pgm` (Kinect depth), `a-*.dump` (accelerometer,
not read). The depth PGM's header says maxval 65535, which by the PGM rules means big-endian samples, but the
recorder wrote LITTLE-endian raw disparity (2047 = no return); metres = 351.3 / (1092.5 - raw), clipped to
[0, 10] as the NYU toolbox does. Depth is the primary stream: one frame per depth frame, with the rgb frame
nearest in time (a depth frame with no rgb frame within 50 ms is left out). The raw depth is on the depth
camera's pixels; it is undistorted and registered to the (distorted) rgb pixels here with the toolbox's
calibration (camera_params.m), so the pipeline's undistortion of rgb moves both alike. No poses.

Labeled (`nyu_depth_v2_labeled.mat`, MATLAB v7.3 = HDF5): `images` (N, 3, W, H) uint8 and `depths`
(N, W, H) metres, axes reversed relative to MATLAB's (H, W, 3, N). Its rgb is already undistorted and its
depth registered (and in-painted). The frames listed by the official splits.mat `testNdxs` (shipped as
manifests/splits/nyu/test_indices.txt) are stored as one sequence of stills, split test.
"""
from __future__ import annotations

import re
from pathlib import Path

import h5py
import numpy as np

from .base import Camera, FrameData, FrameRef, InputError, Option, SequenceSource, fixed_triplet_dt
from .cameras import intrinsics_matrix
from .depth import register_depth
from .files import find_folders, is_dir, listdir, read_bytes
from .images import read_rgb
from .texts import nearest, text_lines
from ..manifests import split_file

NAME = "nyu"
VERSION = "1"
ENVIRONMENT = "indoor"
DEFAULT_TRIPLET_DT = 1 / 3
default_triplet_dt = fixed_triplet_dt(DEFAULT_TRIPLET_DT)
READS = "raw scene folders of r-*.ppm / d-*.pgm; --labeled nyu_depth_v2_labeled.mat for the official test frames"
LICENCE = 'the terms on the NYU Depth Dataset V2 page'  # shown on the QA page (inspect --html)
CITATION = 'N. Silberman, D. Hoiem, P. Kohli, R. Fergus: Indoor Segmentation and Support Inference from RGBD Images. ECCV 2012'
DEPTH_COST = "raw: undistort + register with the 2.5 cm parallax (~11 ms a frame); labeled: read as stored"
OPTIONS = (Option("labeled", "nyu_depth_v2_labeled.mat: store its 654 official test frames (split test)", Path),)

NATIVE_SIZE = (640, 480)
FPS = 30.0
MAX_PAIR_DT = 0.05  # an rgb frame further than this from its depth frame belongs to another moment
NO_RETURN = 2047
DEPTH_PARAM1, DEPTH_PARAM2, MAX_DEPTH = 351.3, 1092.5, 10.0
LABELED_FRAMES = 1449
PGM_HEADER_BYTES = 4096  # magic, sizes, maxval and any comments
MAX_FRAME_READ = 64 << 20  # bytes HDF5 may decompress to read one labeled frame (the real file: ~1 MB)

# The NYU toolbox's calibration (camera_params.m); distortion in OpenCV order k1 k2 p1 p2 k3.
K_RGB = intrinsics_matrix(5.1885790117450188e+02, 5.1946961112127485e+02, 3.2558244941119034e+02, 2.5373616633400465e+02)
DIST_RGB = np.array([2.0796615318809061e-01, -5.8613825163911781e-01, 7.2231363135888329e-04,
                     1.0479627195765181e-03, 4.9856986684705107e-01])
K_DEPTH = intrinsics_matrix(5.8262448167737955e+02, 5.8269103270988637e+02, 3.1304475870804731e+02, 2.3844389626620386e+02)
DIST_DEPTH = np.array([-9.9897236553084481e-02, 3.9065324602765344e-01, 1.9290592870229277e-03,
                       -1.9422022475975055e-03, -5.1031725053400578e-01])
_R_LIST = np.array([9.9997798940829263e-01, 5.0518419386157446e-03, 4.3011152014118693e-03,
                    -5.0359919480810989e-03, 9.9998051861143999e-01, -3.6879781309514218e-03,
                    -4.3196624923060242e-03, 3.6662365748484798e-03, 9.9998394948385538e-01]).reshape(3, 3)
_T = np.array([2.5031875059141302e-02, -2.9342312935846411e-04, 6.6238747008330102e-04])


def depth_to_rgb() -> np.ndarray:
    """4x4 taking depth-camera points to rgb-camera points.

    The toolbox computes X_rgb = R X_d + T with R = -inv(A) (A: its nine numbers row by row) and T as listed;
    that R is a rotation times -1, which its projection (x/z, y/z) cannot see. Taking the sign out gives
    the proper rigid motion X_rgb = inv(A) X_d - T (the rgb camera sits 2.5 cm to the depth camera's right).
    """
    out = np.eye(4)
    out[:3, :3] = np.linalg.inv(_R_LIST)
    out[:3, 3] = -_T
    return out


DEPTH_TO_RGB = depth_to_rgb()
_NAME = re.compile(r"^([rd])-(\d+(?:\.\d+)?)-(\d+)\.(ppm|pgm)$")


def read_pgm16_le(path: str | Path, size: tuple[int, int] = NATIVE_SIZE) -> np.ndarray:
    """A binary PGM (P5) whose 16-bit samples are little-endian, whatever its header implies."""
    data = read_bytes(str(path), PGM_HEADER_BYTES + size[0] * size[1] * 2)  # a bigger file is no NYU frame
    fields, pos = [], 0
    while len(fields) < 4:  # magic, width, height, maxval; `#` comments may sit between them
        while pos < len(data) and data[pos:pos + 1].isspace():
            pos += 1
        if data[pos:pos + 1] == b"#":
            pos = data.find(b"\n", pos) + 1 or len(data)
            continue
        end = pos
        while end < len(data) and not data[end:end + 1].isspace():
            end += 1
        if end == pos or end - pos > 16:
            raise InputError(path, "not a PGM file (bad header)")
        fields.append(data[pos:end])
        pos = end
    pos += 1  # the single whitespace byte that ends the header
    if fields[0] != b"P5" or not all(f.isdigit() for f in fields[1:]):
        raise InputError(path, "not a binary PGM (P5) file")
    w, h, maxval = (int(f) for f in fields[1:])
    if (w, h) != tuple(size):
        raise InputError(path, f"size {w}x{h}, NYU raw depth is {size[0]}x{size[1]}")
    if maxval < 256:
        raise InputError(path, f"maxval {maxval}: an 8-bit PGM, not Kinect depth")
    if len(data) - pos < w * h * 2:
        raise InputError(path, f"file is truncated ({len(data) - pos} bytes of samples, {w * h * 2} needed)")
    return np.frombuffer(data, "<u2", count=w * h, offset=pos).reshape(h, w)


def raw_to_metres(raw: np.ndarray) -> np.ndarray:
    """Kinect disparity to metres, the toolbox's way; no return (2047) and out-of-range values become 0."""
    raw = raw.astype(np.float64)
    with np.errstate(divide="ignore"):
        metres = DEPTH_PARAM1 / (DEPTH_PARAM2 - raw)
    metres = np.clip(np.nan_to_num(metres, nan=0.0, posinf=0.0, neginf=0.0), 0.0, MAX_DEPTH)
    metres[raw == NO_RETURN] = 0.0
    return metres.astype(np.float32)


def read_depth(path: str | Path) -> np.ndarray:
    """A raw depth frame registered onto the rgb camera's raw (distorted) pixels, metres."""
    depth = raw_to_metres(read_pgm16_le(path))
    return register_depth(depth, K_DEPTH, K_RGB, NATIVE_SIZE, DEPTH_TO_RGB, DIST_DEPTH, DIST_RGB)


def _stream(folder: Path, kind: str) -> tuple[np.ndarray, list[Path]]:
    entries = []
    for p in listdir(folder):
        m = _NAME.match(p.name)
        if m and m.group(1) == kind:
            entries.append((float(m.group(2)), p))
    entries.sort()
    for (t0, p0), (t1, p1) in zip(entries, entries[1:]):
        if t1 == t0:
            raise InputError(p1, f"same timestamp as {p0.name}")
    return np.array([t for t, _ in entries]), [p for _, p in entries]


def load_scene(folder: Path) -> SequenceSource:
    t_depth, depth_files = _stream(folder, "d")
    t_rgb, rgb_files = _stream(folder, "r")
    if not len(t_rgb):
        raise InputError(folder, "depth frames but no r-*.ppm rgb frames")
    best = nearest(t_rgb, t_depth, MAX_PAIR_DT)
    frames = [FrameRef(float(t_depth[k]), str(rgb_files[best[k]]), key=str(depth_files[k])) for k in np.flatnonzero(best >= 0)]
    if not frames:
        raise InputError(folder, f"no depth frame has an rgb frame within {MAX_PAIR_DT * 1000:.0f} ms of it")

    def read(ref: FrameRef) -> FrameData:
        rgb = read_rgb(ref.source_rgb)
        if rgb.shape[1::-1] != NATIVE_SIZE:
            raise InputError(ref.source_rgb, f"size {rgb.shape[1]}x{rgb.shape[0]}, NYU raw rgb is 640x480")
        return FrameData(rgb, read_depth(ref.key))

    return SequenceSource(name=folder.name, source=str(folder), camera=Camera(K_RGB, NATIVE_SIZE, DIST_RGB),
                          environment=ENVIRONMENT, fps=FPS, frames=frames, read=read, has_depth=True,
                          extra_attrs={"depth_registration": "nyu toolbox calibration"})


def read_index_list(path: Path) -> list[int]:
    """A shipped list of 1-based frame indices of the labeled file, one a line."""
    out = []
    for n, line in text_lines(path):
        text = line.strip()
        if text:
            if not (text.isascii() and text.isdigit() and 1 <= int(text) <= LABELED_FRAMES):
                raise InputError(path, f"not a frame index from 1 to {LABELED_FRAMES}: {text[:20]!r}", line=n)
            out.append(int(text))
    return out


def _frame_read_bytes(dset: h5py.Dataset) -> int:
    """Bytes HDF5 decompresses to read dset[i]: every chunk the frame's slab touches, whole."""
    chunks = dset.chunks or (1,) + dset.shape[1:]
    count = 1
    for size, chunk in zip(dset.shape[1:], chunks[1:]):
        count *= -(-size // chunk)
    return count * int(np.prod(chunks, dtype=np.int64)) * dset.dtype.itemsize


def _labeled_arrays(path: Path) -> tuple[tuple[int, int], np.dtype]:
    """Check the labeled file's `images` and `depths` (shapes, types, and what reading one frame costs) and
    return the image (W, H) and depth dtype."""
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        raise InputError(path, "file is missing") from None
    except OSError:
        raise InputError(path, "not a MATLAB v7.3 (HDF5) .mat file, or unreadable") from None
    with f:
        if not isinstance(f.get("images"), h5py.Dataset) or not isinstance(f.get("depths"), h5py.Dataset):
            raise InputError(path, "no `images` and `depths` arrays: not nyu_depth_v2_labeled.mat")
        img, dep = f["images"], f["depths"]
        if img.ndim != 4 or img.shape[1] != 3 or img.dtype != np.uint8 or img.shape[0] != LABELED_FRAMES:
            raise InputError(path, f"`images` is {img.dtype} {img.shape}, expected uint8 ({LABELED_FRAMES}, 3, W, H)")
        if dep.shape != (img.shape[0],) + img.shape[2:] or dep.dtype.kind != "f" or dep.dtype.itemsize > 8:
            raise InputError(path, f"`depths` is {dep.dtype} {dep.shape}, expected float {(img.shape[0],) + img.shape[2:]}")
        W, H = img.shape[2:]
        if not (0 < W <= NATIVE_SIZE[0] and 0 < H <= NATIVE_SIZE[1]):
            raise InputError(path, f"frames of {W}x{H}; the labeled frames are {NATIVE_SIZE[0]}x{NATIVE_SIZE[1]}")
        for dset in (img, dep):
            cost = _frame_read_bytes(dset)
            if cost > MAX_FRAME_READ:
                raise InputError(path, f"`{dset.name.lstrip('/')}` is chunked so that reading one frame "
                                       f"decompresses {cost} bytes (at most {MAX_FRAME_READ})")
        return (W, H), dep.dtype


def load_labeled(path: Path) -> SequenceSource:
    size, _ = _labeled_arrays(path)
    indices = read_index_list(split_file("nyu", "test_indices.txt"))
    frames = [FrameRef(float(k), f"{path}#{i}", key=i - 1) for k, i in enumerate(indices)]

    def read(ref: FrameRef) -> FrameData:
        try:
            with h5py.File(path, "r") as f:  # one handle per read: h5py handles do not cross processes
                rgb = np.ascontiguousarray(f["images"][ref.key].transpose(2, 1, 0))
                depth = np.ascontiguousarray(f["depths"][ref.key].T, dtype=np.float32)
        except OSError as exc:
            raise InputError(ref.source_rgb, f"cannot read: {exc}") from None
        return FrameData(rgb, np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32))

    return SequenceSource(name="labeled_test", source=str(path), camera=Camera(K_RGB, size), environment=ENVIRONMENT,
                          fps=0.0, frames=frames, read=read, has_depth=True, default_split="test", stills=True,
                          extra_attrs={"labeled_indices": "manifests/splits/nyu/test_indices.txt (1-based)"})


def find_scenes(paths: list[Path]) -> list[Path]:
    """Each path is a scene folder (holding d-*.pgm) or a folder of them."""
    return find_folders(paths, lambda p: is_dir(p) and any(q.name.startswith("d-") and q.name.endswith(".pgm") and _NAME.match(q.name) for q in listdir(p)),
                        "no NYU raw scene here (no d-*.pgm in it or in its subfolders)")


def discover(paths: list[Path], options: dict) -> list[SequenceSource]:
    """Raw scene folders (or folders of them); a .mat path, like --labeled, names the labeled file."""
    mats = [Path(p).expanduser() for p in paths if Path(p).suffix == ".mat"]
    if options.get("labeled"):
        mats.append(Path(options["labeled"]).expanduser())
    raw = [p for p in paths if Path(p).suffix != ".mat"]
    return [load_scene(folder) for folder in find_scenes(raw)] + [load_labeled(m) for m in dict.fromkeys(mats)]

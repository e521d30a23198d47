"""Make3D: still images with laser depth, for testing depth (no video, so no triplets; no intrinsics).

`Test134/img-<stem>.jpg` (1704 wide x 2272 tall) paired by stem with `Gridlaserdata/depth_sph_corr-<stem>.mat`
(MATLAB v5) whose `Position3DGrid` is 55 x 305 x 4 (rows along the image height, columns along its width);
channel 3 (0-based) is depth in metres. `Train400Img` / `Train400Depth` are laid out likewise. The grid is kept
at its native 305x55 as `depth_full`; nothing is resampled onto the image, since the grid's registration to
the image is only approximate. Make3D publishes no camera intrinsics: K is a placeholder (recorded as unknown).
"""
from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path

import numpy as np

from .base import Camera, FrameData, FrameRef, InputError, SequenceSource, fixed_triplet_dt
from .cameras import intrinsics_matrix
from .files import input_folders, is_dir, is_file, listdir, read_bytes
from .images import read_rgb

NAME = "make3d"
VERSION = "1"
ENVIRONMENT = "outdoor"
DEFAULT_TRIPLET_DT = 1.0  # never used: stills form no triplets
default_triplet_dt = fixed_triplet_dt(DEFAULT_TRIPLET_DT)
READS = "Test134/img-*.jpg + Gridlaserdata/depth_sph_corr-*.mat; Train400Img/ + Train400Depth/ likewise"
LICENCE = 'the terms on the Make3D dataset page (Stanford)'  # shown on the QA page (inspect --html)
CITATION = 'A. Saxena, M. Sun, A. Y. Ng: Make3D: Learning 3D Scene Structure from a Single Still Image. TPAMI 2009'
DEPTH_COST = "the native 305x55 laser grid, read as stored (~1 ms)"
OPTIONS = ()

GRID_SHAPE = (55, 305, 4)
DEPTH_CHANNEL = 3
MAX_MAT_BYTES = 16 * 1024 * 1024  # one grid is ~0.5 MB; refuse anything far larger before parsing it
MAX_VARIABLE_BYTES = 4 * 1024 * 1024  # what one variable of the file may inflate to (the grid: 0.54 MB)
MI_COMPRESSED = 15
NUMERIC_CLASSES = {"double", "single", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64"}
# (folder of images, folder of depth, sequence name, split)
PARTS = (("Test134", "Gridlaserdata", "test134", "test"), ("Train400Img", "Train400Depth", "train400", "train"))


def read_grid(path: str | Path) -> np.ndarray:
    """Position3DGrid's depth channel, (55, 305) float32 metres; non-finite or negative -> 0 (unknown)."""
    path = Path(path)
    data = read_bytes(str(path), MAX_MAT_BYTES)
    check_mat5(path, data)
    import scipy.io  # here, not above: 0.2 s that every ingest paid, as the registry imports every adapter

    try:
        found = [v for v in scipy.io.whosmat(io.BytesIO(data)) if v[0] == "Position3DGrid"][:1]
        if found and (found[0][1] != GRID_SHAPE or found[0][2] not in NUMERIC_CLASSES):
            raise InputError(path, f"Position3DGrid is {found[0][2]} of {found[0][1]}, expected a numeric 55x305x4 grid")
        mat = scipy.io.loadmat(io.BytesIO(data), variable_names=["Position3DGrid"]) if found else {}
    except InputError:
        raise
    except Exception as exc:  # scipy raises ValueError, TypeError, OSError... for a damaged file
        raise InputError(path, f"not a readable MATLAB v5 .mat file ({type(exc).__name__})") from None
    grid = mat.get("Position3DGrid")
    if not isinstance(grid, np.ndarray) or grid.shape != GRID_SHAPE or grid.dtype.kind not in "fiu":
        got = "no Position3DGrid" if grid is None else f"Position3DGrid of {getattr(grid, 'shape', '?')}"
        raise InputError(path, f"{got}, expected a numeric 55x305x4 grid")
    depth = grid[:, :, DEPTH_CHANNEL].astype(np.float32)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)


def check_mat5(path: Path, data: bytes) -> None:
    """A MATLAB v5 file whose every variable holds at most MAX_VARIABLE_BYTES, checked before scipy reads it.

    scipy inflates a compressed variable whole, however large the header says it is: a 4 MB file of zeros
    inflates to 4 GB. Walking the top-level elements and inflating each one with a cap costs ~1 ms."""
    if len(data) < 128 or data[126:128] not in (b"IM", b"MI"):
        raise InputError(path, "not a readable MATLAB v5 .mat file (no v5 header)")
    order = "<" if data[126:128] == b"IM" else ">"
    pos = 128
    while pos + 8 <= len(data):
        kind, nbytes = struct.unpack_from(order + "II", data, pos)
        body = data[pos + 8:pos + 8 + nbytes]
        if len(body) != nbytes:
            raise InputError(path, f"not a readable MATLAB v5 .mat file (variable at byte {pos} is truncated)")
        if kind == MI_COMPRESSED:
            inflate = zlib.decompressobj()
            try:
                inflated = len(inflate.decompress(body, MAX_VARIABLE_BYTES + 1))
            except zlib.error:
                raise InputError(path, f"not a readable MATLAB v5 .mat file (variable at byte {pos} is damaged)") from None
            if inflated > MAX_VARIABLE_BYTES:
                raise InputError(path, f"variable at byte {pos} inflates to more than {MAX_VARIABLE_BYTES} bytes: "
                                       "too large for a Make3D depth grid")
            pos += 8 + nbytes
        else:
            pos += 8 + nbytes + (-nbytes % 8)  # uncompressed elements are padded to 8 bytes


def load_part(img_dir: Path, depth_dir: Path, name: str, split: str) -> SequenceSource:
    images = [p for p in listdir(img_dir) if p.name.startswith("img-") and p.name.endswith(".jpg")]
    if not images:
        raise InputError(img_dir, "no img-*.jpg images")
    pairs = []
    for img in images:
        depth = depth_dir / f"depth_sph_corr-{img.stem[len('img-'):]}.mat"
        if not is_file(depth):
            raise InputError(img, f"no depth grid for it ({depth} is missing)")
        pairs.append((img, depth))
    first = read_rgb(images[0])
    size = first.shape[1::-1]
    W, H = size
    # Placeholder K (fx = W, about a 53° horizontal field of view, centred): intrinsics_known = False says so.
    camera = Camera(intrinsics_matrix(float(W), float(W), (W - 1) / 2, (H - 1) / 2), size, known=False)
    frames = [FrameRef(float(k), str(img), key=str(depth)) for k, (img, depth) in enumerate(pairs)]

    def read(ref: FrameRef) -> FrameData:
        rgb = read_rgb(ref.source_rgb)
        if rgb.shape[1::-1] != size:
            raise InputError(ref.source_rgb, f"size {rgb.shape[1]}x{rgb.shape[0]}, the other images are {W}x{H}")
        return FrameData(rgb, depth_full=read_grid(ref.key))

    return SequenceSource(name=name, source=str(img_dir), camera=camera, environment=ENVIRONMENT, fps=0.0,
                          frames=frames, read=read, default_split=split, depth_full_size=GRID_SHAPE[1::-1],
                          stills=True, folders=(str(img_dir), str(depth_dir)))


def discover(paths: list[Path], options: dict) -> list[SequenceSource]:
    """Each path is the folder holding Test134/ + Gridlaserdata/ and/or Train400Img/ + Train400Depth/."""
    out, where = [], {}
    # Make3D publishes the images and the depths as separate tarballs (Test134.tar.gz, Test134Depth.tar.gz):
    # a part's two folders may come from two inputs
    for path in input_folders(paths):
        held = {p.name: p for p in [path, *listdir(path)] if is_dir(p)}
        for p in [q for q in held.values() if q.name.endswith(":")]:
            held.update({q.name: q for q in listdir(p) if is_dir(q)})
        if not any(n in held for part in PARTS for n in part[:2]):
            raise InputError(path, "no Make3D here (no Test134/ or Train400Img/ folder)")
        for name, folder in held.items():
            where.setdefault(name, folder)
    for img, depth, name, split in PARTS:
        if img in where:
            if depth not in where:
                raise InputError(where[img].parent / depth, f"missing: the depth of {img}/")
            out.append(load_part(where[img], where[depth], name, split))
    if not out:
        raise InputError(paths[0], "no Make3D here (no Test134/ or Train400Img/ folder)")
    return out

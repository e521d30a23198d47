"""Camera trajectories: the network's triplet poses turned into consecutive steps, chained, and written and read
as TUM and KITTI trajectory files.

Conventions (docs/FORMAT.md): poses are camera-to-world 4x4 matrices. A *step* T_{k+1<-k} maps points in
camera k into camera k+1 (inv(G_{k+1}) @ G_k for camera-to-world G), which is what the network's
`T_next_centre` is for a triplet centred at k, and what monodepth2 calls the local pose of frame k.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InputError, warn
from .text_file import read_text_file

FORMATS = {"tum": 8, "kitti": 12}  # numbers per line
QUATERNION_TOLERANCE = 1e-3  # |norm - 1| up to this is rounding in the file: normalized; beyond, refused
MAX_TRAJECTORY_BYTES = 1 << 30
ROTATION_TOLERANCE = 1e-3  # max |R^T R - I| of a pose file's 3x3 part: the tolerance TUM quaternion norms get


def steps_from_triplets(T_prev_centre: np.ndarray, T_next_centre: np.ndarray) -> np.ndarray:
    """Poses predicted for the triplets centred at frames 1 .. N-2 (each (N-2, 4, 4)) -> the N-1 steps
    T_{k+1<-k}, k = 0 .. N-2: centre->next of each triplet, and for the first step the inverse of the first
    triplet's centre->prev (T_{0<-1})."""
    T_prev_centre, T_next_centre = np.asarray(T_prev_centre, np.float64), np.asarray(T_next_centre, np.float64)
    if T_prev_centre.shape != T_next_centre.shape or T_prev_centre.ndim != 3 or len(T_prev_centre) == 0:
        raise ValueError("steps_from_triplets wants two (n, 4, 4) arrays of the same n >= 1")
    return np.concatenate([np.linalg.inv(T_prev_centre[:1]), T_next_centre])


def chain_camera_to_world(steps: np.ndarray) -> np.ndarray:
    """Steps T_{k+1<-k} (N-1, 4, 4) -> camera-to-world poses (N, 4, 4), the first frame at the identity."""
    poses = [np.eye(4)]
    for step in np.asarray(steps, np.float64):
        poses.append(poses[-1] @ np.linalg.inv(step))
    return np.stack(poses)


def steps_from_poses(poses: np.ndarray) -> np.ndarray:
    """Camera-to-world poses (N, 4, 4) -> the steps T_{k+1<-k} = inv(G_{k+1}) @ G_k (N-1, 4, 4)."""
    poses = np.asarray(poses, np.float64)
    return np.linalg.inv(poses[1:]) @ poses[:-1]


def write_tum(path: str | Path, timestamps: np.ndarray, poses: np.ndarray, comment: str = "") -> Path:
    """`timestamp tx ty tz qx qy qz qw` per line (camera-to-world, scalar-last quaternion), '#' comment lines first."""
    poses = np.asarray(poses, np.float64)
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    lines = [f"# {c}" for c in comment.splitlines()]
    for t, T, q in zip(np.asarray(timestamps, np.float64), poses, quats):
        lines.append(" ".join([f"{t:.6f}"] + [f"{v:.9g}" for v in (*T[:3, 3], *q)]))
    return _write(path, lines)


def write_kitti(path: str | Path, poses: np.ndarray) -> Path:
    """12 numbers per line: the top 3x4 of each camera-to-world pose, row-major (KITTI's format has no comments)."""
    lines = [" ".join(f"{v:.9g}" for v in T[:3, :4].ravel()) for T in np.asarray(poses, np.float64)]
    return _write(path, lines)


def _write(path: str | Path, lines: list[str]) -> Path:
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def latest_per_stamp(path: str | os.PathLike, lines, stamps) -> np.ndarray:
    """Which rows to keep, in time order, reading a timestamped file as the TUM tools do (associate.py puts the
    rows in a dict by timestamp, then sorts): of rows sharing a timestamp the later one wins, and an unsorted file
    is sorted. Repeats are reported in one warning line (their count, the first repeating line); not an error:
    the benchmark's own fr2/desk groundtruth.txt repeats a stamp."""
    stamps = np.asarray(stamps, np.float64)
    _, last = np.unique(stamps[::-1], return_index=True)  # unique sorts: `keep` is in time order
    keep = len(stamps) - 1 - last
    if len(keep) < len(stamps):
        repeats = np.ones(len(stamps), bool)
        repeats[np.unique(stamps, return_index=True)[1]] = False
        first = int(np.flatnonzero(repeats)[0])
        count = len(stamps) - len(keep)
        warn(path, f"{count} line{'s' if count > 1 else ''} repeat{'' if count > 1 else 's'} an earlier timestamp "
                   f"(first {stamps[first]:.6f}): the later line of each is kept, as the TUM tools read them",
             line=int(lines[first]))
    return keep


def check_rotations(path: str | Path, lines, R: np.ndarray) -> None:
    """Each (3, 3) of R (N, 3, 3) must be a rotation: max |R^T R - I| within ROTATION_TOLERANCE (KITTI's
    files carry 7 to 9 digits) and det R > 0, the rule TUM quaternions follow; the error names the first line that is not."""
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries fail the test, as they must
        error = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(R)
    bad = np.flatnonzero(~(error <= ROTATION_TOLERANCE) | ~(det > 0))
    if len(bad):
        k = int(bad[0])
        raise InputError(path, f"the 3x3 part is not a rotation (max |R^T R - I| = {error[k]:.3g}, det R = "
                               f"{det[k]:.3g})", line=int(lines[k]))


# --- reading ------------------------------------------------------------------------------------------------


def trajectory_format(path: str | Path) -> str:
    """`tum` or `kitti`, from the number of fields on the file's first pose line."""
    for n, fields in _rows(path):
        for name, width in FORMATS.items():
            if len(fields) == width:
                return name
        raise InputError(path, f"{len(fields)} fields: neither a TUM (8) nor a KITTI (12) trajectory line", line=n)
    raise InputError(path, "no poses in the file")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory (`timestamp tx ty tz qx qy qz qw`, '#' comments) as timestamps (N,) and camera-to-world
    poses (N, 4, 4), read as the TUM tools read it: in time order, a repeated timestamp keeping its later line
    (one warning line, `latest_per_stamp`). Quaternions are normalized within 1e-3 of unit length."""
    lines, values = _numbers(path, FORMATS["tum"], "timestamp tx ty tz qx qy qz qw")
    norms = np.linalg.norm(values[:, 4:], axis=1)
    for k in np.flatnonzero(np.abs(norms - 1) > QUATERNION_TOLERANCE):
        raise InputError(path, f"quaternion of norm {norms[k]:.6f} is not a rotation (qx qy qz qw of unit length)",
                         line=lines[k])
    keep = latest_per_stamp(path, lines, values[:, 0])
    values, norms = values[keep], norms[keep]
    poses = np.tile(np.eye(4), (len(values), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(values[:, 4:] / norms[:, None]).as_matrix()
    poses[:, :3, 3] = values[:, 1:4]
    return values[:, 0], poses


def read_kitti(path: str | Path) -> np.ndarray:
    """A KITTI trajectory (12 numbers a line: the top 3x4 of a camera-to-world pose, row-major) as (N, 4, 4);
    each 3x3 part must be a rotation (`check_rotations`)."""
    lines, values = _numbers(path, FORMATS["kitti"], "a 3x4 row-major pose")
    poses = np.tile(np.eye(4), (len(values), 1, 1))
    poses[:, :3, :4] = values.reshape(-1, 3, 4)
    check_rotations(path, lines, poses[:, :3, :3])
    return poses


def _rows(path: str | Path):
    """(line number, fields) of each non-blank, non-comment line; commas count as spaces, as the TUM tools read them."""
    text = read_text_file(Path(path), MAX_TRAJECTORY_BYTES, "trajectory file")
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield n, line.replace(",", " ").split()


def _numbers(path: str | Path, width: int, layout: str) -> tuple[list[int], np.ndarray]:
    lines, rows = [], []
    for n, fields in _rows(path):
        if len(fields) != width:
            raise InputError(path, f"expected {width} numbers ({layout}), found {len(fields)}", line=n)
        try:
            row = [float(f) for f in fields]
        except ValueError:
            bad = next(f for f in fields if not _is_float(f))
            raise InputError(path, f"not a number: {bad!r}", line=n) from None
        if not np.all(np.isfinite(row)):
            raise InputError(path, "not a finite number", line=n)
        lines.append(n)
        rows.append(row)
    if not rows:
        raise InputError(path, "no poses in the file")
    return lines, np.array(rows, np.float64)


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True

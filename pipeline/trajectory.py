"""Camera trajectories: the network's triplet poses turned into consecutive steps, chained, and written as
TUM and KITTI trajectory files.

Conventions (docs/FORMAT.md): poses are camera-to-world 4x4 matrices. A *step* T_{k+1<-k} maps points in
camera k into camera k+1 (inv(G_{k+1}) @ G_k for camera-to-world G), which is what the network's
`T_next_centre` is for a triplet centred at k, and what monodepth2 calls the local pose of frame k.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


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

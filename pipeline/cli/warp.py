"""Inverse warping with stored geometry: the check that depth, pose and K agree with the pixels.

Warping source frame s into centre frame c: back-project centre pixels with the centre's depth and K,
move them by inv(pose_s) @ pose_c (both camera-to-world), project with K, sample s bilinearly.
"""
from __future__ import annotations

import cv2
import numpy as np


def warp_into(source: np.ndarray, depth: np.ndarray, K: np.ndarray, c2w_center: np.ndarray,
              c2w_source: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`source` resampled onto the centre view, and a mask of pixels with a valid projection."""
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    points = rays * depth[..., None]
    T = np.linalg.inv(c2w_source) @ c2w_center
    moved = points @ T[:3, :3].T + T[:3, 3]
    z = moved[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = moved @ K.T
        us, vs = proj[..., 0] / z, proj[..., 1] / z
    valid = (depth > 0) & (z > 1e-3) & (us >= 0) & (us <= W - 1) & (vs >= 0) & (vs <= H - 1)
    mapx = np.where(valid, us, -1).astype(np.float32)
    mapy = np.where(valid, vs, -1).astype(np.float32)
    warped = cv2.remap(source, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return warped, valid


def photometric_error(center: np.ndarray, warped: np.ndarray, valid: np.ndarray) -> float:
    """Mean absolute difference in grey levels (0-255) over valid pixels."""
    diff = np.abs(center.astype(np.float32) - warped.astype(np.float32))
    if diff.ndim == 3:
        diff = diff.mean(axis=-1)
    return float(diff[valid].mean()) if valid.any() else float("nan")


def triplet_error(group, prev: int, center: int, nxt: int, pose_offset: np.ndarray | None = None) -> float:
    """Mean photometric error of warping prev and next into centre for a stored sequence group.

    `pose_offset` (4x4) perturbs the centre pose, for checking that a wrong pose is caught.
    """
    from ..storage import checked
    from ..storage.store import read_depth

    K = np.array(group.attrs["K"])
    poses = np.stack([checked.read(group, "pose", i) for i in (prev, center, nxt)])
    c2w_c = poses[1] if pose_offset is None else poses[1] @ pose_offset
    depth = read_depth(group, center)
    rgb_c = checked.read(group, "rgb", center)
    errors = []
    for i, src in ((prev, poses[0]), (nxt, poses[2])):
        warped, valid = warp_into(checked.read(group, "rgb", i), depth, K, c2w_c, src)
        errors.append(photometric_error(rgb_c, warped, valid))
    return float(np.mean(errors))

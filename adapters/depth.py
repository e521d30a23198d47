"""Depth moved onto another camera's pixels: a depth camera's image registered onto a colour camera's, by the
nearest sample where the two share centre and axes (`resampling`), by a z-buffered projection where they do not."""
from __future__ import annotations

import functools

import cv2
import numpy as np


def register_depth(depth: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray, color_size: tuple[int, int],
                   depth_to_color: np.ndarray | None = None, depth_dist: np.ndarray | None = None,
                   color_dist: np.ndarray | None = None) -> np.ndarray:
    """Depth seen by a depth camera (metres, 0 = none) re-sampled onto a colour camera's pixels (W, H = color_size).

    The result is colour-frame z on the colour camera's raw pixels (with `color_dist`, distorted as they are).
    Cameras that share their centre and axes (no `depth_to_color` motion, no distortion: ScanNet's) see each
    ray alike, so each colour pixel takes the depth sample nearest its ray (`resampling`, ~1 ms). Otherwise
    every depth pixel is moved into the colour camera and z-buffered (`_project_depth`)."""
    affine = resampling(K_depth, K_color, depth_to_color, depth_dist, color_dist)
    if affine is not None:
        return resample(depth, affine, color_size)
    return _project_depth(depth, K_depth, K_color, color_size, depth_to_color if _moves(depth_to_color) else None,
                          depth_dist, color_dist)


def resampling(K_depth: np.ndarray, K_color: np.ndarray, depth_to_color: np.ndarray | None = None,
               depth_dist: np.ndarray | None = None, color_dist: np.ndarray | None = None) -> np.ndarray | None:
    """Where the cameras share centre and axes and neither is distorted: colour pixel p sees the ray
    K_color^-1 p, which the depth camera images at K_depth K_color^-1 p, an affine map (2x3, returned). None
    where registration needs parallax (`_project_depth`)."""
    if _moves(depth_to_color) or depth_dist is not None or color_dist is not None:
        return None
    Kd, Kc = np.asarray(K_depth, np.float64)[:3, :3], np.asarray(K_color, np.float64)[:3, :3]
    return (Kd @ np.linalg.inv(Kc))[:2]


def _moves(depth_to_color: np.ndarray | None) -> bool:
    return depth_to_color is not None and not np.array_equal(depth_to_color, np.eye(4))


def resample(depth: np.ndarray, affine: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Depth at each pixel p of a (W, H) = size grid: the sample nearest affine @ (p, 1) (rounded, as OpenCV's
    nearest does; 0 outside), never averaged across an edge."""
    return cv2.warpAffine(np.asarray(depth, np.float32), np.asarray(affine, np.float64), tuple(size),
                          flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


@functools.lru_cache(maxsize=8)
def _rays(K: bytes, dist: bytes | None, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 x/z and y/z of every pixel's ray, lens distortion undone; the same for every frame."""
    H, W = shape
    K = np.frombuffer(K).reshape(3, 3)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    if dist is None:
        y = (v - K[1, 2]) / K[1, 1]
        return ((u - K[0, 2] - K[0, 1] * y) / K[0, 0]).astype(np.float32), y.astype(np.float32)
    pix = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
    rays = cv2.undistortPoints(pix, K, np.frombuffer(dist)).reshape(H, W, 2)
    return np.ascontiguousarray(rays[..., 0], np.float32), np.ascontiguousarray(rays[..., 1], np.float32)


def _project_depth(depth: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray, color_size: tuple[int, int],
                   depth_to_color: np.ndarray | None, depth_dist: np.ndarray | None,
                   color_dist: np.ndarray | None) -> np.ndarray:
    """Back-project each valid depth pixel with K_depth (undoing `depth_dist`), move it by `depth_to_color`,
    project it with K_color (applying `color_dist`) and keep the nearest z per colour pixel. Where the colour
    grid is finer than the depth grid, pixels no point landed on take the nearest z of their neighbours within
    half the point spacing. In float32: depth is known to a millimetre, float32 carries 7 digits."""
    W, H = color_size
    rx, ry = _rays(np.ascontiguousarray(np.asarray(K_depth, np.float64)[:3, :3]).tobytes(),
                   None if depth_dist is None else np.asarray(depth_dist, np.float64).tobytes(), depth.shape)
    valid = depth > 0
    z = np.asarray(depth, np.float32)[valid]
    x, y = rx[valid] * z, ry[valid] * z
    if depth_to_color is not None:
        # Written out per row: a (N, 3) @ (3, 3) matmul is many times slower for N ~ 300k on a busy machine.
        R, t = np.asarray(depth_to_color[:3, :3], np.float32), np.asarray(depth_to_color[:3, 3], np.float32)
        x, y, z = (R[i, 0] * x + R[i, 1] * y + R[i, 2] * z + t[i] for i in range(3))
    front = z > 1e-6
    x, y, z = x[front], y[front], z[front]
    xn, yn = x / z, y / z
    if color_dist is not None:
        # OpenCV's lens model (k1 k2 p1 p2 [k3]) written out: cv2.projectPoints is ~10x slower here.
        k1, k2, p1, p2, k3 = (np.float32(v) for v in (list(np.asarray(color_dist, float)) + [0.0])[:5])
        r2 = xn * xn + yn * yn
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xn, yn = (xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn),
                  yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn)
    Kc = np.asarray(K_color, np.float64)[:3, :3]
    ui = np.rint(xn * np.float32(Kc[0, 0]) + yn * np.float32(Kc[0, 1]) + np.float32(Kc[0, 2])).astype(np.int32)
    vi = np.rint(yn * np.float32(Kc[1, 1]) + np.float32(Kc[1, 2])).astype(np.int32)
    inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    zbuf = np.full(H * W, np.inf, np.float32)
    np.minimum.at(zbuf, vi[inside] * W + ui[inside], z[inside])
    zbuf = zbuf.reshape(H, W)
    spacing = max(Kc[0, 0] / K_depth[0, 0], Kc[1, 1] / K_depth[1, 1])
    radius = max(1, int(round(spacing / 2)))
    holes = np.isinf(zbuf)
    nearest = cv2.erode(zbuf, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8), borderType=cv2.BORDER_REPLICATE)
    zbuf[holes] = nearest[holes]
    zbuf[np.isinf(zbuf)] = 0.0
    return zbuf

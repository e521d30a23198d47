"""Bring every camera to one size: undistort, centre-crop to the target aspect (or not), resize; move K exactly.

Pixel centres sit at integer coordinates. Cropping by (x0, y0) moves the principal point by (-x0, -y0).
Resizing a width W to w maps a coordinate u to (u + 0.5) * w / W - 0.5 (OpenCV's resize uses the same
half-pixel convention), so fx' = fx * sx and cx' = (cx + 0.5) * sx - 0.5.

A JPEG decoded at 1/s of its size (its DCT scaling: `SequenceSource.read_reduced`) is that same resize by 1/s
(adapters/images.py `reduced_camera`), so the crop and resize below start from the reduced image and K follows by
the same formulas; `native_crop` is the crop in native pixels.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ...adapters.depth import resample
from ...adapters.images import reduced_camera
from ...core.errors import UsageError
from ...core.resize import resize_rgb

@dataclass(frozen=True)
class Plan:
    """How one native image becomes a stored one."""

    native_size: tuple[int, int]  # W, H
    crop: tuple[int, int, int, int]  # x0, y0, width, height in native pixels
    size: tuple[int, int]  # stored W, H
    fit: str

    @property
    def scale(self) -> tuple[float, float]:
        return self.size[0] / self.crop[2], self.size[1] / self.crop[3]


def make_plan(native_size: tuple[int, int], size: tuple[int, int], fit: str) -> Plan:
    """Centre crop to the target aspect ("crop") or take the whole frame ("resize")."""
    W, H = native_size
    w, h = size
    if fit == "resize":
        return Plan(native_size, (0, 0, W, H), size, fit)
    if fit != "crop":
        raise UsageError(f"--fit must be 'crop' or 'resize', got {fit!r}")
    if W * h >= H * w:  # too wide: keep the full height
        cw, ch = min(W, round(H * w / h)), H
    else:
        cw, ch = W, min(H, round(W * h / w))
    return Plan(native_size, ((W - cw) // 2, (H - ch) // 2, cw, ch), size, fit)


def reduction(native_size: tuple[int, int], size: tuple[int, int], fit: str, reducible: bool) -> int:
    """The largest s of 8, 4, 2 by which a decoder may shrink the native image and still leave at least the stored
    size inside the crop (s dividing the native size, so the crop stays whole native pixels); else 1."""
    if not reducible:
        return 1
    _, _, cw, ch = make_plan(native_size, size, fit).crop
    W, H = native_size
    return next((s for s in (8, 4, 2) if cw >= s * size[0] and ch >= s * size[1] and W % s == 0 and H % s == 0), 1)


def transform_K(K: np.ndarray, plan: Plan) -> np.ndarray:
    """K of the stored image, from K of the (undistorted) native one."""
    x0, y0, _, _ = plan.crop
    sx, sy = plan.scale
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 2] -= x0
    out[1, 2] -= y0
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out


class Normalizer:
    """Undistort + crop + resize for one camera; the remap tables are built once per sequence (`tables`).

    With `reduce` s > 1 the images it is given are the native ones decoded at 1/s (`read_reduced`): `plan` is in
    their pixels, `native_crop` in native ones."""

    def __init__(self, K: np.ndarray, native_size: tuple[int, int], dist: np.ndarray | None,
                 size: tuple[int, int], fit: str, reduce: int = 1, tables: bool = True):
        self.reduce = reduce
        if reduce > 1:
            K, native_size = reduced_camera(K, native_size, reduce)
        self.plan = make_plan(native_size, size, fit)
        self.native_K = np.asarray(K, dtype=np.float64)
        self.K = transform_K(self.native_K, self.plan)
        self.maps = None
        if tables and dist is not None and np.any(np.asarray(dist) != 0):
            # Undistort onto the same K, so the crop/resize formulas above apply unchanged.
            self.maps = cv2.initUndistortRectifyMap(self.native_K, np.asarray(dist, dtype=np.float64), None,
                                                    self.native_K, native_size, cv2.CV_32FC1)

    def _stored_to_image(self) -> np.ndarray:
        """3x3: a stored pixel to the (undistorted) image pixel it was resized from (the module's formula)."""
        (x0, y0, cw, ch), (w, h) = self.plan.crop, self.plan.size
        return np.array([[cw / w, 0, x0 + 0.5 * cw / w - 0.5], [0, ch / h, y0 + 0.5 * ch / h - 0.5], [0, 0, 1]])

    @property
    def native_crop(self) -> tuple[int, int, int, int]:
        return tuple(v * self.reduce for v in self.plan.crop)

    def _prepare(self, img: np.ndarray, interp: int) -> np.ndarray:
        if self.maps is not None:
            img = cv2.remap(img, self.maps[0], self.maps[1], interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        x0, y0, cw, ch = self.plan.crop
        return img[y0:y0 + ch, x0:x0 + cw]

    def rgb(self, img: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(resize_rgb(self._prepare(img, cv2.INTER_LINEAR), self.plan.size))

    def depth(self, depth: np.ndarray, affine: np.ndarray | None = None) -> np.ndarray:
        """Nearest, never averaged across an edge: a mean of foreground and background depth is nowhere. With
        `affine` (FrameData.depth_affine) `depth` is on the depth camera's pixels, sampled once for each stored
        pixel through the crop, the resize and the affine together."""
        if affine is not None:
            if self.maps is None:
                return resample(depth, np.asarray(affine, np.float64) @ self._stored_to_image(), self.plan.size)
            depth = resample(depth, affine, self.plan.native_size)  # onto the image's pixels, undistorted below
        depth = self._prepare(depth, cv2.INTER_NEAREST)
        if depth.shape[1::-1] == self.plan.size:
            return np.ascontiguousarray(depth)
        return cv2.resize(depth, self.plan.size, interpolation=cv2.INTER_NEAREST_EXACT)

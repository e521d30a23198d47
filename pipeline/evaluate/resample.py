"""Where a prediction lands on a ground-truth grid: the store's undistortion, crop and resize undone.

Two kinds of prediction arrive here. Ours are made on the stored view (the store's crop of the undistorted native
image, resized): they are resized back onto that crop, and native pixels outside it get NaN ("not evaluated").
Anyone's (`--predictions`) are made on the whole source image, monodepth2's convention: they are resized to the
native size (and undistorted where the store undistorted the frames). Resizing is bilinear (OpenCV's half-pixel
mapping, the same the store's K transform assumes). A ground truth kept on the stored grid (TUM, 7-Scenes, NYU)
is compared at the native pixels its values came from (the store's nearest-neighbour resize).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np


@dataclass(frozen=True)
class View:
    """How a sequence's stored frames were cut from its native (undistorted) images."""

    native_size: tuple[int, int]  # W, H
    crop: tuple[int, int, int, int]  # x0, y0, w, h of the native region resized to `size`
    size: tuple[int, int]  # stored W, H
    K: tuple | None = None  # native K and distortion, only where the store undistorted the frames
    dist: tuple | None = None

    @staticmethod
    def of(attrs) -> "View":
        dist = attrs.get("distortion")
        undistorted = dist is not None and any(v != 0 for v in dist)
        return View(tuple(attrs["native_size"]), tuple(attrs["crop"]), tuple(attrs["size"]),
                    tuple(map(tuple, attrs["native_K"])) if undistorted else None, tuple(dist) if undistorted else None)


def resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bilinear resize to (W, H) of a float map (NaN spreads to its neighbours: they are not evaluated either)."""
    img = np.asarray(img, np.float32)
    return img if img.shape[1::-1] == tuple(size) else cv2.resize(img, tuple(size), interpolation=cv2.INTER_LINEAR)


def ours_to_native(pred: np.ndarray, view: View) -> np.ndarray:
    """A prediction on the stored view -> the native image (H, W), NaN outside the view."""
    x0, y0, w, h = view.crop
    W, H = view.native_size
    canvas = np.full((H, W), np.nan, np.float32)
    canvas[y0:y0 + h, x0:x0 + w] = resize(pred, (w, h))
    return canvas


def theirs_to_native(pred: np.ndarray, view: View) -> np.ndarray:
    """A prediction on the whole source image -> the native (undistorted) image (H, W)."""
    native = resize(pred, view.native_size)
    if view.dist is None:
        return native
    mx, my = _undistort_maps(view.K, view.dist, view.native_size)
    return cv2.remap(native, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))


@lru_cache(maxsize=8)
def _undistort_maps(K: tuple, dist: tuple, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    # The store's own undistortion (pipeline/ingest/normalize.py): onto the same K
    K = np.array(K, np.float64)
    return cv2.initUndistortRectifyMap(K, np.array(dist, np.float64), None, K, size, cv2.CV_32FC1)


@lru_cache(maxsize=32)
def stored_sources(view: View) -> tuple[np.ndarray, np.ndarray]:
    """The native row and column each stored pixel's depth came from (the store resizes depth with OpenCV's
    INTER_NEAREST_EXACT: asked of OpenCV itself rather than re-derived)."""
    x0, y0, w, h = view.crop
    W, H = view.size
    cols = cv2.resize(np.arange(w, dtype=np.float32)[None, :], (W, 1), interpolation=cv2.INTER_NEAREST_EXACT)[0]
    rows = cv2.resize(np.arange(h, dtype=np.float32)[:, None], (1, H), interpolation=cv2.INTER_NEAREST_EXACT)[:, 0]
    return rows.astype(np.int64) + y0, cols.astype(np.int64) + x0


def on_stored_grid(pred: np.ndarray, view: View, theirs: bool) -> np.ndarray:
    """A prediction on the stored view's pixels."""
    if not theirs:
        return resize(pred, view.size)
    rows, cols = stored_sources(view)
    return theirs_to_native(pred, view)[np.ix_(rows, cols)]


def on_native_grid(pred: np.ndarray, view: View, theirs: bool) -> np.ndarray:
    return theirs_to_native(pred, view) if theirs else ours_to_native(pred, view)


def on_region(pred: np.ndarray, view: View, theirs: bool, region: tuple[int, int, int, int]) -> np.ndarray:
    """A prediction over a native region (x0, y0, w, h): the prediction itself where ours covers exactly that
    region, else the native resampling cut to it (NaN where the view does not reach)."""
    if not theirs and tuple(view.crop) == tuple(region):
        return np.asarray(pred, np.float32)
    x0, y0, w, h = region
    return on_native_grid(pred, view, theirs)[y0:y0 + h, x0:x0 + w]

"""The one rule for resizing a colour frame, shared by ingest (native frames to the store's size), mix (a store to
the mix's size) and eval (stored frames to the size a network trained at)."""
from __future__ import annotations

import cv2
import numpy as np

# Below this scale a resize averages (INTER_AREA); above it bilinear, whose 2x2 footprint still covers the
# pixels between two samples (and costs a fifth of OpenCV's area path for a non-integer factor).
AREA_BELOW = 0.8


def resize_rgb(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """`img` (H, W, 3) at `size` (W, H); the same array when it already is. Pixel centres map as OpenCV's resize
    maps them: u -> (u + 0.5) * w / W - 0.5, which is how ingest moves K."""
    size = (int(size[0]), int(size[1]))
    if img.shape[1::-1] == size:
        return img
    area = min(size[0] / img.shape[1], size[1] / img.shape[0]) < AREA_BELOW
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA if area else cv2.INTER_LINEAR)

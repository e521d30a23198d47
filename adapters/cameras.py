"""Cameras as text gives them: a K from fx, fy, cx, cy, the command line's --intrinsics, and KITTI's --cameras."""
from __future__ import annotations

import numpy as np

from ..core.errors import UsageError


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def parse_intrinsics(text: str) -> tuple[float, float, float, float]:
    """`fx,fy,cx,cy` as given on the command line."""
    parts = text.split(",")
    if len(parts) != 4:
        raise UsageError(f"--intrinsics wants fx,fy,cx,cy (4 numbers), got {text!r}")
    try:
        fx, fy, cx, cy = (float(p) for p in parts)
    except ValueError:
        raise UsageError(f"--intrinsics wants numbers, got {text!r}") from None
    return fx, fy, cx, cy


def parse_cameras(value) -> list[int]:
    """KITTI's --cameras `2,3` (or a list of ints) -> [2, 3]: the colour cameras only (raw and odometry)."""
    if value is None:
        return [2]
    items = value.split(",") if isinstance(value, str) else list(value)
    try:
        cams = sorted({int(c) for c in items})
    except ValueError:
        raise UsageError(f"--cameras wants a list of 2 and 3, e.g. 2,3; got {value!r}") from None
    if not cams or any(c not in (2, 3) for c in cams):
        raise UsageError(f"--cameras takes the colour cameras 2 and 3, got {value!r}")
    return cams

"""The tests' geometric check that stored depth, pose and K agree with the pixels: frames warped into a centre
frame with the QA page's warp (model/geometry.py's inverse warp), and their photometric error."""
from __future__ import annotations

import numpy as np

from simvodis_data.pipeline.cli.qa_page import warp_frame
from simvodis_data.pipeline.storage import checked
from simvodis_data.pipeline.storage.store import read_depth


def warp_into(source: np.ndarray, depth: np.ndarray, K: np.ndarray, c2w_centre: np.ndarray,
              c2w_source: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`source` resampled onto the centre view, given both camera-to-world poses, and the mask of valid pixels."""
    return warp_frame(source, depth, K, np.linalg.inv(c2w_source) @ c2w_centre)


def photometric_error(centre: np.ndarray, warped: np.ndarray, valid: np.ndarray) -> float:
    """Mean absolute difference in grey levels (0-255) over valid pixels."""
    diff = np.abs(centre.astype(np.float32) - warped.astype(np.float32))
    if diff.ndim == 3:
        diff = diff.mean(axis=-1)
    return float(diff[valid].mean()) if valid.any() else float("nan")


def triplet_error(group, prev: int, centre: int, nxt: int, pose_offset: np.ndarray | None = None) -> float:
    """Mean photometric error of warping prev and next into centre for a stored sequence group; `pose_offset`
    (4x4) perturbs the centre pose, for checking that a wrong pose is caught."""
    K = np.array(group.attrs["K"])
    poses = np.stack([checked.read(group, "pose", i) for i in (prev, centre, nxt)])
    c2w_centre = poses[1] if pose_offset is None else poses[1] @ pose_offset
    depth = read_depth(group, centre)
    rgb_centre = checked.read(group, "rgb", centre)
    errors = [photometric_error(rgb_centre, *warp_into(checked.read(group, "rgb", i), depth, K, c2w_centre, c2w))
              for i, c2w in ((prev, poses[0]), (nxt, poses[2]))]
    return float(np.mean(errors))

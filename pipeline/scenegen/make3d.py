"""Write generated stills in Make3D's layout: `Test134/img-<stem>.jpg` with `Gridlaserdata/depth_sph_corr-<stem>.mat`
(MATLAB v5, `Position3DGrid` 55 x 305 x 4: camera-frame x, y, z and depth), and Train400Img/ + Train400Depth/.

Each still looks down the street scene from a different place; the grid is rendered by a camera with the same
field of view sampling the image at 305 columns by 55 rows, so grid cell (r, c) sees what the image shows there.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import scipy.io

from simvodis_data.pipeline.scenegen.render import outdoor_path, render, street_scene

IMAGE_SIZE = (1704, 2272)  # W, H: Make3D's portrait stills
GRID_SIZE = (305, 55)  # W, H of Position3DGrid's first two axes as (rows, columns) = (55, 305)


def _K(size: tuple[int, int]) -> np.ndarray:
    W, H = size
    # A portrait still: the same focal length in both axes at full resolution, scaled per axis for the grid.
    f = 0.75 * IMAGE_SIZE[0]
    sx, sy = W / IMAGE_SIZE[0], H / IMAGE_SIZE[1]
    return np.array([[f * sx, 0, (IMAGE_SIZE[0] / 2) * sx - 0.5], [0, f * sy, (IMAGE_SIZE[1] / 2) * sy - 0.5], [0, 0, 1.0]])


def grid_for(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Position3DGrid (55, 305, 4) from a grid-sized z-depth: x, y, z in the camera frame, then depth."""
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth, depth], axis=-1)


def write_make3d(root: str | Path, test: int = 3, train: int = 0, image_size: tuple[int, int] = IMAGE_SIZE,
                 seed: int = 0) -> Path:
    """Render `test` stills into root/Test134 + root/Gridlaserdata and `train` into Train400Img + Train400Depth."""
    root = Path(root)
    scene = street_scene(seed)
    K_img, K_grid = _K(image_size), _K(GRID_SIZE)
    parts = ((test, "Test134", "Gridlaserdata", 0), (train, "Train400Img", "Train400Depth", 50))
    for count, img_dir, depth_dir, offset in parts:
        if not count:
            continue
        (root / img_dir).mkdir(parents=True, exist_ok=True)
        (root / depth_dir).mkdir(parents=True, exist_ok=True)
        for k, c2w in enumerate(outdoor_path(np.arange(count) * 1.7 + offset)):
            stem = f"10.21op2-p-{139 + k * 4:03d}t000"
            rgb, _ = render(scene, K_img, image_size, c2w)
            _, depth = render(scene, K_grid, GRID_SIZE, c2w)
            cv2.imwrite(str(root / img_dir / f"img-{stem}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            scipy.io.savemat(str(root / depth_dir / f"depth_sph_corr-{stem}.mat"),
                             {"Position3DGrid": grid_for(depth.astype(np.float64), K_grid)}, format="5")
    return root

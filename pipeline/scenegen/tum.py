"""Write a generated sequence in TUM RGB-D's exact on-disk layout (as unpacked from the benchmark's .tgz)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from simvodis_data.pipeline.scenegen.render import cluttered_room, handheld_path, indoor_path, render, room_scene

CAMERAS = {  # native K and distortion of the three freiburg sensors (the values the adapter must know)
    1: ((517.306408, 516.469215, 318.643040, 255.313989), (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)),
    2: ((520.908620, 521.007327, 325.141442, 249.701764), (0.231222, -0.784899, -0.003257, -0.000105, 0.917205)),
    3: ((535.4, 539.2, 320.1, 247.6), None),
}
T0 = 1305031102.0
LAYOUTS = {"room": lambda seed: (room_scene(seed), indoor_path),
           "cluttered": lambda seed: (cluttered_room(seed), lambda t: handheld_path(t, seed))}


def _header(kind: str, name: str, columns: str) -> str:
    return f"# {kind}\n# file: '{name}.bag'\n# {columns}\n"


def write_tum(root: str | Path, frames: int = 60, freiburg: int = 3, name: str = "gen", seed: int = 0,
              gt_gap: tuple[float, float] | None = None, layout: str = "room", fps: float = 30.0) -> Path:
    """Render `frames` frames at ~`fps` Hz (irregular, as the real timestamps are) into
    root/rgbd_dataset_freiburg<freiburg>_<name>/ and return that folder. `gt_gap` = (start, end) seconds
    after the first frame where the groundtruth has no samples. `layout`: "room" (`room_scene`, `indoor_path`)
    or "cluttered" (`cluttered_room(seed)` walked by `handheld_path(seed)`: a different room for every seed)."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {', '.join(LAYOUTS)}")
    rng = np.random.default_rng(seed)
    folder = Path(root) / f"rgbd_dataset_freiburg{freiburg}_{name}"
    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(exist_ok=True)
    (fx, fy, cx, cy), dist = CAMERAS[freiburg]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    scene, path = LAYOUTS[layout](seed)
    t_rel = np.arange(frames) / fps + rng.uniform(-0.004, 0.004, frames) * 30.0 / fps
    t_rel[0] = 0.0
    t_depth = t_rel + rng.uniform(-0.012, 0.012, frames)  # within the association's 0.02 s at any rate
    rgb_lines, depth_lines = [], []
    for k, (t, td, c2w) in enumerate(zip(t_rel, t_depth, path(t_rel))):
        rgb, depth = render(scene, K, (640, 480), c2w, None if dist is None else np.array(dist))
        stamp, dstamp = f"{T0 + t:.6f}", f"{T0 + td:.6f}"
        cv2.imwrite(str(folder / "rgb" / f"{stamp}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(folder / "depth" / f"{dstamp}.png"), np.clip(np.round(depth * 5000), 0, 65535).astype(np.uint16))
        rgb_lines.append(f"{stamp} rgb/{stamp}.png\n")
        depth_lines.append(f"{dstamp} depth/{dstamp}.png\n")
    bag = folder.name
    (folder / "rgb.txt").write_text(_header("color images", bag, "timestamp filename") + "".join(rgb_lines))
    (folder / "depth.txt").write_text(_header("depth maps", bag, "timestamp filename") + "".join(depth_lines))
    gt_t = np.arange(-0.2, t_rel[-1] + 0.2, 0.01)
    if gt_gap is not None:
        gt_t = gt_t[(gt_t < gt_gap[0]) | (gt_t > gt_gap[1])]
    lines = []
    for t, c2w in zip(gt_t, path(gt_t)):
        q = Rotation.from_matrix(c2w[:3, :3]).as_quat()
        lines.append(f"{T0 + t:.4f} " + " ".join(f"{v:.6f}" for v in (*c2w[:3, 3], *q)) + "\n")
    (folder / "groundtruth.txt").write_text(_header("ground truth trajectory", bag, "timestamp tx ty tz qx qy qz qw") + "".join(lines))
    return folder

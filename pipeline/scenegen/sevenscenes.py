"""Write generated sequences in Microsoft 7-Scenes' layout: `<scene>/seq-XX/frame-%06d.color.png`, `.depth.png`
(uint16 millimetres, 65535 = invalid), `.pose.txt` (camera-to-world, formatted as the real files are: tab
separated, right-aligned, 3-digit exponents, CRLF) and `<scene>/TrainSplit.txt` / `TestSplit.txt`."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from simvodis_data.pipeline.scenegen.render import indoor_path, render, room_scene

K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)


def format_number(v: float) -> str:
    """`9.3817085e-001`: C's %e as Microsoft's runtime printed it (three exponent digits)."""
    mantissa, exp = f"{v:.7e}".split("e")
    return f"{mantissa}e{exp[0]}{int(exp[1:]):03d}"


def format_pose(c2w: np.ndarray) -> str:
    return "".join("".join(f"{format_number(v):>16}\t" for v in row) + "\r\n" for row in c2w)


def write_7scenes(root: str | Path, scene: str = "office", sequences: dict[int, str] | None = None, frames: int = 12,
                  jpg: bool = False, invalid_box: bool = True, seed: int = 0) -> Path:
    """Render root/<scene>/seq-XX/ for each sequence number -> split ("train" | "test"), `frames` frames each,
    consecutive sequences continuing along the path. `invalid_box`: a patch of 65535 (invalid) depth.
    Returns the scene folder."""
    sequences = sequences or {1: "train", 2: "test"}
    folder = Path(root) / scene
    room = room_scene(seed)
    for n, (seq, _) in enumerate(sorted(sequences.items())):
        seq_dir = folder / f"seq-{seq:02d}"
        seq_dir.mkdir(parents=True, exist_ok=True)
        t = (n * frames + np.arange(frames)) / 30.0
        for i, c2w in enumerate(indoor_path(t)):
            rgb, depth = render(room, K, SIZE, c2w)
            mm = np.clip(np.round(depth * 1000), 0, 65534).astype(np.uint16)
            mm[depth <= 0] = 65535
            if invalid_box:
                mm[:24, :32] = 65535  # the sensor's dead corner
            stem = seq_dir / f"frame-{i:06d}"
            cv2.imwrite(f"{stem}.color.{'jpg' if jpg else 'png'}", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            cv2.imwrite(f"{stem}.depth.png", mm)
            Path(f"{stem}.pose.txt").write_bytes(format_pose(c2w).encode())
    for name, split in (("TrainSplit.txt", "train"), ("TestSplit.txt", "test")):
        listed = [s for s, sp in sorted(sequences.items()) if sp == split]
        (folder / name).write_bytes("".join(f"sequence{s}\r\n" for s in listed).encode())
    return folder

"""Write a generated scene in ScanNet's layouts: `scans/<scene>/<scene>.sens` (SensorData v4), or the folders
its exporter writes (color/, depth/, pose/, intrinsic/).

Colour and depth are rendered by two cameras at the same pose with ScanNet's own intrinsics (scaled when a
smaller size is asked for), so the adapter has to register depth to colour as it must for the real files.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from simvodis_data.pipeline.scenegen.render import indoor_path, render, room_scene

COLOR_SIZE, DEPTH_SIZE = (1296, 968), (640, 480)
K_COLOR = np.array([[1169.62, 0.0, 646.30], [0.0, 1167.11, 489.93], [0.0, 0.0, 1.0]])  # scene0000_00's
K_DEPTH = np.array([[577.59, 0.0, 318.91], [0.0, 578.73, 242.68], [0.0, 0.0, 1.0]])
DEPTH_SHIFT = 1000.0
T0_US = 19_000_000  # device clock of the first frame, microseconds


def scaled_K(K: np.ndarray, native: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """K for an image of `size` covering the same field of view as `native` (pixel centres at integers)."""
    sx, sy = size[0] / native[0], size[1] / native[1]
    out = K.copy()
    out[0, 0], out[1, 1] = K[0, 0] * sx, K[1, 1] * sy
    out[0, 2], out[1, 2] = (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
    return out


def _mat4(K: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = K
    return out


def sens_header(K_color: np.ndarray, K_depth: np.ndarray, color_size: tuple[int, int], depth_size: tuple[int, int],
                frames: int, sensor: str = "StructureSensor") -> bytes:
    name = sensor.encode()
    mats = np.stack([_mat4(K_color), np.eye(4), _mat4(K_depth), np.eye(4)]).astype("<f4")
    return (struct.pack("<IQ", 4, len(name)) + name + mats.tobytes()
            + struct.pack("<iiIIIIfQ", 2, 1, *color_size, *depth_size, DEPTH_SHIFT, frames))


def sens_frame(c2w: np.ndarray, t_color_us: int, t_depth_us: int, jpeg: bytes, depth_zlib: bytes) -> bytes:
    return (np.asarray(c2w, "<f4").tobytes() + struct.pack("<4Q", t_color_us, t_depth_us, len(jpeg), len(depth_zlib))
            + jpeg + depth_zlib)


def encode_frame(rgb: np.ndarray, depth: np.ndarray, quality: int = 95) -> tuple[bytes, bytes]:
    """JPEG colour and zlib uint16 millimetre depth, as the ScanNet recorder stores them."""
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    mm = np.clip(np.round(depth * DEPTH_SHIFT), 0, 65535).astype("<u2")
    return jpeg.tobytes(), zlib.compress(mm.tobytes(), 1)


def write_sens(path: str | Path, header: bytes, frames: Iterable[bytes]) -> Path:
    """Stream a .sens file: `header` then each encoded frame (from sens_frame), never all in memory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(header)
        for blob in frames:
            f.write(blob)
    return path


def render_frames(frames: int, color_size: tuple[int, int], depth_size: tuple[int, int], seed: int = 0):
    """(c2w, rgb, depth) per frame at 30 Hz along indoor_path; depth rendered by the depth camera."""
    scene = room_scene(seed)
    Kc, Kd = scaled_K(K_COLOR, COLOR_SIZE, color_size), scaled_K(K_DEPTH, DEPTH_SIZE, depth_size)
    for c2w in indoor_path(np.arange(frames) / 30.0):
        rgb, _ = render(scene, Kc, color_size, c2w)
        _, depth = render(scene, Kd, depth_size, c2w)
        yield c2w, rgb, depth


def write_scannet(root: str | Path, frames: int = 30, name: str = "scene0000_00", color_size=COLOR_SIZE,
                  depth_size=DEPTH_SIZE, lost: Iterable[int] = (), export: bool = False, seed: int = 0) -> Path:
    """Render a scene into root/scans/<name>/ (a .sens file, or with `export` the exporter's folders); frames in
    `lost` get ScanNet's -inf pose. Returns the scene folder."""
    folder = Path(root) / "scans" / name
    folder.mkdir(parents=True, exist_ok=True)
    lost = set(lost)
    Kc, Kd = scaled_K(K_COLOR, COLOR_SIZE, color_size), scaled_K(K_DEPTH, DEPTH_SIZE, depth_size)
    rendered = render_frames(frames, color_size, depth_size, seed)
    if not export:
        def blobs():
            for i, (c2w, rgb, depth) in enumerate(rendered):
                pose = np.full((4, 4), -np.inf) if i in lost else c2w
                t = T0_US + round(i * 1e6 / 30)
                yield sens_frame(pose, t, t + 1200, *encode_frame(rgb, depth))
        write_sens(folder / f"{name}.sens", sens_header(Kc, Kd, color_size, depth_size, frames), blobs())
        return folder
    for sub in ("color", "depth", "pose", "intrinsic"):
        (folder / sub).mkdir(exist_ok=True)
    for i, (c2w, rgb, depth) in enumerate(rendered):
        cv2.imwrite(str(folder / "color" / f"{i}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(folder / "depth" / f"{i}.png"), np.clip(np.round(depth * DEPTH_SHIFT), 0, 65535).astype(np.uint16))
        np.savetxt(folder / "pose" / f"{i}.txt", np.full((4, 4), -np.inf) if i in lost else c2w, fmt="%f")
    for kind, M in (("intrinsic_color", _mat4(Kc)), ("intrinsic_depth", _mat4(Kd)),
                    ("extrinsic_color", np.eye(4)), ("extrinsic_depth", np.eye(4))):
        np.savetxt(folder / "intrinsic" / f"{kind}.txt", M, fmt="%f")
    return folder

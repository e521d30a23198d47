"""Write generated data in NYU Depth v2's layouts: a raw scene folder (r-*.ppm, little-endian d-*.pgm, a-*.dump)
and the labeled file (MATLAB v7.3: HDF5 behind MATLAB's 512-byte header, arrays with MATLAB's axes reversed).

The rgb camera has the toolbox's K and lens distortion; the depth camera sits where the toolbox's extrinsics put
it, with its own K and distortion, and records raw Kinect disparity, so the adapter's decoding, undistortion
and registration are all exercised.
"""
from __future__ import annotations

import struct
import time
from pathlib import Path

import cv2
import h5py
import numpy as np

from simvodis_data.pipeline.scenegen.render import indoor_path, render, room_scene

T0 = 1294439283.0

# The published facts the files are made from, copied here from the NYU toolbox (camera_params.m,
# depth_rel2depth.m) rather than imported from the adapter, so that a wrong constant there fails its tests.
NATIVE_SIZE = (640, 480)
NO_RETURN = 2047  # Kinect raw disparity of a pixel without a return
DEPTH_PARAM1, DEPTH_PARAM2 = 351.3, 1092.5  # metres = DEPTH_PARAM1 / (DEPTH_PARAM2 - raw)
K_RGB = np.array([[5.1885790117450188e+02, 0, 3.2558244941119034e+02],
                  [0, 5.1946961112127485e+02, 2.5373616633400465e+02], [0, 0, 1]])
DIST_RGB = np.array([2.0796615318809061e-01, -5.8613825163911781e-01, 7.2231363135888329e-04,
                     1.0479627195765181e-03, 4.9856986684705107e-01])  # OpenCV order k1 k2 p1 p2 k3
K_DEPTH = np.array([[5.8262448167737955e+02, 0, 3.1304475870804731e+02],
                    [0, 5.8269103270988637e+02, 2.3844389626620386e+02], [0, 0, 1]])
DIST_DEPTH = np.array([-9.9897236553084481e-02, 3.9065324602765344e-01, 1.9290592870229277e-03,
                       -1.9422022475975055e-03, -5.1031725053400578e-01])
TOOLBOX_R = np.array([[9.9997798940829263e-01, 5.0518419386157446e-03, 4.3011152014118693e-03],
                      [-5.0359919480810989e-03, 9.9998051861143999e-01, -3.6879781309514218e-03],
                      [-4.3196624923060242e-03, 3.6662365748484798e-03, 9.9998394948385538e-01]])
TOOLBOX_T = np.array([2.5031875059141302e-02, -2.9342312935846411e-04, 6.6238747008330102e-04])
# The toolbox maps X_rgb = -inv(R) X_depth + T; its projection cannot see the overall sign, so the rigid
# motion that places the rgb camera 2.5 cm to the depth camera's right is inv(R) X_depth - T.
DEPTH_TO_RGB = np.block([[np.linalg.inv(TOOLBOX_R), -TOOLBOX_T[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])


def metres_to_raw(depth: np.ndarray) -> np.ndarray:
    """Kinect raw disparity for z-depth in metres (inverse of the toolbox's conversion); no depth -> 2047."""
    with np.errstate(divide="ignore"):
        raw = np.round(DEPTH_PARAM2 - DEPTH_PARAM1 / depth)
    return np.where((depth > 0) & (raw >= 0) & (raw < NO_RETURN), raw, NO_RETURN).astype(np.uint16)


def write_pgm16_le(path: str | Path, raw: np.ndarray) -> None:
    """P5 with maxval 65535 in the header and little-endian samples, as the NYU recorder wrote them."""
    h, w = raw.shape
    Path(path).write_bytes(f"P5\n{w} {h}\n65535\n".encode() + np.ascontiguousarray(raw, "<u2").tobytes())


def write_nyu_raw(root: str | Path, frames: int = 8, name: str = "bedroom_0001", seed: int = 0) -> Path:
    """Render root/<name>/ with `frames` depth frames at ~30 Hz and an rgb stream offset from it in time
    (one extra rgb frame); returns the folder."""
    rng = np.random.default_rng(seed)
    folder = Path(root) / name
    folder.mkdir(parents=True, exist_ok=True)
    scene = room_scene(seed)
    t_depth = np.arange(frames) / 30.0 + rng.uniform(-0.003, 0.003, frames)
    t_rgb = np.append(t_depth + rng.uniform(0.004, 0.012, frames), t_depth[-1] + 1 / 30)
    for k, (t, c2w) in enumerate(zip(t_rgb, indoor_path(t_rgb))):
        rgb, _ = render(scene, K_RGB, NATIVE_SIZE, c2w, DIST_RGB)
        cv2.imwrite(str(folder / f"r-{T0 + t:.6f}-{2956226351 + 33 * k}.ppm"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    for k, (t, c2w) in enumerate(zip(t_depth, indoor_path(t_depth))):
        # The depth camera's pose: rgb camera-to-world composed with depth-to-rgb.
        _, depth = render(scene, K_DEPTH, NATIVE_SIZE, c2w @ DEPTH_TO_RGB, DIST_DEPTH)
        stamp = f"{T0 + t:.6f}-{2955601249 + 33 * k}"
        write_pgm16_le(folder / f"d-{stamp}.pgm", metres_to_raw(depth))
        (folder / f"a-{stamp}.dump").write_bytes(struct.pack("<4d", 0.0, -9.81, 0.0, 0.0))
    return folder


def labeled_frames(count: int, size: tuple[int, int], seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """`count` undistorted rgb (H, W, 3) and registered depth (H, W) frames seen by the rgb camera."""
    scene = room_scene(seed)
    sx, sy = size[0] / NATIVE_SIZE[0], size[1] / NATIVE_SIZE[1]
    K = K_RGB.copy()
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = K[0, 0] * sx, K[1, 1] * sy, (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
    out = [render(scene, K, size, c2w) for c2w in indoor_path(np.linspace(0.0, 6.0, count))]
    return np.stack([r for r, _ in out]), np.stack([d for _, d in out])


def write_mat73_header(path: str | Path) -> None:
    """MATLAB's text header in the first 128 bytes of the 512-byte HDF5 user block."""
    text = (f"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: {time.strftime('%a %b %d %H:%M:%S %Y')} "
            "HDF5 schema 1.00 .").encode()
    header = text.ljust(116, b" ") + b"\x00" * 8 + struct.pack("<H", 0x0200) + b"IM"
    with open(path, "r+b") as f:
        f.write(header)


def write_nyu_labeled(path: str | Path, rgb: np.ndarray, depth: np.ndarray, count: int = 1449) -> Path:
    """A nyu_depth_v2_labeled.mat of `count` frames cycling through the given ones (frame i = given i % len)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n, H, W = depth.shape
    with h5py.File(path, "w", userblock_size=512) as f:
        images = f.create_dataset("images", (count, 3, W, H), np.uint8, chunks=(1, 3, W, H), compression="gzip")
        depths = f.create_dataset("depths", (count, W, H), np.float32, chunks=(1, W, H), compression="gzip")
        for name, cls in (("images", "uint8"), ("depths", "single")):
            f[name].attrs["MATLAB_class"] = np.bytes_(cls)
        for i in range(count):
            images[i] = rgb[i % n].transpose(2, 1, 0)  # MATLAB (H, W, 3, N) read by HDF5 in reverse axis order
            depths[i] = depth[i % n].T
    write_mat73_header(path)
    return path

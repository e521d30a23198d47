"""Write generated extracts in the Málaga Urban Dataset's exact on-disk layout (the extract zips, unpacked).

`malaga-urban-dataset-extract-XX/malaga-urban-dataset-extract-XX_rectified_<W>x<H>_Images/
img_CAMERA1_<unix time>_{left,right}.jpg` at ~20 Hz and `camera_params_rectified_a=0_<W>x<H>.txt` (MRPT INI).
The left camera drives `outdoor_path`; the right one sits 0.119471 m to its right (the real baseline). The
GPS/IMU logs are not written: nothing here reads them.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from simvodis_data.pipeline.scenegen.render import outdoor_path, render, street_scene

NATIVE_SIZE = (1024, 768)
K_1024 = (795.11588, 517.12973, 395.59665)  # fx = fy, cx, cy of the rectified 1024x768 images
BASELINE = 0.119471
T0 = 1261228749.918590
PERIOD = 0.05


def intrinsics(size: tuple[int, int]) -> np.ndarray:
    """The real rectified K resized to `size` (pixel centres at integer coordinates)."""
    f, cx, cy = K_1024
    sx, sy = size[0] / NATIVE_SIZE[0], size[1] / NATIVE_SIZE[1]
    return np.array([[f * sx, 0, (cx + 0.5) * sx - 0.5], [0, f * sy, (cy + 0.5) * sy - 0.5], [0, 0, 1.0]])


def params_text(K: np.ndarray, size: tuple[int, int]) -> str:
    """The rectified camera-params file: MRPT INI, both cameras with the same K, no distortion."""
    cams = []
    for side in ("LEFT", "RIGHT"):
        cams.append(f"[CAMERA_PARAMS_{side}]\nresolution=[{size[0]} {size[1]}]\ncx={K[0, 2]:.5f}\ncy={K[1, 2]:.5f}\n"
                    f"fx={K[0, 0]:.5f}\nfy={K[1, 1]:.5f}\n"
                    "dist=[0.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00]    "
                    "// The order is: [K1 K2 T1 T2 K3]\n")
    return ("% Camera calibration of the Malaga Urban Dataset stereo camera, rectified images (alpha=0)\n"
            "% (MRPT INI format: load with mrpt::img::TStereoCamera)\n\n" + "\n".join(cams) +
            f"\n[CAMERA_PARAMS_LEFT2RIGHT_POSE]\ntranslation_only=[{BASELINE} 0 0]\n"
            "rotation_matrix_only=[1 0 0;0 1 0;0 0 1]\n"
            f"pose_quaternion=[{BASELINE} 0 0 1 0 0 0]\n")


def write_malaga(root: str | Path, extracts: tuple[str, ...] = ("02",), frames: int = 40,
                 size: tuple[int, int] = NATIVE_SIZE, right: bool = True, seed: int = 0) -> Path:
    """Render `frames` stereo pairs per extract under root/ and return root."""
    root = Path(root)
    K = intrinsics(size)
    scene = street_scene(seed, length=40.0 + 0.6 * frames)
    rng = np.random.default_rng(seed)
    to_right = np.eye(4)
    to_right[0, 3] = BASELINE
    for number in extracts:
        name = f"malaga-urban-dataset-extract-{number}"
        images = root / name / f"{name}_rectified_{size[0]}x{size[1]}_Images"
        images.mkdir(parents=True, exist_ok=True)
        (root / name / f"camera_params_rectified_a=0_{size[0]}x{size[1]}.txt").write_text(params_text(K, size))
        t = np.arange(frames) * PERIOD + rng.uniform(-0.0005, 0.0005, frames)
        for t_rel, c2w in zip(t, outdoor_path(t)):
            stamp = f"{T0 + t_rel:.6f}"
            for side, pose in (("left", c2w), ("right", c2w @ to_right))[: 2 if right else 1]:
                rgb, _ = render(scene, K, size, pose)
                cv2.imwrite(str(images / f"img_CAMERA1_{stamp}_{side}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, 95])
    return root

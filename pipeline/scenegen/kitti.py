"""Write generated drives in KITTI raw's and KITTI odometry's exact on-disk layouts.

Raw: `<date>/calib_{cam_to_cam,velo_to_cam,imu_to_velo}.txt` and `<date>/<drive>/image_02|03/{timestamps.txt,
data/%010d.png}`, `velodyne_points/{timestamps*.txt,data/%010d.bin}`, optionally the annotated depth maps
`proj_depth/groundtruth/image_0X/%010d.png` (left out for the first and last 5 frames, as KITTI does).
The grey cameras and oxts/ are not written: nothing here reads them.
Odometry: `dataset/sequences/XX/{calib.txt,times.txt,image_2/%06d.png}` and `dataset/poses/XX.txt`.

The rig is KITTI's own (2011_09_26 and odometry 00 calibrations), scaled to the requested image size. Camera 0
(rectified) drives along `outdoor_path`; camera c sits at t_c = K_c^-1 P_c[:, 3] in its frame
(X_c = X_0 + t_c); the velodyne's points come from ray-casting the same scene, so they lie on its surfaces.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from simvodis_data.pipeline.scenegen.render import Scene, outdoor_path, render, street_scene

RAW_SIZE = (1242, 375)  # 2011_09_26
ODOMETRY_SIZE = (1241, 376)  # sequences 00-02
# Real rectified K (fx, cx, cy) and last columns P_c[:, 3] of the two KITTI calibrations (2011_09_26, odometry 00).
RAW_K = (7.215377e+02, 6.095593e+02, 1.728540e+02)
RAW_P3 = {0: (0.0, 0.0, 0.0), 1: (-3.875744e+02, 0.0, 0.0), 2: (4.485728e+01, 2.163791e-01, 2.745884e-03),
          3: (-3.395242e+02, 2.199936e+00, 2.729905e-03)}
ODOMETRY_K = (7.188560e+02, 6.071928e+02, 1.852157e+02)
ODOMETRY_P3 = {0: (0.0, 0.0, 0.0), 1: (-3.861448e+02, 0.0, 0.0), 2: (4.538225e+01, -1.130887e-01, 3.779761e-03),
               3: (-3.372877e+02, 2.369057e+00, 4.915215e-03)}
R_RECT_00 = np.array([[9.999239e-01, 9.837760e-03, -7.445048e-03], [-9.869795e-03, 9.999421e-01, -4.278459e-03],
                      [7.402527e-03, 4.351614e-03, 9.999631e-01]])
VELO_R = np.array([[7.533745e-03, -9.999714e-01, -6.166020e-04], [1.480249e-02, 7.280733e-04, -9.998902e-01],
                   [9.998621e-01, 7.523790e-03, 1.480755e-02]])
VELO_T = np.array([-4.069766e-03, -7.631618e-02, -2.717806e-01])
ODOMETRY_TR = np.array([[4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
                        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
                        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01]])
TEXTURE_STRETCH = 0.5  # see street_for
T0_NS = {"2011_09_26": np.datetime64("2011-09-26T13:02:25.961661696", "ns")}


@dataclass(frozen=True)
class Rig:
    """A KITTI camera rig at one image size (rectified frames)."""

    size: tuple[int, int]
    K: np.ndarray  # 3x3, shared by the four rectified cameras
    offsets: dict[int, np.ndarray]  # camera -> t_c

    def P(self, cam: int) -> np.ndarray:
        return self.K @ np.c_[np.eye(3), self.offsets[cam]]

    def camera_pose(self, c2w_cam0: np.ndarray, cam: int) -> np.ndarray:
        """Camera-to-world of camera `cam` from camera 0's."""
        T = np.eye(4)
        T[:3, 3] = -self.offsets[cam]
        return c2w_cam0 @ T


def make_rig(size: tuple[int, int], native: tuple[int, int], k: tuple[float, float, float], p3: dict) -> Rig:
    """The real rig at `size`: K resized (pixel centres at integer coordinates), offsets t_c = K^-1 P_c[:, 3]."""
    fx, cx, cy = k
    K_native = np.array([[fx, 0, cx], [0, fx, cy], [0, 0, 1.0]])
    sx, sy = size[0] / native[0], size[1] / native[1]
    K = np.array([[fx * sx, 0, (cx + 0.5) * sx - 0.5], [0, fx * sy, (cy + 0.5) * sy - 0.5], [0, 0, 1.0]])
    return Rig(tuple(size), K, {c: np.linalg.solve(K_native, col) for c, col in p3.items()})


def velo_to_rect0() -> np.ndarray:
    """4x4: velodyne -> rectified camera 0 (R_rect_00 · [R|T])."""
    rect, velo = np.eye(4), np.eye(4)
    rect[:3, :3] = R_RECT_00
    velo[:3, :3], velo[:3, 3] = VELO_R, VELO_T
    return rect @ velo


def _numbers(values) -> str:
    return " ".join(f"{v:.6e}" for v in np.ravel(values))


def _write_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _stamps(n: int, rng: np.random.Generator, period: float = 0.1036) -> np.ndarray:
    """Seconds after the first frame: KITTI's ~10.36 Hz sync rate with millisecond jitter."""
    t = np.arange(n) * period + rng.uniform(-0.001, 0.001, n)
    t[0] = 0.0
    return t


# --- KITTI raw ---------------------------------------------------------------------------------------------


def write_raw_calibration(date_dir: Path, rig: Rig) -> None:
    """calib_cam_to_cam.txt, calib_velo_to_cam.txt and calib_imu_to_velo.txt of one date folder."""
    date_dir.mkdir(parents=True, exist_ok=True)
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    unrect = (1392, 512)
    for cam in range(4):
        lines += [f"S_{cam:02d}: {_numbers(unrect)}",
                  f"K_{cam:02d}: {_numbers(np.array([[980.0, 0, 690.0], [0, 980.0, 233.0], [0, 0, 1]]))}",
                  f"D_{cam:02d}: {_numbers([-0.37, 0.2, 0.002, 0.001, -0.07])}",
                  f"R_{cam:02d}: {_numbers(np.eye(3))}", f"T_{cam:02d}: {_numbers(rig.offsets[cam])}",
                  f"S_rect_{cam:02d}: {_numbers(rig.size)}",
                  f"R_rect_{cam:02d}: {_numbers(R_RECT_00 if cam == 0 else np.eye(3))}",
                  f"P_rect_{cam:02d}: {_numbers(rig.P(cam))}"]
    (date_dir / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    (date_dir / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: {_numbers(VELO_R)}\nT: {_numbers(VELO_T)}\n"
        f"delta_f: {_numbers([0, 0])}\ndelta_c: {_numbers([0, 0])}\n")
    (date_dir / "calib_imu_to_velo.txt").write_text(
        f"calib_time: 25-May-2012 16:47:16\nR: {_numbers(np.eye(3))}\nT: {_numbers([-0.81, 0.32, -0.8])}\n")


def velodyne_scan(scene: Scene, c2w_cam0: np.ndarray) -> np.ndarray:
    """(N, 4) float32 velodyne points (x y z reflectance, velodyne frame) of the scene, ahead of and behind the car.

    Ray-cast through virtual pinhole cameras at the velodyne's centre, the forward one with 64 rows spanning the
    HDL-64's +2 to -25 degrees; rays that hit nothing (sky) return no point, as on the real sensor.
    """
    rect0_from_velo = velo_to_rect0()
    points = []
    views = ((0.0, np.array([[170.0, 0, 199.5], [0, 128.0, 4.5], [0, 0, 1]]), (400, 64)),  # 100 degrees wide
             (np.pi, np.array([[42.5, 0, 49.5], [0, 32.0, 1.0], [0, 0, 1]]), (100, 16)))  # sparse, behind
    for yaw, K, size in views:
        cam_in_rect0 = np.eye(4)
        cam_in_rect0[:3, :3] = [[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]]
        cam_in_rect0[:3, 3] = rect0_from_velo[:3, 3]
        rgb, depth = render(scene, K, size, c2w_cam0 @ cam_in_rect0)
        v, u = np.nonzero(depth > 0)
        z = depth[v, u].astype(np.float64)
        cam_pts = np.c_[(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z, np.ones_like(z)]
        velo_pts = (np.linalg.inv(rect0_from_velo) @ cam_in_rect0 @ cam_pts.T).T
        points.append(np.c_[velo_pts[:, :3], rgb[v, u].mean(axis=1) / 255.0])
    return np.concatenate(points).astype("<f4")


def street_for(frames: int, seed: int) -> Scene:
    """The street, just long enough for `frames` frames at 10 Hz (fewer boxes render faster).

    Its texture waves are stretched to 0.5 m and 1.4 m: a car camera sees surfaces out to tens of metres, where
    the room-sized 0.25 m waves alias (a far ground pixel spans a metre) and no warp could reproduce them.
    """
    scene = street_scene(seed, length=40.0 + 1.2 * frames)
    for box in scene.boxes:
        box.freqs = box.freqs * TEXTURE_STRETCH
    return scene


def write_kitti_raw(root: str | Path, drives: tuple[str, ...] = ("2011_09_26_drive_0001_sync",), frames: int = 20,
                    size: tuple[int, int] = RAW_SIZE, cameras: tuple[int, ...] = (2, 3), annotated: bool = False,
                    seed: int = 0) -> Path:
    """Render `frames` frames of each drive (10 Hz) under root/<date>/ and return root.

    Camera 0's path is `outdoor_path` in `street_for(frames, seed)` for every drive.
    """
    root = Path(root)
    rig = raw_rig(size)
    scene = street_for(frames, seed)
    for d, drive in enumerate(drives):
        date = drive[:10]
        write_raw_calibration(root / date, rig)
        rng = np.random.default_rng(seed + d)
        t = _stamps(frames, rng)
        t0 = T0_NS.get(date, np.datetime64(f"{date.replace('_', '-')}T12:00:00", "ns"))
        folder = root / date / drive
        poses = outdoor_path(t)
        for cam in cameras:
            cam_dir = folder / f"image_0{cam}"
            stamps = t + rng.uniform(0, 2e-4, frames) * (cam - 2)  # each camera has its own trigger times
            _write_kitti_times(cam_dir / "timestamps.txt", t0, stamps)
            for i, c2w in enumerate(poses):
                rgb, depth = render(scene, rig.K, rig.size, rig.camera_pose(c2w, cam))
                _write_png(cam_dir / "data" / f"{i:010d}.png", rgb)
                if annotated and 5 <= i < frames - 5:
                    png = folder / "proj_depth" / "groundtruth" / f"image_0{cam}" / f"{i:010d}.png"
                    png.parent.mkdir(parents=True, exist_ok=True)
                    cv2.imwrite(str(png), np.clip(np.round(depth * 256), 0, 65535).astype(np.uint16))
        velo = folder / "velodyne_points"
        (velo / "data").mkdir(parents=True, exist_ok=True)
        for name, shift in (("timestamps.txt", 0.0), ("timestamps_start.txt", -0.05), ("timestamps_end.txt", 0.05)):
            _write_kitti_times(velo / name, t0, t + shift)
        for i, c2w in enumerate(poses):
            velodyne_scan(scene, c2w).tofile(velo / "data" / f"{i:010d}.bin")
    return root


def _write_kitti_times(path: Path, t0: np.datetime64, seconds: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    stamps = t0 + np.round(seconds * 1e9).astype("timedelta64[ns]")
    path.write_text("".join(str(s).replace("T", " ") + "\n" for s in stamps))


def raw_rig(size: tuple[int, int] = RAW_SIZE) -> Rig:
    return make_rig(size, RAW_SIZE, RAW_K, RAW_P3)


# --- KITTI odometry ----------------------------------------------------------------------------------------


def odometry_rig(size: tuple[int, int] = ODOMETRY_SIZE) -> Rig:
    return make_rig(size, ODOMETRY_SIZE, ODOMETRY_K, ODOMETRY_P3)


def write_kitti_odometry(root: str | Path, sequences: tuple[str, ...] = ("00",), frames: int = 30,
                         size: tuple[int, int] = ODOMETRY_SIZE, cameras: tuple[int, ...] = (2,), poses: bool = True,
                         seed: int = 0) -> Path:
    """Render `frames` frames of each sequence into root/dataset/ and return that folder.

    Camera 0 drives `outdoor_path` in `street_for(frames, seed)`; poses/XX.txt is its pose relative to frame 0.
    """
    dataset = Path(root) / "dataset"
    rig = odometry_rig(size)
    scene = street_for(frames, seed)
    for s, seq in enumerate(sequences):
        folder = dataset / "sequences" / seq
        folder.mkdir(parents=True, exist_ok=True)
        calib = [f"P{cam}: " + " ".join(f"{v:.12e}" for v in rig.P(cam).ravel()) for cam in range(4)]
        calib.append("Tr: " + " ".join(f"{v:.12e}" for v in ODOMETRY_TR.ravel()))
        (folder / "calib.txt").write_text("\n".join(calib) + "\n")
        t = _stamps(frames, np.random.default_rng(seed + s))
        (folder / "times.txt").write_text("".join(f"{v:.6e}\n" for v in t))
        cam0 = outdoor_path(t)
        for cam in cameras:
            for i, c2w in enumerate(cam0):
                rgb, _ = render(scene, rig.K, rig.size, rig.camera_pose(c2w, cam))
                _write_png(folder / f"image_{cam}" / f"{i:06d}.png", rgb)
        if poses:
            (dataset / "poses").mkdir(parents=True, exist_ok=True)
            rel = np.linalg.inv(cam0[0]) @ cam0
            (dataset / "poses" / f"{seq}.txt").write_text("".join(_numbers(p[:3]) + "\n" for p in rel))
    return dataset

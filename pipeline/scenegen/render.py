"""Ray-cast renderer of textured box scenes with exact z-depth, and smooth camera paths.

Written here because the tests need exact depth and poses and no installable renderer gives them without a
GPU. Scenes are axis-aligned boxes: a room seen from inside, solid blocks, or an open street (ground and
facades, sky where nothing is hit). Texture is a smooth function of the 3-D point, so bilinear resampling of
a rendered image is accurate and a warp with the true geometry reproduces the target frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

SKY = np.array([0.55, 0.7, 0.9])


@dataclass
class Box:
    lo: np.ndarray
    hi: np.ndarray
    inside: bool  # True: the camera is inside it (a room); its inner faces are seen
    freqs: np.ndarray = field(default=None)  # (n, 3, 3): n waves per colour channel
    phases: np.ndarray = field(default=None)  # (n, 3)
    amps: np.ndarray = field(default=None)  # (n,): each wave's amplitude about the grey 0.5


@dataclass
class Scene:
    boxes: list[Box]
    sky: bool = False  # rays that hit nothing get the sky colour and depth 0


def _textured(lo, hi, inside: bool, rng: np.random.Generator, waves=(0.25, 0.7), amps=(0.28, 0.18)) -> Box:
    # Wavelengths of 0.25 m and 0.7 m: fine enough to pin a pose to millimetres, smooth at a pixel.
    n = len(waves)
    dirs = rng.normal(size=(n, 3, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    freqs = dirs * (2 * np.pi / np.array(waves))[:, None, None]
    return Box(np.asarray(lo, float), np.asarray(hi, float), inside, freqs, rng.uniform(0, 2 * np.pi, size=(n, 3)),
               np.asarray(amps, float))


def room_scene(seed: int = 0) -> Scene:
    """A 6 x 3 x 8 m room with three blocks in it (indoor)."""
    rng = np.random.default_rng(seed)
    boxes = [_textured([-3, -1.5, -2], [3, 1.5, 6], True, rng)]
    for lo, hi in ([-2.2, 0.3, 2.5], [-1.2, 1.5, 3.5]), ([0.8, -0.5, 3.8], [2.0, 1.5, 4.8]), ([-0.4, 0.6, 4.6], [0.4, 1.5, 5.4]):
        boxes.append(_textured(lo, hi, False, rng))
    return Scene(boxes)


def cluttered_room(seed: int = 0) -> Scene:
    """A deep room of random size (5-8 m wide, 2.8 m high, 10-14 m long) with 6-9 blocks at random places
    (indoor). Seen from `handheld_path(seed)`, surfaces lie 1-14 m away, so no single depth fits a frame: the
    learning benchmark's scenes (the fixed `room_scene`'s depth varies too little to tell a network from a constant).
    Its texture is five waves per channel, 0.4 m to 3 m long: no wave under 4 pixels at 10 m at 128x40 (room_scene's
    0.25 m averages to grey there), and a sum of many lengths is far less periodic than two, so that a photometric
    loss has one clear minimum rather than one every wavelength."""
    rng = np.random.default_rng([seed, 0x524F4F4D])
    half, length = rng.uniform(2.5, 4.0), rng.uniform(10.0, 14.0)
    waves, amps = (0.4, 0.65, 1.1, 1.8, 3.0), (0.16, 0.15, 0.14, 0.13, 0.12)
    boxes = [_textured([-half, -1.4, -1.5], [half, 1.4, length], True, rng, waves, amps)]
    for _ in range(int(rng.integers(6, 10))):
        w, d, h = rng.uniform(0.5, 1.6), rng.uniform(0.5, 1.6), rng.uniform(0.6, 2.6)
        z = rng.uniform(2.0, length - 1.0)
        # the first 6 m of the middle lane is where the camera walks: blocks there stand beside it
        lane = 1.1 if z < 6.5 else 0.0
        side = rng.choice([-1.0, 1.0])
        x = side * rng.uniform(lane + w / 2, max(lane + w / 2, half - w / 2 - 0.1))
        # most stand on the floor (y = 1.4, y points down), some hang from the ceiling
        y0, y1 = (1.4 - h, 1.4) if rng.random() < 0.8 else (-1.4, -1.4 + 0.4 * h)
        boxes.append(_textured([x - w / 2, y0, z - d / 2], [x + w / 2, y1, z + d / 2], False, rng, waves, amps))
    return Scene(boxes)


def street_scene(seed: int = 0, length: float = 200.0) -> Scene:
    """A street along +z: ground plane (y = 1.65 below the camera), facades at x = +-7, parked blocks, sky."""
    rng = np.random.default_rng(seed)
    boxes = [_textured([-40, 1.65, -20], [40, 3.0, length], False, rng),
             _textured([-12, -12, -20], [-7, 1.65, length], False, rng),
             _textured([7, -12, -20], [12, 1.65, length], False, rng)]
    for z in np.arange(5.0, length, 9.0):
        side = rng.choice([-1, 1])
        x0 = side * rng.uniform(3.5, 4.5)
        boxes.append(_textured([x0 - 0.9, 0.2, z], [x0 + 0.9, 1.65, z + 4.0], False, rng))
    return Scene(boxes, sky=True)


def _hit(box: Box, o: np.ndarray, inv: np.ndarray) -> np.ndarray:
    """Ray parameter of the first visible hit with `box` (inf where none), for rays o + t d from one origin `o`
    (3,), given inv = 1 / d (N, 3)."""
    with np.errstate(invalid="ignore"):
        t1 = (box.lo - o) * inv
        t2 = (box.hi - o) * inv
    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
    # fmax / fmin skip the NaN of a ray parallel to a face through the origin (0 * inf), as nanmax would
    tmin = np.fmax(np.fmax(near[:, 0], near[:, 1]), near[:, 2])
    tmax = np.fmin(np.fmin(far[:, 0], far[:, 1]), far[:, 2])
    if box.inside:
        return np.where(tmax > 1e-6, tmax, np.inf)
    return np.where((tmax >= tmin) & (tmin > 1e-6), tmin, np.inf)


def _shade(box: Box, p: np.ndarray) -> np.ndarray:
    waves = np.sin(np.einsum("nij,kj->kni", box.freqs, p) + box.phases[None])  # (k, n, 3)
    return np.clip(0.5 + np.einsum("kni,n->ki", waves, box.amps), 0.0, 1.0)


def render(scene: Scene, K: np.ndarray, size: tuple[int, int], c2w: np.ndarray,
           dist: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 (H, W, 3) and z-depth float32 (H, W) seen by a camera with pose `c2w` (camera-to-world).

    With `dist`, the image is what a lens with that OpenCV distortion records: each pixel looks along the
    ray of its undistorted coordinates.
    """
    W, H = size
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=-1)
    if dist is not None:
        rays = cv2.undistortPoints(pix.reshape(-1, 1, 2), K, np.asarray(dist, float)).reshape(-1, 2)
    else:
        rays = (pix - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
    rays_cam = np.concatenate([rays, np.ones((rays.shape[0], 1))], axis=1)  # z = 1: t is z-depth
    d = rays_cam @ c2w[:3, :3].T
    o = np.broadcast_to(c2w[:3, 3], d.shape)
    with np.errstate(divide="ignore"):
        inv = 1.0 / d
    ts = np.stack([_hit(b, c2w[:3, 3], inv) for b in scene.boxes])
    nearest = np.argmin(ts, axis=0)
    t = ts[nearest, np.arange(ts.shape[1])]
    colour = np.tile(SKY, (t.shape[0], 1))
    for i, box in enumerate(scene.boxes):
        sel = (nearest == i) & np.isfinite(t)
        if sel.any():
            colour[sel] = _shade(box, o[sel] + t[sel, None] * d[sel])
    depth = np.where(np.isfinite(t), t, 0.0)
    rgb = np.round(colour * 255).astype(np.uint8).reshape(H, W, 3)
    return rgb, depth.astype(np.float32).reshape(H, W)


def pose(position, yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world from a position and yaw (about y), pitch (about x), roll (about z), radians."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("yxz", [yaw, pitch, roll]).as_matrix()
    T[:3, 3] = position
    return T


def indoor_path(t: np.ndarray) -> np.ndarray:
    """A slow hand-held sweep through room_scene: ~0.3 m/s, gentle rotation. (N, 4, 4) camera-to-world."""
    out = []
    for s in np.atleast_1d(t):
        p = [0.6 * np.sin(0.35 * s), 0.15 * np.sin(0.9 * s + 1.0), -0.5 + 0.25 * s]
        out.append(pose(p, yaw=0.25 * np.sin(0.4 * s), pitch=0.06 * np.sin(0.7 * s), roll=0.03 * np.sin(1.1 * s)))
    return np.stack(out)


def handheld_path(t: np.ndarray, seed: int = 0) -> np.ndarray:
    """A walk down the middle of `cluttered_room(seed)` at ~0.4 m/s, swaying 0.5 m, looking around (yaw +-0.4 rad,
    pitch +-0.1, roll +-0.05): translation and rotation in every step. (N, 4, 4) camera-to-world."""
    rng = np.random.default_rng([seed, 0x57414C4B])
    ph = rng.uniform(0, 2 * np.pi, 6)
    out = []
    for s in np.atleast_1d(t):
        p = [0.5 * np.sin(0.45 * s + ph[0]), 0.2 * np.sin(0.8 * s + ph[1]), 0.4 * s]
        out.append(pose(p, yaw=0.4 * np.sin(0.5 * s + ph[2]), pitch=0.1 * np.sin(0.6 * s + ph[3]),
                        roll=0.05 * np.sin(0.9 * s + ph[4])))
    return np.stack(out)


def outdoor_path(t: np.ndarray, speed: float = 8.0) -> np.ndarray:
    """A car driving down street_scene at `speed` m/s with a slight weave. (N, 4, 4) camera-to-world."""
    out = []
    for s in np.atleast_1d(t):
        p = [0.8 * np.sin(0.2 * s), 0.0, speed * s]
        out.append(pose(p, yaw=0.15 * np.cos(0.2 * s), pitch=0.01 * np.sin(s)))
    return np.stack(out)

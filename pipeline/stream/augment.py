"""Training augmentation of a triplet: one set of random parameters for its three frames.

Colour jitter follows torchvision's ColorJitter for brightness, contrast and saturation: they blend the image
with black, with its mean grey level and with its grey image by a factor in [0.8, 1.2], in a random order with the
hue step. Each of them is an affine map of RGB, and so is the hue step here, so the four compose into one 3x4
matrix per frame, applied in a single saturating uint8 pass (cv2.transform), which costs a fraction of the
per-op OpenCV chain with an HSV round trip that it replaces (the figures: benchmarks/RESULTS.md, Streaming
loader, jitter). Two differences from torchvision:

- No clamping between the steps, only once at the end. Where no step's values leave 0..255 the result is
  torchvision's float path to within one grey level (uint8 rounding, cv2.transform's fixed point); where one
  does (e.g. brightness 1.2 on a highlight, then contrast 0.8) ours keeps what torchvision clipped (a fraction
  of a grey level on average: RESULTS.md).
- Hue is a rotation of chroma about the grey axis by hue x 2 pi that keeps luma Y, instead of torchvision's shift
  of H in HSV, which keeps max(R, G, B) and min(R, G, B) but not luma. The rotation is in the plane of the
  circular hue atan2(sqrt(3) (G - B), 2R - G - B), where the six HSV primaries and secondaries sit at HSV's own
  hue angles, so a colour's circular hue angle moves by the drawn amount. The two hue steps change the pixels by
  similar amounts yet their results lie apart (RESULTS.md): a hue augmentation of the same range and similar
  strength, not an approximation of torchvision's, and no single affine map can be one (HSV's shift is piecewise
  linear per hue sector). TensorFlow Addons' adjust_hsv_in_yiq rotates hue the same way, about Y in YIQ. Keeping
  HSV's hue would give back most of what the single pass saves (the affine steps around an HSV round trip).

A horizontal flip mirrors the camera too: a pixel u becomes W - 1 - u, so cx' = W - 1 - cx (pixel centres at
integer coordinates) and the skew changes sign. The flipped frames are what a camera in the mirror world
x -> -x sees, so a relative pose T = [R | t] (source <- centre, in camera coordinates) becomes F T F with
F = diag(-1, 1, 1, 1): R' = F R F, t' = (-tx, ty, tz). Depth maps flip with the images.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

JITTER_P = 0.5
FLIP_P = 0.5
BRIGHTNESS = CONTRAST = SATURATION = (0.8, 1.2)
HUE = (-0.1, 0.1)


@dataclass(frozen=True)
class Params:
    jitter: bool
    order: tuple[int, ...]  # of 0 brightness, 1 contrast, 2 saturation, 3 hue
    brightness: float
    contrast: float
    saturation: float
    hue: float
    flip: bool


def draw(seed: int, epoch: int, index: int) -> Params:
    """The parameters of one triplet: a pure function of (seed, epoch, index), so a resumed run repeats them."""
    rng = np.random.default_rng([seed, epoch, index, 0x41554721])
    # Everything is drawn whether used or not, so each parameter has a fixed place in the random stream.
    jitter = bool(rng.random() < JITTER_P)
    order = tuple(int(i) for i in rng.permutation(4))
    b, c, s = (float(rng.uniform(*r)) for r in (BRIGHTNESS, CONTRAST, SATURATION))
    h = float(rng.uniform(*HUE))
    flip = bool(rng.random() < FLIP_P)
    return Params(jitter, order, b, c, s, h, flip)


def jitter(frames: np.ndarray, p: Params) -> np.ndarray:
    """Colour-jittered copy of `frames` (n, H, W, 3) uint8 RGB, the same parameters for every frame.

    One affine colour map per frame (`affine`), applied by one saturating cv2.transform pass; the frames share
    its 3x3 part and differ only in the contrast step's offset (each frame's own mean grey level)."""
    frames = np.ascontiguousarray(frames)
    out = np.empty_like(frames)
    for f, o, m in zip(frames, out, affine(p, [cv2.mean(f)[:3] for f in frames])):
        cv2.transform(f, m, dst=o)
    return out


GREY = np.array([0.299, 0.587, 0.114])  # ITU-R 601 luma, as torchvision's rgb_to_grayscale
# RGB -> (Y, c1, c2): luma and the chroma plane of the circular hue atan2(sqrt(3) (G - B), 2R - G - B), in which
# the six HSV primaries and secondaries sit exactly 60 degrees apart (c1, c2 vanish on grey).
YC = np.array([GREY, [1.0, -0.5, -0.5], [0.0, np.sqrt(3) / 2, -np.sqrt(3) / 2]])
_YC_INV = np.linalg.inv(YC)


def hue_matrix(hue: float) -> np.ndarray:
    """3x3 RGB map that rotates chroma (c1, c2) by hue x 2 pi and keeps luma Y: a hue shift of `hue` turns."""
    c, s = np.cos(2 * np.pi * hue), np.sin(2 * np.pi * hue)
    R = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return _YC_INV @ R @ YC


def affine(p: Params, mean_rgb) -> np.ndarray:
    """The jitter of `p` as 3x4 float32 matrices [A | b] on RGB (0..255), one per mean colour in `mean_rgb`
    ((n, 3), or (3,) for one matrix): the frames' mean colours before the jitter.

    The four steps in p.order, composed without clamping in between: brightness f x, contrast
    f x + (1 - f) g (1, 1, 1) with g the mean grey level of the image so far, exactly GREY . (A mean + b) (the mean
    colour pushed through the steps before it), saturation f x + (1 - f) Y(x) (1, 1, 1), hue `hue_matrix`."""
    mean = np.asarray(mean_rgb, dtype=np.float64)
    means = mean.reshape(-1, 3)
    A, b = np.eye(3), np.zeros_like(means)  # x -> A x + b[k] for frame k
    for op in p.order:
        if op == 0:
            A, b = p.brightness * A, p.brightness * b
        elif op == 1:
            grey = (means @ A.T + b) @ GREY
            A, b = p.contrast * A, p.contrast * b + (1.0 - p.contrast) * grey[:, None]
        else:
            M = (p.saturation * np.eye(3) + (1.0 - p.saturation) * np.outer(np.ones(3), GREY) if op == 2
                 else hue_matrix(p.hue))
            A, b = M @ A, b @ M.T
    out = np.concatenate([np.broadcast_to(A, (len(b), 3, 3)), b[:, :, None]], axis=2).astype(np.float32)
    return out.reshape(mean.shape[:-1] + (3, 4))


def flip_K(K: np.ndarray, width: int) -> np.ndarray:
    """Intrinsics of the horizontally mirrored image of `width` pixels."""
    out = np.array(K, dtype=K.dtype, copy=True)
    out[0, 2] = width - 1 - K[0, 2]
    out[0, 1] = -K[0, 1]
    return out


def flip_pose(T: np.ndarray) -> np.ndarray:
    """A 4x4 rigid transform (camera or world coordinates) in the mirror world x -> -x."""
    F = np.diag([-1.0, 1.0, 1.0, 1.0])
    return F @ T @ F


def apply_inplace(frames: np.ndarray, K: np.ndarray, p: Params) -> np.ndarray:
    """`apply` into `frames` itself (C-contiguous (n, H, W, 3) uint8): the same pixels, no new buffer. K out."""
    if p.jitter:
        for f, m in zip(frames, affine(p, [cv2.mean(f)[:3] for f in frames])):
            cv2.transform(f, m, dst=f)  # per pixel, so in place is exact
    if p.flip:
        n, H, W, _ = frames.shape
        rows = frames.reshape(n * H, W, 3)
        cv2.flip(rows, 1, dst=rows)
        K = flip_K(K, W)
    return K


def apply(frames: np.ndarray, K: np.ndarray, p: Params) -> tuple[np.ndarray, np.ndarray]:
    """Augmented frames (n, H, W, 3) and their K."""
    if p.jitter:
        frames = jitter(frames, p)
    if p.flip:
        n, H, W, _ = frames.shape
        # cv2.flip mirrors each row of the tall image, i.e. every frame, in one SIMD pass
        frames = cv2.flip(np.ascontiguousarray(frames).reshape(n * H, W, 3), 1).reshape(n, H, W, 3)
        K = flip_K(K, W)
    return frames, K

"""Training augmentation of a triplet: one set of random parameters for its three frames.

Colour jitter follows torchvision's ColorJitter: brightness, contrast and saturation blend the image with
black, with its mean grey level and with its grey image by a factor in [0.8, 1.2]; hue rotates H in HSV by up
to 0.1 turn; the four run in a random order. It is done on uint8 with OpenCV (saturating, rounding), which
differs from torchvision's float path by about one grey level and costs a fraction of it.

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
    """Colour-jittered copy of `frames` (n, H, W, 3) uint8 RGB, the same for every frame."""
    n, H, W, _ = frames.shape
    img = np.ascontiguousarray(frames).reshape(n * H, W, 3)  # one tall image: one OpenCV call per op
    for op in p.order:
        if op == 0:  # blend with black; never negative, so convertScaleAbs is a plain saturating scale
            img = cv2.convertScaleAbs(img, alpha=p.brightness)
        elif op == 1:  # blend with the frame's mean grey level
            img = np.concatenate([cv2.addWeighted(f, p.contrast, f, 0.0, (1.0 - p.contrast) * _mean_grey(f))
                                  for f in img.reshape(n, H, W, 3)]).reshape(n * H, W, 3)
        elif op == 2:  # blend with the grey image: one 3x3 colour matrix
            img = cv2.transform(img, (p.saturation * np.eye(3) + (1 - p.saturation) * GREY[None]).astype(np.float32))
        else:
            img = _hue(img, p.hue)
    return img.reshape(n, H, W, 3)


GREY = np.array([0.299, 0.587, 0.114])  # ITU-R 601 luma, as torchvision's rgb_to_grayscale


def _mean_grey(frame: np.ndarray) -> float:
    return float(np.dot(cv2.mean(frame)[:3], GREY))


def _hue(img: np.ndarray, factor: float) -> np.ndarray:
    # *_FULL maps hue to 0..255 for a full turn, so the shift is a modular lookup table on the H channel.
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV_FULL)
    ramp = np.arange(256)
    lut = np.stack([(ramp + int(round(factor * 256))) % 256, ramp, ramp], -1).astype(np.uint8).reshape(256, 1, 3)
    return cv2.cvtColor(cv2.LUT(hsv, lut), cv2.COLOR_HSV2RGB_FULL)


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


def apply(frames: np.ndarray, K: np.ndarray, p: Params) -> tuple[np.ndarray, np.ndarray]:
    """Augmented (n, 3, H, W) channels-first frames and their K, from (n, H, W, 3) frames."""
    if p.jitter:
        frames = jitter(frames, p)
    if p.flip:
        frames = frames[:, :, ::-1]
        K = flip_K(K, frames.shape[2])
    return np.ascontiguousarray(frames.transpose(0, 3, 1, 2)), K

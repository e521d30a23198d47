"""What every picture for people shares: colour bars with their unit, titles over rows and columns, text at one
legible size. Images are BGR uint8 (OpenCV's order); callers holding RGB flip the channels.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

FONT = cv2.FONT_HERSHEY_SIMPLEX
TEXT_SCALE = 0.45  # about 10 px capitals: readable at 100 %, whatever the size of the image beside it
TEXT_HEIGHT = 18  # a line of text with its margins
BAR_WIDTH = 78  # the colour strip and its tick labels
MIN_DISPLAY_HEIGHT = 192  # pictures of smaller frames are drawn at an integer multiple of their size
PATH_COLOURS = [(60, 60, 60), (40, 40, 220), (200, 120, 0), (0, 160, 0)]  # top views: ground truth grey first


def display_scale(height: int) -> int:
    """The integer upscale that makes a frame of `height` at least MIN_DISPLAY_HEIGHT tall (1 when it is)."""
    return max(1, math.ceil(MIN_DISPLAY_HEIGHT / max(height, 1)))


def upscale(img: np.ndarray, scale: int) -> np.ndarray:
    """Each pixel as a scale x scale block (no smoothing: the picture still shows the stored pixels)."""
    return img if scale == 1 else np.repeat(np.repeat(img, scale, 0), scale, 1)


def text_width(text: str, scale: float = TEXT_SCALE) -> int:
    return cv2.getTextSize(text, FONT, scale, 1)[0][0]


def put_text(img: np.ndarray, text: str, x: int, y: int, colour=(0, 0, 0), scale: float = TEXT_SCALE) -> None:
    """Text with its baseline at y."""
    cv2.putText(img, text, (int(x), int(y)), FONT, scale, colour, 1, cv2.LINE_AA)


def titled(img: np.ndarray, text: str, background=(255, 255, 255)) -> np.ndarray:
    """`img` under a strip holding `text` (cut with "..." when wider than the image)."""
    strip = np.full((TEXT_HEIGHT, img.shape[1], 3), background, np.uint8)
    while len(text) > 4 and text_width(text) > img.shape[1] - 8:
        text = text[:-4] + "..."
    put_text(strip, text, 4, TEXT_HEIGHT - 5, (0, 0, 0) if sum(background) > 380 else (255, 255, 255))
    return np.concatenate([strip, img], 0)


def nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """About `count` round numbers (1, 2 or 5 times a power of ten) in [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo] if math.isfinite(lo) else []
    raw = (hi - lo) / max(count - 1, 1)
    power = 10 ** math.floor(math.log10(raw))
    steps = [m * power for m in (0.5, 1, 2, 5, 10)]
    k = next(i for i, step in enumerate(steps) if step >= raw)
    for step in (steps[k], steps[k - 1]):  # the finer step where the coarser leaves fewer than two ticks
        first = math.ceil(lo / step - 1e-9) * step
        ticks = [round(first + i * step, 10) for i in range(int((hi - first) / step + 1e-9) + 1)]
        if len(ticks) >= 2:
            break
    return ticks


def colour_map(values: np.ndarray, lo: float, hi: float, valid: np.ndarray | None = None,
               cmap: int = cv2.COLORMAP_MAGMA) -> np.ndarray:
    """BGR colours of `values` spread linearly over [lo, hi] (clipped; NaN takes lo's colour), black outside
    `valid`: the one colour rule of every depth, disparity and error picture (its colour_bar matches)."""
    norm = np.clip((np.nan_to_num(np.asarray(values, np.float32), nan=lo) - lo) / max(hi - lo, 1e-12), 0, 1)
    out = cv2.applyColorMap(np.round(norm * 255).astype(np.uint8), cmap)
    if valid is not None:
        out[~valid] = 0
    return out


def inverse_depth_colours(depth: np.ndarray) -> tuple[np.ndarray, float]:
    """BGR colours of 1/depth from 0 to its 95th percentile, unknown (depth <= 0) black; and that percentile (1/m),
    which the brightest colour stands for."""
    valid = depth > 0
    inv = np.where(valid, 1 / np.where(valid, depth, 1), 0)
    top = float(np.percentile(inv[valid], 95)) if valid.any() else 1.0
    return colour_map(inv, 0.0, top, valid), top


def colour_bar(height: int, lo: float, hi: float, unit: str, cmap: int = cv2.COLORMAP_MAGMA,
               inverse: bool = False) -> np.ndarray:
    """A vertical colour bar (BGR, BAR_WIDTH wide) for colours spread linearly over [lo, hi], hi at the top.

    inverse: the colours are of 1/value (e.g. 1/depth), and the ticks are labelled in the value (metres), so
    near and far read directly; `unit` is printed above the ticks."""
    bar = np.full((height, BAR_WIDTH, 3), 255, np.uint8)
    top, bottom = TEXT_HEIGHT, height - 6
    if bottom - top < 8:
        return bar
    levels = np.linspace(255, 0, bottom - top).astype(np.uint8)[:, None]
    bar[top:bottom, 4:16] = cv2.applyColorMap(np.repeat(levels, 12, 1), cmap)
    put_text(bar, unit, 2, TEXT_HEIGHT - 6, scale=0.38)
    for position, shown in bar_ticks(lo, hi, inverse, int(np.clip((bottom - top) // 28, 2, 6))):
        y = int(round(bottom - 1 - (position - lo) / max(hi - lo, 1e-12) * (bottom - top - 1)))
        if top <= y < bottom:
            cv2.line(bar, (16, y), (20, y), (0, 0, 0), 1)
            put_text(bar, f"{shown:.3g}", 22, min(max(y + 4, top + 8), bottom), scale=0.38)
    return bar


def bar_ticks(lo: float, hi: float, inverse: bool, count: int) -> list[tuple[float, float]]:
    """(place on the colour scale, value printed) of a colour bar's ticks. inverse: the scale is of 1/value; the
    ticks are spread evenly on it, each at the 2-digit value nearest its place."""
    if not inverse:
        return [(v, v) for v in nice_ticks(lo, hi, count)]
    values = sorted({float(f"{1 / p:.2g}") for p in np.linspace(lo, hi, count + 1) if p > 0.05 * hi})
    return [(1 / v, v) for v in values if lo <= 1 / v <= hi]


def with_bar(img: np.ndarray, bar: np.ndarray) -> np.ndarray:
    """`img` with a colour bar of the same height on its right."""
    if bar.shape[0] != img.shape[0]:
        bar = cv2.resize(bar, (bar.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST)
    return np.concatenate([img, bar], 1)


def pad_to(img: np.ndarray, width: int, value: int = 255) -> np.ndarray:
    return img if img.shape[1] >= width else np.pad(img, ((0, 0), (0, width - img.shape[1]), (0, 0)),
                                                    constant_values=value)


def top_view(centres: dict[str, np.ndarray], unit: str, title: str, size: int = 640) -> np.ndarray:
    """Camera centres seen from above (BGR): x to the right, z up the picture (the camera's y points down), one
    scale on both axes, each axis ticked and labelled in `unit` ("m", or "network units" for a monocular
    trajectory). centres: name -> (N, 3) positions, one colour each; each path starts at a filled dot and ends at
    a ring."""
    paths = [(name, np.asarray(v, float).reshape(-1, 3)[:, [0, 2]], PATH_COLOURS[n % len(PATH_COLOURS)])
             for n, (name, v) in enumerate(centres.items())]
    left, right, top, bottom = 64, 16, 30 + TEXT_HEIGHT * (len(paths) + 1), 44
    canvas = np.full((size, size, 3), 255, np.uint8)
    points = [np.asarray(p, float) for _, p, _ in paths if len(p)]
    allp = np.concatenate(points) if points else np.zeros((1, 2))
    centre = (allp.min(0) + allp.max(0)) / 2
    span = max(float(np.ptp(allp, 0).max()), 1e-9) * 1.05
    side = min(size - left - right, size - top - bottom)
    ox, oy = left + (size - left - right - side) / 2, top + (size - top - bottom - side) / 2

    def px(v):  # (N, 2) x, z -> (N, 2) pixels
        v = np.asarray(v, float)
        return np.stack([ox + ((v[:, 0] - centre[0]) / span + 0.5) * side,
                         oy + side - ((v[:, 1] - centre[1]) / span + 0.5) * side], 1)

    lo = centre - span / 2
    for axis in (0, 1):
        for t in nice_ticks(lo[axis], lo[axis] + span, 6):
            a = px(np.array([[t, lo[1]]]) if axis == 0 else np.array([[lo[0], t]]))[0]
            if axis == 0:
                cv2.line(canvas, (int(a[0]), int(oy)), (int(a[0]), int(oy + side)), (225, 225, 225), 1)
                put_text(canvas, f"{t:.3g}", a[0] - 10, oy + side + 16, scale=0.38)
            else:
                cv2.line(canvas, (int(ox), int(a[1])), (int(ox + side), int(a[1])), (225, 225, 225), 1)
                put_text(canvas, f"{t:.3g}", 4, a[1] + 4, scale=0.38)
    cv2.rectangle(canvas, (int(ox), int(oy)), (int(ox + side), int(oy + side)), (0, 0, 0), 1)
    put_text(canvas, f"x ({unit})", ox + side / 2 - 30, size - 8)
    put_text(canvas, f"z ({unit})", 4, oy - 6)
    put_text(canvas, title, 8, 18)
    for n, (name, p, colour) in enumerate(paths):
        put_text(canvas, name, 8, 18 + TEXT_HEIGHT * (n + 1), colour)
        if not len(p):
            continue
        pts = px(p).round().astype(np.int32)
        cv2.polylines(canvas, [pts], False, colour, 2, cv2.LINE_AA)
        cv2.circle(canvas, tuple(int(v) for v in pts[0]), 5, colour, -1)
        cv2.circle(canvas, tuple(int(v) for v in pts[-1]), 6, colour, 2)
    return canvas

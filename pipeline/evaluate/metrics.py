"""Depth error metrics as the field computes them (monodepth2's compute_errors, its masks and median scaling).

Each image is scored on its own valid pixels and the scores are averaged over images (not pooled over pixels).
Everything is float64: the reference code's float32 agrees to far more than the 3 printed decimals.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
MIN_DEPTH = 1e-3  # predictions are clamped to [MIN_DEPTH, cap]
# Garg et al.'s crop as fractions of the ground-truth height and width (monodepth2's evaluate_depth.py)
GARG = (0.40810811, 0.99189189, 0.03594771, 0.96405229)


def garg_crop(shape: tuple[int, int]) -> tuple[slice, slice]:
    """Rows and columns of the Garg crop of an (H, W) map: int32 of each fraction times the size."""
    H, W = shape
    top, bottom, left, right = np.array([GARG[0] * H, GARG[1] * H, GARG[2] * W, GARG[3] * W]).astype(np.int32)
    return slice(int(top), int(bottom)), slice(int(left), int(right))


def crop_mask(shape: tuple[int, int], rows: slice, cols: slice) -> np.ndarray:
    return _crop_mask(tuple(shape), (rows.start, rows.stop), (cols.start, cols.stop))


@lru_cache(maxsize=16)
def _crop_mask(shape: tuple[int, int], rows: tuple[int, int], cols: tuple[int, int]) -> np.ndarray:
    mask = np.zeros(shape, bool)
    mask[rows[0]:rows[1], cols[0]:cols[1]] = True
    mask.flags.writeable = False  # shared between frames
    return mask


def compute_errors(gt: np.ndarray, pred: np.ndarray, log10: bool = False, deltas: bool = True) -> dict[str, float]:
    """The metrics of one image over paired valid pixels (1-D arrays of depths in metres, pred > 0)."""
    gt, pred = np.asarray(gt, np.float64), np.asarray(pred, np.float64)
    log = np.log10 if log10 else np.log
    out = {"abs_rel": float(np.mean(np.abs(gt - pred) / gt)),
           "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
           "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
           "rmse_log": float(np.sqrt(np.mean((log(gt) - log(pred)) ** 2)))}
    if deltas:
        ratio = np.maximum(gt / pred, pred / gt)
        out.update({f"a{k}": float(np.mean(ratio < 1.25 ** k)) for k in (1, 2, 3)})
    return out


def scale_and_clamp(gt: np.ndarray, pred: np.ndarray, median_scaling: bool = True, scale_factor: float = 1.0,
                    cap: float = 80.0) -> tuple[np.ndarray, float | None]:
    """Prediction times `scale_factor`, then times median(gt) / median(pred) (the per-image ratio, returned),
    clamped to [MIN_DEPTH, cap]."""
    pred = np.asarray(pred, np.float64) * scale_factor
    ratio = None
    if median_scaling:
        ratio = float(np.median(gt) / np.median(pred))
        pred = pred * ratio
    return np.clip(pred, MIN_DEPTH, cap), ratio


def score_image(gt: np.ndarray, pred: np.ndarray, median_scaling: bool = True, scale_factor: float = 1.0,
                cap: float = 80.0, log10: bool = False, deltas: bool = True) -> tuple[dict[str, float], float | None]:
    """Metrics and median-scaling ratio of one image's valid pixels (paired 1-D depths)."""
    scaled, ratio = scale_and_clamp(gt, pred, median_scaling, scale_factor, cap)
    return compute_errors(gt, scaled, log10, deltas), ratio


def summarise(scores: list[dict[str, float]], ratios: list[float]) -> dict:
    """Mean of each metric over images; the ratios' median and the std of ratio / median (monodepth2 prints both)."""
    names = [m for m in METRICS if scores and m in scores[0]]
    out: dict = {"metrics": {m: float(np.mean([s[m] for s in scores])) for m in names} if scores else {}}
    if ratios:
        med = float(np.median(ratios))
        out["ratios"] = {"median": med, "std": float(np.std(np.asarray(ratios) / med)), "count": len(ratios)}
    return out

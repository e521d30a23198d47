"""The KITTI odometry benchmark's metric: the segment errors of its devkit (evaluate_odometry.cpp), vectorised.

Segments start at every 10th frame and end at the first frame whose path length along the ground truth exceeds
the start's by 100, 200, ..., 800 m. Each segment's error pose is inv(inv(P_a) P_b) inv(Q_a) Q_b (P estimate,
Q ground truth, camera-to-world); its translation norm and rotation angle are divided by the length. The
benchmark reports their means over all segments, in % and deg/100 m, and plots them per length and per speed
(the length over the segment's frames at 10 Hz). Inverses are general 4x4 inverses, as the devkit's
Matrix::inv; everything is in float64 (the devkit keeps path lengths and errors in 32-bit floats: about 1e-7
relative).
"""
from __future__ import annotations

from dataclasses import dataclass

from pathlib import Path

import cv2
import numpy as np

from . import report

LENGTHS = np.arange(100.0, 801.0, 100.0)  # metres
STEP = 10  # a segment starts at every 10th frame (every second at 10 Hz)
FRAME_RATE = 10.0  # Hz: KITTI's; the devkit's speed assumes it
SPEEDS = np.arange(2.0, 25.0, 2.0)  # m/s: the devkit's speed bins, each +- 2 m/s (so a segment is in two)
SPEED_HALF_WIDTH = 2.0
MIN_PLOTTED = 3  # the devkit plots a bin only with more than 2.5 segments
TO_PERCENT, TO_DEG_PER_100M = 100.0, 180.0 / np.pi * 100.0


@dataclass
class Segments:
    first: np.ndarray  # start frame of each segment
    last: np.ndarray  # end frame
    length: np.ndarray  # metres (the nominal length: 100 .. 800)
    t_err: np.ndarray  # translation error / length (m/m)
    r_err: np.ndarray  # rotation error / length (rad/m)
    speed: np.ndarray  # m/s

    def __len__(self) -> int:
        return len(self.first)


def path_distances(poses: np.ndarray) -> np.ndarray:
    """Distance travelled along the positions up to each pose (0 at the first)."""
    xyz = np.asarray(poses, np.float64)[:, :3, 3]
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])


def rotation_error(E: np.ndarray) -> np.ndarray:
    """The devkit's rotation angle of error poses (..., 4, 4): acos of (trace - 1) / 2, clamped to [-1, 1]."""
    d = 0.5 * (E[..., 0, 0] + E[..., 1, 1] + E[..., 2, 2] - 1.0)
    return np.arccos(np.clip(d, -1.0, 1.0))


def segments(estimate: np.ndarray, groundtruth: np.ndarray) -> Segments:
    """Every segment of the devkit's calcSequenceErrors, in its order (by start frame, then by length)."""
    P, Q = np.asarray(estimate, np.float64), np.asarray(groundtruth, np.float64)
    if P.shape != Q.shape:
        raise ValueError(f"{len(P)} estimated poses for {len(Q)} ground-truth poses")
    dist = path_distances(Q)
    first = np.repeat(np.arange(0, len(Q), STEP), len(LENGTHS))
    length = np.tile(LENGTHS, len(first) // len(LENGTHS))
    # the first frame whose distance exceeds the start's by the length (dist never decreases, so it is after first)
    last = np.searchsorted(dist, dist[first] + length, side="right")
    keep = last < len(Q)
    first, last, length = first[keep], last[keep], length[keep]
    delta_gt = np.linalg.inv(Q[first]) @ Q[last]
    delta_est = np.linalg.inv(P[first]) @ P[last]
    E = np.linalg.inv(delta_est) @ delta_gt
    t = np.linalg.norm(E[:, :3, 3], axis=1)
    speed = length / ((last - first + 1) / FRAME_RATE)
    return Segments(first, last, length, t / length, rotation_error(E) / length, speed)


def _row(seg: Segments, mask: np.ndarray) -> dict:
    n = int(mask.sum())
    return {"segments": n,
            "t_err_percent": float(np.mean(seg.t_err[mask]) * TO_PERCENT) if n else None,
            "r_err_deg_per_100m": float(np.mean(seg.r_err[mask]) * TO_DEG_PER_100M) if n else None}


def summary(seg: Segments, alignment: str) -> dict:
    """The benchmark's numbers: means over all segments, and per length and per speed bin (with counts)."""
    body = {"alignment": alignment, "devkit": "evaluate_odometry.cpp", **_row(seg, np.ones(len(seg), bool))}
    body["lengths"] = [{"length_m": float(L), **_row(seg, seg.length == L)} for L in LENGTHS
                       if np.any(seg.length == L)]
    body["speeds"] = [{"speed_kmh": float(s * 3.6), **_row(seg, np.abs(seg.speed - s) < SPEED_HALF_WIDTH)}
                      for s in SPEEDS if np.any(np.abs(seg.speed - s) < SPEED_HALF_WIDTH)]
    return body


LENGTH_COLUMNS = ["length_m", "segments", "t_err_percent", "r_err_deg_per_100m"]
SPEED_COLUMNS = ["speed_kmh", "segments", "t_err_percent", "r_err_deg_per_100m"]


def describe(body: dict) -> str:
    """One line for the printed report."""
    if not body["segments"]:
        return "KITTI segment errors: no segment (the ground truth's path is shorter than 100 m)"
    note = "" if body["alignment"] in ("none", "se3") else " (the devkit aligns nothing: --align none for its numbers)"
    return (f"KITTI segment errors ({body['segments']} segments, after {body['alignment']} alignment{note}): "
            f"t_err {body['t_err_percent']:.2f} %, r_err {body['r_err_deg_per_100m']:.2f} deg/100 m")


# --- the devkit's two plots ------------------------------------------------------------------------------


def plots(body: dict) -> dict[str, np.ndarray]:
    """error_vs_length.png and error_vs_speed.png: translation (%) and rotation (deg/100 m) side by side, over
    the bins the devkit plots (3 segments or more)."""
    out = {}
    for name, rows, key, label in (("error_vs_length", body["lengths"], "length_m", "path length (m)"),
                                   ("error_vs_speed", body["speeds"], "speed_kmh", "speed (km/h)")):
        rows = [r for r in rows if r["segments"] >= MIN_PLOTTED]
        x = np.array([r[key] for r in rows])
        panels = [line_plot(x, np.array([r["t_err_percent"] for r in rows]), label, "translation error (%)"),
                  line_plot(x, np.array([r["r_err_deg_per_100m"] for r in rows]), label, "rotation error (deg/100 m)")]
        out[name] = np.concatenate(panels, axis=1)
    return out


def line_plot(x: np.ndarray, y: np.ndarray, xlabel: str, ylabel: str, size: tuple[int, int] = (480, 360)) -> np.ndarray:
    """A small line plot with markers and labelled axes (BGR); 'no segment' when empty."""
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 30, 50
    font, black = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0)
    cv2.putText(img, ylabel, (left, 20), font, 0.5, black, 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (left + (W - left - right) // 2 - 50, H - 12), font, 0.45, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (W - right, H - bottom), black, 1)
    if not len(x):
        cv2.putText(img, "no segment", (W // 2 - 40, H // 2), font, 0.5, black, 1, cv2.LINE_AA)
        return img
    x0, x1 = float(x.min()), float(x.max()) if x.max() > x.min() else float(x.min()) + 1.0
    y1 = float(np.max(y)) * 1.15 if np.max(y) > 0 else 1.0
    px = lambda v: int(round(left + (v - x0) / (x1 - x0) * (W - left - right - 20) + 10))
    py = lambda v: int(round(H - bottom - v / y1 * (H - top - bottom)))
    for k in range(5):  # y ticks from 0
        v = y1 * k / 4
        cv2.line(img, (left - 4, py(v)), (left, py(v)), black, 1)
        cv2.putText(img, f"{v:.2f}", (8, py(v) + 4), font, 0.4, black, 1, cv2.LINE_AA)
    for v in x:
        cv2.line(img, (px(v), H - bottom), (px(v), H - bottom + 4), black, 1)
        cv2.putText(img, f"{v:.0f}", (px(v) - 12, H - bottom + 18), font, 0.4, black, 1, cv2.LINE_AA)
    points = np.array([[px(a), py(b)] for a, b in zip(x, y)], np.int32)
    cv2.polylines(img, [points], False, (200, 80, 0), 2, cv2.LINE_AA)
    for p in points:
        cv2.circle(img, tuple(int(v) for v in p), 4, (40, 40, 220), -1, cv2.LINE_AA)
    return img


def write(out: Path, prefix: str, body: dict) -> None:
    """The segment metric's per-length and per-speed CSVs and the devkit's two plots."""
    report.write_csv(out / f"{prefix}kitti_lengths.csv", body["lengths"], LENGTH_COLUMNS)
    report.write_csv(out / f"{prefix}kitti_speeds.csv", body["speeds"], SPEED_COLUMNS)
    for name, image in plots(body).items():
        report.write_png(out / f"{prefix}{name}.png", image)

"""What a training run leaves for people to read: metrics.jsonl (with the throughput of the steps logged
together) and val.jsonl, TensorBoard events, and epoch_XXX.png (the loss curves above validation depth maps)."""
from __future__ import annotations

import json
import os

import cv2
import numpy as np
import torch

from ..core import pictures

PANELS_PER_ROW = 2


class Window:
    """The steps logged together: their time, the part of it spent waiting for data, the examples they took."""

    def __init__(self) -> None:
        self.wait, self.time, self.examples = 0.0, 0.0, 0

    def rates(self) -> dict[str, float]:
        """metrics.jsonl's examples_per_s and data_wait_frac."""
        return {"examples_per_s": self.examples / max(self.time, 1e-9),
                "data_wait_frac": self.wait / max(self.time, 1e-9)}


def append_jsonl(path: str, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def jsonl_lines(path: str) -> list[tuple[str, dict]]:
    """(line, record) of each line that parses; a kill mid-append leaves the last one cut."""
    out = []
    with open(path, errors="replace") as f:
        for line in f:
            try:
                record = json.loads(line)
            except ValueError:
                continue
            if isinstance(record, dict):
                out.append((line.rstrip("\n") + "\n", record))
    return out


def tensorboard(run_dir: str, purge_step: int):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    # purge_step hides the events a killed run wrote past the checkpoint it resumes from
    return SummaryWriter(os.path.join(run_dir, "tb"), purge_step=purge_step)


def depth_panel(frame: torch.Tensor, disp: torch.Tensor) -> np.ndarray:
    """RGB frame above its colour-mapped disparity, each titled, the disparity with its colour bar (BGR uint8 for
    OpenCV). The colours span the 1st to 99th percentile of the network's disparity (its 1/depth, before the
    depth range is applied)."""
    rgb = frame.permute(1, 2, 0).cpu().numpy()[..., ::-1]
    d = disp.float().cpu().numpy()
    lo, hi = float(np.percentile(d, 1)), float(np.percentile(d, 99))
    colour = pictures.colour_map(d, lo, hi)
    blank = np.full((rgb.shape[0], pictures.BAR_WIDTH, 3), 255, np.uint8)
    top = pictures.titled(pictures.with_bar(np.ascontiguousarray(rgb), blank), "validation frame")
    bottom = pictures.titled(pictures.with_bar(colour, pictures.colour_bar(colour.shape[0], lo, hi, "1/depth")),
                             "predicted disparity (1/depth)")
    return np.concatenate([top, bottom], 0)


def _plot(canvas: np.ndarray, xs, ys, x_range, y_range, colour) -> None:
    h, w = canvas.shape[:2]
    m = 40
    px = m + (np.asarray(xs, float) - x_range[0]) / max(x_range[1] - x_range[0], 1e-9) * (w - 2 * m)
    py = h - m - (np.asarray(ys, float) - y_range[0]) / max(y_range[1] - y_range[0], 1e-9) * (h - 2 * m)
    pts = np.stack([px, py], 1).round().astype(np.int32)
    if len(pts) == 1:
        cv2.circle(canvas, tuple(int(v) for v in pts[0]), 3, colour, -1)
    else:
        cv2.polylines(canvas, [pts], False, colour, 2, cv2.LINE_AA)


def report_image(history: list, val_history: list, panels: list, width: int = 960) -> np.ndarray:
    """Loss curves (train blue, val red) above a row of validation depth maps."""
    canvas = np.full((300, width, 3), 255, np.uint8)
    series = [([r["step"] for r in history], [r["loss"] for r in history], (200, 80, 0)),
              ([r["step"] for r in val_history], [r["val_loss"] for r in val_history], (0, 0, 220))]
    allx = [x for s in series for x in s[0]]
    ally = [y for s in series for y in s[1]]
    cv2.rectangle(canvas, (40, 40), (width - 40, 260), (0, 0, 0), 1)
    if allx:
        xr, yr = (min(allx), max(allx) + 1e-9), (min(ally), max(ally) + 1e-9)
        for xs, ys, colour in series:
            if xs:
                _plot(canvas, xs, ys, xr, yr, colour)
        font = cv2.FONT_HERSHEY_SIMPLEX
        cv2.putText(canvas, f"{yr[1]:.4f}", (44, 54), font, 0.4, (0, 0, 0), 1)
        cv2.putText(canvas, f"{yr[0]:.4f}", (44, 276), font, 0.4, (0, 0, 0), 1)
        cv2.putText(canvas, f"step {int(xr[1])}", (width - 110, 290), font, 0.4, (0, 0, 0), 1)
    cv2.putText(canvas, "loss (photometric + smoothness) against step: train (blue), val (red)", (44, 30),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    if not panels:
        return canvas
    rows = []
    for k in range(0, len(panels), PANELS_PER_ROW):  # two a row: their text stays at a readable size
        row = np.concatenate([pictures.pad_to(p, max(q.shape[1] for q in panels)) for p in panels[k:k + PANELS_PER_ROW]], 1)
        scale = min(1.0, width / row.shape[1])
        if scale < 1:
            row = cv2.resize(row, (width, max(1, int(round(row.shape[0] * scale)))), interpolation=cv2.INTER_AREA)
        rows.append(pictures.pad_to(row, width))
    return np.concatenate([canvas, *rows], 0)

"""What evaluation writes and prints: metrics.json (last: its presence means the folder is complete),
per_frame.csv, PNG panels, and tables rounded to 3 decimals in the paper's column order."""
from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import cv2
import numpy as np

from ...core import durable, pictures
from ...core.errors import UsageError

METRICS_FILE = "metrics.json"
PANEL_WIDTH = 640
TOP_VIEW_TITLE = "top view: x right, z forward"


def prepare(out: str | Path | None) -> Path | None:
    """The output folder, made; a metrics.json of an earlier run is removed first, so that a run that stops
    half way never leaves a folder that looks complete."""
    if out is None:
        return None
    out = durable.local_folder(out, "eval")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / METRICS_FILE).unlink(missing_ok=True)
    except OSError as exc:
        from ..storage.location import fault_of

        raise (fault_of(exc, str(out)) or exc) from None
    return out


def _clean(value):
    """JSON without NaN: a metric that could not be computed is null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, np.generic):
        return _clean(value.item())
    return value


def write_json(path: Path, body: dict) -> Path:
    return durable.write_text(path, json.dumps(_clean(body), indent=1, default=str) + "\n")


def write_csv(path: Path, rows: list[dict], columns: list[str]) -> Path:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    return durable.write_text(path, buf.getvalue())


def write_png(path: Path, image: np.ndarray) -> Path:
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed")
    return durable.write_bytes(path, data.tobytes())


def write_top_view(path: Path, trajectories: dict[str, np.ndarray]) -> Path:
    """A PNG of camera-to-world trajectories (name -> (N, 4, 4)) seen from above, in metres."""
    return write_png(path, pictures.top_view({name: poses[:, :3, 3] for name, poses in trajectories.items()}, "m",
                                             TOP_VIEW_TITLE))


def table(rows: dict[str, dict[str, float]], columns: list[str], labels: dict[str, str] | None = None,
          first: str = "") -> str:
    """A plain-text table: one row per key, the columns' values with 3 decimals ("-" where absent)."""
    labels = labels or {}
    heads = [first] + [labels.get(c, c) for c in columns]
    body = [[name] + [_fmt(values.get(c)) for c in columns] for name, values in rows.items()]
    widths = [max(len(r[i]) for r in [heads] + body) for i in range(len(heads))]
    line = lambda cells: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([line(heads)] + [line(r) for r in body])


def _fmt(value) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value:.3f}"


# --- pictures -------------------------------------------------------------------------------------------


def _fit(img: np.ndarray, width: int = PANEL_WIDTH) -> np.ndarray:
    h = max(1, round(img.shape[0] * width / img.shape[1]))
    return cv2.resize(img, (width, h), interpolation=cv2.INTER_NEAREST if img.shape[1] < width else cv2.INTER_AREA)


def depth_panel(rgb: np.ndarray, gt: np.ndarray, pred: np.ndarray, mask: np.ndarray, title: str) -> np.ndarray:
    """Image, ground truth, prediction and |error| / gt, stacked (BGR), each row titled and the coloured ones
    with their colour bar (depth in metres, coloured by 1/depth). Sparse ground truth is dilated for display only;
    the prediction is shown where it was evaluated or could be."""
    lo, hi = (float(np.percentile(gt[mask], 2)), float(np.percentile(gt[mask], 98))) if mask.any() else (0.0, 1.0)
    grow = lambda m: cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0 if m.mean() < 0.2 else m
    shown = cv2.dilate(np.where(mask, gt, 0).astype(np.float32), np.ones((3, 3), np.uint8)) if mask.mean() < 0.2 else gt
    err = np.where(mask, np.abs(gt - pred) / np.where(mask, gt, 1), 0)
    near, far = 1 / max(lo, 1e-3), 1 / max(hi, 1e-3)  # the colour range, in 1/depth
    rows = [("image", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR), None),
            ("ground truth (black: none)", pictures.colour_map(1 / np.maximum(shown, 1e-3), far, near, grow(mask)),
             (far, near, "depth m", cv2.COLORMAP_MAGMA, True)),
            ("prediction (scaled as evaluated)", pictures.colour_map(1 / np.maximum(pred, 1e-3), far, near, np.isfinite(pred)),
             (far, near, "depth m", cv2.COLORMAP_MAGMA, True)),
            ("|error| / ground truth", pictures.colour_map(err, 0.0, 0.5, grow(mask), cv2.COLORMAP_JET),
             (0.0, 0.5, "rel. err", cv2.COLORMAP_JET, False))]
    out = []
    for label, img, bar in rows:
        img = _fit(img)
        strip = (pictures.colour_bar(img.shape[0], bar[0], bar[1], bar[2], bar[3], inverse=bar[4]) if bar
                 else np.full((img.shape[0], pictures.BAR_WIDTH, 3), 255, np.uint8))
        out.append(pictures.titled(pictures.with_bar(img, strip), label))
    return pictures.titled(np.concatenate(out, 0), title, background=(60, 60, 60))

"""`simvodis-data eval depth`: one split's depth metrics, for a trained run or anyone's predictions array.

Each frame: the prediction (a disparity, or a depth with `predictions_are="depth"`) is moved onto the ground
truth's grid (pipeline/evaluate/resample.py), inverted to depth, median-scaled and clamped, and scored on the
split's valid pixels (pipeline/evaluate/metrics.py); the scores are averaged over frames.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from tqdm import tqdm

from ...core.errors import InputError, UsageError
from ...core.inputs import regular
from . import metrics, report, resample, splits

if TYPE_CHECKING:  # the network (and torch) load only when a run is evaluated
    from .predict import Predictor

COLUMNS = ["row", "entry", "sequence", "frame", "status", "valid_pixels", "outside_view", *metrics.METRICS, "ratio"]
MAX_NPY_BYTES = 64 << 30


@dataclass
class DepthOptions:
    split: str
    data: str | Path
    out: str | Path | None = None
    cap: float | None = None  # tum and 7scenes only
    protocol: str = "paper"  # make3d: paper | godard
    median_scaling: bool = True
    scale_factor: float = 1.0
    partial: bool = False
    sequences: list[str] | None = None  # tum and 7scenes only
    frames_step: int = 1
    panels: int = 2  # PNG panels of the best and of the worst frames
    progress: bool = True


@dataclass
class Scored:
    row: dict
    panel: tuple | None = None  # (abs_rel, ground truth, prediction on its grid, protocol mask, scale applied)


@dataclass
class _Panels:
    """The frames with the lowest and the highest abs_rel so far (`keep` of each)."""
    keep: int
    best: list = field(default_factory=list)
    worst: list = field(default_factory=list)
    seen: int = 0

    def offer(self, key: float, item: tuple) -> None:
        self.seen += 1
        self.best = sorted(self.best + [(key, self.seen, item)], key=lambda b: b[:2])[:self.keep]
        self.worst = sorted(self.worst + [(-key, self.seen, item)], key=lambda b: b[:2])[:self.keep]


def evaluate_depth(options: DepthOptions, predictor: Predictor | None = None, predictions: str | Path | None = None,
                   predictions_are: str = "disparity", echo=None) -> dict:
    """Evaluate and (with options.out) write metrics.json, per_frame.csv and panels; returns metrics.json's body."""
    started = time.time()
    chosen = splits.protocol(options.split, options.cap, options.protocol)
    if (predictor is None) == (predictions is None):
        raise UsageError("give one of --run RUN, --checkpoint FILE or --predictions FILE.npy")
    if predictions_are not in ("disparity", "depth"):
        raise UsageError("--predictions-are must be disparity or depth")
    selection = splits.select(chosen, options.data, options.sequences, options.frames_step)
    check_found(selection, options.partial)
    given = read_npy(predictions, len(selection.frames), f"frames in split {chosen.split}'s list", 3) \
        if predictions is not None else None
    unusable = check_values(predictions, given, predictions_are, options.partial) if given is not None else set()
    store = splits.Store.of(selection)
    for sequence in sorted({f.sequence for f in selection.found}):
        store.group(sequence)  # every sequence's ground truth checked before any work
    if predictor is not None and chosen.region == "half":
        _check_serves_half(store, selection)
    out = report.prepare(options.out)
    panels = _Panels(options.panels)
    rows = []
    found = selection.found
    step = predictor.batch_size if predictor is not None else 64
    bar = tqdm(total=len(found), desc=f"eval depth {chosen.split}", disable=not options.progress, dynamic_ncols=True)
    for start in range(0, len(found), step):
        batch = found[start:start + step]
        preds = predictor.disparities([store.rgb(f) for f in batch]) if predictor is not None \
            else [np.asarray(given[f.row], np.float32) for f in batch]
        for frame, pred in zip(batch, preds):
            if frame.row in unusable:  # --partial: skipped, saying why
                rows.append({"row": frame.row, "entry": frame.entry, "sequence": frame.sequence, "frame": frame.index,
                             "valid_pixels": 0, "outside_view": 0, "status": UNUSABLE.format(kinds=PLURAL[predictions_are])})
                continue
            scored = score_frame(store, frame, pred, predictor is None, predictions_are, options)
            rows.append(scored.row)
            if scored.panel is not None:
                panels.offer(scored.panel[0], (frame, *scored.panel))
        bar.update(len(batch))
    bar.close()
    body = _summary(selection, rows, options, predictor, predictions, predictions_are, time.time() - started)
    if not body["counts"]["evaluated"]:  # nothing measured is not a result
        skipped = ", ".join(f"{v} {k}" for k, v in body["counts"]["skipped"].items())
        raise InputError(predictions if predictions is not None else selection.store,
                         f"no frame of split {chosen.split} could be evaluated (skipped: {skipped})")
    if out is not None:
        _write(out, selection, rows, panels, store, body, predictions_are)
    return body


def check_found(selection: splits.Selection, partial: bool) -> None:
    missing, total = len(selection.missing), len(selection.frames)
    if not selection.found:
        raise InputError(selection.store, f"none of the {total} frames of split {selection.protocol.split} is here "
                                          f"(first: {selection.frames[0].entry})")
    if missing and not partial:
        raise InputError(selection.store, f"{missing} of the {total} frames of split {selection.protocol.split} are "
                                          f"missing (first: {selection.missing[0].entry}); pass --partial to evaluate "
                                          f"the {total - missing} found")


def read_npy(path: str | Path, expected: int, what: str, ndim: int, tail: tuple | None = None) -> np.ndarray:
    """A .npy array (memory-mapped, no pickles) of `expected` rows of `ndim` dimensions (and shape `tail` after
    the first), or an InputError naming the file."""
    path = Path(path).expanduser()
    if regular(path, "predictions array").st_size > MAX_NPY_BYTES:
        raise InputError(path, f"{path.stat().st_size} bytes: larger than any predictions array")
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise InputError(path, f"not a .npy array ({str(exc).splitlines()[0][:120]})") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu" or arr.ndim != ndim:
        raise InputError(path, f"holds {getattr(arr, 'dtype', '?')} of shape {getattr(arr, 'shape', '?')}, expected "
                               f"numbers of {ndim} dimensions")
    if tail is not None and tuple(arr.shape[1:]) != tuple(tail):
        raise InputError(path, f"holds shape {arr.shape}, expected (N, {', '.join(map(str, tail))})")
    if len(arr) != expected:
        raise InputError(path, f"holds {len(arr)} predictions, the {expected} {what} need one each")
    return arr


PLURAL = {"disparity": "disparities", "depth": "depths"}
UNUSABLE = "prediction holds {kinds} that are not positive and finite"


def check_values(path: str | Path, arr: np.ndarray, kind: str, partial: bool = False) -> set[int]:
    """Every value positive and finite (a zero disparity is no depth at all; NaN and inf are none either): the
    first frame that is not is refused by its index, or, with `partial`, the set of such frames is returned."""
    unusable: set[int] = set()
    for start in range(0, len(arr), 64):
        chunk = np.asarray(arr[start:start + 64])
        with np.errstate(invalid="ignore"):
            bad = ~((chunk > 0) & np.isfinite(chunk)).reshape(len(chunk), -1).all(1)
        if bad.any() and not partial:
            k = start + int(np.argmax(bad))
            raise InputError(path, f"prediction {k} holds NaN, infinite, zero or negative {PLURAL[kind]}; pass --partial "
                                   "to evaluate the other frames")
        unusable |= {start + int(k) for k in np.flatnonzero(bad)}
    return unusable


def _check_serves_half(store: splits.Store, selection: splits.Selection) -> None:
    for seq in sorted({f.sequence for f in selection.found}):
        view = resample.View.of(store.group(seq).attrs)
        x0, y0, w, h = region_of("half", view.native_size)
        cx, cy, cw, ch = view.crop
        if not (cx <= x0 and cy <= y0 and cx + cw >= x0 + w and cy + ch >= y0 + h):
            raise InputError(store.path / "store.zarr" / seq,
                             f"its view (crop {list(view.crop)}) does not hold the 2:1 centre crop {[x0, y0, w, h]} "
                             "that --protocol godard evaluates: ingest Make3D with a 2:1 --size (e.g. 640x320)")


def region_of(region: str, native_size: tuple[int, int]) -> tuple[int, int, int, int]:
    """Make3D's native regions: the 640:192 centre band the paper evaluates, or Godard's 2:1 centre crop."""
    W, H = native_size
    h = round(W * 192 / 640) if region == "band" else W // 2
    return 0, (H - h) // 2, W, h


def on_grid(store: splits.Store, frame: splits.Frame, pred: np.ndarray, theirs: bool
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ground truth, prediction on its grid, the protocol's pixel mask) of one frame."""
    p = store.protocol
    view = resample.View.of(store.group(frame.sequence).attrs)
    gt = store.truth(frame)
    crop = np.ones(gt.shape, bool)
    if p.grid == "native":
        grid = resample.on_native_grid(pred, view, theirs)
        if p.crop == "garg":
            crop = metrics.crop_mask(gt.shape, *metrics.garg_crop(gt.shape))
    elif p.grid == "stored":
        grid = resample.on_stored_grid(pred, view, theirs)
        if p.crop == "nyu":
            crop = splits.nyu_crop_mask(*resample.stored_sources(view), view.native_size)
    else:
        gt, grid = _make3d(gt, pred, view, theirs, p)
        crop = np.ones(gt.shape, bool)
    return gt, grid, store.valid(gt) & crop


def _make3d(grid_truth: np.ndarray, pred: np.ndarray, view: resample.View, theirs: bool,
            p: splits.Protocol) -> tuple[np.ndarray, np.ndarray]:
    """Make3D's laser rows and the prediction on the same grid.

    paper: our band prediction resized onto laser rows 21:33 (SimVODIS's script); a whole-image prediction is
    resized to the whole laser grid first (monodepth2's resize to the ground truth), then cut to those rows.
    godard: laser rows 17:38 resized (nearest) onto the prediction of the 2:1 centre crop."""
    top, bottom = p.grid_rows
    gt = grid_truth[top:bottom]
    if p.region == "band":
        if theirs:
            return gt, resample.resize(pred, grid_truth.shape[::-1])[top:bottom]
        band = resample.on_region(pred, view, False, region_of("band", view.native_size))
        return gt, resample.resize(band, gt.shape[::-1])
    x0, y0, w, h = region_of("half", view.native_size)
    if theirs:  # the crop in the prediction's own pixels
        (W, H), (pw, ph) = view.native_size, pred.shape[::-1]
        half = np.asarray(pred, np.float32)[round(y0 * ph / H):round((y0 + h) * ph / H), round(x0 * pw / W):round((x0 + w) * pw / W)]
    else:
        half = resample.on_region(pred, view, False, (x0, y0, w, h))
    return cv2.resize(gt, half.shape[::-1], interpolation=cv2.INTER_NEAREST), half


def score_frame(store: splits.Store, frame: splits.Frame, pred: np.ndarray, theirs: bool, kind: str,
                options: DepthOptions) -> Scored:
    p = store.protocol
    with np.errstate(all="ignore"):  # extreme values (1e38) overflow in resampling: judged below, never printed
        gt, grid, mask = on_grid(store, frame, pred, theirs)
        values = grid[mask]  # only the protocol's pixels are inverted and scored: sparse ground truth stays cheap
        depth = 1.0 / values if kind == "disparity" else values
    seen = np.isfinite(depth) & (depth > 0)
    row = {"row": frame.row, "entry": frame.entry, "sequence": frame.sequence, "frame": frame.index,
           "valid_pixels": int(len(values)), "outside_view": int(len(values) - seen.sum())}
    if not seen.any():
        row["status"] = "no valid ground truth" if not len(values) else "no valid ground truth inside the view"
        return Scored(row)
    with np.errstate(all="ignore"):
        scores, ratio = metrics.score_image(gt[mask][seen], depth[seen], options.median_scaling, options.scale_factor,
                                            p.cap, p.log10, p.deltas)
    if not all(np.isfinite(v) for v in scores.values()) or (ratio is not None and not np.isfinite(ratio)):
        row["status"] = f"{PLURAL[kind]} out of range (its scores are not finite)"
        return Scored(row)
    row.update(status="evaluated", ratio=ratio, **scores)
    factor = options.scale_factor * (ratio or 1.0)
    return Scored(row, (scores["abs_rel"], gt, grid, mask, factor) if options.panels else None)


def _summary(selection: splits.Selection, rows: list[dict], options: DepthOptions, predictor, predictions,
             kind: str, seconds: float) -> dict:
    done = [r for r in rows if r["status"] == "evaluated"]
    skipped: dict[str, int] = {}
    if selection.missing:
        skipped["not in DATA"] = len(selection.missing)
    for r in rows:
        if r["status"] != "evaluated":
            skipped[r["status"]] = skipped.get(r["status"], 0) + 1
    body = metrics.summarise([{m: r[m] for m in metrics.METRICS if m in r} for r in done],
                             [r["ratio"] for r in done if r.get("ratio") is not None])
    valid = sum(r["valid_pixels"] for r in rows)
    outside = sum(r["outside_view"] for r in rows)
    stored = selection.protocol.grid == "stored"
    return {
        "split": selection.protocol.split, "protocol": selection.protocol.describe(), "data": str(selection.store),
        "predictions": predictor.describe() if predictor is not None else {"file": str(predictions), "kind": kind},
        "options": {"median_scaling": options.median_scaling, "scale_factor": options.scale_factor,
                    "partial": options.partial, "frames_step": options.frames_step, "sequences": options.sequences},
        "counts": {"listed": len(selection.frames), "found": len(selection.found), "evaluated": len(done),
                   "skipped": skipped},
        **body,
        "pixels": {"valid": valid, "outside_view": None if stored else outside,
                   "outside_view_fraction": None if stored or not valid else outside / valid,
                   **({"note": "this ground truth is stored on the view's own pixels: none lies outside it"}
                      if stored else {})},
        "seconds": round(seconds, 2),
    }


def _write(out: Path, selection: splits.Selection, rows: list[dict], panels: _Panels, store: splits.Store,
           body: dict, kind: str) -> None:
    missing = [{"row": f.row, "entry": f.entry, "status": "not in DATA"} for f in selection.missing]
    report.write_csv(out / "per_frame.csv", sorted(rows + missing, key=lambda r: r["row"]), COLUMNS)
    names = []
    for tag, bucket in (("best", panels.best), ("worst", panels.worst)):
        for n, (_, _, (frame, abs_rel, gt, grid, mask, factor)) in enumerate(bucket):
            name = f"panel_{tag}_{n}.png"
            with np.errstate(all="ignore"):
                depth = 1.0 / grid if kind == "disparity" else grid
                shown = np.clip(depth * factor, metrics.MIN_DEPTH, store.protocol.cap)
            mask = mask & np.isfinite(depth)
            panel = report.depth_panel(store.rgb(frame), gt, shown, mask, f"{tag}: {frame.entry}  abs_rel {abs_rel:.3f}")
            report.write_png(out / name, panel)
            names.append(name)
    report.write_json(out / report.METRICS_FILE, {**body, "panels": names})


def format_result(body: dict) -> str:
    """The printed result: the paper's columns with 3 decimals, then the counts and the scaling ratios."""
    shown = [m for m in metrics.METRICS if m in body.get("metrics", {})]
    lines = [report.table({body["split"]: body.get("metrics", {})}, shown, first="split")]
    c = body["counts"]
    skipped = ", ".join(f"{v} {k}" for k, v in c["skipped"].items()) or "none"
    lines.append(f"frames: {c['listed']} listed, {c['found']} found, {c['evaluated']} evaluated; skipped: {skipped}")
    if "ratios" in body:
        lines.append(f"scaling ratios: median {body['ratios']['median']:.3f}, std {body['ratios']['std']:.3f}")
    if body["pixels"].get("outside_view_fraction"):
        lines.append(f"valid ground-truth pixels outside the stored view (not evaluated): "
                     f"{body['pixels']['outside_view_fraction']:.1%}")
    return "\n".join(lines)

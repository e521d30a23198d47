"""`simvodis-data infer`: camera trajectory, depth, boxes, classes and masks of a video in one pass of the network.

Frames are taken one triplet step apart by time (pipeline/infer/source.py). Each goes through the frozen
backbone once: depth and detections need only the frame itself, and the pose branch gets its triplets
(k-1, k, k+1) from a sliding window of the last frames' features. So N frames give N depth maps, N sets of
detections and N poses, chained from the N-2 triplets' relative poses (core/trajectory.py: centre->next of
each triplet, the first step from the first triplet's centre->prev, inverted).

Outputs (pipeline/infer/outputs.py, docs/INFER.md) are written to OUT.partial and renamed to OUT when complete:
an interrupted run leaves no OUT, and the next run starts OUT.partial afresh.
"""
from __future__ import annotations

import itertools
import os
import shutil
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from ...model.checkpoint import MODEL_FIELDS, find_checkpoint, load_trained
from ...model.network import SimVODIS
from ...model.device import pick_device
from ...core import durable
from ..storage import location
from .outputs import COCO_IDS, SCALE_NOTE, Outputs
from .plan import TOOL, InferOptions, Plan, plan
from .source import Source
from ...core.trajectory import chain_camera_to_world, steps_from_triplets
from ..ingest.triplets import GAP_TOLERANCE
from ...core.errors import UsageError

MARKER = ".simvodis-infer"  # in OUT.partial: the folder is infer's own, so a rerun may remove it
PARTS = ("read", "backbone", "depth", "pose", "detection", "waiting_for_writer")

# Triplet features of the pose level (M, 3, C, h, w) = [prev, centre, next] and the triplets' source frame
# indices (M, 3) -> T (M, 2, 4, 4) = [T_prev_centre, T_next_centre]. The network's pose branch by default;
# tests put the ground truth here.
PoseHead = Callable[[torch.Tensor, np.ndarray], "torch.Tensor | np.ndarray"]


class Timer:
    """Seconds spent per part (CUDA work is waited for, so each part is charged its own time)."""

    def __init__(self, device: torch.device):
        self.device = device
        self.seconds: dict[str, float] = defaultdict(float)

    @contextmanager
    def __call__(self, part: str):
        start = time.perf_counter()
        yield
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self.seconds[part] += time.perf_counter() - start


class FeatureWindow:
    """The network over a stream of frames, each through the frozen backbone once. The pose level of the last two
    frames is kept, so that a new frame completes the triplet centred on the frame before it."""

    def __init__(self, model: SimVODIS, size: tuple[int, int], pose_head: PoseHead | None = None,
                 timer: Timer | None = None):
        self.model, self.size = model, (size[1], size[0])  # (H, W), as the network takes it
        self.device = next(model.parameters()).device
        self.key = "0" if model.cfg.pose_level == "p2" else "1"
        self.pose_head = pose_head or self.network_pose
        self.timer = timer or Timer(self.device)
        self.tail: torch.Tensor | None = None  # pose level of the last two frames
        self.tail_rows = np.zeros(0, np.int64)

    def network_pose(self, triplets: torch.Tensor, rows: np.ndarray) -> torch.Tensor:
        return self.model.predict_pose({self.key: triplets})["T"]

    @torch.no_grad()
    def push(self, frames: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, list[dict], np.ndarray, np.ndarray]:
        """frames uint8 (B, H, W, 3) RGB, source frame indices rows (B,) -> depth (B, H, W) float32, B detection
        dicts (torch tensors on the device), and for the triplets the new frames complete: their source frame
        indices (M, 3) and T (M, 2, 4, 4) float64."""
        x = torch.from_numpy(np.ascontiguousarray(frames)).to(self.device).permute(0, 3, 1, 2).contiguous()
        with self.timer("backbone"):
            feats, images = self.model.encode_frames(x)
        with self.timer("depth"):
            depth = self.model.depth_of_frames(feats, self.size)["depth"][:, 0].float().cpu().numpy()
        with self.timer("detection"):
            dets = self.model.detect_frames(feats, images, self.size)
        with self.timer("pose"):
            trip_rows, T = self._poses(feats[self.key], np.asarray(rows, np.int64))
        return depth, dets, trip_rows, T

    def _poses(self, level: torch.Tensor, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        level = level if self.tail is None else torch.cat([self.tail, level])
        rows = np.concatenate([self.tail_rows, rows])
        self.tail, self.tail_rows = level[-2:].clone(), rows[-2:]  # a copy: the batch's features can go
        m = len(level) - 2
        if m <= 0:
            return np.zeros((0, 3), np.int64), np.zeros((0, 2, 4, 4))
        # (M, 3, C, h, w) windows over the frames, a view: no frame's features are copied.
        triplets = level.unfold(0, 3, 1).permute(0, 4, 1, 2, 3)
        trip_rows = np.stack([rows[i:i + 3] for i in range(m)])
        T = self.pose_head(triplets, trip_rows)
        T = T.float().cpu().numpy() if torch.is_tensor(T) else np.asarray(T)
        return trip_rows, T.astype(np.float64)


def infer(source: str | Path, out: str | Path, options: InferOptions | None = None,
          pose_head: PoseHead | None = None, prepared: Plan | None = None) -> dict:
    """Run a trained SimVODIS over SOURCE (video file, image folder or DATA/<dataset>) and write OUT; returns
    summary.json's content. Bad input raises InputError (or ValueError) before anything is written. `prepared`:
    the infer_plan.plan of the same arguments, when the caller checked them before importing this module."""
    options = options or InferOptions()
    planned = plan(source, out, options) if prepared is None else prepared
    if str(options.device).startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"--device {options.device}: no CUDA device here")
    out, partial, rerun, src, rows, dt = (planned.out, planned.partial, planned.rerun, planned.source, planned.rows,
                                          planned.dt)
    trained = load_trained(find_checkpoint(options.run, options.checkpoint), pick_device(options.device))
    heads = trained.model.maskrcnn.roi_heads
    heads.score_thresh, heads.detections_per_img = options.score, options.max_detections
    try:
        _fresh_partial(partial)
    except OSError as exc:  # a read-only or full disk before anything is written: nothing to remove
        raise (location.fault_of(exc, str(partial)) or exc) from None
    outputs = None
    try:
        outputs = Outputs(partial, src, rows, _sampled_rate(src, rows), rerun)
        summary = _run(trained, src, rows, dt, outputs, options, pose_head, planned.trained_on)
    except BaseException as exc:
        if outputs is not None:
            outputs.abort()
        shutil.rmtree(partial, ignore_errors=True)
        fault = location.fault_of(exc, str(partial)) if isinstance(exc, Exception) else None
        if fault is not None:  # a full or read-only disk: one line, not a traceback
            raise fault from None
        raise
    _publish(partial, out)
    return summary


def _run(trained, src: Source, rows: np.ndarray, dt: float, outputs: Outputs, options: InferOptions,
         pose_head: PoseHead | None, trained_on: dict | None = None) -> dict:
    """The network over every sampled frame, the trajectory, and summary.json."""
    start = time.perf_counter()
    window = FeatureWindow(trained.model, src.size, pose_head)
    frames = src.read(rows)
    T = []
    with tqdm(total=len(rows), desc="infer", unit="frame", disable=not options.progress, dynamic_ncols=True) as bar:
        for k in range(0, len(rows), options.batch_size):
            with window.timer("read"):
                batch = list(itertools.islice(frames, options.batch_size))
            if len(batch) != len(rows[k:k + options.batch_size]):
                raise RuntimeError(f"{src.path}: the reader gave {k + len(batch)} of {len(rows)} frames")
            depth, dets, _, poses = window.push(np.stack(batch), rows[k:k + len(batch)])
            T.append(poses)
            for i, rgb in enumerate(batch):
                outputs.frame(k + i, rgb, depth[i], _detections(dets[i]))
            bar.update(len(batch))
    T = np.concatenate(T)
    poses = chain_camera_to_world(steps_from_triplets(T[:, 0], T[:, 1]))
    outputs.finish(poses)
    seconds = window.timer.seconds
    seconds["waiting_for_writer"] = outputs.writer.waited
    summary = _summary(trained, src, rows, dt, options, dict(seconds), outputs.writer.busy, time.perf_counter() - start)
    # what the run trained on, the defaults of --size, --triplet-dt and --environment
    return outputs.write_summary({**summary, "trained_on": {k: list(v) if isinstance(v, tuple) else v
                                                            for k, v in (trained_on or {}).items()}})


def _detections(det: dict) -> dict:
    """One frame's detections as numpy, masks thresholded at 0.5, without labels that are no COCO category."""
    keep = np.isin(det["labels"].cpu().numpy(), list(COCO_IDS))
    return {"boxes": det["boxes"].float().cpu().numpy()[keep], "labels": det["labels"].cpu().numpy()[keep],
            "scores": det["scores"].float().cpu().numpy()[keep], "masks": (det["masks"][:, 0] > 0.5).cpu().numpy()[keep]}


def _summary(trained, src: Source, rows: np.ndarray, dt: float, options: InferOptions, seconds: dict,
             writing: float, wall: float) -> dict:
    t = src.timestamps[rows]
    steps = np.diff(t)
    parts = {p: round(seconds.get(p, 0.0), 3) for p in PARTS}
    parts["other"] = round(max(0.0, wall - sum(seconds.get(p, 0.0) for p in PARTS)), 3)
    return {
        "tool": TOOL, "version": 1,
        "source": {"kind": src.kind, "path": str(src.path), "name": src.name, "frames": len(src.timestamps),
                   "size": list(src.size), "K": np.asarray(src.K).tolist(), "environment": src.environment, **src.info},
        "frames": len(rows), "triplets": len(rows) - 2, "triplet_dt": dt,
        "irregular_steps": int(np.sum(np.abs(steps - dt) > GAP_TOLERANCE * dt)),
        "first_timestamp": float(t[0]), "last_timestamp": float(t[-1]),
        "model": {"checkpoint": str(trained.path), "step": trained.step, "epoch": trained.epoch, "seed": trained.config.seed,
                  "config": {k: getattr(trained.config, k) for k in MODEL_FIELDS}},
        "score": options.score, "max_detections": options.max_detections, "batch_size": options.batch_size,
        "device": str(next(trained.model.parameters()).device), "torch_threads": torch.get_num_threads(),
        "scale": SCALE_NOTE,
        "seconds": round(wall, 3), "frames_per_s": round(len(rows) / wall, 4),
        # Main-thread parts add up to the wall time; writing runs beside them on the writer thread.
        "time_s": {**parts, "writing": round(writing, 3)},
        "time_share": {**{p: round(v / wall, 4) for p, v in parts.items()}, "writing": round(writing / wall, 4)},
    }


def _sampled_rate(src: Source, rows: np.ndarray) -> float:
    """Frames per second of source time: the preview plays at the recording's own pace."""
    span = float(src.timestamps[rows[-1]] - src.timestamps[rows[0]])
    return (len(rows) - 1) / span if span > 0 else 1.0


def _fresh_partial(partial: Path) -> None:
    """An empty OUT.partial marked as infer's; one left by an interrupted run is removed, anything else refused."""
    if partial.exists():
        if not (partial / MARKER).is_file():
            raise UsageError(f"{partial}: exists and infer did not make it; move it away")
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    (partial / MARKER).write_text("written by simvodis-data infer; complete when renamed without .partial\n")


def _publish(partial: Path, out: Path) -> None:
    """OUT.partial becomes OUT; a replaced OUT is moved aside first and removed after. The marker goes only
    after the rename: killed at any point, OUT.partial still carries it and the rerun removes it."""
    os.sync()  # every file on disk before the rename is: a power loss must not leave an OUT of empty files
    for stale in out.parent.glob(f".{out.name}.replaced.*"):  # moved aside by a run killed before its rename
        if stale.name.rsplit(".", 1)[-1].isdigit() and not durable.pid_alive(int(stale.name.rsplit(".", 1)[-1])):
            shutil.rmtree(stale, ignore_errors=True)
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.replaced.{os.getpid()}")
        os.replace(out, old)
    os.replace(partial, out)
    (out / MARKER).unlink()
    durable.fsync_dir(out)
    durable.fsync_dir(out.parent)
    if old is not None:
        shutil.rmtree(old)

"""The files `infer` writes (docs/INFER.md): per frame as it is made, on one writer thread, then the trajectory and
summary.json at the end.

Everything goes into OUT.partial; pipeline/infer/run.py renames it to OUT once summary.json is written. Per-frame
files are appended as they come (depth.zarr a whole shard at a time, detections.json streamed), so memory does
not grow with the video's length; the writer's queue is short, so a slow disk holds the network back rather
than piling frames up in memory.
"""
from __future__ import annotations

import contextlib
import json
import queue
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import zarr
from pycocotools import mask as coco_mask
from torchvision.models.detection import MaskRCNN_ResNet50_FPN_Weights

from ...core import durable
from ..storage import shards
from ...core import trajectory
from .source import Source
from ...core.pictures import (BAR_WIDTH, TEXT_HEIGHT, colour_bar, colour_map, display_scale, put_text, text_width,
                              top_view, upscale, with_bar)

# torchvision's COCO label i is COCO category id i; "N/A" marks the ids COCO leaves unused.
LABEL_NAMES = MaskRCNN_ResNet50_FPN_Weights.COCO_V1.meta["categories"]
CATEGORIES = [{"id": i, "name": name} for i, name in enumerate(LABEL_NAMES) if name not in ("__background__", "N/A")]
COCO_IDS = {c["id"] for c in CATEGORIES}
SCALE_NOTE = ("monocular: the translation is in the network's own units (the scale of a single camera's motion is "
              "unknown; it is not metres)")
PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1]  # level 1: a third of level 3's encode time, files ~10 % larger
MASK_ALPHA = 0.5
QUEUE_FRAMES = 4


def frame_name(k: int) -> str:
    return f"{k:06d}.png"


def colour(i: int) -> tuple[int, int, int]:
    """A distinct saturated RGB colour for detection i (golden-ratio steps around the hue circle)."""
    hsv = np.uint8([[[int(i * 0.618034 * 180) % 180, 220, 255]]])
    return tuple(int(v) for v in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])


def disparity_colours(depth: np.ndarray) -> np.ndarray:
    """RGB magma preview of 1 / depth, from its minimum to its 95th percentile (monodepth2's test_simple scaling)."""
    disp = 1.0 / np.maximum(depth, 1e-6)
    return colour_map(disp, float(disp.min()), float(np.percentile(disp, 95)))[..., ::-1].copy()


def depth_picture(depth: np.ndarray, scale: int = 1) -> np.ndarray:
    """depth/NNNNNN.png: disparity_colours at `scale`, with a colour bar of 1/depth in the network's units."""
    disp = 1.0 / np.maximum(depth, 1e-6)
    lo, hi = float(disp.min()), float(np.percentile(disp, 95))
    picture = upscale(disparity_colours(depth), scale)
    return with_bar(picture, colour_bar(picture.shape[0], lo, hi, "1/depth")[..., ::-1])


def draw_overlay(rgb: np.ndarray, dets: dict, scale: int = 1) -> np.ndarray:
    """The frame at `scale` with each detection's mask tinted in its colour, its box outlined and its class and
    score on a label in its colour; labels are drawn at one legible size and moved down until none overlaps
    another (at a stored 320x96 the frame is drawn twice as large, so that they fit)."""
    out = upscale(rgb, scale).copy()
    for i, mask in enumerate(dets["masks"]):
        big = upscale(mask, scale)
        out[big] = np.round((1 - MASK_ALPHA) * out[big] + MASK_ALPHA * np.array(colour(i))).astype(np.uint8)
    boxes = [tuple(int(round(v * scale)) for v in box) for box in dets["boxes"]]
    texts = [f"{LABEL_NAMES[label]} {score:.2f}" for label, score in zip(dets["labels"], dets["scores"])]
    for i, (x0, y0, x1, y1) in enumerate(boxes):
        cv2.rectangle(out, (x0, y0), (max(x0, x1 - 1), max(y0, y1 - 1)), colour(i), 1)
    for i, (text, (lx, ly, w, h)) in enumerate(zip(texts, place_labels(boxes, texts, out.shape[1], out.shape[0]))):
        cv2.rectangle(out, (lx, ly), (lx + w - 1, ly + h - 1), colour(i), -1)
        put_text(out, text, lx + 3, ly + h - 5, (0, 0, 0) if sum(colour(i)) > 380 else (255, 255, 255))
    return out


def place_labels(boxes: list[tuple[int, int, int, int]], texts: list[str], W: int, H: int) -> list[tuple[int, int, int, int]]:
    """(x, y, w, h) of each box's label: at its top left corner, inside the picture, moved down a line at a time
    until it overlaps no label placed before it (where no free place is left below, back at the corner)."""
    placed: list[tuple[int, int, int, int]] = []
    for (x0, y0, _, _), text in zip(boxes, texts):
        w, h = text_width(text) + 6, TEXT_HEIGHT - 2
        lx, ly = min(max(x0, 0), max(W - w, 0)), min(max(y0, 0), max(H - h, 0))
        while any(lx < px + pw and px < lx + w and ly < py + ph and py < ly + h for px, py, pw, ph in placed):
            ly += h
        if ly + h > H:
            ly = min(max(y0, 0), max(H - h, 0))
        placed.append((lx, ly, w, h))
    return placed


def coco_results(k: int, dets: dict, first_id: int) -> list[dict]:
    """COCO results entries (bbox [x, y, w, h], compressed RLE made by pycocotools) of frame k's detections."""
    if not len(dets["masks"]):
        return []
    rles = coco_mask.encode(np.asfortranarray(np.moveaxis(dets["masks"], 0, -1).astype(np.uint8)))
    out = []
    for i, (box, label, score, rle) in enumerate(zip(dets["boxes"], dets["labels"], dets["scores"], rles)):
        x0, y0, x1, y1 = (float(v) for v in box)
        out.append({"id": first_id + i, "image_id": k, "category_id": int(label),
                    "bbox": [round(x0, 3), round(y0, 3), round(x1 - x0, 3), round(y1 - y0, 3)],
                    "score": round(float(score), 5), "area": int(coco_mask.area(rle)),
                    "segmentation": {"size": [int(v) for v in rle["size"]], "counts": rle["counts"].decode("ascii")}})
    return out


class Outputs:
    """OUT.partial's files. `frame` hands one frame's results to the writer thread; `finish` writes the rest."""

    def __init__(self, folder: Path, source: Source, rows: np.ndarray, preview_fps: float, rerun_path: Path | None):
        self.folder, self.source, self.rows = folder, source, rows
        W, H = source.size
        for sub in ("frames", "depth", "overlay"):
            (folder / sub).mkdir()
        group = zarr.open_group(str(folder / "depth.zarr"), mode="w")
        n = len(rows)
        self.depth = group.create_array("depth", shape=(n, H, W), dtype="float32", chunks=(1, H, W),
                                        shards=(shards.STORE_SHARD, H, W), compressors=shards.STORE_CODEC, fill_value=0)
        group.create_array("timestamp", shape=(n,), dtype="float64", chunks=(n,))[:] = source.timestamps[rows]
        group.update_attributes({"K": np.asarray(source.K).tolist(), "size": list(source.size), "unit": SCALE_NOTE,
                                 "source": str(source.path)})
        self.depth_block: list[np.ndarray] = []
        self.scale = display_scale(H)  # of the pictures (depth/, overlay/, preview.mp4), so their text is legible
        self.preview = cv2.VideoWriter(str(folder / "preview.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), preview_fps,
                                       (3 * W * self.scale + BAR_WIDTH, H * self.scale))
        if not self.preview.isOpened():
            raise RuntimeError(f"{folder / 'preview.mp4'}: OpenCV cannot write MPEG-4 here")
        self.coco = open(folder / "detections.json", "w")
        self.coco.write('{"info": ' + json.dumps({"description": f"simvodis-data infer: {source.path}"})
                        + ', "annotations": [')
        self.detections = 0
        self.rerun = RerunLog(rerun_path, source) if rerun_path is not None else None
        self.writer = _Writer()

    def frame(self, k: int, rgb: np.ndarray, depth: np.ndarray, dets: dict) -> None:
        """Queue frame k's files (waits while the writer is QUEUE_FRAMES frames behind)."""
        self.writer.put(self._write_frame, k, rgb, depth, dets)

    def _write_frame(self, k: int, rgb: np.ndarray, depth: np.ndarray, dets: dict) -> None:
        name = frame_name(k)
        depth_rgb, overlay = depth_picture(depth, self.scale), draw_overlay(rgb, dets, self.scale)
        for sub, image in (("frames", rgb), ("depth", depth_rgb), ("overlay", overlay)):
            write_png(self.folder / sub / name, image)
        shown = np.concatenate([upscale(rgb, self.scale), depth_rgb, overlay], 1)
        self.preview.write(cv2.cvtColor(shown, cv2.COLOR_RGB2BGR))
        results = coco_results(k, dets, self.detections + 1)
        for entry in results:
            self.coco.write((", " if self.detections else "") + json.dumps(entry))
            self.detections += 1
        self.depth_block.append(depth)
        if len(self.depth_block) == shards.STORE_SHARD or k == len(self.rows) - 1:
            start = k + 1 - len(self.depth_block)
            self.depth[start:k + 1] = np.stack(self.depth_block)  # whole shards: no read-modify-write
            self.depth_block = []
        if self.rerun is not None:
            self.rerun.frame(k, float(self.source.timestamps[self.rows[k]]), rgb, depth, dets)

    def finish(self, poses: np.ndarray) -> None:
        """Wait for the writer, then write the trajectory files and close detections.json (and the recording)."""
        self.writer.close()
        self.preview.release()
        self._close_detections()
        t = self.source.timestamps[self.rows]
        comment = (f"simvodis-data infer: {self.source.path}\ncamera-to-world, the first frame at the identity; "
                   f"x right, y down, z forward\n{SCALE_NOTE}\ntimestamp tx ty tz qx qy qz qw")
        trajectory.write_tum(self.folder / "trajectory.tum", t, poses, comment=comment)
        trajectory.write_kitti(self.folder / "trajectory.kitti", poses)
        write_png(self.folder / "trajectory.png", camera_top_view(poses))
        if self.rerun is not None:
            self.rerun.finish(t, poses)

    def write_summary(self, summary: dict) -> dict:
        """summary.json, written last: with it OUT.partial is complete."""
        summary = {**summary, "detections": self.detections,
                   "outputs": sorted(p.name for p in self.folder.iterdir() if not p.name.startswith(".")) + ["summary.json"]}
        durable.write_text(self.folder / "summary.json", json.dumps(summary, indent=1))
        return summary

    def _close_detections(self) -> None:
        W, H = self.source.size
        images = [{"id": k, "file_name": f"frames/{frame_name(k)}", "width": W, "height": H,
                   "timestamp": float(self.source.timestamps[r]), "source": self.source.labels[r]}
                  for k, r in enumerate(self.rows)]
        self.coco.write('], "images": ' + json.dumps(images) + ', "categories": ' + json.dumps(CATEGORIES) + "}\n")
        self.coco.close()

    def abort(self) -> None:
        """Stop writing (after an error or an interruption); OUT.partial is left for the caller to remove. Never
        raises: the error being handled is the one to report (closing a file on a full disk fails again)."""
        steps = [lambda: self.writer.close(raise_error=False), self.preview.release, self.coco.close]
        for step in steps + ([self.rerun.abort] if self.rerun is not None else []):
            with contextlib.suppress(Exception):
                step()


def write_png(path: Path, rgb: np.ndarray) -> None:
    """An RGB image as a PNG file. Encoded in memory and written by Python, so a failed write (a full disk) is
    an OSError naming the file: cv2.imwrite only returns False, after libpng printed its own line."""
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), PNG)
    if not ok:
        raise RuntimeError(f"{path}: OpenCV cannot encode a {rgb.shape} image as PNG")
    with open(path, "wb") as f:
        f.write(data)


class _Writer:
    """One thread that runs the queued writes in order; the first error it meets is raised in the caller."""

    def __init__(self):
        self.queue: queue.Queue = queue.Queue(maxsize=QUEUE_FRAMES)
        self.error: BaseException | None = None
        self.busy = 0.0  # seconds spent writing
        self.waited = 0.0  # seconds the caller waited for room in the queue
        self.thread = threading.Thread(target=self._run, name="infer-writer", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while (item := self.queue.get()) is not None:
            if self.error is not None:
                continue  # drain: the caller raises the error at its next put or at close
            start = time.perf_counter()
            try:
                item[0](*item[1:])
            except BaseException as exc:  # noqa: BLE001 (re-raised in the caller's thread)
                self.error = exc
            self.busy += time.perf_counter() - start

    def put(self, fn, *args) -> None:
        if self.error is not None:
            raise self.error
        start = time.perf_counter()
        self.queue.put((fn, *args))
        self.waited += time.perf_counter() - start

    def close(self, raise_error: bool = True) -> None:
        if self.thread.is_alive():
            self.queue.put(None)
            self.thread.join()
        if raise_error and self.error is not None:
            raise self.error


class RerunLog:
    """The same outputs as a Rerun recording (rerun-sdk, the optional extra `rerun`), written to a temp file and
    renamed when complete."""

    def __init__(self, path: Path, source: Source):
        import rerun as rr  # checked by pipeline.infer before any work

        self.rr, self.path, self.tmp = rr, Path(path), durable.temp_name(path)
        self.rec = rr.RecordingStream("simvodis-data infer")
        self.rec.save(str(self.tmp))
        W, H = source.size
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)  # x right, y down, z forward
        self.rec.log("world/camera/image", rr.Pinhole(image_from_camera=np.asarray(source.K), resolution=[W, H],
                                                      camera_xyz=rr.ViewCoordinates.RDF), static=True)
        self.rec.log("world/camera/image", rr.AnnotationContext([(c["id"], c["name"], colour(c["id"]))
                                                                  for c in CATEGORIES]), static=True)

    def _time(self, k: int, t: float) -> None:
        self.rec.set_time("frame", sequence=k)
        self.rec.set_time("time", duration=t)

    def frame(self, k: int, t: float, rgb: np.ndarray, depth: np.ndarray, dets: dict) -> None:
        rr = self.rr
        self._time(k, t)
        self.rec.log("world/camera/image/rgb", rr.Image(rgb))
        self.rec.log("world/camera/image/depth", rr.DepthImage(depth, meter=1.0))
        labels = [f"{LABEL_NAMES[c]} {s:.2f}" for c, s in zip(dets["labels"], dets["scores"])]
        self.rec.log("world/camera/image/boxes", rr.Boxes2D(array=dets["boxes"], array_format=rr.Box2DFormat.XYXY,
                                                            class_ids=dets["labels"], labels=labels))
        classes = np.zeros(depth.shape, np.uint16)
        for mask, label in zip(dets["masks"], dets["labels"]):
            classes[mask] = label
        self.rec.log("world/camera/image/masks", rr.SegmentationImage(classes, opacity=0.5))

    def finish(self, times: np.ndarray, poses: np.ndarray) -> None:
        for k, (t, pose) in enumerate(zip(times, poses)):
            self._time(k, float(t))
            self.rec.log("world/camera", self.rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        self.rec.log("world/trajectory", self.rr.LineStrips3D([poses[:, :3, 3]]), static=True)
        self.rec.flush()
        self.rec.disconnect()
        durable.replace(self.tmp, self.path)

    def abort(self) -> None:
        self.rec.disconnect()
        self.tmp.unlink(missing_ok=True)


def camera_top_view(poses: np.ndarray, size: int = 480) -> np.ndarray:
    """trajectory.png (RGB): the camera centres seen from above, equal axes in the network's units (a monocular
    trajectory has no metric scale)."""
    bgr = top_view({"camera (start: dot, end: ring)": np.asarray(poses)[:, :3, 3]}, "network units",
                   "top view of the camera, monocular scale", size)
    return bgr[..., ::-1].copy()

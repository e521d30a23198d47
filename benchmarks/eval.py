"""Evaluation is not the bottleneck next to the network: metric time for the 697 Eigen frames, `eval trajectory`
on a 4,500-pose KITTI file, and prediction throughput at 640x192 (resnet50 Mask R-CNN, random weights).

    python benchmarks/eval.py                   # all three, CPU (and CUDA when present)
    python benchmarks/eval.py --only metrics    # metrics | trajectory | predict

Each part times this project's code, a baseline (the reference code's way: monodepth2's full-map resize and float32
metrics; evo for trajectories; when installed) and the physical limit (the arithmetic no implementation avoids,
plain numpy / plain torch), in the same run, and prints the ratios.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from simvodis_data.pipeline.evaluate import splits  # noqa: E402
from simvodis_data.pipeline.evaluate.depth import DepthOptions, score_frame  # noqa: E402
from simvodis_data.pipeline.evaluate.metrics import METRICS, summarise  # noqa: E402

EIGEN_FRAMES, KITTI = 697, (1242, 375)
CROP = (0, 1, 1242, 373)  # the store's default 640x192 crop of a 1242x375 frame


def _best(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


# --- metrics -------------------------------------------------------------------------------------------------


class MemoryStore(splits.Store):
    """The split's store with its frames in memory: the timing leaves out reading them."""

    def __init__(self, protocol, truths):
        self.protocol, self.truths = protocol, truths
        self.attrs = {"native_size": list(KITTI), "crop": list(CROP), "size": [640, 192], "distortion": None,
                      "native_K": np.eye(3).tolist()}

    def group(self, sequence):
        return SimpleNamespace(attrs=self.attrs)

    def truth(self, frame):
        return self.truths[frame.index % len(self.truths)]


def _kitti_like(rng, pool: int = 8):
    """Velodyne-like ground truth (~5 % of the pixels, lower two thirds) and smooth 640x192 disparities."""
    truths, preds = [], []
    for _ in range(pool):
        gt = np.zeros(KITTI[::-1], np.float32)
        rows = rng.integers(140, 375, 23000)
        cols = rng.integers(0, 1242, 23000)
        gt[rows, cols] = rng.uniform(2, 85, 23000)
        truths.append(gt)
        preds.append(cv2.GaussianBlur(rng.uniform(0.01, 0.5, (192, 640)).astype(np.float32), (0, 0), 4))
    return truths, preds


def _monodepth2_way(gt: np.ndarray, disp: np.ndarray) -> list:
    """evaluate_depth.py's per-frame work: resize the disparity to the ground truth, mask, median-scale, float32."""
    H, W = gt.shape
    depth = 1 / cv2.resize(disp, (W, H))
    mask = (gt > 1e-3) & (gt < 80)
    crop = np.zeros(mask.shape, bool)
    crop[153:371, 44:1197] = True
    g, p = gt[mask & crop], depth[mask & crop]
    p = np.clip(p * (np.median(g) / np.median(p)), 1e-3, 80)
    thresh = np.maximum(g / p, p / g)
    return [np.mean(np.abs(g - p) / g), np.mean((g - p) ** 2 / g), np.sqrt(np.mean((g - p) ** 2)),
            np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)), *[(thresh < 1.25 ** k).mean() for k in (1, 2, 3)]]


def _limit_frame(g: np.ndarray, rows: np.ndarray, cols: np.ndarray, disp: np.ndarray) -> list:
    """The least work: bilinear samples of the disparity at the valid pixels only, then the metrics."""
    x = (cols + 0.5) * (640 / 1242) - 0.5
    y = (rows - CROP[1] + 0.5) * (192 / 373) - 0.5
    x0, y0 = np.clip(np.floor(x).astype(np.int64), 0, 638), np.clip(np.floor(y).astype(np.int64), 0, 190)
    fx, fy = x - x0, y - y0
    d = (disp[y0, x0] * (1 - fx) * (1 - fy) + disp[y0, x0 + 1] * fx * (1 - fy) + disp[y0 + 1, x0] * (1 - fx) * fy
         + disp[y0 + 1, x0 + 1] * fx * fy)
    p = 1 / d
    p = np.clip(p * (np.median(g) / np.median(p)), 1e-3, 80)
    ratio = np.maximum(g / p, p / g)
    diff = g - p
    return [np.mean(np.abs(diff) / g), np.mean(diff ** 2 / g), np.sqrt(np.mean(diff ** 2)),
            np.sqrt(np.mean(np.log(g / p) ** 2)), *[(ratio < 1.25 ** k).mean() for k in (1, 2, 3)]]


def bench_metrics() -> None:
    cv2.setNumThreads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    rng = np.random.default_rng(0)
    truths, preds = _kitti_like(rng)
    protocol = splits.protocol("eigen")
    store = MemoryStore(protocol, truths)
    options = DepthOptions(split="eigen", data=".", panels=0, progress=False)
    frames = [splits.Frame(str(i), i, "s", i) for i in range(EIGEN_FRAMES)]

    def ours():
        rows = [score_frame(store, f, preds[f.index % len(preds)], False, "disparity", options).row for f in frames]
        summarise([{m: r[m] for m in METRICS} for r in rows], [r["ratio"] for r in rows])

    def baseline():
        np.mean([_monodepth2_way(truths[i % 8], preds[i % 8]) for i in range(EIGEN_FRAMES)], 0)

    valid = []
    for gt in truths:
        r, c = np.nonzero((gt > 1e-3) & (gt < 80))
        keep = (r >= 153) & (r < 371) & (c >= 44) & (c < 1197)
        valid.append((gt[r[keep], c[keep]].astype(np.float64), r[keep], c[keep]))

    def limit():
        np.mean([_limit_frame(*valid[i % 8], preds[i % 8].astype(np.float64)) for i in range(EIGEN_FRAMES)], 0)

    t_ours, t_base, t_limit = _best(ours), _best(baseline), _best(limit)
    print(f"metrics, {EIGEN_FRAMES} Eigen frames (1242x375 ground truth, 640x192 predictions), one core:")
    print(f"  eval depth's scoring (score_frame + summarise): {t_ours:.2f} s ({t_ours / EIGEN_FRAMES * 1e3:.2f} ms/frame)")
    print(f"  baseline, monodepth2's way (full-map resize, float32): {t_base:.2f} s; ours / baseline {t_ours / t_base:.2f}")
    print(f"  limit (samples at the valid pixels only + the metrics): {t_limit:.2f} s; ours / limit {t_ours / t_limit:.2f}")


# --- trajectory ------------------------------------------------------------------------------------------------


def bench_trajectory(poses: int = 4500) -> None:
    from simvodis_data.pipeline.evaluate import trajectory_error
    from simvodis_data.pipeline.evaluate.trajectory_files import TrajectoryOptions, evaluate_trajectory
    from simvodis_data.pipeline.fixtures.render import outdoor_path
    from simvodis_data.core.trajectory import write_kitti

    folder = Path(tempfile.mkdtemp(prefix="bench-traj-"))
    gt = outdoor_path(np.arange(poses) * 0.1)
    est = np.array(gt)
    est[:, :3, 3] = 0.3 * est[:, :3, 3] + np.random.default_rng(0).normal(0, 0.05, (poses, 3))
    write_kitti(folder / "gt.txt", gt)
    write_kitti(folder / "est.txt", est)
    ours = _best(lambda: evaluate_trajectory(folder / "est.txt", folder / "gt.txt", TrajectoryOptions()), 5)

    def limit():
        a = np.fromstring((folder / "est.txt").read_text(), sep=" ").reshape(-1, 3, 4)  # noqa: NPY201
        b = np.fromstring((folder / "gt.txt").read_text(), sep=" ").reshape(-1, 3, 4)  # noqa: NPY201
        R, t, c = trajectory_error.umeyama(a[:, :, 3], b[:, :, 3], True)
        np.linalg.norm(c * a[:, :, 3] @ R.T + t - b[:, :, 3], axis=1)

    t_limit = _best(limit, 5)
    print(f"eval trajectory, {poses}-pose KITTI files (read + Sim(3) + APE + RPE): {ours:.3f} s")
    print(f"  limit (C number parsing + Umeyama + APE only): {t_limit:.3f} s; ours / limit {ours / t_limit:.2f}")
    try:
        from evo.core import metrics
        from evo.tools import file_interface
    except ImportError:
        print("  baseline evo: not installed")
        return

    def evo_way():
        ref = file_interface.read_kitti_poses_file(str(folder / "gt.txt"))
        e = file_interface.read_kitti_poses_file(str(folder / "est.txt"))
        e.align(ref, correct_scale=True)
        for metric in (metrics.APE(metrics.PoseRelation.translation_part),
                       metrics.RPE(metrics.PoseRelation.translation_part, 1, metrics.Unit.frames)):
            metric.process_data((ref, e))
            metric.get_all_statistics()

    t_evo = _best(evo_way, 3)
    print(f"  baseline evo (read, align, APE, RPE): {t_evo:.3f} s; ours / evo {ours / t_evo:.2f}")


# --- prediction ------------------------------------------------------------------------------------------------


def bench_predict(device: torch.device, frames: int = 8, batch: int = 4) -> None:
    from simvodis_data.model.checkpoint import Trained
    from simvodis_data.model.network import SimVODIS
    from simvodis_data.model.config import TrainConfig
    from simvodis_data.pipeline.evaluate.predict import Predictor

    config = TrainConfig(run_dir="bench", backbone="resnet50", pretrained=False)
    torch.manual_seed(0)
    model = SimVODIS(config.model_config()).to(device).eval()
    predictor = Predictor(Trained(model, config, Path("bench"), 0, 0), device, batch)
    rgb = [np.random.default_rng(k).integers(0, 255, (192, 640, 3), np.uint8) for k in range(frames)]
    x = torch.from_numpy(np.stack(rgb[:batch])).permute(0, 3, 1, 2).contiguous().to(device)

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    def limit():
        with torch.inference_mode():
            for _ in range(frames // batch):
                feats, _ = model.encode_frames(x)
                model.depth_of_frames(feats, (192, 640))
        sync()

    predictor.disparities(rgb[:batch])  # warm-up
    limit()
    t_ours = _best(lambda: (predictor.disparities(rgb), sync()), 2)
    t_limit = _best(limit, 2)
    t_pose = _best(lambda: (predictor.triplet_poses(lambda k: rgb[k], frames), sync()), 1)
    print(f"prediction, resnet50 at 640x192, {device}, batch {batch}, torch threads {torch.get_num_threads()}:")
    print(f"  Predictor.disparities: {frames / t_ours:.2f} frames/s")
    print(f"  limit (the network alone on a ready tensor): {frames / t_limit:.2f} frames/s; ours / limit "
          f"{t_limit / t_ours:.2f}")
    print(f"  Predictor.triplet_poses: {(frames - 2) / t_pose:.2f} triplets/s (each frame encoded once)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=("metrics", "trajectory", "predict"))
    args = parser.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.2f}")
    if args.only in (None, "trajectory"):
        bench_trajectory()
    if args.only in (None, "predict"):
        bench_predict(torch.device("cpu"))
        if torch.cuda.is_available():
            bench_predict(torch.device("cuda"), frames=64, batch=16)
    if args.only in (None, "metrics"):  # last: it pins the process to one core
        bench_metrics()
    print(f"load average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

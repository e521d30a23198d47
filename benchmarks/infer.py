"""Time `simvodis-data infer`: frames/s, the share of each part, the feature window against per-triplet encoding,
the share of output writing, and peak RSS for a video and one 10x as long.

    python benchmarks/infer.py                       # 640x192, resnet50, CPU (or CUDA when present)
    python benchmarks/infer.py --frames 24 --device cuda
    python benchmarks/infer.py --parts rss            # only the peak-RSS part (speed: only the rest)

1. `infer` on a generated video (640x192 stored, the ResNet-50 Mask R-CNN with random weights: the COCO ones do
   not change the cost) reports its own time split (summary.json): backbone, depth, pose and detection heads,
   reading, and the writer thread's time. Pose on P2 with the released kernels (7,5,5,3), as the paper.
2. The baseline on the same frames and the same network: every triplet encoded on its own (`SimVODIS.forward`
   with detections, as the official code runs its network), one triplet per output frame.
3. The bound: the window saves exactly two backbone passes per frame, so with the measured per-frame times
   (backbone b, everything else r) no window can beat (3b + r) / (b + r) times the baseline.
4. Peak RSS of the whole `infer` command (a fresh process each) on a generated video and one 10x as long
   (ResNet-18, pose on P3, 320x96: the memory is the streaming's, not the network's).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from simvodis_data.core.run_folder import last_checkpoint  # noqa: E402
from simvodis_data.model.checkpoint import load_trained  # noqa: E402
from simvodis_data.model.synthetic import plane_batch  # noqa: E402
from simvodis_data.model.config import TrainConfig  # noqa: E402
from simvodis_data.model.train import train  # noqa: E402
from simvodis_data.pipeline.infer.run import FeatureWindow, InferOptions, infer  # noqa: E402
from simvodis_data.pipeline.infer.source import open_source  # noqa: E402
from simvodis_data.pipeline.fixtures.video import make_clip, write_video  # noqa: E402
from simvodis_data.pipeline.cli.training import save_run  # noqa: E402

PARTS = ("backbone", "depth", "pose", "detection", "read", "waiting_for_writer", "other")


def checkpoint(folder: Path, backbone: str, pose_level: str, kernels=(7, 5, 5, 3)) -> Path:
    """A run of one training step (random Mask R-CNN weights), so that infer loads it as it would a real one."""
    config = TrainConfig(run_dir=str(folder), epochs=1, max_steps=1, backbone=backbone, pretrained=False,
                         pose_level=pose_level, pose_kernels=kernels, progress=False, keep_epoch_checkpoints=False,
                         val_images=1)
    save_run(folder, "MIX", None, 0, config)
    batch = {k: v for k, v in plane_batch(1, 64, 128, seed=0).items() if k in ("frames", "K", "inv_K", "index")}
    train(config, lambda epoch, state: [batch])
    return folder


def video(path: Path, seconds: float, size=(640, 480), fps: float = 10.0) -> tuple[Path, str]:
    clip = make_clip([("move", seconds)], fps=fps, size=size, environment="indoor")
    K = clip.K
    return write_video(path, clip), ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))


def per_triplet(model, frames: np.ndarray, device: torch.device) -> tuple[float, float]:
    """Wall seconds per output frame (median) when every triplet is encoded on its own (one forward per
    triplet), and CPU seconds of this process per output frame (mean)."""
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous().to(device)
    times = []
    cpu = time.process_time()
    with torch.no_grad():
        for k in range(1, len(frames) - 1):
            start = time.perf_counter()
            model(x[k - 1:k + 2][None], detect=True)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            times.append(time.perf_counter() - start)
    return float(np.median(times)), (time.process_time() - cpu) / len(times)


def window_and_baseline(work: Path, frames: int, device: str, score: float) -> dict:
    run = checkpoint(work / "run50", "resnet50", "p2")
    path, intrinsics = video(work / "walk.mp4", seconds=((frames - 1) * 3 + 1) / 10)  # 10 fps, every 3rd sampled
    options = InferOptions(run=run, size=(640, 192), camera={"intrinsics": intrinsics, "environment": "indoor"},
                           score=score, device=device, batch_size=4, progress=False)
    trained = load_trained(last_checkpoint(run), torch.device("cuda" if device == "cuda" else "cpu"))
    src = open_source(path, size=(640, 192), options=options.camera)
    rows = src.sample(src.default_dt)[:frames]
    images = np.stack(list(src.read(rows)))
    heads = trained.model.maskrcnn.roi_heads
    heads.score_thresh, heads.detections_per_img = score, options.max_detections
    FeatureWindow(trained.model, src.size).push(images[:1], rows[:1])  # warm-up: kernels picked, caches filled
    cpu = time.process_time()
    summary = infer(path, work / "out", options)
    cpu = (time.process_time() - cpu) / summary["frames"]  # model loading included: against the window
    baseline, baseline_cpu = per_triplet(trained.model, images, next(trained.model.parameters()).device)
    return {"summary": summary, "baseline_s": baseline, "cpu_s": cpu, "baseline_cpu_s": baseline_cpu}


# The child writes its own peak (VmHWM, reset by exec): ru_maxrss from wait4 would count this process's size at
# the fork, since Linux carries the larger of the two across exec.
CHILD = ("import atexit, sys; from pathlib import Path; status = Path(sys.argv.pop(1)); "
         "atexit.register(lambda: status.write_text(Path('/proc/self/status').read_text())); "
         "from simvodis_data.pipeline.cli.main import main; main()")


def peak_rss(work: Path, seconds: float, run: Path, tag: str) -> tuple[int, float, int]:
    """Peak RSS (bytes) and wall seconds of one `infer` command in a fresh process, and its frame count."""
    path, intrinsics = video(work / f"{tag}.mp4", seconds, size=(320, 240))
    out, status = work / f"out_{tag}", work / f"status_{tag}"
    args = [sys.executable, "-c", CHILD, str(status), "infer", str(path), "--run", str(run), "--out", str(out),
            "--intrinsics", intrinsics, "--environment", "indoor", "--size", "320x96", "--score", "0.02",
            "--max-detections", "5", "--device", "cpu", "--quiet"]
    start = time.perf_counter()
    subprocess.run(args, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.DEVNULL, check=True)
    wall = time.perf_counter() - start
    hwm = next(line for line in status.read_text().splitlines() if line.startswith("VmHWM:"))
    frames = json.loads((out / "summary.json").read_text())["frames"]
    return int(hwm.split()[1]) * 1024, wall, frames


def report(result: dict, device: str) -> None:
    s = result["summary"]
    n, wall = s["frames"], s["seconds"]
    per_frame = {p: s["time_s"][p] / n for p in PARTS}
    b = per_frame["backbone"]
    rest = sum(per_frame[p] for p in ("depth", "pose", "detection"))
    window_fps, base_fps = n / wall, 1.0 / result["baseline_s"]
    print(f"device {s['device']}, torch threads {s['torch_threads']}, {n} frames at 640x192, "
          f"load average {os.getloadavg()[0]:.2f}\n")
    print("| part | s/frame | share of infer's wall time |\n| --- | --- | --- |")
    for p in PARTS:
        print(f"| {p} | {per_frame[p]:.3f} | {s['time_share'][p]:.1%} |")
    print(f"| writing (writer thread, beside the rest) | {s['time_s']['writing'] / n:.3f} | "
          f"{s['time_share']['writing']:.1%} (goal < 15 %) |\n")
    print("| what | frames/s |\n| --- | --- |")
    print(f"| infer, feature window (whole command: read, network, writing) | {window_fps:.4f} |")
    print(f"| per-triplet encoding (SimVODIS.forward per triplet, network only) | {base_fps:.4f} |")
    print(f"| **ratio** | **{window_fps / base_fps:.2f}x** (goal 2.5x) |")
    print(f"| bound: (3b + r) / (b + r), b = backbone {b:.3f} s, r = heads {rest:.3f} s | "
          f"{(3 * b + rest) / (b + rest):.2f}x |")
    print(f"| CPU seconds per frame (this process, all threads): window {result['cpu_s']:.2f}, per-triplet "
          f"{result['baseline_cpu_s']:.2f} | ratio {result['baseline_cpu_s'] / result['cpu_s']:.2f}x |\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=8, help="sampled frames of the 640x192 run")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--score", type=float, default=0.7)
    parser.add_argument("--rss-seconds", type=float, default=3.0, help="length of the short video (the long: 10x)")
    parser.add_argument("--parts", choices=("all", "speed", "rss"), default="all")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="infer-bench-") as tmp:
        work = Path(tmp)
        if args.parts != "rss":
            report(window_and_baseline(work, args.frames, args.device, args.score), args.device)
        if args.parts == "speed":
            return
        run = checkpoint(work / "run18", "resnet18", "p3", kernels=(3, 3, 3, 3))
        short = peak_rss(work, args.rss_seconds, run, "short")
        long = peak_rss(work, 10 * args.rss_seconds, run, "long")
        print("| video | frames | wall (s) | peak RSS (MB) |\n| --- | --- | --- | --- |")
        for name, (rss, wall, n) in (("1x", short), ("10x", long)):
            print(f"| {name} | {n} | {wall:.1f} | {rss / 1e6:.0f} |")
        print(f"| **ratio 10x / 1x** | | | **{long[0] / short[0]:.3f}** (goal < 1.2) |")
        print(f"\nload average after the run: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

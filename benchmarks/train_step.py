"""Time one SimVODIS training step, split by stage, and count pose-branch MACs.

    python benchmarks/train_step.py                 # paper network 640x192 + a small size
    python benchmarks/train_step.py --steps 3 --batch 4 --device cuda

Stages: data wait (next() on a generator rendering synthetic triplets), encoder (frozen Mask
R-CNN backbone + FPN on the 3B upsampled frames), pose branch, depth branch, loss, and
backward + Adam step. Random weights: the COCO checkpoint does not change the cost.
Each size runs --warmup untimed steps, then --steps timed steps (median reported).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from simvodis_data.model.losses import LossConfig, compute_losses  # noqa: E402
from simvodis_data.model.network import ModelConfig, SimVODIS  # noqa: E402
from simvodis_data.model.synthetic import plane_batch  # noqa: E402

STAGES = ("data", "encoder", "pose", "depth", "loss", "backward")


def pose_branch_macs(height: int, width: int, level: str = "p2", kernels=(7, 5, 5, 3),
                     upsample: float = 2.0) -> int:
    """Multiply-accumulates of the pose branch for one triplet of H x W frames."""
    stride = 4 if level == "p2" else 8
    h = int(height * upsample) // stride
    w = int(width * upsample) // stride
    widths = (768, 256, 128, 64, 12)
    macs = 0
    for i, k in enumerate(kernels):
        h, w = h - k + 1, w - k + 1
        macs += h * w * k * k * widths[i] * widths[i + 1]
    return macs


def _batches(batch: int, height: int, width: int):
    seed = 0
    while True:
        b = plane_batch(batch, height, width, seed=seed)
        yield {k: b[k] for k in ("frames", "K", "inv_K", "index")}
        seed += 1


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_steps(cfg: ModelConfig, batch: int, height: int, width: int, steps: int,
               device: torch.device, warmup: int = 1) -> dict[str, float]:
    """Median seconds per stage over ``steps`` timed steps (after ``warmup`` untimed ones)."""
    torch.manual_seed(0)
    model = SimVODIS(cfg).to(device)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=2e-5)
    loss_cfg = LossConfig(scales=cfg.scales)
    data = _batches(batch, height, width)
    amp = device.type == "cuda"
    samples: dict[str, list[float]] = {s: [] for s in STAGES}
    for step in range(steps + warmup):
        marks = [time.perf_counter()]
        b = {k: v.to(device) for k, v in next(data).items()}
        _sync(device)
        marks.append(time.perf_counter())
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            feats, _ = model.encode(b["frames"])
            _sync(device)
            marks.append(time.perf_counter())
            pose = model.predict_pose(feats)
            _sync(device)
            marks.append(time.perf_counter())
            depth = model.predict_depth(feats, (height, width))
            _sync(device)
            marks.append(time.perf_counter())
        out = {"disp": [d.float() for d in depth["disp"]], "T": pose["T"].float()}
        losses = compute_losses(b["frames"].float() / 255, out, b["K"], b["inv_K"], loss_cfg)
        _sync(device)
        marks.append(time.perf_counter())
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        opt.step()
        _sync(device)
        marks.append(time.perf_counter())
        if step >= warmup:
            for name, a, z in zip(STAGES, marks, marks[1:]):
                samples[name].append(z - a)
    return {k: statistics.median(v) for k, v in samples.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--sizes", choices=("all", "paper", "small"), default="all",
                        help="paper: 640x192 only; small: 320x96 only")
    args = parser.parse_args()
    device = torch.device(args.device)
    runs = [("R50, p2 (paper)", "resnet50", "p2", 640, 192),
            ("R50, p3", "resnet50", "p3", 640, 192),
            ("R50, p2", "resnet50", "p2", 320, 96),
            ("R18, p2", "resnet18", "p2", 320, 96)]
    if args.sizes != "all":
        runs = [r for r in runs if (r[3] == 640) == (args.sizes == "paper")]
    print(f"device: {device}, threads: {torch.get_num_threads()}, batch {args.batch}, "
          f"{args.steps} timed step(s) after {args.warmup} warm-up\n")
    header = "| network | size | " + " | ".join(STAGES) + " | total (s) |"
    print(header)
    print("|" + "---|" * (len(STAGES) + 3))
    for name, backbone, level, w, h in runs:
        cfg = ModelConfig(backbone=backbone, pretrained=False, pose_level=level)
        t = time_steps(cfg, args.batch, h, w, args.steps, device, args.warmup)
        cells = " | ".join(f"{t[s]:.3f}" for s in STAGES)
        print(f"| {name} | {w}x{h} | {cells} | {sum(t.values()):.2f} |", flush=True)
    print("\nPose-branch MACs per triplet (kernels 7,5,5,3):")
    print("| size | p2 | p3 | p2/p3 |\n|---|---|---|---|")
    for w, h in ((640, 192), (320, 96)):
        p2, p3 = pose_branch_macs(h, w, "p2"), pose_branch_macs(h, w, "p3")
        print(f"| {w}x{h} | {p2 / 1e9:.1f} G | {p3 / 1e9:.1f} G | {p2 / p3:.1f}x |")


if __name__ == "__main__":
    main()

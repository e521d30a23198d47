"""The supervised upper bound of learn.py: the same network and recipe trained on the rooms' TRUE depth.

    python benchmarks/supervised_bound.py --data /tmp/learn          # a learn.py --out folder (its data/, test_data/)

If the true depth cannot teach the network a room it never saw in N steps, the photometric loss, which sees depth
only through the warp, cannot either: this separates what the data and the step budget allow from what the
self-supervision achieves. Same model as learn.py's default (resnet18, trainable BatchNorm encoder, max depth 10),
Adam at the same rate stepped x0.1 at the same step, 12 frames a step (what a batch of 4 triplets puts through the
encoder), random horizontal flips; loss: the scale-invariant log error (lambda 0.85), since median scaling leaves
only the shape of the depth to learn. Scored with `eval depth --split tum`'s protocol and metrics (per-frame median
scaling, abs_rel and δ<1.25), on the held-out room and on every sixth training frame (the fit).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch
import zarr

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from simvodis_data.model.network import ModelConfig, SimVODIS, set_bn_momentum  # noqa: E402
from simvodis_data.pipeline.evaluate import metrics, splits  # noqa: E402
from simvodis_data.pipeline.storage import checked  # noqa: E402
from simvodis_data.pipeline.storage.store import read_depth  # noqa: E402

TUM = splits.PROTOCOLS["tum"]  # the held-out room's protocol in `eval depth --split tum`


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a learn.py --out folder")
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--every", type=int, default=200, help="score every N steps")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--bn-momentum", type=float, default=0.1, help="as train --bn-momentum (0.01: the runs of round 3)")
    p.add_argument("--lr-step-at", type=int, default=355, help="step where the rate drops x0.1 (learn.py's 3 epochs)")
    p.add_argument("--max-depth", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def load_frames(store: str) -> tuple[np.ndarray, np.ndarray]:
    """Every frame with depth of a store: RGB (N, H, W, 3) uint8 and depth (N, H, W) metres."""
    root = zarr.open_group(store, mode="r")
    rgb, depth = [], []
    for name in sorted(root.group_keys()):  # zarr lists groups in no fixed order: a seed must mean one sample order
        rgb.append(checked.read(root[name], "rgb", slice(None)))
        depth.append(read_depth(root[name], slice(None)))
    return np.concatenate(rgb), np.concatenate(depth)


def scale_invariant_log(pred: torch.Tensor, gt: torch.Tensor, lam: float = 0.85) -> torch.Tensor:
    valid = gt > 1e-3
    diff = torch.where(valid, torch.log(pred.clamp(min=1e-3)) - torch.log(gt.clamp(min=1e-3)), 0.0)
    n = valid.sum(dim=(1, 2)).clamp(min=1)
    mean = diff.sum((1, 2)) / n
    return ((diff ** 2).sum((1, 2)) / n - lam * mean ** 2).mean()


def median_scaled(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """Mean abs_rel and δ<1.25 over frames, each scored as `eval depth --split tum` scores it (its valid range,
    per-frame median scaling, its clamp)."""
    scores = []
    for p, g in zip(pred, gt):
        valid = (g > TUM.valid_min) & (g < TUM.valid_max)
        scores.append(metrics.score_image(g[valid], p[valid], cap=TUM.cap)[0])
    summary = metrics.summarise(scores, [])["metrics"]
    return summary["abs_rel"], summary["a1"]


def main(argv=None) -> int:
    a = parse_args(argv)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    rgb, depth = load_frames(f"{a.data}/data/tum/store.zarr")  # the rooms: the street has no depth
    test_rgb, test_depth = load_frames(f"{a.data}/test_data/tum/store.zarr")
    model = SimVODIS(ModelConfig(backbone="resnet18", pretrained=False, finetune_encoder=True, encoder_norm="batch",
                                 pose_level="p3", pose_kernels=(3, 3, 3, 3), max_depth=a.max_depth))
    set_bn_momentum(model, a.bn_momentum)  # as the trainer does (train --bn-momentum)
    opt = torch.optim.Adam([q for q in model.parameters() if q.requires_grad], lr=a.lr)

    def predict(images: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(images).permute(0, 3, 1, 2).contiguous()
        feats, _ = model.encode_frames(x)
        return model.depth_of_frames(feats, tuple(x.shape[-2:]))["depth"][:, 0]

    @torch.no_grad()
    def score(images: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
        model.eval()
        out = median_scaled(predict(images).numpy(), gt)
        model.train()
        return out

    print(f"{len(rgb)} training frames, {len(test_rgb)} held-out; step 0 held-out abs_rel / a1 "
          f"{score(test_rgb, test_depth)}", flush=True)
    started, losses = time.time(), []
    for step in range(1, a.steps + 1):
        idx = rng.choice(len(rgb), 12, replace=False)
        x, gt = rgb[idx], torch.from_numpy(depth[idx])
        if rng.random() < 0.5:
            x, gt = np.ascontiguousarray(x[:, :, ::-1]), gt.flip(-1)
        loss = scale_invariant_log(predict(x), gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if step == a.lr_step_at:
            for group in opt.param_groups:
                group["lr"] *= 0.1
        if step % a.every == 0:
            held, fit = score(test_rgb, test_depth), score(rgb[::6], depth[::6])
            print(f"step {step}: loss {np.mean(losses[-a.every:]):.3f}  held-out abs_rel / a1 {held[0]:.3f} / "
                  f"{held[1]:.3f}  training frames {fit[0]:.3f} / {fit[1]:.3f}  {time.time() - started:.0f} s",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Analytically rendered triplets (textured plane, known depth and poses) in the stream's format.

Used by tests and benchmarks where real data is not at hand: the geometry is exact, so a warp
with the true depth and pose must reproduce the centre frame.
"""
from __future__ import annotations

import math

import torch


def intrinsics(height: int, width: int) -> torch.Tensor:
    """A KITTI-like pinhole camera (fx ~ 0.58 W, fy ~ 1.92 H) for an H x W image."""
    return torch.tensor([[0.58 * width, 0.0, (width - 1) / 2],
                         [0.0, 1.92 * height, (height - 1) / 2],
                         [0.0, 0.0, 1.0]])


def _texture(u: torch.Tensor, v: torch.Tensor, seed: int) -> torch.Tensor:
    """Smooth 3-channel texture on plane coordinates (metres), values in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    channels = []
    for _ in range(3):
        freq = 1.0 + 3.0 * torch.rand(4, 2, generator=g)
        phase = 2 * math.pi * torch.rand(4, generator=g)
        wave = sum(torch.sin(freq[i, 0] * u + freq[i, 1] * v + phase[i]) for i in range(4))
        channels.append(0.5 + 0.12 * wave)
    return torch.stack(channels).clamp(0, 1)


def render_plane(pose: torch.Tensor, K: torch.Tensor, height: int, width: int,
                 normal=(0.0, 0.0, 1.0), offset: float = 5.0, seed: int = 0):
    """Render the plane n.X = offset (world frame) seen from camera-to-world ``pose`` (4, 4).

    Returns (image float (3, H, W) in [0, 1], z-depth (1, H, W)).
    """
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64),
                            torch.arange(width, dtype=torch.float64), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)], 0).reshape(3, -1)
    rays = torch.linalg.inv(K.double()) @ pix               # z component is 1: s below is z-depth
    rot, centre = pose[:3, :3].double(), pose[:3, 3].double()
    n = torch.tensor(normal, dtype=torch.float64)
    s = (offset - n @ centre) / (n @ (rot @ rays))
    world = centre[:, None] + s * (rot @ rays)
    image = _texture(world[0], world[1], seed).reshape(3, height, width)
    return image.float(), s.reshape(1, height, width).float()


def translation_pose(tx: float = 0.0, ty: float = 0.0, tz: float = 0.0) -> torch.Tensor:
    pose = torch.eye(4)
    pose[:3, 3] = torch.tensor([tx, ty, tz])
    return pose


def plane_triplet(height: int, width: int, motion=(0.0, 0.0, 0.5), seed: int = 0,
                  normal=(0.0, 0.0, 1.0), offset: float = 5.0) -> dict[str, torch.Tensor]:
    """One triplet moving with constant velocity ``motion`` (metres/frame, camera axes).

    Returns frames uint8 (3, 3, H, W), K, inv_K, depth (1, H, W) of the centre frame and
    poses (3, 4, 4) camera-to-world for [prev, centre, next].
    """
    K = intrinsics(height, width)
    poses = torch.stack([translation_pose(*[-m for m in motion]), torch.eye(4),
                         translation_pose(*motion)])
    images, depths = zip(*(render_plane(p, K, height, width, normal, offset, seed) for p in poses))
    frames = (torch.stack(images) * 255).round().to(torch.uint8)
    return {"frames": frames, "K": K, "inv_K": torch.linalg.inv(K), "depth": depths[1],
            "poses": poses}


def plane_batch(batch_size: int, height: int, width: int, seed: int = 0,
                motion=(0.0, 0.0, 0.5)) -> dict[str, torch.Tensor]:
    """A batch in TripletStream's format (plus ground truth), one texture per sample."""
    samples = [plane_triplet(height, width, motion, seed=seed * 1000 + i) for i in range(batch_size)]
    batch = {k: torch.stack([s[k] for s in samples]) for k in samples[0]}
    batch["index"] = torch.arange(seed * batch_size, (seed + 1) * batch_size, dtype=torch.int64)
    return batch

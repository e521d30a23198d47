"""Self-supervised losses: photometric reprojection (SSIM + L1), auto-masking, smoothness.

Images are float in [0, 1], (B, 3, H, W). The centre frame is the target; prev and next are
sources warped into it with the predicted depth and relative poses.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import LossConfig
from .geometry import disp_to_depth, warp


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel (1 - SSIM) / 2 over 3x3 windows with reflection padding, clamped to [0, 1]."""
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = F.avg_pool2d(x, 3, 1)
    mu_y = F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x ** 2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y ** 2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    den = (mu_x ** 2 + mu_y ** 2 + c1) * (sigma_x + sigma_y + c2)
    return torch.clamp((1 - num / den) / 2, 0, 1)


def photometric_error(pred: torch.Tensor, target: torch.Tensor, use_ssim: bool = True,
                      ssim_weight: float = LossConfig.ssim_weight) -> torch.Tensor:
    """Per-pixel error (B, 1, H, W): 0.85 * (1 - SSIM) / 2 + 0.15 * L1, channel-averaged."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    if not use_ssim:
        return l1
    return ssim_weight * ssim(pred, target).mean(1, keepdim=True) + (1 - ssim_weight) * l1


def smoothness(disp: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of mean-normalised disparity (scalar)."""
    # Normalising by the mean stops the network from shrinking disparity to dodge this term.
    disp = disp / (disp.mean((2, 3), keepdim=True) + 1e-7)
    dx = (disp[..., :, :-1] - disp[..., :, 1:]).abs()
    dy = (disp[..., :-1, :] - disp[..., 1:, :]).abs()
    ix = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True)
    iy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def combine_reprojection(reprojection: torch.Tensor, identity: torch.Tensor | None,
                         min_reprojection: bool = True,
                         generator: torch.Generator | None = None
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel loss from (B, S, H, W) source errors and optional unwarped-source errors.

    Returns (per-pixel loss (B, H, W), mask (B, H, W) of pixels where a warped source won).
    """
    if not min_reprojection:
        reprojection = reprojection.mean(1, keepdim=True)
        identity = identity.mean(1, keepdim=True) if identity is not None else None
    if identity is None:
        best = reprojection.min(1).values
        return best, torch.ones_like(best, dtype=torch.bool)
    # Tiny noise breaks exact ties (e.g. static textureless regions) in favour of neither side.
    noise = torch.randn(identity.shape, generator=generator, device=identity.device,
                        dtype=identity.dtype)
    identity = identity + noise * 1e-5
    both = torch.cat([identity, reprojection], dim=1)
    best, idx = both.min(1)
    return best, idx >= identity.shape[1]


def compute_losses(images: torch.Tensor, outputs: dict, K: torch.Tensor, inv_K: torch.Tensor,
                   cfg: LossConfig, generator: torch.Generator | None = None
                   ) -> dict[str, torch.Tensor]:
    """Total loss for a batch.

    images: float (B, 3, 3, H, W) in [0, 1] ordered [prev, centre, next].
    outputs: network outputs with ``disp`` (list of (B, 1, h, w), full resolution first) and
    ``T`` (B, 2, 4, 4) = [T_prev_centre, T_next_centre].
    generator: RNG for the auto-mask tie-break noise (the trainer's, so resumes are exact).
    """
    if len(outputs["disp"]) < cfg.scales:
        raise ValueError(f"loss wants {cfg.scales} scales, network gave {len(outputs['disp'])}")
    prev, target, nxt = images[:, 0], images[:, 1], images[:, 2]
    h, w = target.shape[-2:]
    sources = (prev, nxt)
    identity = None
    if not cfg.no_automask:
        identity = torch.cat([photometric_error(s, target, not cfg.no_ssim, cfg.ssim_weight)
                              for s in sources], 1)
    total = photometric_total = smooth_total = 0.0
    for scale, disp in enumerate(outputs["disp"][: cfg.scales]):
        # Low-resolution disparities are upsampled so every scale is judged at full resolution.
        disp_full = F.interpolate(disp, (h, w), mode="bilinear", align_corners=False)
        _, depth = disp_to_depth(disp_full, cfg.min_depth, cfg.max_depth)
        reproj = torch.cat(
            [photometric_error(warp(s, depth, outputs["T"][:, i], K, inv_K), target,
                               not cfg.no_ssim, cfg.ssim_weight) for i, s in enumerate(sources)], 1)
        per_pixel, _ = combine_reprojection(reproj, identity, not cfg.no_min_reprojection,
                                            generator)
        photometric = per_pixel.mean()
        color = F.interpolate(target, disp.shape[-2:], mode="area") if disp.shape[-2:] != (h, w) else target
        smooth = smoothness(disp, color)
        total = total + photometric + cfg.smoothness_weight * smooth / (2 ** scale)
        photometric_total = photometric_total + photometric
        smooth_total = smooth_total + smooth
    n = cfg.scales
    return {"loss": total / n, "photometric": photometric_total / n, "smoothness": smooth_total / n}

"""SimVODIS's pose and depth branches over the FPN levels, layer for layer those of the official code.

docs/MODEL.md has the table. Both run under bf16 autocast on a GPU except for their last layers (the pose's
12-channel conv and mean, the disparity heads), which stay in float32: in bf16 poses and depth would come in steps.
"""
from __future__ import annotations

import contextlib

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..core.errors import UsageError

FPN_LEVELS = ("0", "1", "2", "3", "pool")  # torchvision's names for P2, P3, P4, P5, P6


class _Pad(nn.Module):
    """Reflection padding by 1; replicate on maps of height or width 1 (P6 of tiny frames),
    which reflection cannot pad."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.pad(x, (1, 1, 1, 1), mode="reflect" if min(x.shape[-2:]) > 1 else "replicate")


def _conv_block(cin: int, cout: int) -> nn.Sequential:
    # BatchNorm as the official decoder has it (eps 1e-3, momentum 0.01), not PyTorch's defaults. eps is part of
    # what the network computes; the momentum only of how training moves the running statistics, which the
    # trainer sets (TrainConfig.bn_momentum, `set_bn_momentum`).
    return nn.Sequential(_Pad(), nn.Conv2d(cin, cout, 3), nn.BatchNorm2d(cout, eps=1e-3, momentum=0.01),
                         nn.ELU(inplace=True))


def no_autocast(device: torch.device):
    """Autocast off on `device` (float32 from here); nothing to turn off on a device without autocast (meta: the
    FLOP count of benchmarks/gpu_check.py)."""
    return torch.autocast(device.type, enabled=False) if device.type in ("cuda", "cpu") else contextlib.nullcontext()


class _Float32(nn.Sequential):
    """Layers that run in float32 under autocast too: the disparity head, whose bf16 sigmoid would give depth in
    steps of 0.2-0.4 % (1 output channel: its cost is nothing next to the decoder's)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with no_autocast(x.device):
            return super().forward(x.float())


def _disp_head(cin: int) -> nn.Sequential:
    return _Float32(_Pad(), nn.Conv2d(cin, 1, 3), nn.Sigmoid())


class PoseBranch(nn.Module):
    """Unpadded convs over the concatenated [centre, prev, next] FPN level -> two 6-vectors."""

    def __init__(self, kernels=(7, 5, 5, 3), channels: int = 256):
        super().__init__()
        widths = (3 * channels, 256, 128, 64, 12)
        layers: list[nn.Module] = []
        for i, k in enumerate(kernels):
            layers.append(nn.Conv2d(widths[i], widths[i + 1], k))
            if i < len(kernels) - 1:
                layers.append(nn.ReLU(inplace=True))
        self.net = nn.Sequential(*layers)
        self.shrink = sum(k - 1 for k in kernels)

    def forward(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """feats (B, 768, h, w) -> axis-angle (B, 2, 3), translation (B, 2, 3)."""
        if min(feats.shape[-2:]) <= self.shrink:
            raise UsageError(f"pose feature map {tuple(feats.shape[-2:])} too small for "
                             f"unpadded kernels (needs > {self.shrink} px); use larger frames")
        # The last conv (12 channels) and the mean over the map in float32: in bf16 the poses would come in
        # steps of 0.4 %. The 0.01 keeps initial poses near identity so early warps are sensible.
        hidden = self.net[:-1](feats)
        with no_autocast(feats.device):
            out = 0.01 * self.net[-1](hidden.float()).mean((2, 3)).view(-1, 2, 6)
        return out[..., :3], out[..., 3:]


class DepthBranch(nn.Module):
    """The official depth decoder. Every level P6..P2 gets a lateral conv 256 -> 128 (`lateral[i]` for
    FPN_LEVELS[i]; official conv5..conv1); the running feature, with that level's lateral concatenated in
    front of it, is upsampled (nearest) to the next level's size and convolved (`up[0..4]`, official
    deconv1..5: 128 -> 128 from P6, then 256 -> 128, the last 256 -> 64 at the frame's size); a sigmoid
    head makes the disparity. With `scales=4` heads on the 128-channel features after up[3], up[2], up[1]
    give 1/2, 1/4, 1/8 of the frame (official depth_pred1..3)."""

    def __init__(self, channels: int = 256, scales: int = 1):
        super().__init__()
        self.scales = scales
        self.lateral = nn.ModuleList(_conv_block(channels, 128) for _ in FPN_LEVELS)
        self.up = nn.ModuleList(_conv_block(128 if i == 0 else 256, 64 if i == 4 else 128) for i in range(5))
        self.head = _disp_head(64)
        self.extra = nn.ModuleList(_disp_head(128) for _ in range(scales - 1))

    def forward(self, feats: dict, size: tuple[int, int]) -> list[torch.Tensor]:
        """feats: FPN levels of the centre frame; size: output (H, W). Returns disparities
        full resolution first, then 1/2, 1/4, 1/8 when scales == 4."""
        # Upsampling to the next level's size is the official x2 wherever sizes halve exactly (frames a
        # multiple of 32 at upsample 2) and still fits the levels together where they do not.
        targets = [feats[FPN_LEVELS[i]].shape[-2:] for i in (3, 2, 1, 0)] + [size]
        x = self.lateral[4](feats["pool"])
        per_step = []
        for step, level in enumerate((None, 3, 2, 1, 0)):
            if level is not None:
                x = torch.cat([self.lateral[level](feats[FPN_LEVELS[level]]), x], 1)
            x = self.up[step](F.interpolate(x, size=tuple(targets[step]), mode="nearest"))
            per_step.append(x)
        disps = [self.head(x)]
        for s, head in enumerate(self.extra):
            disps.append(head(per_step[3 - s]))  # after up[3]: 1/2 of the frame; up[2]: 1/4; up[1]: 1/8
        return disps

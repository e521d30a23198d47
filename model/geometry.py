"""Camera geometry for view synthesis: rotations, rigid transforms, (back-)projection.

Conventions (shared with the data pipeline):
  * camera x right, y down, z forward; depth is z-depth in metres;
  * intrinsics K are in pixels for the H x W image, pixel centres at integer coordinates;
  * a relative pose ``T_src_tgt`` maps 3-D points from the target (centre) camera frame into
    the source camera frame; with camera-to-world poses ``P`` it equals ``inv(P_src) @ P_tgt``.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

_EPS = 1e-7


def disp_to_depth(disp: torch.Tensor, min_depth: float, max_depth: float):
    """Map a sigmoid output in [0, 1] to (scaled disparity, depth) within [min_depth, max_depth]."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    scaled = min_disp + (max_disp - min_disp) * disp
    return scaled, 1.0 / scaled


def _skew(v: torch.Tensor) -> torch.Tensor:
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*v.shape[:-1], 3, 3)


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: (..., 3) rotation vectors -> (..., 3, 3) rotation matrices."""
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True)
    theta = torch.sqrt(theta2 + _EPS * _EPS)
    small = theta2 < 1e-8
    # Taylor expansions near zero keep the gradient finite for the tiny rotations the
    # pose branch outputs at initialisation (it is scaled by 0.01).
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    k = _skew(axis_angle)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(k)
    return eye + a[..., None] * k + b[..., None] * (k @ k)


def transformation_from_parameters(axis_angle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vector and (..., 3) translation -> (..., 4, 4) rigid transform [R | t]."""
    rot = axis_angle_to_matrix(axis_angle)
    top = torch.cat([rot, translation[..., :, None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel coordinates (3, H*W), x varying fastest, centres at integers."""
    ys, xs = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones_like(xs).reshape(-1)], dim=0)


def backproject(depth: torch.Tensor, inv_K: torch.Tensor) -> torch.Tensor:
    """Depth (B, 1, H, W) and inverse intrinsics (B, 3, 3) -> camera points (B, 3, H*W)."""
    b, _, h, w = depth.shape
    pix = pixel_grid(h, w, depth.device, depth.dtype)
    rays = inv_K.to(depth.dtype) @ pix
    return rays * depth.reshape(b, 1, h * w)


def project(points: torch.Tensor, K: torch.Tensor, T: torch.Tensor | None = None) -> torch.Tensor:
    """Camera points (B, 3, N), optionally moved by T (B, 4, 4), -> pixel coordinates (B, 2, N)."""
    if T is not None:
        points = T[:, :3, :3] @ points + T[:, :3, 3:]
    cam = K.to(points.dtype) @ points
    return cam[:, :2] / (cam[:, 2:3] + _EPS)


def warp(source: torch.Tensor, depth: torch.Tensor, T: torch.Tensor, K: torch.Tensor,
         inv_K: torch.Tensor) -> torch.Tensor:
    """Inverse-warp ``source`` into the target view given the target's depth and T_src_tgt.

    Bilinear sampling with border padding; all tensors share the target resolution.
    """
    b, _, h, w = depth.shape
    pix = project(backproject(depth, inv_K), K, T).reshape(b, 2, h, w)
    # align_corners=True makes -1/+1 the centres of the outer pixels, matching integer centres.
    gx = pix[:, 0] / (w - 1) * 2.0 - 1.0
    gy = pix[:, 1] / (h - 1) * 2.0 - 1.0
    grid = torch.stack([gx, gy], dim=-1)
    return F.grid_sample(source, grid.to(source.dtype), mode="bilinear", padding_mode="border",
                         align_corners=True)

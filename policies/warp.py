"""Pixel-space helpers of the video predictor and the planner cost: warping, compositing, pixel maps.

Kept apart from any network so they can be tested exactly:
- `flow_warp`: backward bilinear warping by a flow field in pixel units: out(x) = image(x + flow(x)).
- `composite`: blend candidate images with compositing masks (softmax over candidates, so they sum to 1).
- one-hot designated-pixel maps and the expected distance of a map to a goal (equation 9's c_t).
The transformations themselves, which move images and designated-pixel maps alike (equation 8), are in
policies/transforms.py.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> Tensor:
    """(1, H, W, 2) pixel coordinates (x = column, y = row) of each pixel centre."""
    ys, xs = torch.meshgrid(torch.arange(height, device=device, dtype=dtype), torch.arange(width, device=device, dtype=dtype),
                            indexing="ij")
    return torch.stack([xs, ys], dim=-1)[None]


def flow_warp(image: Tensor, flow: Tensor) -> Tensor:
    """Backward-warp (B, C, H, W) by flow (B, 2, H, W) (dx, dy in pixels); outside the image reads as 0."""
    b, _, h, w = image.shape
    src = flow.permute(0, 2, 3, 1) + pixel_grid(h, w, image.device, image.dtype)  # (B, H, W, 2) source pixels
    # grid_sample wants [-1, 1] with -1 / 1 at the centres of the border pixels (align_corners=True). In place on
    # the fresh `src` (the planner warps ~400 maps a step; three new tensors cost as much as the sampling), the same
    # arithmetic as 2 * src / scale - 1, so an integer shift still lands exactly on pixel centres.
    scale = torch.tensor([max(w - 1, 1), max(h - 1, 1)], device=image.device, dtype=image.dtype)
    return F.grid_sample(image, src.mul_(2).div_(scale).sub_(1), mode="bilinear", padding_mode="zeros", align_corners=True)


def composite(candidates: Tensor | list[Tensor], mask_logits: Tensor) -> tuple[Tensor, Tensor]:
    """candidates (B, K, C, H, W), or a list of groups (B, K_j, C, H, W) with K_j summing to K; mask logits (B, K, H, W)
    -> (blend (B, C, H, W), masks (B, K, H, W)). Groups are blended one by one: no (B, K, C, H, W) copy is made."""
    masks = torch.softmax(mask_logits, dim=1)  # sums to 1 over the K candidates at every pixel
    groups = [candidates] if isinstance(candidates, Tensor) else candidates
    blend, k = None, 0
    for g in groups:
        part = (masks[:, k:k + g.shape[1]].unsqueeze(2) * g).sum(1)
        blend, k = (part if blend is None else blend + part), k + g.shape[1]
    if k != masks.shape[1]:
        raise ValueError(f"{k} candidates for {masks.shape[1]} masks")
    return blend, masks


def one_hot_maps(pixels: Tensor, height: int, width: int) -> Tensor:
    """(B, D, 2) integer pixels (x, y) -> (B, D, H, W) maps with all mass on those pixels."""
    b, d, _ = pixels.shape
    maps = torch.zeros(b, d, height * width, dtype=torch.float32, device=pixels.device)
    index = (pixels[..., 1].long() * width + pixels[..., 0].long()).unsqueeze(-1)
    return maps.scatter_(-1, index, 1.0).reshape(b, d, height, width)


def point_pixels(points, height: int, width: int) -> np.ndarray:
    """(..., 2) points in camera coordinates -> the (x, y) pixel each falls in, clipped to the image (integer-valued
    floats; + 0.5 is that pixel's centre, where a one-hot map of the point has its expected position)."""
    return np.clip(np.floor(np.asarray(points, dtype=np.float64)), 0, [width - 1, height - 1])


def point_maps(points, height: int, width: int) -> Tensor:
    """(B, D, 2) points in camera coordinates (pixel centres at +0.5) -> (B, D, H, W) one-hot maps on the pixel
    each point falls in (clipped to the image)."""
    return one_hot_maps(torch.as_tensor(point_pixels(points, height, width)), height, width)


def expected_pixels(maps: Tensor) -> Tensor:
    """(..., H, W) distributions -> (..., 2) expected position in camera coordinates (pixel centres at +0.5)."""
    grid = pixel_grid(*maps.shape[-2:], device=maps.device, dtype=maps.dtype)[0]  # (H, W, 2)
    return (maps[..., None] * grid).sum(dim=(-3, -2)) + 0.5


def expected_distance(prob: Tensor, goal: Tensor) -> Tensor:
    """E_{p ~ prob} ||p - goal|| in pixels: prob (B, D, H, W), goal (B, D, 2) (x, y) -> (B, D)."""
    h, w = prob.shape[-2:]
    grid = pixel_grid(h, w, prob.device, prob.dtype)[0]  # (H, W, 2)
    dist = torch.linalg.norm(grid[None, None] - goal[:, :, None, None, :], dim=-1)  # (B, D, H, W)
    return (prob * dist).sum(dim=(-2, -1))

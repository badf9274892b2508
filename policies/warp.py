"""Transformations of a flow-based video predictor (SNA/SAVP style) and designated-pixel propagation.

These are the parts of the predictor that the planner's cost depends on, kept apart from any
network so they can be tested exactly:
- `flow_warp`: backward bilinear warping by a flow field in pixel units: out(x) = image(x + flow(x)).
- `composite`: blend candidate images with compositing masks (softmax over candidates, so they sum to 1).
- `propagate`: the paper's equation 8, P_{t+1} = F_{t+1<-t} o P_t: the same flows and masks applied to
  probability maps over image locations (one per designated pixel), renormalised to sum 1.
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
    src = pixel_grid(h, w, image.device, image.dtype) + flow.permute(0, 2, 3, 1)  # (B, H, W, 2) source pixels
    # grid_sample wants [-1, 1] with -1 / 1 at the centres of the border pixels (align_corners=True).
    scale = torch.tensor([max(w - 1, 1), max(h - 1, 1)], device=image.device, dtype=image.dtype)
    return F.grid_sample(image, 2 * src / scale - 1, mode="bilinear", padding_mode="zeros", align_corners=True)


def composite(candidates: Tensor, mask_logits: Tensor) -> tuple[Tensor, Tensor]:
    """candidates (B, K, C, H, W), mask logits (B, K, H, W) -> (blend (B, C, H, W), masks (B, K, H, W))."""
    masks = torch.softmax(mask_logits, dim=1)  # sums to 1 over the K candidates at every pixel
    return (masks.unsqueeze(2) * candidates).sum(1), masks


def propagate(prob: Tensor, flows: Tensor, masks: Tensor, first: Tensor | None = None, eps: float = 1e-12) -> Tensor:
    """One step of designated-pixel propagation.

    prob (B, D, H, W): the distribution of each of D designated pixels at time t (each sums to 1).
    flows (B, N, 2, H, W): the N flows that warp the previous frame; masks (B, K, H, W) with K = N + 1
    (+ 1 if `first`): weights of the N warped maps, the unwarped previous map, and the first-frame map
    `first` (B, D, H, W). Returns P_{t+1} (B, D, H, W), renormalised to sum 1.
    """
    b, d, h, w = prob.shape
    n = flows.shape[1]
    warped = [flow_warp(prob, flows[:, k]) for k in range(n)]  # each (B, D, H, W)
    candidates = torch.stack(warped + [prob] + ([first] if first is not None else []), dim=1)  # (B, K, D, H, W)
    if masks.shape[1] != candidates.shape[1]:
        raise ValueError(f"need {candidates.shape[1]} masks (flows + previous{' + first' if first is not None else ''}), got {masks.shape[1]}")
    out = (masks.unsqueeze(2) * candidates).sum(1)
    return out / out.sum(dim=(-2, -1), keepdim=True).clamp_min(eps)


def one_hot_maps(pixels: Tensor, height: int, width: int) -> Tensor:
    """(B, D, 2) integer pixels (x, y) -> (B, D, H, W) maps with all mass on those pixels."""
    b, d, _ = pixels.shape
    maps = torch.zeros(b, d, height * width, dtype=torch.float32, device=pixels.device)
    index = (pixels[..., 1].long() * width + pixels[..., 0].long()).unsqueeze(-1)
    return maps.scatter_(-1, index, 1.0).reshape(b, d, height, width)


def point_maps(points, height: int, width: int) -> Tensor:
    """(B, D, 2) points in camera coordinates (pixel centres at +0.5) -> (B, D, H, W) one-hot maps on the pixel
    each point falls in (clipped to the image)."""
    pix = np.clip(np.floor(np.asarray(points, dtype=np.float64)), 0, [width - 1, height - 1])
    return one_hot_maps(torch.as_tensor(pix), height, width)


def expected_distance(prob: Tensor, goal: Tensor) -> Tensor:
    """E_{p ~ prob} ||p - goal|| in pixels: prob (B, D, H, W), goal (B, D, 2) (x, y) -> (B, D)."""
    h, w = prob.shape[-2:]
    grid = pixel_grid(h, w, prob.device, prob.dtype)[0]  # (H, W, 2)
    dist = torch.linalg.norm(grid[None, None] - goal[:, :, None, None, :], dim=-1)  # (B, D, H, W)
    return (prob * dist).sum(dim=(-2, -1))

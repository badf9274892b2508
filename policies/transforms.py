"""Transformations of the video predictor: how the previous frame is moved to make candidates for the next.

A transformation reads the network's features at one step and returns `params`; `apply(params, x)` then
moves ANY (B, C, H, W) tensor with them. The predictor applies it once to the image and the
designated-pixel maps stacked along the channels, so the image it composites and the maps the planner
scores (equation 8, P_{t+1} = F_{t+1<-t} o P_t) are moved by the same numbers and cannot disagree.

Registry (`TRANSFORMS`; `PredictorConfig.transforms` names any combination):
    flow         N dense flow fields, backward bilinear warping out(x) = in(x + flow(x)) (the paper's F)
    flow_coarse  N flows predicted at H/4 and upsampled, plus a full-resolution residual (coarse-to-fine:
                 a coarse flow gets a gradient from pixels several pixels away, a dense one only within ~1 px)
    cdna         N normalised K x K kernels shared over the image (Finn et al. 2016, SAVP's default):
                 out(x) = sum_u k(u) in(x + u - K//2), applied by FFT; a kernel can express a shift of up to
                 K//2 pixels from the first step, and its gradient comes from every pixel of the image
    hand         robot-aware (Hu et al. 2022, "Know Thyself"): the rigid motion of the commanded fingertip
                 displacement (dx, dy, dz, dyaw) seen through the known camera, for points at the fingertips'
                 height (the fingers, a held tool) and on the table (a pushed piece): two candidates with no
                 learned parameters, right from step 0 where they apply; the masks learn where that is, and
                 (PredictorConfig.push) the table candidate is preferred where the held footprint swept (contact)

Every transformation also reports `motion(params)`: the displacement (px) it gives each pixel, for
diagnostics and the viewer (a CDNA kernel's is its mean offset, the same everywhere).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from gvf.policies.warp import flow_warp, pixel_grid


@dataclass
class StepFeatures:
    """What a transformation may read at one step (B sequences)."""

    decoded: Tensor
    """(B, g, H, W) full-resolution decoder features."""
    coarse: Tensor
    """(B, 2g, H/4, W/4) decoder features at a quarter of the resolution."""
    summary: Tensor
    """(B, F) the bottleneck pooled, with the actions and state (what a kernel shared over the image reads). Pooled,
    not flattened: Adam moves each of ~1,500 flattened inputs' weights by ~lr per step, which blew the hidden
    layer up and saturated the kernels within 50 steps."""
    state: Tensor
    """(B, S) robot state in data units: x, y, z, yaw, opening of the fingertips."""
    actions: Tensor
    """(B, k, A) the control actions of this model step in data units: dx, dy, dz, dyaw."""
    commanded: tuple[Tensor, Tensor] | None = None
    """Where the actions take the fingertips (CommandedMotion: (B, 3) displacement, (B,) yaw change), computed once per
    step by the predictor; None: a transformation that needs it computes it."""


class CommandedMotion(nn.Module):
    """Where k control actions take the fingertips, as the env moves its servo target: each action clipped to
    max_delta, the position kept inside the workspace box after every step (None: no box; a random walk leans on
    the walls, and without the box its prediction drifts off by centimetres within an episode). What it cannot
    know, the servo's lag, contact and the task's allowed region, is left to a learned residual."""

    def __init__(self, max_delta: tuple[float, ...], workspace: tuple[tuple[float, float], ...] | None):
        super().__init__()
        self.register_buffer("max_delta", torch.tensor(max_delta, dtype=torch.float32), persistent=False)
        inf = [[-math.inf] * 3, [math.inf] * 3]
        box = torch.tensor(workspace, dtype=torch.float32).T if workspace is not None else torch.tensor(inf)
        self.register_buffer("box", box, persistent=False)  # (2, 3) low and high corner

    def forward(self, tip: Tensor, actions: Tensor) -> tuple[Tensor, Tensor]:
        """tip (B, 3), actions (B, k, A) in data units -> the displacement (B, 3) and the yaw change (B,) over the k steps."""
        a = torch.maximum(torch.minimum(actions, self.max_delta), -self.max_delta)
        p = tip
        for i in range(a.shape[1]):
            p = torch.maximum(torch.minimum(p + a[:, i, :3], self.box[1]), self.box[0])
        return p - tip, a[..., 3].sum(1)


class Transformation(nn.Module):
    """Base: `count` operators from `forward(features)`; `apply` moves a tensor with them."""

    count: int

    def forward(self, f: StepFeatures) -> Tensor:
        raise NotImplementedError

    def apply(self, params: Tensor, x: Tensor) -> Tensor:
        """params from forward, x (B, C, H, W) -> (B, count, C, H, W)."""
        raise NotImplementedError

    def motion(self, params: Tensor) -> Tensor:
        """(B, count, 2, H, W) the displacement in pixels (dx, dy) each operator gives a pixel (source - target)."""
        raise NotImplementedError

    def regularizer(self, params: Tensor) -> Tensor:
        """A smoothness penalty for the learned parameters (0 where there is nothing to smooth)."""
        return params.new_zeros(())


def total_variation(flows: Tensor) -> Tensor:
    """Mean absolute difference of neighbouring flow vectors: (..., 2, H, W) -> ()."""
    return (flows[..., 1:, :] - flows[..., :-1, :]).abs().mean() + (flows[..., :, 1:] - flows[..., :, :-1]).abs().mean()


def warp_all(x: Tensor, flows: Tensor) -> Tensor:
    """x (B, C, H, W) warped by each of N flows (B, N, 2, H, W) -> (B, N, C, H, W), in one grid_sample."""
    b, n = flows.shape[:2]
    out = flow_warp(x.repeat_interleave(n, dim=0), flows.flatten(0, 1))  # (B N, C, H, W)
    return out.unflatten(0, (b, n))


class DenseFlow(Transformation):
    """N flow fields from the full-resolution features (zero-initialised: the identity)."""

    def __init__(self, channels: int, count: int, **_):
        super().__init__()
        self.count = count
        self.head = nn.Conv2d(channels, 2 * count, 3, padding=1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, f: StepFeatures) -> Tensor:
        b, _, h, w = f.decoded.shape
        return self.head(f.decoded).reshape(b, self.count, 2, h, w)  # (B, N, 2, H, W) pixels

    def apply(self, params: Tensor, x: Tensor) -> Tensor:
        return warp_all(x, params)

    def motion(self, params: Tensor) -> Tensor:
        return params

    def regularizer(self, params: Tensor) -> Tensor:
        return total_variation(params)


class CoarseFlow(DenseFlow):
    """N flows at H/4 (upsampled bilinearly, values x4 per unit) plus a full-resolution residual."""

    def __init__(self, channels: int, count: int, **_):
        super().__init__(channels, count)
        self.coarse = nn.Conv2d(2 * channels, 2 * count, 3, padding=1)
        nn.init.zeros_(self.coarse.weight)
        nn.init.zeros_(self.coarse.bias)

    def forward(self, f: StepFeatures) -> Tensor:
        b, _, h, w = f.decoded.shape
        # x4: one unit of the coarse head is one coarse pixel, so the same step size moves 4x further
        coarse = 4.0 * F.interpolate(self.coarse(f.coarse), size=(h, w), mode="bilinear", align_corners=False)
        return (coarse + self.head(f.decoded)).reshape(b, self.count, 2, h, w)


def fft_size(n: int) -> int:
    """The smallest 5-smooth number >= n (factors 2, 3, 5 only): an FFT of 61 (a prime) costs several times one of 64."""
    while True:
        m = n
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        if m == 1:
            return n
        n += 1


def check_kernel_size(kernel_size: int, image_hw: tuple[int, int]) -> None:
    """A CDNA kernel is odd (centred) and fits in the image."""
    if kernel_size % 2 == 0 or kernel_size > min(image_hw):
        raise ValueError(f"kernel_size must be odd and at most the image's smaller side ({min(image_hw)}), got {kernel_size}")


class CDNA(Transformation):
    """N normalised kernels of K x K shared over the image, from the step's summary vector; applied by FFT."""

    def __init__(self, channels: int, count: int, summary: int, kernel_size: int, image_hw: tuple[int, int], **_):
        super().__init__()
        self.count, self.k, self.hw = count, kernel_size, tuple(image_hw)
        check_kernel_size(kernel_size, self.hw)
        self.net = nn.Sequential(nn.Linear(summary, 64), nn.ReLU(), nn.Linear(64, count * kernel_size**2))
        # kernel = softmax(log prior + 0.1 net(summary)): the prior is broad (a Gaussian of sigma K/4), since a
        # peaked start has almost no gradient towards a shift of a few pixels; the 0.1 slows the logits so that
        # Adam does not saturate the softmax to a one-hot at a wrong shift (no gradient left) in the first few dozen
        # steps: on a moving square, scale 1 stuck at a 2 px shift for a 3 px motion, 0.1 found it exactly.
        r = torch.arange(kernel_size, dtype=torch.float32) - kernel_size // 2
        d2 = r[:, None] ** 2 + r[None] ** 2
        nn.init.zeros_(self.net[2].weight)
        nn.init.zeros_(self.net[2].bias)
        self.register_buffer("log_prior", (-d2 / (2.0 * (kernel_size / 4) ** 2)).flatten(), persistent=False)
        self.register_buffer("offsets", torch.stack(torch.meshgrid(r, r, indexing="xy"), dim=-1), persistent=False)  # (K, K, 2) dx, dy

    def forward(self, f: StepFeatures) -> Tensor:
        b = f.summary.shape[0]
        logits = self.log_prior + 0.1 * self.net(f.summary).reshape(b, self.count, self.k * self.k)
        return torch.softmax(logits, dim=-1).reshape(b, self.count, self.k, self.k)  # (B, N, K, K), each sums to 1

    def apply(self, params: Tensor, x: Tensor) -> Tensor:
        b, c, h, w = x.shape
        k, r = self.k, self.k // 2
        # A circular convolution of size P equals the zero-padded one on the kept H x W as long as P >= H + r (what
        # wraps around lands in the padding), so P = H + r, rounded up to a size FFTs like, not H + K - 1.
        ph, pw = fft_size(h + r), fft_size(w + r)
        # out(y) = sum_u k(u) in(y + u - r) is the circular convolution of `in` with g((r - u) mod P) = k(u): the
        # kernel flipped, zero-padded and rolled back by r.
        g = torch.roll(F.pad(params.flip(-2, -1), (0, pw - k, 0, ph - k)), shifts=(-r, -r), dims=(-2, -1))  # (B, N, ph, pw)
        fx = torch.fft.rfft2(x, s=(ph, pw))  # (B, C, ph, pw/2+1)
        full = torch.fft.irfft2(fx[:, None] * torch.fft.rfft2(g)[:, :, None], s=(ph, pw))  # (B, N, C, ph, pw)
        return full[..., :h, :w]

    def motion(self, params: Tensor) -> Tensor:
        mean = (params[..., None] * self.offsets).sum(dim=(-3, -2))  # (B, N, 2) expected offset of the source pixel
        return mean[..., None, None].expand(*mean.shape, *self.hw)

    def extra_repr(self) -> str:
        return f"count={self.count}, kernel_size={self.k}"


class HandMotion(Transformation):
    """The commanded rigid motion of the hand, seen through the camera, as two candidates.

    A point that moves with the hand goes from p to R(dyaw)(p - f) + f + d (f the fingertips, d the commanded
    displacement). Which 3-D point a pixel shows is unknown, so each candidate assumes a plane:
      0: the fingertips' horizontal plane, moving with the full (dx, dy, dz, dyaw): exact for the fingers and a
         tool held between them;
      1: the table plane at `plane_z`, moving with (dx, dy, dyaw) only: roughly what a pushed piece does.
    For an output pixel x the ray meets the plane (after the motion) at p; the source is
    p_src = R(-dyaw)(p - f - d) + f, and the backward flow is project(p_src) - x. The camera is the one the data
    were rendered with (PredictorConfig.camera). No learned parameters: right from step 0 where it applies.
    """

    def __init__(self, camera: dict, image_hw: tuple[int, int], max_delta: tuple[float, ...],
                 workspace: tuple[tuple[float, float], ...] | None = None, plane_z: float = 0.012, **_):
        super().__init__()
        self.count = 2
        h, w = image_hw
        pos, rot = torch.tensor(camera["pos"], dtype=torch.float32), torch.tensor(camera["rot"], dtype=torch.float32).reshape(3, 3)
        focal = 0.5 * h / math.tan(math.radians(camera["fovy"]) / 2)
        centres = pixel_grid(h, w)[0] + 0.5  # (H, W, 2) camera coordinates of pixel centres
        ray = torch.stack([(centres[..., 0] - w / 2) / focal, -(centres[..., 1] - h / 2) / focal, -torch.ones(h, w)], -1) @ rot.T
        self.register_buffer("ray", ray, persistent=False)  # (H, W, 3) world direction of each pixel's ray
        self.register_buffer("cam_pos", pos, persistent=False)
        self.register_buffer("cam_rot", rot, persistent=False)
        self.commanded = CommandedMotion(max_delta, workspace)
        self.focal, self.plane_z, self.hw = focal, plane_z, (h, w)
        # what does not change from step to step: the pixel grid and where every ray meets the table plane
        self.register_buffer("pix", pixel_grid(h, w), persistent=False)  # (1, H, W, 2)
        self.register_buffer("table", self.on_plane(torch.tensor([plane_z])), persistent=False)  # (1, H, W, 3)

    def on_plane(self, z: Tensor) -> Tensor:
        """(B,) plane heights -> (B, H, W, 3) where each pixel's ray meets the plane z."""
        t = (z[:, None, None] - self.cam_pos[2]) / self.ray[None, ..., 2]  # (B, H, W)
        return self.cam_pos + t[..., None] * self.ray[None]

    def project(self, p: Tensor) -> Tensor:
        """(..., 3) world points -> (..., 2) pixel indices (x = column, y = row)."""
        q = (p - self.cam_pos) @ self.cam_rot  # camera frame, looking along -z
        h, w = self.hw
        # a point at or behind the camera plane (a ray near the horizon met the plane far behind) has depth <= 0: its
        # pixel is meaningless and x / 0 would make the gradient NaN even where the value is bounded later (it did:
        # training a hand-only model with the copies withheld went NaN at step 1), so the depth is kept positive
        depth = (-q[..., 2]).clamp_min(1e-3)
        u = w / 2 + self.focal * q[..., 0] / depth
        v = h / 2 - self.focal * q[..., 1] / depth
        return torch.stack([u, v], -1) - 0.5  # camera coordinates -> pixel indices

    def _flow(self, plane: Tensor, tip: Tensor, d: Tensor, yaw: Tensor) -> Tensor:
        """plane (B, H, W, 3) points shown after the motion, tip (B, 3), d (B, 3), yaw (B,) -> (B, 2, H, W) backward flow."""
        rel = plane - (tip + d)[:, None, None]  # relative to the moved fingertips
        c, s = torch.cos(-yaw)[:, None, None], torch.sin(-yaw)[:, None, None]
        src = torch.stack([c * rel[..., 0] - s * rel[..., 1], s * rel[..., 0] + c * rel[..., 1], rel[..., 2]], -1) + tip[:, None, None]
        # rays near the horizon meet a plane far away or behind the camera: their flows are huge or not finite; any
        # flow beyond the image reads zeros anyway, so bound them (a NaN would poison the whole batch's gradient)
        bound = 2.0 * max(self.hw)
        flow = torch.nan_to_num(self.project(src) - self.pix, nan=bound, posinf=bound, neginf=-bound).clamp(-bound, bound)
        return flow.permute(0, 3, 1, 2)

    def forward(self, f: StepFeatures) -> Tensor:
        tip = f.state[:, :3]
        d, yaw = f.commanded if f.commanded is not None else self.commanded(tip, f.actions)  # (B, 3), (B,)
        held = self._flow(self.on_plane(tip[:, 2] + d[:, 2]), tip, d, yaw)  # the fingertips' plane, full motion
        on_table = torch.cat([tip[:, :2], torch.full_like(tip[:, 2:], self.plane_z)], 1)  # the point of the table below them
        flat = torch.cat([d[:, :2], torch.zeros_like(d[:, 2:])], 1)  # a pushed piece does not move vertically
        table = self._flow(self.table.expand(len(tip), -1, -1, -1), on_table, flat, yaw)
        return torch.stack([held, table], 1)  # (B, 2, 2, H, W)

    def apply(self, params: Tensor, x: Tensor) -> Tensor:
        return warp_all(x, params)

    def motion(self, params: Tensor) -> Tensor:
        return params

    def proximity(self, tip: Tensor, displacement: Tensor, sigma_px: float = 4.0) -> Tensor:
        """(B, 3) fingertips and (B, 3) their commanded displacement (data units) -> (B, 2, H, W): where the hand is,
        from proprioception and the camera (the robot-aware input of Hu et al.): a Gaussian (sigma_px) around the
        fingertips' pixel now and one around where the commanded motion takes them."""
        maps = [torch.exp(-(self.pix - self.project(p)[:, None, None]).square().sum(-1) / (2 * sigma_px**2))
                for p in (tip, tip + displacement)]
        return torch.stack(maps, 1)

    PUSH_DEPTH = 4.0
    """Logits the table candidate starts down where nothing was swept (as the held prior's depth)."""

    def pushed(self, held: Tensor, params: Tensor, fractions: int = 4) -> Tensor:
        """Contact: where a piece ends up that the hand (or what it holds) swept over during the step.

        held (B, H, W) in [0, 1]: where the hand and what moves with it are after the step (its compositing weight);
        params (B, 2, 2, H, W) from forward -> (B, H, W) in [0, 1], in the output frame. A pixel x of the held
        footprint was at x + f(x) before the step (f the held-plane flow) and at x + (1 - a) f(x) a fraction a of the
        way, so backward-warping `held` by -(1 - a) f gives the footprint at a; their maximum over a is the region
        swept. A piece there is pushed along: the table-plane candidate reads from the swept region."""
        held_flow, table_flow = params[:, 0], params[:, 1]  # (B, 2, H, W) each
        # fractions 0, 1/(n-1), ..., 1; at a = 1 the footprint is `held` itself (no warp needed)
        back = torch.stack([-(1.0 - a) * held_flow for a in torch.linspace(0, 1, fractions).tolist()[:-1]], 1)  # (B, n-1, 2, H, W)
        swept = torch.maximum(warp_all(held[:, None], back).amax(1), held[:, None])  # (B, 1, H, W) swept region, before the step
        return flow_warp(swept, table_flow)[:, 0].clamp(0.0, 1.0)  # moved like a pushed piece

    @staticmethod
    def mask_prior(proximity: Tensor, depth: float = 4.0) -> Tensor:
        """(B, 2, H, W) proximity -> (B, H, W) an additive logit for the held-plane candidate: 0 where the hand is or
        goes, -depth far from it. A learned mask alone gives the hand's candidate up within ~100 steps (it is wrong
        on the 95 % of pixels away from the hand, and a softmax weight near 0 has no gradient left), so the
        robot-aware prior keeps it on the hand from the start; the learned logits correct it (a held tool)."""
        return depth * (proximity.amax(1) - 1.0)


TRANSFORMS: dict[str, type[Transformation]] = {"flow": DenseFlow, "flow_coarse": CoarseFlow, "cdna": CDNA, "hand": HandMotion}


def check_names(names: tuple[str, ...]) -> None:
    """A non-empty combination of registered transformations, each named once; the error lists the valid ones."""
    unknown = [t for t in names if t not in TRANSFORMS]
    if unknown:
        raise ValueError(f"unknown transformation {unknown[0]!r}; valid transformations: {', '.join(TRANSFORMS)}")
    if not names or len(set(names)) != len(names):
        raise ValueError(f"transforms must name each transformation once, got {tuple(names)}")


def build_transform(name: str, **kwargs) -> Transformation:
    """One registered transformation; an unknown name lists the valid ones."""
    if name not in TRANSFORMS:
        raise KeyError(f"unknown transformation {name!r}; valid transformations: {', '.join(TRANSFORMS)}")
    return TRANSFORMS[name](**kwargs)

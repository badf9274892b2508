"""`gvf eval predictor`: how good are the predictions, next to the trivial copy-last-frame baseline.

On held-out episodes (those the training run recorded as held out, when the dataset is one it trained
on; otherwise every episode), each non-overlapping sequence is predicted from its context frames and
all its actions, with no ground truth afterwards. Per predicted step:
- PSNR and SSIM of the predicted frame, and of the last context frame copied forward;
- designated-pixel tracking error: a one-hot map at the true image position of an object point (from
  the privileged observation.environment_state) at the last context frame is propagated with the
  predicted flows and masks; the error is the distance (px) from the map's expected position to the
  point's true projection. The copy baseline leaves the point where it was. Only points that really
  move (more than 1 px over the sequence) are scored: a still point is trivially tracked by both.
Perceptual metrics predict planning success poorly (VP2); this is a sanity check, planning is the test.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from gvf_data.camera import Camera
from gvf_data.dataset import open_dataset
from gvf_data.env import env_slots
from pipelines.train_predictor import all_sequences, load_predictor, sequence_batch, span
from pipelines.training import fingerprint, load_episodes
from policies.warp import pixel_grid, point_maps


def psnr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) in [0, 1] -> (...) peak signal-to-noise ratio (dB)."""
    mse = (a - b).square().mean(dim=(-3, -2, -1)).clamp_min(1e-10)
    return 10 * torch.log10(1.0 / mse)


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = 7, sigma: float = 1.5) -> torch.Tensor:
    """(N, 3, H, W) in [0, 1] -> (N,) mean structural similarity (Gaussian window, per channel, Wang et al. 2004)."""
    c1, c2 = 0.01**2, 0.03**2
    x = torch.arange(window, dtype=a.dtype) - window // 2
    g = torch.exp(-x.square() / (2 * sigma**2))
    g = (g / g.sum())[:, None] * (g / g.sum())[None]  # (w, w)
    kernel = g.expand(a.shape[1], 1, window, window)
    blur = lambda t: F.conv2d(t, kernel, groups=a.shape[1])  # valid convolution: no padding artefacts
    mu_a, mu_b = blur(a), blur(b)
    var_a, var_b, cov = blur(a * a) - mu_a**2, blur(b * b) - mu_b**2, blur(a * b) - mu_a * mu_b
    s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))
    return s.mean(dim=(-3, -2, -1))


def object_pixels(env_state: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(..., E) environment states -> (..., K, 2) projected object positions and (..., K) presence."""
    slots = env_slots(env_state)
    pix = camera.project(slots[..., 1:4].reshape(-1, 3)).reshape(*slots.shape[:-1], 2)
    return pix, slots[..., 0] > 0.5


def tracked_point(pix: np.ndarray, present: np.ndarray, context: int) -> tuple[np.ndarray, np.ndarray]:
    """The object point to track in each sequence: the present one that moves most after the context.

    pix (B, T, K, 2), present (B, T, K) -> (index (B,), its largest image displacement (B,) in px)."""
    moved = np.linalg.norm(pix[:, context:] - pix[:, context - 1:context], axis=-1).max(1)  # (B, K)
    pick = np.argmax(np.where(present[:, context - 1], moved, -1), axis=1)
    return pick, moved[np.arange(len(pick)), pick]


@torch.no_grad()
def evaluate_predictor(checkpoint: Path, dataset: Path, max_episodes: int = 20, batch: int = 32) -> dict:
    model = load_predictor(checkpoint).cpu()  # small batches of small images: the CPU is fine, and inputs live there
    cfg = model.config
    open_dataset(dataset)
    info_path = Path(checkpoint) / "train_info.json"
    if not info_path.exists():
        info_path = Path(checkpoint) / "pretrained_model" / "train_info.json"
    info = json.loads(info_path.read_text()) if info_path.exists() else {}
    ep = load_episodes((Path(dataset),), span(cfg))
    root = fingerprint(dataset)["root"]
    trained_on = any(d["root"] == root for d in info.get("datasets", []))
    if trained_on:
        held = {i for r, i in info.get("held_out", []) if r == root}
        keep = np.array([i for i, e in enumerate(ep.index) if e in held], dtype=int)
        if not len(keep):  # nothing unseen to score: say so rather than score training data
            return {"checkpoint": str(checkpoint), "dataset": str(dataset), "which": "no held-out episode of this training dataset "
                    "(evaluate on one collected with another --seed)", "episodes": 0, "sequences": 0, "per_step": [],
                    "beats_copy_every_step": None}
        ep, which = ep.subset(keep[:max_episodes]), "held-out episodes of a training dataset"
    else:
        ep, which = ep.subset(np.arange(min(max_episodes, len(ep.starts)))), "a dataset the model did not train on"
    h, w = cfg.image_shape[1:]
    camera = Camera.for_scene(h, w)
    starts = all_sequences(ep, cfg)
    c = cfg.context_frames
    steps = cfg.sequence_length - c
    sums = {k: np.zeros(steps) for k in ("psnr", "psnr_copy", "ssim", "ssim_copy", "track", "track_copy")}
    tracked = np.zeros(steps)
    grid = pixel_grid(h, w)[0]  # (H, W, 2)
    for k in range(0, len(starts), batch):
        b = sequence_batch(ep, starts[k:k + batch], cfg, "cpu")
        frames = starts[k:k + batch, None] + cfg.action_repeat * np.arange(cfg.sequence_length)[None]  # (B, T)
        pix, present = object_pixels(ep.env_state[frames], camera)  # (B, T, K, 2), (B, T, K)
        pick, moved = tracked_point(pix, present, c)
        rows = np.arange(len(pick))
        start_pix = np.clip(np.floor(pix[rows, c - 1, pick]), 0, [w - 1, h - 1])  # the pixel the point starts in
        maps = point_maps(pix[rows, c - 1, pick][:, None], h, w)  # (B, 1, H, W)
        first = point_maps(pix[rows, 0, pick][:, None], h, w)
        out = model.rollout(b["observation.images.front"], b["observation.state"][:, 0], b["action"], pixel_maps=maps, first_maps=first)
        pred, true = out.images[:, c - 1:].clamp(0, 1), b["observation.images.front"][:, c:]  # (B, steps, 3, H, W)
        copy = b["observation.images.front"][:, c - 1:c].expand_as(true)
        n = len(pick)
        sums["psnr"] += psnr(pred, true).sum(0).numpy()
        sums["psnr_copy"] += psnr(copy, true).sum(0).numpy()
        sums["ssim"] += ssim(pred.flatten(0, 1), true.flatten(0, 1)).reshape(n, steps).sum(0).numpy()
        sums["ssim_copy"] += ssim(copy.flatten(0, 1), true.flatten(0, 1)).reshape(n, steps).sum(0).numpy()
        expected = (out.pixel_maps[:, :, 0, :, :, None] * grid).sum(dim=(2, 3)).numpy() + 0.5  # (B, steps, 2) camera coords
        truth = pix[:, c:][rows, :, pick]  # (B, steps, 2) the point's true positions
        valid = moved > 1.0
        sums["track"] += (np.linalg.norm(expected - truth, axis=-1) * valid[:, None]).sum(0)
        sums["track_copy"] += (np.linalg.norm(start_pix[:, None] + 0.5 - truth, axis=-1) * valid[:, None]).sum(0)
        tracked += valid.sum()
    n = len(starts)
    per_step = [{"psnr": round(sums["psnr"][i] / n, 3), "psnr_copy": round(sums["psnr_copy"][i] / n, 3),
                 "ssim": round(sums["ssim"][i] / n, 4), "ssim_copy": round(sums["ssim_copy"][i] / n, 4),
                 "tracking_px": round(sums["track"][i] / max(tracked[i], 1), 3),
                 "tracking_px_copy": round(sums["track_copy"][i] / max(tracked[i], 1), 3)} for i in range(steps)]
    return {"checkpoint": str(checkpoint), "dataset": str(dataset), "which": which, "episodes": int(len(ep.starts)),
            "sequences": int(n), "tracked_sequences": int(tracked[0]), "context_frames": c, "action_repeat": cfg.action_repeat,
            "per_step": per_step, "beats_copy_every_step": bool(all(r["psnr"] > r["psnr_copy"] for r in per_step))}

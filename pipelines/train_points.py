"""`gvf train predictor --kind points`: the points predictor (policies/points.py) on random, demo and on-policy data.

A sample is an open-loop sequence of `horizon` control steps from a random frame of an episode drawn by the datasets'
weights (`--dataset DIR[:WEIGHT]`, as for the video predictor): the frame, the state, the actions, and every item in
view as a tracked point, its position after each step as the target. The targets are the simulator's object positions
projected to pixels, standing in for a point tracker run on the recorded video; the model reads only the frame, the
state, the actions and the points' first pixels. The loss is the model's (a Huber distance in pixels at every step,
the points that move weighted more). Adam, clipping, atomic checkpoints and --resume come from the shared loop.
"""

from __future__ import annotations

import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from gvf_data.camera import Camera
from gvf_data.constants import ACTION_KEY, IMAGE_KEY, STATE_KEY
from gvf_data.dataset import open_dataset
from gvf_data.seeds import stream
from gvf.pipelines.predictor_data import all_sequences, points_batch, sample_starts
from gvf.pipelines.training import Episodes, check_output, fit, is_main_process, load_episodes, resolve_device, run_record, save_final, \
    split_episodes
from gvf.policies.points import PointsConfig, PointsModel


@dataclass(frozen=True)
class PointsTrainConfig:
    """One points-predictor training run."""

    datasets: tuple[tuple[Path, float], ...]
    """(dataset dir, sampling weight) pairs: random, demo and/or on-policy data."""
    out: Path
    """Output directory."""
    steps: int = 3000
    """Optimiser steps."""
    batch_size: int = 32
    """Sequences per step."""
    horizon: int = 21
    """Control steps per training sequence (the planner's H)."""
    seed: int = 0
    """Seeds the init, the sampling and the validation split."""
    device: str = "auto"
    """cpu, cuda, or auto (cuda if available)."""
    lr: float = 3e-3
    """Adam learning rate (measured: 1e-3 had not left leave-in-place after 400 steps, 3e-3 had)."""
    val_fraction: float = 0.05
    """Episodes held out for the validation error and `gvf eval predictor`."""
    save_every: int = 500
    """Checkpoint period (steps)."""
    resume: bool = False
    """Continue from the last checkpoint in `out`."""
    command: str = field(default_factory=lambda: shlex.join(["gvf", *sys.argv[1:]]))
    """Recorded with the checkpoint."""

    def __post_init__(self):
        if not self.datasets:
            raise ValueError("give at least one --dataset DIR[:WEIGHT]")
        if self.steps <= 0 or self.batch_size <= 0 or self.save_every <= 0 or self.horizon <= 0:
            raise ValueError("--steps, --batch-size, --save-every and the horizon must be positive")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"--val-fraction must be in (0, 1), got {self.val_fraction}")
        if any(w <= 0 for _, w in self.datasets):
            raise ValueError("dataset weights must be positive")
        if not self.lr > 0:
            raise ValueError(f"the learning rate must be positive, got {self.lr}")


@torch.no_grad()
def validation_error(model: PointsModel, ep: Episodes, device: str, batch: int = 64) -> dict:
    """Mean error (px) at the last step of the held-out sequences, of the points that move (> 1 px) and of those that
    stay, next to leaving every point in place."""
    model.eval()
    cfg, camera = model.config, Camera.for_scene(*model.config.image_shape[1:])
    starts, ends = all_sequences(ep, cfg)
    sums = np.zeros(4)  # moving error, moving leave-in-place, moving count, still error summed
    still = 0.0
    for k in range(0, len(starts), batch):
        b = points_batch(ep, starts[k:k + batch], ends[k:k + batch], cfg.horizon, camera, device)
        out = model.rollout(b[IMAGE_KEY], b[STATE_KEY], b[ACTION_KEY], b["pixels"])
        valid = b["valid"][:, -1]  # (B, D)
        moved = (b["truth"][:, -1] - b["pixels"]).norm(dim=-1)
        err = (out.points[:, -1] - b["truth"][:, -1]).norm(dim=-1)
        moving = valid & (moved > 1.0)
        sums += [err[moving].sum().item(), moved[moving].sum().item(), moving.sum().item(), err[valid & ~moving].sum().item()]
        still += (valid & ~moving).sum().item()
    model.train()
    n = max(sums[2], 1)
    return {"moving_px": round(sums[0] / n, 3), "moving_px_in_place": round(sums[1] / n, 3), "moving_points": int(sums[2]),
            "still_px": round(sums[3] / max(still, 1), 3), "still_points": int(still)}


def train(cfg: PointsTrainConfig, progress: Callable[[int, int, float], None] | None = None) -> dict:
    """Train and return train_info (also written to out/train_info.json)."""
    device = resolve_device(cfg.device)
    roots = tuple(p for p, _ in cfg.datasets)
    for root in roots:
        open_dataset(root)
    check_output(cfg.out, cfg.resume)
    torch.manual_seed(cfg.seed)
    rng = stream(cfg.seed, "train")
    episodes = load_episodes(roots, 2)
    train_set, val = split_episodes(episodes, cfg.val_fraction, cfg.seed)
    h, w = episodes.images.shape[1:3]
    mconf = PointsConfig(device=device, image_shape=(3, h, w), state_dim=episodes.state.shape[1], action_dim=episodes.action.shape[1],
                         horizon=cfg.horizon, lr=cfg.lr, push_to_hub=False)
    model = PointsModel(mconf).to(device)
    weights = tuple(w for _, w in cfg.datasets)
    info = {"kind": "points", "command": cfg.command, "seed": cfg.seed, **run_record(device), "datasets": episodes.fingerprints,
            "world": episodes.world, "weights": list(weights), "train_episodes": int(len(train_set.starts)),
            "val_episodes": int(len(val.starts)), "held_out": val.held_out(), "steps": cfg.steps, "batch_size": cfg.batch_size,
            "horizon": cfg.horizon, "lr": cfg.lr,
            "supervision": "tracked points (the simulator's object positions projected, standing in for a point tracker)"}
    camera = Camera.for_scene(h, w)

    def loss_fn(step: int):
        starts, ends = sample_starts(train_set, rng, cfg.batch_size, cfg.horizon + 1, weights)
        return model(points_batch(train_set, starts, ends, cfg.horizon, camera, device))

    last = fit(model, Path(cfg.out), cfg.steps, cfg.save_every, rng, info, loss_fn, cfg.resume, progress)
    if not is_main_process(device):
        return info
    info["train_loss"] = round(last["loss"], 5)
    info["validation"] = validation_error(model, val, device)
    info["val_loss"] = info["validation"]["moving_px"]
    save_final(Path(cfg.out), model, info)
    return info

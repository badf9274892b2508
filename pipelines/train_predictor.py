"""`gvf train predictor`: the video prediction model on random, demo and on-policy data.

A sample is a sequence of `sequence_length` frames spaced `action_repeat` control steps apart, with the
robot state and every control action between them, cut from episodes decoded into memory once
(pipelines/training.py). Several datasets mix with weights (`--dataset DIR[:WEIGHT]`: a dataset's share
of the samples is its weight, whatever its size). The loss is the config's l1/l2 image loss plus the flow
total-variation and state terms; scheduled sampling feeds the true frame with the inverse-sigmoid
probability k / (k + exp(step / k)), per sequence and step (SAVP). Adam, clipping, atomic checkpoints and
--resume come from the shared loop.
"""

from __future__ import annotations

import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from gvf_data.card import package_versions
from gvf_data.dataset import IMAGE_KEY, open_dataset
from pipelines.training import (Episodes, check_output, fit, images_tensor, load_episodes, load_pretrained, resolve_device,
                                save_final, split_episodes)
from policies.predictor import PRESETS, PredictorConfig, VideoPredictor, ground_truth_probability, step_flops


@dataclass(frozen=True)
class PredictorTrainConfig:
    """One predictor training run."""

    datasets: tuple[tuple[Path, float], ...]
    """(dataset dir, sampling weight) pairs: random, demo and/or on-policy data."""
    out: Path
    """Output directory."""
    preset: str = "lean"
    """Model size preset: paper, lean or tiny (policies/predictor.PRESETS)."""
    steps: int = 2000
    """Optimiser steps."""
    batch_size: int = 16
    """Sequences per step (16 as SAVP)."""
    seed: int = 0
    """Seeds the init, the sampling and the validation split."""
    device: str = "auto"
    """cpu, cuda, or auto (cuda if available)."""
    loss: str = "l1"
    """Image loss: l1 (reference) or l2."""
    val_fraction: float = 0.05
    """Episodes held out for the validation loss and `gvf eval predictor`."""
    save_every: int = 500
    """Checkpoint period (steps)."""
    resume: bool = False
    """Continue from the last checkpoint in `out`."""
    command: str = field(default_factory=lambda: shlex.join(["gvf", *sys.argv[1:]]))
    """Recorded with the checkpoint."""

    def __post_init__(self):
        if not self.datasets:
            raise ValueError("give at least one --dataset DIR[:WEIGHT]")
        if self.preset not in PRESETS:
            raise KeyError(f"unknown predictor preset {self.preset!r}; valid presets: {', '.join(PRESETS)}")
        if self.steps <= 0 or self.batch_size <= 0 or self.save_every <= 0:
            raise ValueError("--steps, --batch-size and --save-every must be positive")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"--val-fraction must be in (0, 1), got {self.val_fraction}")
        if any(w <= 0 for _, w in self.datasets):
            raise ValueError("dataset weights must be positive")


def sequence_batch(ep: Episodes, starts: np.ndarray, cfg: PredictorConfig, device: str) -> dict:
    """Sequences starting at frames `starts` (B,): images (B, T, 3, H, W), states (B, T, S), actions (B, (T-1)k, A)."""
    frames = starts[:, None] + cfg.action_repeat * np.arange(cfg.sequence_length)[None]  # (B, T)
    acts = starts[:, None] + np.arange((cfg.sequence_length - 1) * cfg.action_repeat)[None]  # (B, (T-1)k)
    return {IMAGE_KEY: images_tensor(ep.images[frames], device), "observation.state": torch.as_tensor(ep.state[frames], device=device),
            "action": torch.as_tensor(ep.action[acts], device=device)}


def span(cfg: PredictorConfig) -> int:
    """Frames one training sequence covers."""
    return (cfg.sequence_length - 1) * cfg.action_repeat + 1


def sample_sequences(ep: Episodes, rng: np.random.Generator, batch: int, cfg: PredictorConfig, device: str,
                     weights: tuple[float, ...] | None = None) -> dict:
    e = ep.draw(rng, batch, weights)
    room = ep.ends[e] - ep.starts[e] - span(cfg) + 1  # start positions that fit the episode
    return sequence_batch(ep, ep.starts[e] + (rng.random(batch) * room).astype(int), cfg, device)


def all_sequences(ep: Episodes, cfg: PredictorConfig, stride: int | None = None) -> np.ndarray:
    """Start frames of non-overlapping sequences in every episode (deterministic: validation and evaluation)."""
    stride = stride or span(cfg)
    return np.concatenate([np.arange(s, e - span(cfg) + 1, stride) for s, e in zip(ep.starts, ep.ends)])


@torch.no_grad()
def validation_loss(model: VideoPredictor, ep: Episodes, device: str, batch: int = 32) -> float:
    """Mean training loss (no ground truth past the context) over the held-out sequences."""
    model.eval()
    starts = all_sequences(ep, model.config)
    total = 0.0
    for k in range(0, len(starts), batch):
        loss, _ = model(sequence_batch(ep, starts[k:k + batch], model.config, device), p_true=0.0)
        total += loss.item() * len(starts[k:k + batch])
    model.train()
    return total / len(starts)


@torch.no_grad()
def planning_speed(config: PredictorConfig, samples: int = 100, horizon: int = 21, repeats: int = 2) -> dict:
    """FLOPs per predicted frame and the measured time to predict `samples` x `horizon` steps on this machine."""
    model = VideoPredictor(config).eval()
    k, (_, h, w) = config.action_repeat, config.image_shape
    steps = -(-horizon // k)  # model steps covering the horizon
    images = torch.rand(samples, config.context_frames, 3, h, w)
    actions = torch.zeros(samples, (config.context_frames - 1 + steps) * k, config.action_dim)
    maps = torch.full((samples, 1, h, w), 1.0 / (h * w))
    model.rollout(images, torch.zeros(samples, config.state_dim), actions, maps)  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        model.rollout(images, torch.zeros(samples, config.state_dim), actions, maps)
    seconds = (time.perf_counter() - t0) / repeats
    frames = samples * (config.context_frames - 1 + steps)
    flops = step_flops(config)
    return {"mflop_per_frame": round(flops / 1e6, 1), "ms_per_frame": round(1e3 * seconds / frames, 3),
            "seconds_per_cem_iteration": round(seconds, 3), "gflops_per_s": round(flops * frames / seconds / 1e9, 1),
            "samples": samples, "horizon": horizon, "model_steps": steps}


def train(cfg: PredictorTrainConfig, progress: Callable[[int, int, float], None] | None = None,
          announce: Callable[[dict], None] | None = None) -> dict:
    """Train and return train_info (also written to out/train_info.json)."""
    device = resolve_device(cfg.device)
    roots = tuple(p for p, _ in cfg.datasets)
    for root in roots:
        open_dataset(root)
    check_output(cfg.out, cfg.resume)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    probe = PredictorConfig.preset(cfg.preset)
    episodes = load_episodes(roots, span(probe))
    train_set, val = split_episodes(episodes, cfg.val_fraction, cfg.seed)
    h, w = episodes.images.shape[1:3]
    mconf = PredictorConfig.preset(cfg.preset, device=device, image_shape=(3, h, w), state_dim=episodes.state.shape[1],
                                   action_dim=episodes.action.shape[1], loss=cfg.loss, push_to_hub=False)
    speed = planning_speed(mconf)
    if announce:
        announce(speed)
    model = VideoPredictor(mconf).to(device)
    model.set_normalization(episodes.stats)
    weights = tuple(w for _, w in cfg.datasets)
    info = {"kind": "predictor", "preset": cfg.preset, "command": cfg.command, "seed": cfg.seed, "versions": package_versions(),
            "device": device, "datasets": episodes.fingerprints, "weights": list(weights),
            "train_episodes": int(len(train_set.starts)), "val_episodes": int(len(val.starts)), "held_out": val.held_out(),
            "steps": cfg.steps, "batch_size": cfg.batch_size, "speed": speed}

    def loss_fn(step: int):
        p_true = ground_truth_probability(step, mconf.schedule_k)
        return model(sample_sequences(train_set, rng, cfg.batch_size, mconf, device, weights), p_true=p_true)

    last = fit(model, Path(cfg.out), cfg.steps, cfg.save_every, rng, info, loss_fn, cfg.resume, progress)
    info["train_loss"] = round(last, 5)
    info["val_loss"] = round(validation_loss(model, val, device), 5)
    save_final(Path(cfg.out), model, info)
    return info


def load_predictor(path: Path) -> VideoPredictor:
    """A trained video predictor from a pretrained_model folder (or a training output dir)."""
    return load_pretrained(path, {"gvf_predictor": VideoPredictor}).eval()

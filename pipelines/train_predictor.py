"""`gvf train predictor`: the video prediction model on random, demo and on-policy data.

A sample is a sequence of `sequence_length` frames spaced `action_repeat` control steps apart, with the
robot state and every control action between them, cut from episodes decoded into memory once
(pipelines/training.py). Several datasets mix with weights (`--dataset DIR[:WEIGHT]`: a dataset's share
of the samples is its weight, whatever its size). Episodes shorter than a sequence are used too: their
last frame is held with zero actions after it. The loss is the config's l1/l2 image loss plus the flow
total-variation and state terms; scheduled sampling feeds the true frame with the inverse-sigmoid
probability k / (k + exp(step / k)), per sequence and step (SAVP), with k scaled to the run so the second
half trains mostly on the model's own predictions. The recipe against the copy trap: the robot's state predicted
by the commanded motion plus a learned residual (PredictorConfig.kinematic_state, the model's default); for `warmup` steps the
previous- and first-frame candidates are withheld, so the masks learn to use the transformations first (a quarter
of the run by default; none for a model with the contact prior, whose analytic candidates need no warm-up).
Optional and reported apart (`track_weight`): supervision of the designated-pixel maps with tracked object
points of items (not tools, unless --track-tools): the most-moving one and `track_points - 1` others at random,
moving or not, from the privileged state here, as a point tracker would give on a robot; the model's inputs
stay pixels, state and actions. Adam, clipping, atomic checkpoints and --resume come from the shared loop.
"""

from __future__ import annotations

import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch

from gvf_data.camera import Camera
from gvf_data.dataset import open_dataset
from gvf_data.seeds import stream
from gvf.pipelines.predictor_data import all_sequences, min_frames, sample_sequences, sequence_batch, supervision_points
from gvf.pipelines.training import (Episodes, check_output, fit, is_main_process, load_episodes, resolve_device, run_record,
                                save_final, split_episodes)
from gvf.policies.predictor import PRESETS, PredictorConfig, VideoPredictor, ground_truth_probability, schedule_k_for, step_flops
from gvf.policies.transforms import check_names


@dataclass(frozen=True)
class PredictorTrainConfig:
    """One predictor training run."""

    datasets: tuple[tuple[Path, float], ...]
    """(dataset dir, sampling weight) pairs: random, demo and/or on-policy data."""
    out: Path
    """Output directory."""
    preset: str = "lean"
    """Model size preset: paper, lean or tiny (policies/predictor.PRESETS)."""
    transforms: tuple[str, ...] | None = None
    """Transformations (policies/transforms.TRANSFORMS); None: the model's default."""
    push: bool | None = None
    """Contact prior of the table candidate (PredictorConfig.push; needs the hand transformation); None: the model's default."""
    warmup: int | None = None
    """Steps with the copy candidates withheld; None: a quarter of the run (0 with the contact prior)."""
    track_weight: float = 0.0
    """Weight of the optional tracked-point supervision of the pixel maps (0: pixels only, the paper's setting)."""
    track_points: int = 1
    """Points supervised per sequence: the most-moving one, and track_points - 1 others at random
    (docs/experiments/predictions_that_move.md)."""
    track_tools: bool = False
    """Supervise tool points too (False: items only, the points a task designates)."""
    track_balance: bool = False
    """Give the supervised points that move and those that stay put equal total weight in each batch."""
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
    change_weight: float = 0.0
    """Extra image-loss weight on the pixels that change between true frames (PredictorConfig.change_weight)."""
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
        if self.transforms is not None:
            check_names(self.transforms)
        if self.warmup is not None and not 0 <= self.warmup <= self.steps:
            raise ValueError(f"--warmup must be in [0, --steps={self.steps}], got {self.warmup}")
        if self.track_weight < 0:
            raise ValueError(f"--track-weight must be >= 0, got {self.track_weight}")
        if self.track_points < 1:
            raise ValueError(f"--track-points must be >= 1, got {self.track_points}")


@torch.no_grad()
def validation_loss(model: VideoPredictor, ep: Episodes, device: str, batch: int = 32) -> float:
    """Mean training loss (no ground truth past the context) over the held-out sequences."""
    model.eval()
    starts, ends = all_sequences(ep, model.config)
    total = 0.0
    for k in range(0, len(starts), batch):
        loss, _ = model(sequence_batch(ep, starts[k:k + batch], model.config, device, ends[k:k + batch]), p_true=0.0)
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
    rng = stream(cfg.seed, "train")
    probe = PredictorConfig.preset(cfg.preset)
    episodes = load_episodes(roots, min_frames(probe))
    train_set, val = split_episodes(episodes, cfg.val_fraction, cfg.seed)
    h, w = episodes.images.shape[1:3]
    extra = {"transforms": tuple(cfg.transforms)} if cfg.transforms else {}
    if cfg.push is not None:
        extra["push"] = cfg.push
    mconf = PredictorConfig.preset(cfg.preset, device=device, image_shape=(3, h, w), state_dim=episodes.state.shape[1],
                                   action_dim=episodes.action.shape[1], loss=cfg.loss, change_weight=cfg.change_weight, push_to_hub=False,
                                   schedule_k=schedule_k_for(cfg.steps), **extra)
    # the warm-up keeps learned transformations from losing their gradient to the copies; with the contact prior the
    # copies are right on the static background and withholding them made the model copy
    # (docs/experiments/predictions_that_move.md)
    warmup = (0 if mconf.push else cfg.steps // 4) if cfg.warmup is None else cfg.warmup
    mconf.warmup_steps = warmup
    speed = planning_speed(mconf)
    if announce:
        announce(speed)
    model = VideoPredictor(mconf).to(device)
    model.set_normalization(episodes.stats)
    weights = tuple(w for _, w in cfg.datasets)
    info = {"kind": "predictor", "preset": cfg.preset, "command": cfg.command, "seed": cfg.seed, **run_record(device),
            "datasets": episodes.fingerprints, "world": episodes.world, "weights": list(weights),
            "train_episodes": int(len(train_set.starts)), "val_episodes": int(len(val.starts)), "held_out": val.held_out(),
            "steps": cfg.steps, "batch_size": cfg.batch_size, "speed": speed, "transforms": list(mconf.transforms), "push": mconf.push,
            "schedule_k": mconf.schedule_k, "warmup_steps": warmup, "track_weight": cfg.track_weight, "track_points": cfg.track_points,
            "track_tools": cfg.track_tools, "track_balance": cfg.track_balance,
            "supervision": "pixels + tracked points (privileged)" if cfg.track_weight > 0 else "pixels"}
    camera = Camera.for_scene(h, w)

    def loss_fn(step: int):
        p_true = ground_truth_probability(step, mconf.schedule_k)
        batch = sample_sequences(train_set, rng, cfg.batch_size, mconf, device, weights)
        track = None
        if cfg.track_weight > 0:
            t = supervision_points(train_set, batch["frames"], mconf, camera, rng, cfg.track_points, not cfg.track_tools,
                                   cfg.track_balance)
            track = {"maps": t["maps"].to(device), "first_maps": t["first_maps"].to(device),
                     "truth": torch.as_tensor(t["truth"], dtype=torch.float32, device=device),
                     "weight": torch.as_tensor(t["weight"], device=device)}
        loss, parts = model(batch, p_true=p_true, withhold_copies=step <= warmup, track=track)
        if track is not None:
            loss = loss + cfg.track_weight * parts.pop("track_loss")
        return loss, parts

    last = fit(model, Path(cfg.out), cfg.steps, cfg.save_every, rng, info, loss_fn, cfg.resume, progress)
    if not is_main_process(device):  # the first process scores and writes the final model
        return info
    info["train_loss"] = round(last["loss"], 5)
    info["val_loss"] = round(validation_loss(model, val, device), 5)
    save_final(Path(cfg.out), model, info)
    return info

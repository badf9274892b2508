"""`gvf train proposal` / `gvf train imitation`: maximum likelihood on 10-step demonstration windows.

Why not lerobot-train: its factory builds only LeRobot's own policy types, and its sampler draws single
frames with fixed delta_timestamps. Here a sample is a random window of `horizon` actions conditioned on
the window's first frame (and, for imitation, the episode's last frame as the goal image); demo datasets
are small, so every episode is decoded into memory once and windows are cut from there. The loop is
short: Adam, gradient clipping, atomic checkpoints, resume.

Output directory:
    checkpoints/NNNNNN/{pretrained_model/, training_state.pt}   every --save-every steps (temp dir + rename)
    pretrained_model/                                          the final model (config.json, model.safetensors)
    train_info.json                                            command, seed, versions, dataset fingerprints, NLLs
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shlex
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from gvf_data.card import package_versions
from gvf_data.dataset import DatasetError, IMAGE_KEY, open_dataset, write_atomic


@dataclass(frozen=True)
class TrainConfig:
    """One training run."""

    datasets: tuple[Path, ...]
    """Demonstration datasets (gvf collect --source demo)."""
    out: Path
    """Output directory."""
    kind: str = "proposal"
    """proposal (g_theta) or imitation (goal-conditioned baseline)."""
    steps: int = 1500
    """Optimiser steps."""
    batch_size: int = 32
    """Windows per step."""
    seed: int = 0
    """Seeds the init, the window sampling and the validation split."""
    device: str = "auto"
    """cpu, cuda, or auto (cuda if available)."""
    num_components: int = 10
    """Mixture components (1 = unimodal ablation)."""
    horizon: int = 10
    """Window length (actions)."""
    val_fraction: float = 0.1
    """Episodes held out for the validation NLL (at least one)."""
    save_every: int = 500
    """Checkpoint period (steps)."""
    resume: bool = False
    """Continue from the last checkpoint in `out`."""
    init_from: Path | None = None
    """A local VGG-16 state dict: its first conv layer initialises the encoder's first layer."""
    command: str = field(default_factory=lambda: shlex.join(["gvf", *sys.argv[1:]]))
    """Recorded with the checkpoint."""

    def __post_init__(self):
        if self.kind not in ("proposal", "imitation"):
            raise KeyError(f"unknown model {self.kind!r}; valid: proposal, imitation")
        if not self.datasets:
            raise ValueError("give at least one --dataset DIR")
        if self.steps <= 0 or self.batch_size <= 0 or self.save_every <= 0:
            raise ValueError("--steps, --batch-size and --save-every must be positive")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"--val-fraction must be in (0, 1), got {self.val_fraction}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"--device must be auto, cpu or cuda, got {self.device!r}")


def resolve_device(name: str) -> str:
    """The one place the device is decided: cuda if asked for or available (auto), else cpu."""
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda asked for, but no CUDA device is available")
    return "cuda" if name == "cuda" or (name == "auto" and torch.cuda.is_available()) else "cpu"


# ---- data ------------------------------------------------------------------------------------------

@dataclass
class Episodes:
    """Demonstration episodes in memory: frames (N, H, W, 3) uint8, state (N, S), action (N, A), bounds."""

    images: np.ndarray
    state: np.ndarray
    action: np.ndarray
    starts: np.ndarray
    ends: np.ndarray
    stats: dict
    fingerprints: list[dict]

    def subset(self, episodes: np.ndarray) -> "Episodes":
        return Episodes(self.images, self.state, self.action, self.starts[episodes], self.ends[episodes], self.stats, self.fingerprints)


def fingerprint(root: Path) -> dict:
    """What identifies a dataset: its path, counts and a hash of its metadata and episode facts."""
    h = hashlib.sha256()
    for name in ("meta/info.json", "meta/gvf_episodes.jsonl"):
        path = Path(root) / name
        if path.exists():
            h.update(path.read_bytes())
    info = json.loads((Path(root) / "meta/info.json").read_text())
    return {"root": str(Path(root).resolve()), "episodes": info["total_episodes"], "frames": info["total_frames"],
            "sha256": h.hexdigest()[:16]}


def load_episodes(roots: tuple[Path, ...], min_length: int) -> Episodes:
    """Decode every frame of the datasets once; episodes shorter than `min_length` are skipped."""
    images, state, action, starts, ends, offset = [], [], [], [], [], 0
    stats = None
    for root in roots:
        ds = open_dataset(root)
        if ds.meta.video_keys:  # videos decode through LeRobot's reader, frame by frame
            items = [ds[i] for i in range(len(ds))]
            cols = {IMAGE_KEY: np.stack([(it[IMAGE_KEY].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for it in items]),
                    "observation.state": np.stack([it["observation.state"].numpy() for it in items]),
                    "action": np.stack([it["action"].numpy() for it in items])}
        else:
            cols = ds.hf_dataset.with_format("numpy")[:]
        images.append(cols[IMAGE_KEY])
        state.append(cols["observation.state"])
        action.append(cols["action"])
        for e in range(ds.num_episodes):
            lo, hi = int(ds.meta.episodes["dataset_from_index"][e]), int(ds.meta.episodes["dataset_to_index"][e])
            if hi - lo >= min_length:
                starts.append(offset + lo)
                ends.append(offset + hi)
        offset += len(cols["action"])
        stats = stats or ds.meta.stats
    if not starts:
        raise DatasetError(f"no episode of {[str(r) for r in roots]} has the {min_length} frames a training window needs")
    state_all, action_all = np.concatenate(state), np.concatenate(action)
    # Normalisation from the data itself (all datasets together), in LeRobot's stats layout.
    stats = {k: {"mean": v.mean(0).tolist(), "std": v.std(0).tolist()} for k, v in
             (("observation.state", state_all), ("action", action_all))}
    return Episodes(np.concatenate(images), state_all, action_all, np.array(starts), np.array(ends), stats,
                    [fingerprint(r) for r in roots])


def window_batch(ep: Episodes, t0: np.ndarray, last: np.ndarray, horizon: int, goal: bool, device: str) -> dict:
    """Windows starting at frames t0 (B,): first frame and state, `horizon` actions, and frame `last` as the goal."""
    idx = t0[:, None] + np.arange(horizon)[None]  # (B, T)
    out = {IMAGE_KEY: _images(ep.images[t0], device), "observation.state": torch.as_tensor(ep.state[t0], device=device),
           "action": torch.as_tensor(ep.action[idx], device=device)}
    if goal:
        out["observation.images.goal"] = _images(ep.images[last], device)
    return out


def sample_windows(ep: Episodes, rng: np.random.Generator, batch: int, horizon: int, goal: bool, device: str) -> dict:
    """A batch of random windows; the goal image is the last frame of the window's episode."""
    e = rng.integers(len(ep.starts), size=batch)
    t0 = ep.starts[e] + (rng.random(batch) * (ep.ends[e] - ep.starts[e] - horizon + 1)).astype(int)
    return window_batch(ep, t0, ep.ends[e] - 1, horizon, goal, device)


def _images(frames: np.ndarray, device: str) -> torch.Tensor:
    return torch.as_tensor(frames, device=device).permute(0, 3, 1, 2).float().div(255.0)  # (B, 3, H, W)


@torch.no_grad()
def validation_nll(policy, ep: Episodes, horizon: int, goal: bool, device: str, batch: int = 128) -> float:
    """Mean NLL per action step over every window of the held-out episodes (nats, data units)."""
    policy.eval()
    starts = np.concatenate([np.arange(s, e - horizon + 1) for s, e in zip(ep.starts, ep.ends)])
    ends = np.concatenate([np.full(e - horizon + 1 - s, e) for s, e in zip(ep.starts, ep.ends)])
    total, count = 0.0, 0
    for k in range(0, len(starts), batch):
        t0 = starts[k:k + batch]
        loss, _ = policy(window_batch(ep, t0, ends[k:k + batch] - 1, horizon, goal, device))
        total += loss.item() * len(t0)
        count += len(t0)
    policy.train()
    return total / count


# ---- checkpoints -----------------------------------------------------------------------------------

def _save_checkpoint(out: Path, step: int, policy, optimizer, rng: np.random.Generator, info: dict) -> Path:
    """checkpoints/NNNNNN written in a temp dir, then renamed: a kill never leaves half a checkpoint."""
    final = out / "checkpoints" / f"{step:06d}"
    tmp = out / "checkpoints" / f".tmp-{step:06d}"
    shutil.rmtree(tmp, ignore_errors=True)
    policy.save_pretrained(tmp / "pretrained_model")
    torch.save({"step": step, "optimizer": optimizer.state_dict(), "numpy_rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(), "info": info}, tmp / "training_state.pt")
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    return final


def last_checkpoint(out: Path) -> Path | None:
    ckpts = sorted(p for p in (Path(out) / "checkpoints").glob("[0-9]*") if (p / "training_state.pt").exists())
    return ckpts[-1] if ckpts else None


def _init_first_conv(policy, path: Path) -> None:
    """Load VGG-16's first conv (64 filters, 3x3) into ours (32 filters): the first 32 filters."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    weight = state.get("features.0.weight")
    if weight is None or tuple(weight.shape[1:]) != (3, 3, 3):
        raise ValueError(f"{path} has no VGG-16 'features.0.weight' of shape (64, 3, 3, 3)")
    conv = policy.encoder.convs[0]
    with torch.no_grad():
        conv.weight.copy_(weight[: conv.out_channels])
        conv.bias.copy_(state["features.0.bias"][: conv.out_channels])


# ---- the loop --------------------------------------------------------------------------------------

def train(cfg: TrainConfig, progress: Callable[[int, int, float], None] | None = None) -> dict:
    """Train and return train_info (also written to out/train_info.json)."""
    from policies.proposal import ImitationConfig, ImitationPolicy, ProposalConfig, ProposalPolicy

    device = resolve_device(cfg.device)
    for root in cfg.datasets:
        open_dataset(root)  # fail early and clearly on a wrong path
    if cfg.resume and last_checkpoint(cfg.out) is None:
        raise DatasetError(f"--resume: {cfg.out} has no checkpoint to resume from")
    if not cfg.resume and (Path(cfg.out) / "checkpoints").exists():
        raise DatasetError(f"{cfg.out} already holds a training run; pass --resume to continue it or choose another --out")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    episodes = load_episodes(cfg.datasets, cfg.horizon)
    order = np.random.default_rng([cfg.seed, 1]).permutation(len(episodes.starts))
    n_val = max(1, int(round(cfg.val_fraction * len(order)))) if len(order) > 1 else 0
    val, train_set = episodes.subset(order[:n_val]), episodes.subset(order[n_val:] if n_val else order)
    h, w = episodes.images.shape[1:3]
    config_cls, policy_cls = (ImitationConfig, ImitationPolicy) if cfg.kind == "imitation" else (ProposalConfig, ProposalPolicy)
    pconf = config_cls(device=device, image_shape=(3, h, w), state_dim=episodes.state.shape[1], action_dim=episodes.action.shape[1],
                       horizon=cfg.horizon, num_components=cfg.num_components, push_to_hub=False)
    policy = policy_cls(pconf).to(device)
    policy.set_normalization(episodes.stats)
    if cfg.init_from is not None:
        _init_first_conv(policy, cfg.init_from)
    optimizer = pconf.get_optimizer_preset().build(policy.parameters())
    info = {"kind": cfg.kind, "command": cfg.command, "seed": cfg.seed, "versions": package_versions(), "device": device,
            "datasets": episodes.fingerprints, "train_episodes": int(len(train_set.starts)), "val_episodes": int(len(val.starts)),
            "steps": cfg.steps, "batch_size": cfg.batch_size, "num_components": cfg.num_components, "horizon": cfg.horizon,
            "saves": 0, "resumed_from": None}
    start = 0
    if cfg.resume:
        ckpt = last_checkpoint(cfg.out)
        state = torch.load(ckpt / "training_state.pt", map_location=device, weights_only=False)
        if state["info"]["datasets"] != episodes.fingerprints:
            raise DatasetError(f"--resume: {cfg.out} was trained on other data ({state['info']['datasets']})")
        policy.load_state_dict(load_policy(ckpt / "pretrained_model").state_dict())
        optimizer.load_state_dict(state["optimizer"])
        rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"])
        start, info["saves"], info["resumed_from"] = state["step"], state["info"]["saves"], state["step"]
    policy.train()
    loss_value = float("nan")
    for step in range(start + 1, cfg.steps + 1):
        batch = sample_windows(train_set, rng, cfg.batch_size, cfg.horizon, pconf.goal_conditioned, device)
        loss, _ = policy(batch)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), pconf.get_optimizer_preset().grad_clip_norm)
        optimizer.step()
        loss_value = loss.item()
        if progress:
            progress(step, cfg.steps, loss_value)
        if step % cfg.save_every == 0 or step == cfg.steps:
            info["saves"] += 1
            _save_checkpoint(Path(cfg.out), step, policy, optimizer, rng, info)
    info["train_nll"] = round(loss_value, 4)
    info["val_nll"] = round(validation_nll(policy, val if n_val else train_set, cfg.horizon, pconf.goal_conditioned, device), 4)
    final = Path(cfg.out) / "pretrained_model"
    tmp = Path(cfg.out) / ".tmp-pretrained_model"
    shutil.rmtree(tmp, ignore_errors=True)
    policy.save_pretrained(tmp)
    (tmp / "train_info.json").write_text(json.dumps(info, indent=2))
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    write_atomic(Path(cfg.out) / "train_info.json", json.dumps(info, indent=2).encode())
    return info


def load_policy(path: Path):
    """A trained proposal or imitation model from a pretrained_model folder (or a training output dir)."""
    from lerobot.configs.policies import PreTrainedConfig

    from policies.proposal import ImitationPolicy, ProposalPolicy

    path = Path(path)
    if (path / "pretrained_model").is_dir():
        path = path / "pretrained_model"
    if not (path / "config.json").exists():
        raise DatasetError(f"{path} is not a pretrained_model folder (no config.json); give the --out of gvf train")
    config = PreTrainedConfig.from_pretrained(path)
    cls = ImitationPolicy if config.type == "gvf_imitation" else ProposalPolicy
    config.device = "cpu" if not torch.cuda.is_available() else config.device
    with contextlib.redirect_stdout(sys.stderr):  # LeRobot prints a progress line; stdout is for --json
        return cls.from_pretrained(path, config=config)

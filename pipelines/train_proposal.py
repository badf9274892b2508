"""`gvf train proposal` / `gvf train imitation`: maximum likelihood on demonstration windows.

lerobot-train trains the paper's model too (the lerobot_policy_gvf plugin, policies/lerobot_processor.py), but the
recipe reads what LeRobot's sampler cannot give: the task's pixels followed through the privileged poses, look-ahead
grasp labels, a share of windows from whole-window starts, DART's intended actions. Here a sample is a random window
of `horizon` actions conditioned on the window's first frame (and, for imitation, the episode's last frame as the goal
image); demo datasets are small, so every episode is decoded into memory once and windows are cut from there. The loop
is short: Adam, gradient clipping, atomic checkpoints, resume.

Output directory:
    checkpoints/NNNNNN/{pretrained_model/, training_state.pt}   every --save-every steps (temp dir + rename)
    pretrained_model/                                          the final model (config.json, model.safetensors): the
                                                               last step's weights, or with --average-from the mean of
                                                               the checkpoints from that step on
    train_info.json                                            command, seed, versions, dataset fingerprints, NLLs
"""

from __future__ import annotations

import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from gvf_data.constants import ACTION_KEY, GOAL_KEY, IMAGE_KEY, INTENDED_KEY, STATE_KEY
from gvf_data.dataset import DatasetError, episode_infos, open_dataset
from gvf_data.layouts import grip_yaw_gap
from gvf_data.seeds import stream
from gvf_data.tasks import designated_track
from gvf.pipelines.training import (Episodes, average_checkpoints, check_output, fit, images_tensor, is_main_process,
                                    load_episodes, resolve_device, run_record, save_final, split_episodes)
from gvf.policies.proposal import (GRASP_KEY, PAD_KEY, PIXEL_INPUTS, PIXELS_KEY, ImitationConfig, ImitationPolicy,
                                   ProposalConfig, ProposalPolicy, pixel_coordinates)


@dataclass(frozen=True)
class TrainConfig:
    """One training run of the proposal or the imitation model (`gvf train proposal|imitation`: one option per field)."""

    datasets: tuple[Path, ...]
    """Demonstration datasets (gvf collect --source demo); repeatable."""
    out: Path
    """Output directory."""
    kind: str = "proposal"
    """proposal (g_theta) or imitation (goal-conditioned baseline)."""
    steps: int = 3000
    """Optimiser steps."""
    batch_size: int = 32
    """Windows per step."""
    seed: int = 0
    """Seeds the init, the window sampling and the validation split."""
    device: str = "auto"
    """cpu, cuda, or auto (cuda if available)."""
    save_every: int = 500
    """Checkpoint period (steps)."""
    resume: bool = False
    """Continue from the last checkpoint in `out`."""
    window: int = 24
    """Actions per training window (the model's horizon): the paper's 10; 24 covers most of a demo and its grasp."""
    grasp_weight: float = 1.0
    """Weight of the auxiliary loss that reads from the first frame where the demo's fingertips first close (the
    planner's --near-grasp reads this head); 0 = the paper's model."""
    conv_kernel: int = 5
    """Kernel size of the image encoder's three convs (odd; the paper's 3)."""
    pose_input: bool = True
    """Feed every later LSTM step the commanded pose, s_1 plus the actions so far (off in the paper)."""
    points_input: bool = True
    """Feed every later LSTM step the first frame's feature points (off in the paper)."""
    pixels_input: str = "task"
    """The task's pixels read beside the image: none (the paper's model), designated (where the pieces to move are) or
    task (and their goals)."""
    table_offsets: bool = True
    """Feed every later LSTM step the task's pixels on the table relative to the commanded pose (needs --pixels-input
    designated|task and --pose-input; off in the paper)."""
    early_share: float = 0.5
    """The share of windows drawn only where a whole window follows (a demo's first frames, which the open-loop samples
    from a first frame need); the others start at any frame, those near a demo's end padded, as replans condition the
    model. 1 = all whole windows (the paper's)."""
    average_from: int | None = None
    """The final model is the mean of the weights checkpointed from this step on; none = from two thirds of the steps;
    0 = the last step's (the paper). A finished run is averaged after the fact with --resume."""
    components: int = 10
    """Mixture components (the paper's 10; 1 = the unimodal ablation)."""
    val_fraction: float = 0.1
    """Episodes held out for the validation NLL (at least one)."""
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
        if self.window < 1:
            raise ValueError(f"--window must be a positive number of actions, got {self.window}")
        if self.components < 1:
            raise ValueError(f"--components must be >= 1 (1 = the unimodal ablation), got {self.components}")
        if not self.grasp_weight >= 0:
            raise ValueError(f"--grasp-weight must be >= 0 (0 = none), got {self.grasp_weight}")
        if self.conv_kernel < 1 or self.conv_kernel % 2 == 0:
            raise ValueError(f"--conv-kernel must be an odd number of pixels (3 in the paper), got {self.conv_kernel}")
        if self.pixels_input not in PIXEL_INPUTS:
            raise ValueError(f"--pixels-input must be one of {', '.join(PIXEL_INPUTS)}, got {self.pixels_input!r}")
        if self.table_offsets and (self.pixels_input == "none" or not self.pose_input):
            raise ValueError("--table-offsets places the task's pixels relative to the commanded pose: add --pixels-input "
                             "designated|task and --pose-input")
        if not 0 <= self.early_share <= 1:
            raise ValueError(f"--early-share must be in [0, 1] (1 = only whole windows, the paper's), got {self.early_share}")
        if self.average_from and not 0 < self.average_from <= self.steps - self.save_every:
            raise ValueError(f"--average-from must leave at least two checkpoints to average: a step in [1, --steps - --save-every = "
                             f"{self.steps - self.save_every}], got {self.average_from}")

    @property
    def every_start(self) -> bool:
        """Whether windows may start at any frame (not only where a whole window follows)."""
        return self.early_share < 1

    @property
    def averaged_from(self) -> int | None:
        """The first checkpointed step the final model averages (None: the last step's weights alone)."""
        if self.average_from is not None:
            return self.average_from or None
        first = (2 * self.steps // 3) // self.save_every * self.save_every  # a checkpointed step, 2/3 of the way
        return first if 0 < first <= self.steps - self.save_every else None

    @classmethod
    def preset(cls, name: str, **given) -> TrainConfig:
        """The config of a named preset (PRESETS), with the values `given` winning."""
        if name not in PRESETS:
            raise KeyError(f"unknown proposal preset {name!r}; valid presets: {', '.join(PRESETS)}")
        return cls(**{**PRESETS[name], **given})


PRESETS: dict[str, dict] = {
    "recipe": {},  # the defaults: the best measured recipe (docs/experiments/proposal.md)
    "paper": {"window": 10, "grasp_weight": 0.0, "conv_kernel": 3, "pose_input": False, "points_input": False,
              "pixels_input": "none", "table_offsets": False, "early_share": 1.0, "average_from": 0},
}
"""Named sets of TrainConfig values; `paper` is the paper's model and windows (Appendix), where the defaults differ."""


def grasp_labels(ep: Episodes, drop: float = 0.01) -> np.ndarray:
    """(N, 3) per frame: the fingertips' x, y, yaw at the episode's first grasp (the first frame whose opening
    is `drop` below the episode's first), for the frames up to it; NaN after it (the tool has moved with the
    hand) and in episodes that never close. Read from observation.state only: proprioception, not privileged."""
    labels = np.full((len(ep.state), 3), np.nan, dtype=np.float32)
    for s, e in zip(ep.starts, ep.ends):
        opening = ep.state[s:e, 4]
        closed = np.flatnonzero(opening < opening[0] - drop)
        if len(closed):
            g = s + closed[0]
            labels[s:g + 1] = ep.state[g, [0, 1, 3]]
    return labels


def pixel_inputs(ep: Episodes, mode: str, size: tuple[int, int]) -> np.ndarray:
    """(N, P) per frame: the PIXELS_KEY input (pixels_input `mode`) as the planner gives it at that frame: the designated
    pieces' centroid where they lie then (tasks.designated_track: found by their recorded start points, followed through
    the episode's object poses) [and their goals' centroid, fixed per demo], in the soft-argmax's coordinates (an image
    of `size`). So a window that starts late reads the pile as pushed so far."""
    from gvf_data.camera import Camera

    camera = Camera.for_scene(*size)
    infos = {root: episode_infos(root) for root in {f["root"] for f in ep.fingerprints}}
    out = np.zeros((len(ep.state), PIXEL_INPUTS[mode]), dtype=np.float32)
    for s, e, k, i in zip(ep.starts, ep.ends, ep.source, ep.index):
        root = ep.fingerprints[k]["root"]
        task = infos[root][i].get("task")
        if task is None:
            raise DatasetError(f"episode {i} of {root} records no task: --pixels-input needs demonstrations (gvf collect --source demo)")
        try:
            track = designated_track(ep.env_state[s:e], task["designated_world"], camera)  # (T, K, 2)
        except ValueError as err:
            raise DatasetError(f"episode {i} of {root}: {err}") from None
        out[s:e, :2] = np.stack([pixel_coordinates(uv, size).numpy() for uv in track])
        if mode == "task":
            out[s:e, 2:] = pixel_coordinates(task["goal_pixels"], size).numpy()
    return out


def window_batch(ep: Episodes, t0: np.ndarray, last: np.ndarray, horizon: int, goal: bool, device: str,
                 rows: dict[str, np.ndarray] | None = None) -> dict:
    """Windows starting at frames t0 (B,): first frame and state, `horizon` actions, and frame `last` (the episode's
    last) as the goal; and each of `rows` (per-frame arrays by batch key: labels such as grasp_labels, inputs such as
    pixel_inputs) at the first frame. A window that runs past `last` repeats its last action there, as LeRobot pads,
    and marks those steps in PAD_KEY so the NLL leaves them out."""
    idx = t0[:, None] + np.arange(horizon)[None]  # (B, T)
    pad = idx > last[:, None]  # (B, T)
    idx = np.minimum(idx, last[:, None])
    out = {IMAGE_KEY: images_tensor(ep.images[t0], device), STATE_KEY: torch.as_tensor(ep.state[t0], device=device),
           ACTION_KEY: torch.as_tensor(ep.action[idx], device=device), PAD_KEY: torch.as_tensor(pad, device=device)}
    if ep.intended is not None:  # DART demos: the labels are what the demonstrator intended, the inputs what it executed
        out[INTENDED_KEY] = torch.as_tensor(ep.intended[idx], device=device)
    if goal:
        out[GOAL_KEY] = images_tensor(ep.images[last], device)
    for key, per_frame in (rows or {}).items():
        out[key] = torch.as_tensor(per_frame[t0], device=device)
    return out


def window_counts(ep: Episodes, horizon: int, every_start: bool = False) -> np.ndarray:
    """(E,) how many windows each episode starts: one per frame that leaves `horizon` actions, and one (padded) for an
    episode shorter than the window; with `every_start`, one per frame (those near the end padded)."""
    if every_start:
        return ep.ends - ep.starts
    return np.maximum(1, ep.ends - ep.starts - horizon + 1)


def sample_windows(ep: Episodes, rng: np.random.Generator, batch: int, horizon: int, goal: bool, device: str,
                   early_share: float = 1.0, rows: dict[str, np.ndarray] | None = None) -> dict:
    """A batch of random windows; the goal image is the last frame of the window's episode. An episode shorter than
    the window gives the window from its first frame, padded (window_batch, which also takes `rows`): every demo is
    learnt whole. A share `early_share` of the windows start where a whole window follows; the others at any frame
    (window_counts with every_start)."""
    e = rng.integers(len(ep.starts), size=batch)
    counts = window_counts(ep, horizon, every_start=early_share < 1)[e]
    if 0 < early_share < 1:
        counts = np.where(rng.random(batch) < early_share, window_counts(ep, horizon)[e], counts)
    t0 = ep.starts[e] + (rng.random(batch) * counts).astype(int)
    return window_batch(ep, t0, ep.ends[e] - 1, horizon, goal, device, rows)


@torch.no_grad()
def head_on_first_frames(predict, policy, ep: Episodes, labels: np.ndarray, device: str) -> tuple[np.ndarray, np.ndarray]:
    """(the first frames of the episodes that have a label (E,), what `predict` (an auxiliary head) reads there (E, D)),
    the policy in eval mode for it."""
    t0 = ep.starts[~np.isnan(labels[ep.starts, 0])]
    if not len(t0):
        return t0, np.zeros((0, labels.shape[1]))
    policy.eval()
    pred = predict({IMAGE_KEY: images_tensor(ep.images[t0], device)}).cpu().numpy()
    policy.train()
    return t0, pred


@torch.no_grad()
def grasp_point_errors(policy, ep: Episodes, grasp: np.ndarray, device: str) -> dict:
    """The auxiliary head on each held-out episode's first frame against its demo's grasp: median distance (cm)
    and yaw error (degrees, mod 180)."""
    t0, pred = head_on_first_frames(policy.predict_grasp, policy, ep, grasp, device)  # (E,), (E, 3)
    if not len(t0):
        return {}

    def errors(guess: np.ndarray) -> tuple[float, float]:  # median cm, median degrees (mod 180)
        return (round(float(np.median(100 * np.linalg.norm(guess[:, :2] - grasp[t0, :2], axis=-1))), 2),
                round(float(np.degrees(np.median(grip_yaw_gap(guess[:, 2], grasp[t0, 2])))), 1))

    # Reference: one guess for every episode, the mean point and the circular mean of the doubled yaw.
    labelled = grasp[~np.isnan(grasp[:, 0])]
    mean_yaw = 0.5 * np.arctan2(np.sin(2 * labelled[:, 2]).mean(), np.cos(2 * labelled[:, 2]).mean())
    constant = np.broadcast_to(np.r_[labelled[:, :2].mean(0), mean_yaw], pred.shape)
    (cm, deg), (cm0, deg0) = errors(pred), errors(constant)
    return {"grasp_point_cm": cm, "grasp_yaw_deg": deg, "grasp_point_cm_constant": cm0, "grasp_yaw_deg_constant": deg0}


@torch.no_grad()
def point_spread(policy, ep: Episodes, device: str) -> dict:
    """How sharp the feature points are on the held-out episodes' first frames: the median over frames and channels of
    each soft-argmax's effective number of positions (exp of its entropy; 1 = one pixel, H*W = uniform), and the
    learned temperature where there is one."""
    policy.eval()
    encoder = policy.encoder
    attention = encoder.points.attention(encoder.convs(images_tensor(ep.images[ep.starts], device)))  # (E, C, H*W)
    policy.train()
    entropy = -(attention * attention.clamp_min(1e-12).log()).sum(-1)  # (E, C)
    out = {"point_spread_positions": round(float(entropy.exp().median()), 1), "point_spread_of": int(attention.shape[-1])}
    if encoder.points.log_temperature is not None:
        out["point_temperature_value"] = round(float(encoder.points.log_temperature.exp()), 4)
    return out


@torch.no_grad()
def validation_nll(policy, ep: Episodes, horizon: int, goal: bool, device: str, batch: int = 128,
                   every_start: bool = False, inputs: dict[str, np.ndarray] | None = None) -> float:
    """Mean NLL per action step over every window of the held-out episodes (nats, data units; an episode shorter than
    the window gives one, padded; with `every_start`, the windows training drew from), given the model's per-frame
    `inputs` beyond image and state (window_batch's rows; no auxiliary labels: the NLL alone)."""
    policy.eval()
    counts = window_counts(ep, horizon, every_start)
    starts = np.concatenate([np.arange(s, s + n) for s, n in zip(ep.starts, counts)])
    ends = np.repeat(ep.ends, counts)
    total, count = 0.0, 0
    for k in range(0, len(starts), batch):
        windows = window_batch(ep, starts[k:k + batch], ends[k:k + batch] - 1, horizon, goal, device, inputs)
        loss, _ = policy(windows)
        real = int((~windows[PAD_KEY]).sum())
        total += loss.item() * real
        count += real
    policy.train()
    return total / count


# ---- the loop --------------------------------------------------------------------------------------

def train(cfg: TrainConfig, progress: Callable[[int, int, float], None] | None = None) -> dict:
    """Train and return train_info (also written to out/train_info.json)."""
    device = resolve_device(cfg.device)
    for root in cfg.datasets:
        open_dataset(root)  # fail early and clearly on a wrong path
    check_output(cfg.out, cfg.resume)
    torch.manual_seed(cfg.seed)
    rng = stream(cfg.seed, "train")
    episodes = load_episodes(cfg.datasets, 1)  # every episode gives windows: one shorter than the window is padded
    train_set, val = split_episodes(episodes, cfg.val_fraction, cfg.seed)
    h, w = episodes.images.shape[1:3]
    config_cls, policy_cls = (ImitationConfig, ImitationPolicy) if cfg.kind == "imitation" else (ProposalConfig, ProposalPolicy)
    pconf = config_cls(device=device, image_shape=(3, h, w), state_dim=episodes.state.shape[1], action_dim=episodes.action.shape[1],
                       horizon=cfg.window, num_components=cfg.components, grasp_weight=cfg.grasp_weight, pose_input=cfg.pose_input,
                       points_input=cfg.points_input, conv_kernel=cfg.conv_kernel, pixels_input=cfg.pixels_input,
                       table_offsets=cfg.table_offsets, push_to_hub=False)
    grasp = grasp_labels(episodes) if cfg.grasp_weight > 0 else None
    inputs = {PIXELS_KEY: pixel_inputs(episodes, cfg.pixels_input, (h, w))} if cfg.pixels_input != "none" else {}
    rows = {**inputs, **({GRASP_KEY: grasp} if grasp is not None else {})}  # per frame, by batch key
    policy = policy_cls(pconf).to(device)
    policy.set_normalization(episodes.stats)
    info = {"kind": cfg.kind, "command": cfg.command, "seed": cfg.seed, **run_record(device),
            "datasets": episodes.fingerprints, "world": episodes.world, "train_episodes": int(len(train_set.starts)), "val_episodes": int(len(val.starts)),
            "steps": cfg.steps, "batch_size": cfg.batch_size, "components": cfg.components, "window": cfg.window,
            "grasp_weight": cfg.grasp_weight, "pose_input": cfg.pose_input, "points_input": cfg.points_input,
            "conv_kernel": cfg.conv_kernel, "early_share": cfg.early_share, "pixels_input": cfg.pixels_input,
            "table_offsets": cfg.table_offsets, "average_from": cfg.averaged_from}

    def loss_fn(step: int):
        batch = sample_windows(train_set, rng, cfg.batch_size, cfg.window, pconf.goal_conditioned, device, cfg.early_share, rows)
        return policy(batch)  # the loss and its terms: the NLL apart from the auxiliary loss

    last = fit(policy, Path(cfg.out), cfg.steps, cfg.save_every, rng, info, loss_fn, cfg.resume, progress)
    if not is_main_process(device):  # the first process scores and writes the final model
        return info
    if cfg.averaged_from is not None:  # scored and saved below as the average, as it will be used
        info["averaged_steps"] = average_checkpoints(policy, Path(cfg.out), cfg.averaged_from)
    # The last step's NLL without the auxiliary losses; None from a checkpoint older than the kept terms.
    info["train_nll"] = round(last["nll"], 4) if "nll" in last else None
    info["val_nll"] = round(validation_nll(policy, val, cfg.window, pconf.goal_conditioned, device, every_start=cfg.every_start,
                                           inputs=inputs), 4)
    if grasp is not None:
        info.update(grasp_point_errors(policy, val, grasp, device))
    info.update(point_spread(policy, val, device))
    save_final(Path(cfg.out), policy, info)
    return info

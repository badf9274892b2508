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
from gvf_data.env import EnvConfig, env_slots
from gvf_data.layouts import grip_yaw_gap
from gvf_data.seeds import stream
from gvf_data.tasks import designated_track
from gvf.pipelines.training import (Episodes, average_checkpoints, check_output, fit, images_tensor, is_main_process,
                                    load_episodes, resolve_device, run_record, save_final, split_episodes)
from gvf.policies.proposal import (GRASP_KEY, PAD_KEY, PILE_KEY, PIXEL_INPUTS, PIXELS_KEY, ImitationConfig, ImitationPolicy,
                                   ProposalConfig, ProposalPolicy, pixel_coordinates)


@dataclass(frozen=True)
class TrainConfig:
    """One training run."""

    datasets: tuple[Path, ...]
    """Demonstration datasets (gvf collect --source demo)."""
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
    num_components: int = 10
    """Mixture components (1 = unimodal ablation)."""
    horizon: int = 24
    """Window length (actions): the paper's 10; 24 covers most of a demo and its grasp (docs/experiments/proposal.md)."""
    val_fraction: float = 0.1
    """Episodes held out for the validation NLL (at least one)."""
    save_every: int = 500
    """Checkpoint period (steps)."""
    resume: bool = False
    """Continue from the last checkpoint in `out`."""
    init_from: Path | None = None
    """A local VGG-16 state dict: its first conv layer initialises the encoder's first layer."""
    grasp_weight: float = 1.0
    """Weight of the auxiliary grasp-point loss (policies/proposal.py): the first frame's feature points predict where
    the demo's fingertips first close (the planner's --near-grasp reads this head); 0 = the paper's model."""
    pile_weight: float = 0.0
    """Weight of the auxiliary pile-position loss (policies/proposal.py): the first frame's feature points predict where the
    pieces the demo moves lie (a training label from the privileged object poses, never an input); 0 = the paper's model."""
    conv_kernel: int = 5
    """Kernel size of the image encoder's three convs (the paper's 3)."""
    pose_input: bool = True
    """Feed every later LSTM step the commanded pose, s_1 plus the actions so far (policies/proposal.py); False = the
    paper's model."""
    points_input: bool = True
    """Feed every later LSTM step the first frame's feature points (policies/proposal.py); False = the paper's model."""
    point_temperature: bool = False
    """Learn the spatial soft-argmax's temperature (policies/proposal.py); False = a fixed 1."""
    plan_modes: int = 1
    """Sequence-level modes drawn once per sequence, trained by the exact marginal likelihood (policies/proposal.py);
    1 = the paper's model."""
    pixels_input: str = "task"
    """The task's pixels the model reads beside the image (policies/proposal.py): none (the paper's model), designated
    (where the pieces to move are) or task (and their goals)."""
    table_offsets: bool = True
    """Feed every later LSTM step the task's pixels on the table relative to the commanded pose (policies/proposal.py); needs
    --pixels-input and --pose-input; False = none."""
    every_start: bool = True
    """Windows start at every frame of a demo (those near its end padded), not only where `horizon` actions follow: so the
    model learns to go on from any frame, as the planner's replans and on-policy collection condition it; with a window
    as long as a demo, the default starts only in its first few frames."""
    early_share: float = 0.5
    """With `every_start`, the share of windows still drawn where a whole window follows (the default's starts, a demo's
    first frames, which the open-loop samples from a first frame need); 0 = all from any frame."""
    average_from: int | None = None
    """The final model is the mean of the weights checkpointed from this step on (every `save_every` steps and the last;
    training.average_checkpoints), not the last step's. None = from two thirds of the steps on (the recipe's 4000 of
    6000), where that leaves two checkpoints, else the last step's; 0 = the last step's (the paper). A finished run can
    be averaged after the fact: `--resume` with no step left to run and this set (the checkpoints stay as they are)."""
    shift: int = 0
    """Random-shift augmentation (DrQ): each training image padded by this many pixels (edge copied) and cropped
    back at a random offset; 0 = none. The actions are not shifted: they move the hand relative to what it sees."""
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
        if self.horizon < 1:
            raise ValueError(f"--window must be a positive number of actions, got {self.horizon}")
        if not 0 <= self.shift <= 16:
            raise ValueError(f"--shift must be 0 (none) to 16 pixels, got {self.shift}")
        if not self.grasp_weight >= 0:
            raise ValueError(f"--grasp-weight must be >= 0 (0 = none), got {self.grasp_weight}")
        if not self.pile_weight >= 0:
            raise ValueError(f"--pile-weight must be >= 0 (0 = none), got {self.pile_weight}")
        if self.conv_kernel < 1 or self.conv_kernel % 2 == 0:
            raise ValueError(f"--conv-kernel must be an odd number of pixels (3 in the paper), got {self.conv_kernel}")
        if not 1 <= self.plan_modes <= 64:
            raise ValueError(f"--plan-modes must be 1 (none) to 64 sequence-level modes, got {self.plan_modes}")
        if self.pixels_input not in PIXEL_INPUTS:
            raise ValueError(f"--pixels-input must be one of {', '.join(PIXEL_INPUTS)}, got {self.pixels_input!r}")
        if self.table_offsets and (self.pixels_input == "none" or not self.pose_input):
            raise ValueError("--table-offsets places the task's pixels relative to the commanded pose: add --pixels-input "
                             "designated|task and --pose-input")
        if not 0 <= self.early_share < 1:
            raise ValueError(f"--early-share must be in [0, 1) (the share of windows drawn as without --every-start), got {self.early_share}")
        if self.early_share and not self.every_start:
            raise ValueError(f"--early-share {self.early_share} mixes --every-start's windows with the default's: add --every-start")
        if self.average_from and not 0 < self.average_from <= self.steps - self.save_every:
            raise ValueError(f"--average-from must leave at least two checkpoints to average: a step in [1, --steps - --save-every = "
                             f"{self.steps - self.save_every}], got {self.average_from}")
        if self.init_from is not None and self.conv_kernel != 3:
            raise ValueError(f"--init-from loads VGG-16's 3x3 filters: it needs --conv-kernel 3, got {self.conv_kernel}")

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
    "paper": {"horizon": 10, "grasp_weight": 0.0, "conv_kernel": 3, "pose_input": False, "points_input": False,
              "pixels_input": "none", "table_offsets": False, "every_start": False, "early_share": 0.0, "average_from": 0},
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


def pile_labels(ep: Episodes, moved: float = 0.02) -> np.ndarray:
    """(N, 2) per frame: x, y of the centroid of the pieces (household items, not tools) that the frame's episode moves
    more than `moved` (m, first frame to last), where they lie in that frame; NaN in episodes that move none.
    From the privileged object poses, as a training label only (the model never reads them)."""
    tools = (ep.world or {}).get("max_tools", EnvConfig().max_tools)
    slots = env_slots(ep.env_state)[:, tools:]  # (N, items, fields)
    present, xy = slots[..., 0] > 0.5, slots[..., 1:3]
    labels = np.full((len(ep.env_state), 2), np.nan, dtype=np.float32)
    for s, e in zip(ep.starts, ep.ends):
        pieces = present[s] & (np.linalg.norm(xy[e - 1] - xy[s], axis=-1) > moved)  # (items,)
        if pieces.any():
            labels[s:e] = xy[s:e, pieces].mean(1)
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


def random_shift(images: torch.Tensor, pad: int, rng: np.random.Generator) -> torch.Tensor:
    """DrQ's augmentation: (B, C, H, W) images padded by `pad` pixels (edges replicated), each cropped back to
    (H, W) at its own random offset in [0, 2 * pad]."""
    b, _, h, w = images.shape
    padded = torch.nn.functional.pad(images, (pad, pad, pad, pad), mode="replicate")  # (B, C, H + 2p, W + 2p)
    dx, dy = rng.integers(0, 2 * pad + 1, size=(2, b))
    return torch.stack([padded[i, :, dy[i]:dy[i] + h, dx[i]:dx[i] + w] for i in range(b)])


def window_counts(ep: Episodes, horizon: int, every_start: bool = False) -> np.ndarray:
    """(E,) how many windows each episode starts: one per frame that leaves `horizon` actions, and one (padded) for an
    episode shorter than the window; with `every_start`, one per frame (those near the end padded)."""
    if every_start:
        return ep.ends - ep.starts
    return np.maximum(1, ep.ends - ep.starts - horizon + 1)


def sample_windows(ep: Episodes, rng: np.random.Generator, batch: int, horizon: int, goal: bool, device: str,
                   every_start: bool = False, rows: dict[str, np.ndarray] | None = None, early_share: float = 0.0) -> dict:
    """A batch of random windows; the goal image is the last frame of the window's episode. An episode shorter than
    the window gives the window from its first frame, padded (window_batch, which also takes `rows`): every demo is
    learnt whole. With `every_start` a window may start at any frame (window_counts), but for a share `early_share`
    drawn as without it."""
    e = rng.integers(len(ep.starts), size=batch)
    counts = window_counts(ep, horizon, every_start)[e]
    if every_start and early_share:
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
def pile_point_errors(policy, ep: Episodes, pile: np.ndarray, device: str) -> dict:
    """The auxiliary pile head on each held-out episode's first frame against where its demo's moved pieces lay: median
    distance (cm), and that of one constant guess for every episode (the mean label)."""
    t0, pred = head_on_first_frames(policy.predict_pile, policy, ep, pile, device)  # (E,), (E, 2)
    if not len(t0):
        return {}
    constant = np.nanmean(pile, axis=0)
    return {"pile_point_cm": round(float(np.median(100 * np.linalg.norm(pred - pile[t0], axis=-1))), 2),
            "pile_point_cm_constant": round(float(np.median(100 * np.linalg.norm(constant - pile[t0], axis=-1))), 2)}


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


# ---- checkpoints -----------------------------------------------------------------------------------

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
                       horizon=cfg.horizon, num_components=cfg.num_components, grasp_weight=cfg.grasp_weight, pile_weight=cfg.pile_weight,
                       pose_input=cfg.pose_input,
                       points_input=cfg.points_input, conv_kernel=cfg.conv_kernel, point_temperature=cfg.point_temperature,
                       plan_modes=cfg.plan_modes, pixels_input=cfg.pixels_input, table_offsets=cfg.table_offsets, push_to_hub=False)
    grasp = grasp_labels(episodes) if cfg.grasp_weight > 0 else None
    pile = pile_labels(episodes) if cfg.pile_weight > 0 else None
    inputs = {PIXELS_KEY: pixel_inputs(episodes, cfg.pixels_input, (h, w))} if cfg.pixels_input != "none" else {}
    rows = {**inputs, **{k: v for k, v in ((GRASP_KEY, grasp), (PILE_KEY, pile)) if v is not None}}  # per frame, by batch key
    policy = policy_cls(pconf).to(device)
    policy.set_normalization(episodes.stats)
    if cfg.init_from is not None:
        _init_first_conv(policy, cfg.init_from)
    info = {"kind": cfg.kind, "command": cfg.command, "seed": cfg.seed, **run_record(device),
            "datasets": episodes.fingerprints, "world": episodes.world, "train_episodes": int(len(train_set.starts)), "val_episodes": int(len(val.starts)),
            "steps": cfg.steps, "batch_size": cfg.batch_size, "num_components": cfg.num_components, "horizon": cfg.horizon,
            "shift": cfg.shift, "grasp_weight": cfg.grasp_weight, "pile_weight": cfg.pile_weight, "pose_input": cfg.pose_input,
            "points_input": cfg.points_input, "conv_kernel": cfg.conv_kernel, "point_temperature": cfg.point_temperature,
            "plan_modes": cfg.plan_modes, "every_start": cfg.every_start, "early_share": cfg.early_share,
            "pixels_input": cfg.pixels_input, "table_offsets": cfg.table_offsets, "average_from": cfg.averaged_from}

    def loss_fn(step: int):
        batch = sample_windows(train_set, rng, cfg.batch_size, cfg.horizon, pconf.goal_conditioned, device, cfg.every_start, rows,
                               cfg.early_share)
        if cfg.shift:
            for key in (IMAGE_KEY, GOAL_KEY):
                if key in batch:
                    batch[key] = random_shift(batch[key], cfg.shift, rng)
        return policy(batch)  # the loss and its terms: the NLL apart from the auxiliary losses

    last = fit(policy, Path(cfg.out), cfg.steps, cfg.save_every, rng, info, loss_fn, cfg.resume, progress)
    if not is_main_process(device):  # the first process scores and writes the final model
        return info
    if cfg.averaged_from is not None:  # scored and saved below as the average, as it will be used
        info["averaged_steps"] = average_checkpoints(policy, Path(cfg.out), cfg.averaged_from)
    # The last step's NLL without the auxiliary losses; None from a checkpoint older than the kept terms.
    info["train_nll"] = round(last["nll"], 4) if "nll" in last else None
    info["val_nll"] = round(validation_nll(policy, val, cfg.horizon, pconf.goal_conditioned, device, every_start=cfg.every_start,
                                           inputs=inputs), 4)
    if grasp is not None:
        info.update(grasp_point_errors(policy, val, grasp, device))
    if pile is not None:
        info.update(pile_point_errors(policy, val, pile, device))
    info.update(point_spread(policy, val, device))
    save_final(Path(cfg.out), policy, info)
    return info

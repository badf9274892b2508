"""The action-conditioned video prediction model (paper, 'Predictive model training'; SAVP/SNA style).

A deterministic recurrent transformation model. At each step it reads the previous image (a true frame
for the context, its own prediction afterwards), the action(s) since that frame and the robot state, and
outputs the parameters of its transformations (policies/transforms.py: dense or coarse-to-fine flows,
CDNA kernels, the robot-aware hand motion) plus compositing masks (softmax over candidates) that blend
the transformed previous frames, the unwarped previous frame and the FIRST frame (what the paper adds so
that occluded parts can be recovered from the first frame):

    e_1 = conv_s2(I_t);  h_1 = ConvLSTM_1(e_1 + A_1(a_t, s_t))              H/2 x W/2, ngf
    e_2 = conv_s2(h_1);  h_2 = ConvLSTM_2(e_2 + A_2(..))                    H/4 x W/4, 2 ngf
    e_3 = conv_s2(h_2);  h_3 = ConvLSTM_3(e_3 + A_3(..))                    H/8 x W/8, 4 ngf
    d_2 = conv(up(h_3) ++ h_2) + A_4;  d_1 = conv(up(d_2) ++ h_1) + A_5;  d_0 = conv(up(d_1) ++ I_t)
    params_j = transform_j(d_0, d_2, [pool(h_3), a_t, s_t], s_t, a_t);  masks = softmax(conv(d_0))
    I_{t+1} = sum_k mask_k * [transform_1(I_t), ..., I_t, I_1]_k
    s_{t+1} = s_t + [commanded fingertip motion, 0] + MLP(pool(h_3), a_t, s_t)     (kinematic_state)

The actions and state enter every level (A_i: a learned per-channel bias, which is what tiling them as
channels into a conv amounts to away from the border). Designated-pixel propagation (equation 8) moves the
maps with the very same operators: each transformation is applied once to the image and the maps stacked
along the channels, and the same masks blend them (the maps renormalised to sum 1).

The robot's own next state is known from the actions up to contact and the servo's lag (the commanded
displacement, clipped and kept in the workspace as the env does, puts the fingertips within a fraction of a pixel
of the truth), so the state head learns only the residual. Learning the whole change instead left the predicted fingertips 5-20 px
off for hundreds of steps; the hand transformation, which reads them, then moved the fingers from the wrong
place, copying the previous frame was the better answer there, and 1 run in 3 fell into the copy for good.

Action repeat: with `action_repeat = k` one model step spans k control steps and takes the k actions
concatenated; the planner then predicts 7 frames for a 21-step horizon. It is the lean preset's main
saving on a CPU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.optim.optimizers import AdamConfig
from lerobot.policies.pretrained import PreTrainedPolicy

from gvf_data.constants import ACTION_KEY, IMAGE_KEY, STATE_KEY
from gvf_data.env import EnvConfig
from gvf.policies.normalize import Standardizer
from gvf.policies.transforms import CDNA, StepFeatures, build_transform, check_kernel_size, check_names, CommandedMotion
from gvf.policies.warp import composite, expected_pixels


DEFAULT_TRANSFORMS = ("hand",)  # with the contact prior: measured best here (docs/experiments/predictions_that_move.md)

PRESETS = {
    # close to the reference (SAVP 'appflow' at 48x64): 5x5 conv-LSTMs, ngf 32, one frame per action
    "paper": dict(ngf=32, kernel=5, num_flows=4, action_repeat=1, context_frames=2, sequence_length=15),
    # CPU planning: 3x3 kernels, ngf 8, one predicted frame per 3 actions
    "lean": dict(ngf=8, kernel=3, num_flows=2, action_repeat=3, context_frames=2, sequence_length=9),
    # tests: everything shrunk so a training run takes seconds
    "tiny": dict(ngf=4, kernel=3, num_flows=2, action_repeat=3, context_frames=2, sequence_length=5, kernel_size=9),
}
COPY_CANDIDATES = 2  # the unwarped previous frame and the first frame, after the transformations' candidates
CHANGE = 0.08  # a pixel 'changes' when its colour (mean over the channels, in [0, 1]) moves by more than this in a model step


@PreTrainedConfig.register_subclass("gvf_predictor")
@dataclass
class PredictorConfig(PreTrainedConfig):
    """Video prediction model (registered as `gvf_predictor`).

    Fields:
        image_shape: (channels, height, width); height and width must be divisible by 8.
        state_dim: size of observation.state (the robot state, also predicted).
        action_dim: size of one control action.
        action_repeat: control steps per model step; the model takes their actions concatenated.
        context_frames: true frames fed before the model runs on its own predictions (2 as SAVP).
        sequence_length: frames per training sequence, context included (model steps, not control steps).
        ngf: channels of the first conv-LSTM (the others have 2 ngf and 4 ngf).
        kernel: kernel size of the conv-LSTMs (5 in the reference, 3 for the lean preset).
        transforms: the transformations that make candidates (policies/transforms.TRANSFORMS, any combination).
        num_flows: flow fields of each flow / flow_coarse transformation.
        num_kernels: kernels of the cdna transformation.
        kernel_size: side of a cdna kernel (odd; K//2 is the largest shift it expresses, in pixels).
        camera: the rendering camera {pos, rot (row-major 3x3), fovy} (the hand transformation projects with it);
            None: the scene's fixed camera at image_shape, filled in when the model is built.
        max_delta: the env's per-step action limits (dx, dy, dz, dyaw): the hand transformation clips as the env does.
        workspace: the env's box for the fingertips ((x0, x1), (y0, y1), (z0, z1)), kept as the env keeps its target
            (EnvConfig.workspace); None: unbounded.
        lr: Adam learning rate (1e-3 as SAVP).
        tv_weight: weight of the flows' total-variation smoothness term (1e-3 as the reference).
        state_weight: weight of the predicted-state loss (squared error in normalised units).
        loss: image reconstruction loss, l1 (reference) or l2.
        schedule_k: k of the inverse-sigmoid scheduled-sampling schedule p_true(step) = k / (k + exp(step / k));
            None: the trainer scales it to the run, so p_true falls to 1/2 halfway (schedule_k_for).
        warmup_steps: training steps in which the copy candidates (previous and first frame) are withheld, so the
            masks learn to use the transformations before copying becomes an easy way out (0: none).
        push: contact (needs the hand transformation): the table-plane candidate is preferred only where the held
            footprint swept during the step (HandMotion.pushed), scaled by a learned gate of the actions and state (a
            tool lifted over the pieces pushes nothing); elsewhere it starts 4 logits down, like the held prior.
            None: on whenever the transformations include hand.
        kinematic_state: the predicted state moves by the commanded fingertip motion (x, y, z, yaw; clipped and kept in
            the workspace as the env does) plus a learned residual (zero at the start); False: the state head learns the whole change.
        change_weight: extra weight of the image loss on the pixels whose colour changes (by more than CHANGE in a
            mean over the channels) between consecutive true frames, the ~5 % that carry the motion (0: every pixel alike).
    """

    image_shape: tuple[int, int, int] = (3, 48, 64)
    state_dim: int = 5
    action_dim: int = 4
    action_repeat: int = 3
    context_frames: int = 2
    sequence_length: int = 9
    ngf: int = 8
    kernel: int = 3
    transforms: tuple[str, ...] = DEFAULT_TRANSFORMS
    num_flows: int = 2
    num_kernels: int = 2
    kernel_size: int = 27
    camera: dict | None = None
    max_delta: tuple[float, float, float, float] = field(default_factory=lambda: EnvConfig().max_delta)
    workspace: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = field(
        default_factory=lambda: EnvConfig().workspace)
    lr: float = 1e-3
    tv_weight: float = 1e-3
    state_weight: float = 1e-2
    loss: str = "l1"
    change_weight: float = 0.0
    schedule_k: float | None = None
    warmup_steps: int = 0
    push: bool | None = None
    kinematic_state: bool = True
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=lambda: {
        "VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.MEAN_STD, "ACTION": NormalizationMode.MEAN_STD})

    def __post_init__(self):
        super().__post_init__()
        c, h, w = self.image_shape
        if c != 3 or h % 8 or w % 8:
            raise ValueError(f"image_shape must be (3, H, W) with H and W divisible by 8 (three stride-2 stages), got {self.image_shape}")
        if self.action_repeat < 1 or self.context_frames < 1 or self.num_flows < 1 or self.num_kernels < 1 or self.ngf < 1:
            raise ValueError("action_repeat, context_frames, num_flows, num_kernels and ngf must be >= 1")
        self.transforms = tuple(self.transforms)
        check_names(self.transforms)
        if "cdna" in self.transforms:
            check_kernel_size(self.kernel_size, (h, w))
        if self.push is None:
            self.push = "hand" in self.transforms
        if self.push and "hand" not in self.transforms:
            raise ValueError(f"push needs the hand transformation (it reads the held footprint), got transforms {self.transforms}")
        if self.kinematic_state and self.state_dim < 4:
            raise ValueError(f"kinematic_state needs a state that starts with x, y, z, yaw (state_dim >= 4), got state_dim {self.state_dim}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.sequence_length <= self.context_frames:
            raise ValueError(f"sequence_length ({self.sequence_length}) must exceed context_frames ({self.context_frames})")
        if self.kernel % 2 == 0 or self.kernel < 1:
            raise ValueError(f"kernel must be odd (same padding), got {self.kernel}")
        if self.loss not in ("l1", "l2"):
            raise ValueError(f"loss must be l1 or l2, got {self.loss!r}")
        if self.change_weight < 0:
            raise ValueError(f"change_weight must be >= 0 (0: every pixel alike), got {self.change_weight}")
        if self.schedule_k is not None and self.schedule_k <= 0:
            raise ValueError(f"schedule_k must be positive, got {self.schedule_k}")
        if not self.input_features:
            self.input_features = {IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, tuple(self.image_shape)),
                                   STATE_KEY: PolicyFeature(FeatureType.STATE, (self.state_dim,))}
        if not self.output_features:
            self.output_features = {ACTION_KEY: PolicyFeature(FeatureType.ACTION, (self.action_dim,))}

    @classmethod
    def preset(cls, name: str, **overrides) -> "PredictorConfig":
        """A named size preset (paper, lean, tiny) with field overrides."""
        if name not in PRESETS:
            raise KeyError(f"unknown predictor preset {name!r}; valid presets: {', '.join(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})

    @property
    def model_action_dim(self) -> int:
        return self.action_dim * self.action_repeat

    @property
    def observation_delta_indices(self) -> list[int]:
        return [i * self.action_repeat for i in range(self.sequence_length)]

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range((self.sequence_length - 1) * self.action_repeat))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=self.lr, grad_clip_norm=10.0)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        pass


def ground_truth_probability(step: int | Tensor, k: float) -> float:
    """Scheduled sampling (inverse sigmoid): the chance a step is fed the true frame, k / (k + exp(step / k))."""
    return float(k / (k + torch.exp(torch.as_tensor(float(step) / k, dtype=torch.float64))))


def schedule_k_for(steps: int) -> float:
    """The k whose schedule feeds the true frame with probability 1/2 at half the run (k ln k = steps / 2).

    SAVP's fixed k = 900 reaches 1/2 only at step 6,100: a run of a few thousand steps would never train on
    its own predictions, though it is used free-running for 7 steps."""
    lo, hi = 1.0 + 1e-9, max(3.0, steps)
    for _ in range(100):  # bisection: k ln k is increasing for k > 1
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mid * math.log(mid) < steps / 2 else (lo, mid)
    return round(0.5 * (lo + hi), 3)


class ConvLSTM(nn.Module):
    """A convolutional LSTM cell; the gates are one conv over [input, hidden]."""

    def __init__(self, in_channels: int, hidden: int, kernel: int):
        super().__init__()
        self.hidden = hidden
        self.gates = nn.Conv2d(in_channels + hidden, 4 * hidden, kernel, padding=kernel // 2)

    def forward(self, x: Tensor, hc: tuple[Tensor, Tensor] | None) -> tuple[Tensor, Tensor]:
        if hc is None:
            zeros = x.new_zeros(x.shape[0], self.hidden, *x.shape[2:])
            hc = (zeros, zeros)
        h, c = hc
        i, f, o, g = self.gates(torch.cat([x, h], dim=1)).chunk(4, dim=1)
        # forget-gate bias of 1 (standard LSTM practice): cells start by remembering
        c = torch.sigmoid(f + 1.0) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        return h, c


@dataclass
class StepOutput:
    """One predicted step for a batch of B."""

    image: Tensor
    """(B, 3, H, W) in [0, 1]."""
    state: Tensor
    """(B, S) normalised."""
    maps: Tensor | None
    """(B, D, H, W) the designated-pixel maps moved with the image (each sums to 1), when maps were given."""
    motion: Tensor | None
    """(B, N, 2, H, W) displacement (px, source - target) of each transformation's candidate (None without details)."""
    masks: Tensor
    """(B, N + 2, H, W): weights of the N transformed frames, the previous frame, the first frame."""
    params: list[Tensor]
    """Each transformation's raw parameters (flows, kernels), in config.transforms order."""
    candidates: Tensor | None = None
    """(B, N + 2, 3, H, W) the images the masks blend (None without details)."""


@dataclass
class Rollout:
    """A predicted sequence: everything after the first frame, T - 1 steps for T input frames."""

    images: Tensor
    """(B, T-1, 3, H, W) predicted frames 2..T."""
    states: Tensor
    """(B, T-1, S) predicted robot states (data units)."""
    motion: Tensor | None
    """(B, T-1, N, 2, H, W) each candidate's displacement in pixels (None with details=False)."""
    masks: Tensor | None
    """(B, T-1, N + 2, H, W) (None with details=False)."""
    pixel_maps: Tensor | None
    """(B, T-C, D, H, W) designated-pixel distributions of the predicted frames C+1..T (C context frames), when maps were given."""
    kernels: Tensor | None = None
    """(B, T-1, n, K, K) the cdna kernels, when the model has them."""
    regularizer: Tensor | None = None
    """() the transformations' smoothness penalty, averaged over the steps."""
    candidates: Tensor | None = None
    """(B, T-1, N + 2, 3, H, W) the images each step's masks blend (None with details=False)."""


class VideoPredictor(PreTrainedPolicy):
    """The predictor as a LeRobot policy: `forward` = training loss, `rollout` = predictions."""

    config_class = PredictorConfig
    name = "gvf_predictor"

    def __init__(self, config: PredictorConfig, **kwargs):
        super().__init__(config)
        cfg = config
        if "hand" in cfg.transforms and cfg.camera is None:  # the world the data were rendered in, saved with the model
            from gvf_data.camera import Camera

            cam = Camera.for_scene(*cfg.image_shape[1:])
            cfg.camera = {"pos": cam.pos.tolist(), "rot": cam.rot.flatten().tolist(), "fovy": cam.fovy}
        g, k = cfg.ngf, cfg.kernel
        h, w = cfg.image_shape[1:]
        cond = cfg.model_action_dim + cfg.state_dim
        self.norm = Standardizer(cfg.state_dim, cfg.action_dim)
        self.enc = nn.ModuleList([nn.Conv2d(3, g, 3, stride=2, padding=1), nn.Conv2d(g, 2 * g, 3, stride=2, padding=1),
                                  nn.Conv2d(2 * g, 4 * g, 3, stride=2, padding=1)])
        self.lstm = nn.ModuleList([ConvLSTM(g, g, k), ConvLSTM(2 * g, 2 * g, k), ConvLSTM(4 * g, 4 * g, k)])
        # A constant (tiled) input through a conv is, away from the zero-padded border, a learned linear
        # function of it added to every pixel: conditioning as a per-channel bias costs no convolution.
        # Encoder levels, then the two decoder levels.
        self.cond = nn.ModuleList([nn.Linear(cond, c) for c in (g, 2 * g, 4 * g, 2 * g, g)])
        summary = 2 * 4 * g + cond  # the bottleneck mean- and max-pooled, with the actions and state
        counts = {"flow": cfg.num_flows, "flow_coarse": cfg.num_flows, "cdna": cfg.num_kernels, "hand": 2}
        self.transforms = nn.ModuleList([build_transform(
            name, channels=g, count=counts[name], summary=summary, kernel_size=cfg.kernel_size, image_hw=(h, w),
            camera=cfg.camera, max_delta=cfg.max_delta, workspace=cfg.workspace) for name in cfg.transforms])
        # robot-aware input: where the hand is and goes, as two image channels of the last decoder level (the masks read them)
        self.hand = next((t for t in self.transforms if hasattr(t, "proximity")), None)
        starts = [sum(t.count for t in self.transforms[:i]) for i in range(len(self.transforms))]
        self.hand_index = next((i0 for i0, t in zip(starts, self.transforms) if t is self.hand), None)  # its held-plane candidate
        self.hand_position = next((j for j, t in enumerate(self.transforms) if t is self.hand), None)  # its params in step()
        extra = 2 if self.hand is not None else 0
        self.dec = nn.ModuleList([nn.Conv2d(4 * g + 2 * g, 2 * g, 3, padding=1), nn.Conv2d(2 * g + g, g, 3, padding=1),
                                  nn.Conv2d(g + 3 + extra, g, 3, padding=1)])
        self.num_candidates = sum(t.count for t in self.transforms)
        self.mask_head = nn.Conv2d(g, self.num_candidates + COPY_CANDIDATES, 3, padding=1)
        # contact: how much the swept region counts, per sequence and step (a tool held low pushes, one lifted does not);
        # it starts at 0.88 so that pushes are tried from the first step
        self.push_gate = nn.Linear(cond, 1) if cfg.push else None
        if self.push_gate is not None:
            nn.init.zeros_(self.push_gate.weight)
            nn.init.constant_(self.push_gate.bias, 2.0)
        self.state_head = nn.Sequential(nn.Linear(4 * g + cond, 64), nn.ReLU(), nn.Linear(64, cfg.state_dim))
        self.commanded = CommandedMotion(cfg.max_delta, cfg.workspace)  # once per step, for the state and the hand
        if cfg.kinematic_state:  # the residual starts at 0: the state starts where the commanded motion takes it
            nn.init.zeros_(self.state_head[2].weight)
            nn.init.zeros_(self.state_head[2].bias)

    # ---- LeRobot's policy interface ----------------------------------------------------------------

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self) -> None:
        pass

    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        raise NotImplementedError("a video predictor does not act; plan with it (gvf plan)")

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        raise NotImplementedError("a video predictor does not act; plan with it (gvf plan)")

    def set_normalization(self, stats: dict) -> None:
        self.norm.set(stats)

    # ---- the model ---------------------------------------------------------------------------------

    def step(self, image: Tensor, first: Tensor, action: Tensor, state: Tensor, hidden: list | None,
             maps: Tensor | None = None, first_maps: Tensor | None = None, withhold_copies: bool = False, details: bool = True):
        """One step. image, first (B, 3, H, W); action (B, k*A), state (B, S) normalised; maps, first_maps
        (B, D, H, W) designated-pixel maps now and in the first frame (optional) -> (StepOutput, hidden).
        `withhold_copies`: no weight on the previous / first frame (the warm-up of the training recipe)."""
        hidden = hidden or [None, None, None]
        cond = torch.cat([action, state], dim=-1)  # (B, kA + S)
        x, skips, new_hidden = image, [], []
        for enc, lstm, lin, hc in zip(self.enc, self.lstm, self.cond, hidden):
            x = F.relu(enc(x)) + lin(cond)[:, :, None, None]  # (B, C, H/2^i, W/2^i)
            hc = lstm(x, hc)
            new_hidden.append(hc)
            x = hc[0]
            skips.append(x)
        d, levels = x, []  # (B, 4g, H/8, W/8)
        raw_state = self.norm.unstate(state)
        step_actions = self.norm.unaction(action.reshape(action.shape[0], self.config.action_repeat, -1))  # (B, k, A) data units
        commanded = self.commanded(raw_state[:, :3], step_actions)  # (B, 3) displacement, (B,) yaw change, data units
        prox = self.hand.proximity(raw_state[:, :3], commanded[0]) if self.hand is not None else None  # (B, 2, H, W)
        top = image if prox is None else torch.cat([image, prox], dim=1)
        for i, (dec, skip) in enumerate(zip(self.dec, [skips[1], skips[0], top])):
            d = F.relu(dec(torch.cat([F.interpolate(d, size=skip.shape[-2:], mode="nearest"), skip], dim=1)))
            if i < 2:
                d = d + self.cond[3 + i](cond)[:, :, None, None]
            levels.append(d)
        feats = StepFeatures(decoded=d, coarse=levels[0], summary=torch.cat([x.mean(dim=(-2, -1)), x.amax(dim=(-2, -1)), cond], dim=1),
                             state=raw_state, actions=step_actions, commanded=commanded)
        # -- transform the image and the maps together: one set of operators for both
        stacked = image if maps is None else torch.cat([image, maps], dim=1)  # (B, 3 + D, H, W)
        first_stacked = first if maps is None else torch.cat([first, first_maps if first_maps is not None else maps], dim=1)
        params = [t(feats) for t in self.transforms]
        moved = [t.apply(p, stacked) for t, p in zip(self.transforms, params)]  # each (B, n_j, 3 + D, H, W)
        candidates = moved + [stacked[:, None], first_stacked[:, None]]  # groups of (B, n, 3 + D, H, W): N + 2 in all
        logits = self.mask_head(d)  # (B, N + 2, H, W)
        if prox is not None:  # the robot-aware prior: the held-plane candidate where the hand is
            i = self.hand_index
            logits = torch.cat([logits[:, :i], logits[:, i:i + 1] + self.hand.mask_prior(prox)[:, None], logits[:, i + 1:]], dim=1)
            if self.push_gate is not None:  # contact: the table candidate (i + 1) where the held footprint swept
                others = torch.cat([logits[:, :i + 1], logits[:, i + 2:]], dim=1)
                held = torch.softmax(others, dim=1)[:, i].detach()  # (B, H, W) the hand's weight without the table candidate
                swept = self.hand.pushed(held, params[self.hand_position])  # (B, H, W)
                gate = torch.sigmoid(self.push_gate(cond))[:, :, None]  # (B, 1, 1)
                prior = self.hand.PUSH_DEPTH * (gate * swept - 1.0)
                logits = torch.cat([logits[:, :i + 1], logits[:, i + 1:i + 2] + prior[:, None], logits[:, i + 2:]], dim=1)
        if withhold_copies:
            logits = torch.cat([logits[:, :-COPY_CANDIDATES], torch.full_like(logits[:, -COPY_CANDIDATES:], -1e4)], dim=1)
        blend, masks = composite(candidates, logits)  # (B, 3 + D, H, W); masks sum to 1 over the candidates
        next_maps = None
        if maps is not None:
            next_maps = blend[:, 3:]
            # renormalised (mass leaves the image); a sliver of uniform mass keeps a map whose every candidate read from
            # outside the image a distribution, and its gradient finite (1 / mass overflowed to NaN with the copies withheld)
            eps = 1e-6
            next_maps = (next_maps + eps / next_maps[0, 0].numel()) / (next_maps.sum(dim=(-2, -1), keepdim=True) + eps)
        motion = torch.cat([t.motion(p) for t, p in zip(self.transforms, params)], dim=1) if details else None  # (B, N, 2, H, W)
        change = self.state_head(torch.cat([x.mean(dim=(-2, -1)), cond], dim=-1))  # (B, S) normalised
        if self.config.kinematic_state:
            d, yaw = commanded
            kinematic = torch.cat([d, yaw[:, None], d.new_zeros(len(d), self.config.state_dim - 4)], dim=1)  # the opening: learned
            change = change + kinematic / self.norm.state_std
        next_state = state + change
        shown = torch.cat([g[:, :, :3] for g in candidates], dim=1) if details else None  # (B, N + 2, 3, H, W)
        return StepOutput(blend[:, :3], next_state, next_maps, motion, masks, params, shown), new_hidden

    @property
    def candidate_names(self) -> list[str]:
        """Names of the N + 2 candidates, in the masks' order: each transformation's (hand_0, ...), previous, first."""
        return [f"{name}_{j}" for name, t in zip(self.config.transforms, self.transforms) for j in range(t.count)] + ["previous", "first"]

    def group_actions(self, actions: Tensor) -> Tensor:
        """(B, T*k, A) control actions (data units) -> (B, T, k*A) normalised model actions."""
        b, tk, a = actions.shape
        k = self.config.action_repeat
        if tk % k:
            raise ValueError(f"{tk} actions do not split into steps of action_repeat={k}")
        return self.norm.action(actions).reshape(b, tk // k, k * a)

    def rollout(self, images: Tensor, states: Tensor, actions: Tensor, pixel_maps: Tensor | None = None,
                true_mask: Tensor | None = None, first_maps: Tensor | None = None, withhold_copies: bool = False,
                details: bool = True) -> Rollout:
        """Predict T-1 frames from T input frames.

        images (B, T_in, 3, H, W) in [0, 1]: the true frames; frame t+1 is predicted from the true frame t
        while t < context_frames, afterwards from the prediction (or, where true_mask (B, T-1) is True,
        the true frame: scheduled sampling). T_in may be just the context: T = context + the number of
        model steps the actions cover. states (B, S): the state at frame 1 (data units); actions
        (B, (T-1)*k, A) data units. pixel_maps (B, D, H, W): designated-pixel maps at the last context
        frame, propagated from there on; first_maps (B, D, H, W): the same points in the first frame (what
        the first-frame candidate carries; default pixel_maps, right when nothing moved in the context).
        `details=False` leaves motion, masks, kernels and candidates out (None): planning and training need only the
        images, states and maps, and stacking the rest cost a quarter of a planning rollout.
        """
        cfg = self.config
        acts = self.group_actions(actions)  # (B, T-1, kA)
        steps, context = acts.shape[1], cfg.context_frames
        state = self.norm.state(states)
        first, image, hidden = images[:, 0], images[:, 0], None
        first_map = first_maps if first_maps is not None else pixel_maps
        maps, outs, out_maps = None, [], []
        for t in range(steps):
            if t > 0:
                if t < context:
                    image = images[:, t]  # context: always the true frame
                elif true_mask is not None:
                    image = torch.where(true_mask[:, t, None, None, None], images[:, t], image)
            if pixel_maps is not None and t == context - 1:  # the maps start at the last context frame
                maps = pixel_maps
            out, hidden = self.step(image, first, acts[:, t], state, hidden, maps, first_map, withhold_copies, details)
            # the next step reads the predicted state as a measurement (where the hand transformation moves the fingers
            # from); detached, only the state loss shapes it: the image and track losses, flowing back through the hand
            # transformation, pulled the fingertips 2-4 px off over 500 steps
            image, state, maps = out.image, out.state.detach(), out.maps
            if maps is not None:
                out_maps.append(maps)
            outs.append(out)
        stack = lambda xs: torch.stack(xs, 1)
        reg = torch.stack([tr.regularizer(p) for o in outs for tr, p in zip(self.transforms, o.params)]).mean()
        motion = masks = kernels = candidates = None
        if details:
            motion, masks, candidates = stack([o.motion for o in outs]), stack([o.masks for o in outs]), stack([o.candidates for o in outs])
            cdna = [[p for tr, p in zip(self.transforms, o.params) if isinstance(tr, CDNA)] for o in outs]
            kernels = stack([torch.cat(k, 1) for k in cdna]) if cdna[0] else None  # (B, T-1, n, K, K)
        return Rollout(stack([o.image for o in outs]), self.norm.unstate(stack([o.state for o in outs])), motion, masks,
                       stack(out_maps) if out_maps else None, kernels, reg, candidates)

    def forward(self, batch: dict[str, Tensor], p_true: float = 0.0, withhold_copies: bool = False,
                track: dict | None = None) -> tuple[Tensor, dict]:
        """Training loss on a batch of sequences: image (B, T, 3, H, W), state (B, T, S), action (B, (T-1)k, A).

        `track` (optional supervision): {"maps", "first_maps"} (B, D, H, W) one-hot maps of D object points at the
        last context frame and the first frame, "truth" (B, T - C, D, 2) their true positions, "weight" (B, D); parts
        then holds "track_loss", the weighted Huber distance (in units of 4 px) of each propagated map's expected
        position from the truth."""
        cfg = self.config
        images, states = batch[IMAGE_KEY], batch[STATE_KEY]
        b, t = images.shape[:2]
        true_mask = torch.rand(b, t - 1, device=images.device) < p_true
        maps = track["maps"] if track is not None else None
        out = self.rollout(images, states[:, 0], batch[ACTION_KEY], pixel_maps=maps, true_mask=true_mask,
                           first_maps=track["first_maps"] if track is not None else None, withhold_copies=withhold_copies,
                           details=False)
        target = images[:, 1:]
        image_loss = frame_loss(out.images, target, images[:, :-1], cfg.loss, cfg.change_weight)
        state_loss = (self.norm.state(out.states) - self.norm.state(states[:, 1:])).square().mean()
        loss = image_loss + cfg.tv_weight * out.regularizer + cfg.state_weight * state_loss
        parts = {"image_loss": image_loss.item(), "tv": out.regularizer.item(), "state_loss": state_loss.item()}
        if track is not None:
            expected = expected_pixels(out.pixel_maps)  # (B, T - C, D, 2)
            huber = F.smooth_l1_loss(expected / 4.0, track["truth"] / 4.0, reduction="none").sum(-1)  # (B, T - C, D)
            w = track["weight"][:, None].expand_as(huber)
            parts["track_loss"] = (huber * w).sum() / w.sum().clamp_min(1.0)
        return loss, parts


def frame_loss(pred: Tensor, target: Tensor, previous: Tensor, loss: str = "l1", change_weight: float = 0.0) -> Tensor:
    """The image loss: pred, target, previous (B, T, 3, H, W) -> (). A mean of |pred - target| (l1) or its square (l2)
    in which the pixels that change from `previous` to `target` count 1 + change_weight times."""
    err = (pred - target).abs() if loss == "l1" else (pred - target).square()
    if change_weight == 0:
        return err.mean()
    changed = ((target - previous).abs().mean(dim=2, keepdim=True) > CHANGE).float()  # (B, T, 1, H, W)
    weight = 1.0 + change_weight * changed
    return (err * weight).sum() / (weight.sum() * err.shape[2])


def step_flops(config: PredictorConfig) -> int:
    """Multiply-adds x 2 of one model step (one predicted frame) at batch 1, counted from the layers."""
    model = VideoPredictor(config)
    _, h, w = config.image_shape
    total, sizes = 0, [(h // 2, w // 2), (h // 4, w // 4), (h // 8, w // 8)]
    for conv, (hh, ww) in zip(model.enc, sizes):
        total += conv.weight.numel() * hh * ww
    for lstm, (hh, ww) in zip(model.lstm, sizes):
        total += lstm.gates.weight.numel() * hh * ww
    for conv, (hh, ww) in zip(model.dec, [sizes[1], sizes[0], (h, w)]):
        total += conv.weight.numel() * hh * ww
    total += model.mask_head.weight.numel() * h * w
    extra = 0
    for t in model.transforms:
        if isinstance(t, CDNA):  # FFT of 3 channels + the kernels, products, inverse: ~5 N log N per transform
            n = (h + t.k - 1) * (w + t.k - 1)
            extra += (3 + 2 * t.count * 3) * 5 * n * math.log2(n) // 2 + t.count * 3 * n * 4
            total += sum(p.numel() for p in t.net.parameters())
        else:  # flows: conv heads (the coarse one at H/4) and bilinear taps
            total += t.head.weight.numel() * h * w if hasattr(t, "head") else 0
            total += t.coarse.weight.numel() * (h // 4) * (w // 4) if hasattr(t, "coarse") else 0
            extra += t.count * 3 * h * w * 8
    composite = (model.num_candidates + COPY_CANDIDATES) * 3 * h * w
    return int(2 * total + extra + composite)

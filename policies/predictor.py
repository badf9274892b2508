"""The action-conditioned video prediction model (paper, 'Predictive model training'; SAVP/SNA style).

A deterministic recurrent transformation model. At each step it reads the previous image (a true frame
for the context, its own prediction afterwards), the action(s) since that frame and the robot state, and
outputs N flow fields that warp the previous frame by bilinear sampling plus K = N + 2 compositing masks
(softmax over candidates) that blend the N warped images, the unwarped previous frame and the FIRST frame
(what the paper adds so that occluded parts can be recovered from the first frame):

    e_1 = conv_s2(I_t);  h_1 = ConvLSTM_1(e_1 + A(a_t, s_t))                 H/2 x W/2, ngf
    e_2 = conv_s2(h_1);  h_2 = ConvLSTM_2(e_2 + A(..))                      H/4 x W/4, 2 ngf
    e_3 = conv_s2(h_2);  h_3 = ConvLSTM_3(e_3 + A(..))                      H/8 x W/8, 4 ngf
    d_2 = conv(up(h_3) ++ h_2);  d_1 = conv(up(d_2) ++ h_1);  d_0 = conv(up(d_1) ++ I_t)
    flows_{1..N} = conv(d_0);  masks = softmax(conv(d_0))
    I_{t+1} = sum_k mask_k * [warp(I_t, flow_1..N), I_t, I_1]_k
    s_{t+1} = s_t + MLP(pool(h_3), a_t, s_t)

Designated-pixel propagation (equation 8) applies the same flows and masks to a probability map per
designated pixel (policies/warp.propagate), so the planner's cost is read off the predicted maps.

Action repeat: with `action_repeat = k` one model step spans k control steps and takes the k actions
concatenated; the planner then predicts 7 frames for a 21-step horizon. It is the lean preset's main
saving on a CPU.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.optim.optimizers import AdamConfig
from lerobot.policies.pretrained import PreTrainedPolicy

from policies.normalize import Standardizer
from policies.warp import flow_warp, propagate

IMAGE_KEY = "observation.images.front"

PRESETS = {
    # close to the reference (SAVP 'appflow' at 48x64): 5x5 conv-LSTMs, ngf 32, one frame per action
    "paper": dict(ngf=32, kernel=5, num_flows=4, action_repeat=1, context_frames=2, sequence_length=15),
    # CPU planning: 3x3 kernels, ngf 8, 2 flows and one predicted frame per 3 actions
    "lean": dict(ngf=8, kernel=3, num_flows=2, action_repeat=3, context_frames=2, sequence_length=9),
    # tests: everything shrunk so a training run takes seconds
    "tiny": dict(ngf=4, kernel=3, num_flows=2, action_repeat=3, context_frames=2, sequence_length=5),
}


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
        num_flows: flow fields that warp the previous frame (the candidates are these, the previous and the first frame).
        lr: Adam learning rate (1e-3 as SAVP).
        tv_weight: weight of the flows' total-variation smoothness term (1e-3 as the reference).
        state_weight: weight of the predicted-state loss (squared error in normalised units).
        loss: image reconstruction loss, l1 (reference) or l2.
        schedule_k: k of the inverse-sigmoid scheduled-sampling schedule p_true(step) = k / (k + exp(step / k)).
    """

    image_shape: tuple[int, int, int] = (3, 48, 64)
    state_dim: int = 5
    action_dim: int = 4
    action_repeat: int = 3
    context_frames: int = 2
    sequence_length: int = 9
    ngf: int = 8
    kernel: int = 3
    num_flows: int = 2
    lr: float = 1e-3
    tv_weight: float = 1e-3
    state_weight: float = 1e-2
    loss: str = "l1"
    schedule_k: float = 900.0
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=lambda: {
        "VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.MEAN_STD, "ACTION": NormalizationMode.MEAN_STD})

    def __post_init__(self):
        super().__post_init__()
        c, h, w = self.image_shape
        if c != 3 or h % 8 or w % 8:
            raise ValueError(f"image_shape must be (3, H, W) with H and W divisible by 8 (three stride-2 stages), got {self.image_shape}")
        if self.action_repeat < 1 or self.context_frames < 1 or self.num_flows < 1 or self.ngf < 1:
            raise ValueError("action_repeat, context_frames, num_flows and ngf must be >= 1")
        if self.sequence_length <= self.context_frames:
            raise ValueError(f"sequence_length ({self.sequence_length}) must exceed context_frames ({self.context_frames})")
        if self.kernel % 2 == 0 or self.kernel < 1:
            raise ValueError(f"kernel must be odd (same padding), got {self.kernel}")
        if self.loss not in ("l1", "l2"):
            raise ValueError(f"loss must be l1 or l2, got {self.loss!r}")
        if self.schedule_k <= 0:
            raise ValueError(f"schedule_k must be positive, got {self.schedule_k}")
        if not self.input_features:
            self.input_features = {IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, tuple(self.image_shape)),
                                   "observation.state": PolicyFeature(FeatureType.STATE, (self.state_dim,))}
        if not self.output_features:
            self.output_features = {"action": PolicyFeature(FeatureType.ACTION, (self.action_dim,))}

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
    return float(k / (k + torch.exp(torch.as_tensor(float(step) / k))))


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
    flows: Tensor
    """(B, N, 2, H, W) in pixels."""
    masks: Tensor
    """(B, N + 2, H, W): weights of the N warped frames, the previous frame, the first frame."""


@dataclass
class Rollout:
    """A predicted sequence: everything after the first frame, T - 1 steps for T input frames."""

    images: Tensor
    """(B, T-1, 3, H, W) predicted frames 2..T."""
    states: Tensor
    """(B, T-1, S) predicted robot states (data units)."""
    flows: Tensor
    """(B, T-1, N, 2, H, W)."""
    masks: Tensor
    """(B, T-1, N + 2, H, W)."""
    pixel_maps: Tensor | None
    """(B, T-C, D, H, W) designated-pixel distributions of the predicted frames C+1..T (C context frames), when maps were given."""


class VideoPredictor(PreTrainedPolicy):
    """The predictor as a LeRobot policy: `forward` = training loss, `rollout` = predictions."""

    config_class = PredictorConfig
    name = "gvf_predictor"

    def __init__(self, config: PredictorConfig, **kwargs):
        super().__init__(config)
        cfg = config
        g, k, n = cfg.ngf, cfg.kernel, cfg.num_flows
        cond = cfg.model_action_dim + cfg.state_dim
        self.norm = Standardizer(cfg.state_dim, cfg.action_dim)
        self.enc = nn.ModuleList([nn.Conv2d(3, g, 3, stride=2, padding=1), nn.Conv2d(g, 2 * g, 3, stride=2, padding=1),
                                  nn.Conv2d(2 * g, 4 * g, 3, stride=2, padding=1)])
        self.lstm = nn.ModuleList([ConvLSTM(g, g, k), ConvLSTM(2 * g, 2 * g, k), ConvLSTM(4 * g, 4 * g, k)])
        # A constant (tiled) input through a conv is, away from the zero-padded border, a learned linear
        # function of it added to every pixel: conditioning as a per-channel bias costs no convolution.
        self.cond = nn.ModuleList([nn.Linear(cond, c) for c in (g, 2 * g, 4 * g)])
        self.dec = nn.ModuleList([nn.Conv2d(4 * g + 2 * g, 2 * g, 3, padding=1), nn.Conv2d(2 * g + g, g, 3, padding=1),
                                  nn.Conv2d(g + 3, g, 3, padding=1)])
        self.flow_head = nn.Conv2d(g, 2 * n, 3, padding=1)
        self.mask_head = nn.Conv2d(g, n + 2, 3, padding=1)
        self.state_head = nn.Sequential(nn.Linear(4 * g + cond, 64), nn.ReLU(), nn.Linear(64, cfg.state_dim))
        nn.init.zeros_(self.flow_head.weight)  # start from zero flow: the identity transformation
        nn.init.zeros_(self.flow_head.bias)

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

    def step(self, image: Tensor, first: Tensor, action: Tensor, state: Tensor, hidden: list | None):
        """image, first (B, 3, H, W); action (B, k*A), state (B, S) normalised -> (StepOutput, hidden)."""
        hidden = hidden or [None, None, None]
        cond = torch.cat([action, state], dim=-1)  # (B, kA + S)
        x, skips, new_hidden = image, [], []
        for enc, lstm, lin, hc in zip(self.enc, self.lstm, self.cond, hidden):
            x = F.relu(enc(x)) + lin(cond)[:, :, None, None]  # (B, C, H/2^i, W/2^i)
            hc = lstm(x, hc)
            new_hidden.append(hc)
            x = hc[0]
            skips.append(x)
        d = x  # (B, 4g, H/8, W/8)
        for dec, skip in zip(self.dec, [skips[1], skips[0], image]):
            d = F.relu(dec(torch.cat([F.interpolate(d, size=skip.shape[-2:], mode="nearest"), skip], dim=1)))
        b, _, h, w = image.shape
        flows = self.flow_head(d).reshape(b, self.config.num_flows, 2, h, w)  # (B, N, 2, H, W) pixels
        masks = torch.softmax(self.mask_head(d), dim=1)  # (B, N + 2, H, W), sums to 1
        warped = [flow_warp(image, flows[:, j]) for j in range(self.config.num_flows)]
        candidates = torch.stack(warped + [image, first], dim=1)  # (B, N + 2, 3, H, W)
        next_image = (masks.unsqueeze(2) * candidates).sum(1)
        next_state = state + self.state_head(torch.cat([x.mean(dim=(-2, -1)), cond], dim=-1))
        return StepOutput(next_image, next_state, flows, masks), new_hidden

    def group_actions(self, actions: Tensor) -> Tensor:
        """(B, T*k, A) control actions (data units) -> (B, T, k*A) normalised model actions."""
        b, tk, a = actions.shape
        k = self.config.action_repeat
        if tk % k:
            raise ValueError(f"{tk} actions do not split into steps of action_repeat={k}")
        return self.norm.action(actions).reshape(b, tk // k, k * a)

    def rollout(self, images: Tensor, states: Tensor, actions: Tensor, pixel_maps: Tensor | None = None,
                true_mask: Tensor | None = None, first_maps: Tensor | None = None) -> Rollout:
        """Predict T-1 frames from T input frames.

        images (B, T_in, 3, H, W) in [0, 1]: the true frames; frame t+1 is predicted from the true frame t
        while t < context_frames, afterwards from the prediction (or, where true_mask (B, T-1) is True,
        the true frame: scheduled sampling). T_in may be just the context: T = context + the number of
        model steps the actions cover. states (B, S): the state at frame 1 (data units); actions
        (B, (T-1)*k, A) data units. pixel_maps (B, D, H, W): designated-pixel maps at the last context
        frame, propagated from there on; first_maps (B, D, H, W): the same points in the first frame (what
        the first-frame candidate carries; default pixel_maps, right when nothing moved in the context).
        """
        cfg = self.config
        acts = self.group_actions(actions)  # (B, T-1, kA)
        steps, context = acts.shape[1], cfg.context_frames
        state = self.norm.state(states)
        first, image, hidden = images[:, 0], images[:, 0], None
        first_map, maps = (first_maps if first_maps is not None else pixel_maps), pixel_maps
        out_images, out_states, out_flows, out_masks, out_maps = [], [], [], [], []
        for t in range(steps):
            if t > 0:
                if t < context:
                    image = images[:, t]  # context: always the true frame
                elif true_mask is not None:
                    image = torch.where(true_mask[:, t, None, None, None], images[:, t], image)
            out, hidden = self.step(image, first, acts[:, t], state, hidden)
            image, state = out.image, out.state
            if maps is not None and t >= context - 1:  # the maps start at the last context frame
                maps = propagate(maps, out.flows, out.masks, first=first_map)
                out_maps.append(maps)
            out_images.append(out.image)
            out_states.append(state)
            out_flows.append(out.flows)
            out_masks.append(out.masks)
        return Rollout(torch.stack(out_images, 1), self.norm.unstate(torch.stack(out_states, 1)), torch.stack(out_flows, 1),
                       torch.stack(out_masks, 1), torch.stack(out_maps, 1) if maps is not None else None)

    def forward(self, batch: dict[str, Tensor], p_true: float = 0.0) -> tuple[Tensor, dict]:
        """Training loss on a batch of sequences: image (B, T, 3, H, W), state (B, T, S), action (B, (T-1)k, A)."""
        cfg = self.config
        images, states = batch[IMAGE_KEY], batch["observation.state"]
        b, t = images.shape[:2]
        true_mask = torch.rand(b, t - 1, device=images.device) < p_true
        out = self.rollout(images, states[:, 0], batch["action"], true_mask=true_mask)
        target = images[:, 1:]
        diff = out.images - target
        image_loss = diff.abs().mean() if cfg.loss == "l1" else diff.square().mean()
        flows = out.flows
        tv = (flows[..., 1:, :] - flows[..., :-1, :]).abs().mean() + (flows[..., :, 1:] - flows[..., :, :-1]).abs().mean()
        state_loss = (self.norm.state(out.states) - self.norm.state(states[:, 1:])).square().mean()
        loss = image_loss + cfg.tv_weight * tv + cfg.state_weight * state_loss
        return loss, {"image_loss": image_loss.item(), "tv": tv.item(), "state_loss": state_loss.item()}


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
    total += (model.flow_head.weight.numel() + model.mask_head.weight.numel()) * h * w
    warp = config.num_flows * 3 * h * w * 8 + (config.num_flows + 2) * 3 * h * w  # bilinear taps + compositing
    return 2 * total + warp

"""The points predictor: where the designated pixels go under an action sequence (beyond the paper).

The planner's cost (equation 9) needs only where the designated points go, not future frames. This model predicts
exactly that from what the planner has: one context frame, the robot state, the designated pixels and the actions.
What the robot does is known from its kinematics; what is learned is what kinematics cannot know: whether the grasp
reflex closes on a tool, where the held tool reaches, and which points the tool or the fingers meet.

    path       p_t, yaw_t    the commanded fingertip path (CommandedMotion: clipped, kept in the workspace), t = 0..T
    table      q_0           each designated pixel's camera ray met with the pieces' plane (TABLE_Z), in metres
    features   F = CNN(I)    a feature map of the context frame; tool = conv(F): logits of which pixels belong to a tool
    grasp      w_t           the chance the reflex closes during step t: the commanded fingertip height below the
                             reflex's while the fingers are still open (closed fingers at the start: t = 0), times
                             grab_t, whether a tool lies between the pads there (F on a small grid in the hand frame,
                             and at t = 0 the pads' measured gap: a hand shut on nothing holds nothing)
    footprint  O_t(r)        sigmoid(`tool` sampled on a K x K grid in the hand frame at (p_t, yaw_t) + a learned prior
                             of the grid): what comes along if the hand closes there; held_s = sum_{t < s} w_t O_t is
                             what the hand carries during step s
    contact    c             1 - (1 - g_tool held_s(r)) (1 - g_hand fingers(r) (1 - held_s)): r is the point in the hand frame,
                             g_* learned gates of the hand's height and the point's own features (a tool held low
                             meets a 5 mm crumb, the bare fingers only a taller piece), `fingers` the hand's own
                             footprint (FINGER_REACH round the fingertips: the robot's geometry, not learned)
    motion     q <- q + c (carried(q) - q)   a point in contact moves with the hand's rigid motion, in `substeps`
                             per control step so a 5 cm step cannot jump over a 1.3 cm crumb

Every step is a differentiable function of F, so the loss on the tracked points alone trains the CNN to find the
tools. The context image is the same for all M samples of a replan, so the planner computes F once (`encode`) and a
replan costs a few milliseconds. Supervision: the datasets' object positions projected to pixels (the simulator's,
standing in for an off-the-shelf point tracker on real video); the model's inputs stay pixels, state and actions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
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
from gvf.policies.prediction import PlanningContext, Prediction
from gvf.policies.proposal import TABLE_Z
from gvf.policies.transforms import CommandedMotion

CLOSED_OPENING = 0.075  # m: a pad gap below this means the reflex has closed
OPEN_OPENING = 0.09  # m: the pads' gap of the open hand
CLOSE_RAMP = 0.002  # m: the reflex's closing as a soft step of the commanded height (the servo lags the command)
HEIGHT_RAMP = 0.005  # m: the contact gates' step in the hand's height
FINGER_REACH = 0.02  # m: round the fingertip point, what the bare fingers (pads and palm) can meet


@PreTrainedConfig.register_subclass("gvf_points")
@dataclass
class PointsConfig(PreTrainedConfig):
    """Points predictor (registered as `gvf_points`).

    Fields:
        image_shape: (channels, height, width) of the camera frames.
        state_dim: size of observation.state (x, y, z, yaw, opening).
        action_dim: size of one control action (dx, dy, dz, dyaw).
        horizon: control steps of a training sequence (the planner's H: the model is trained open-loop over it).
        channels: width of the image CNN.
        grid: cells per side of the footprint grid in the hand frame (odd: the fingers sit on its centre cell).
        reach: half-width (m) of the footprint grid: how far from the fingers a held tool can meet a point.
        substeps: contact checks per control step.
        camera: the rendering camera {pos, rot (row-major 3x3), fovy}; None: the scene's camera at image_shape,
            filled in when the model is built.
        max_delta: the env's per-step action limits (the commanded path clips as the env does).
        workspace: the env's box for the fingertips, kept as the env keeps its target.
        reflex_close_height: the env's reflex height (m): the fingers close when the commanded fingertips go below it.
        move_weight: extra loss weight of the points that move (> 1 px) in a training sequence: they are few, and
            they are what the cost ranks by.
        held_weight: weight of the grasp's own loss: the predicted chance a tool is held after each step against the
            tracked tools (a cross-entropy). Through the pieces alone a missed grasp costs only where the hand then
            passes a pile, and the model predicted a grasp for every proposal sample (the paper's optimistic model).
        lr: Adam learning rate.
    """

    image_shape: tuple[int, int, int] = (3, 48, 64)
    state_dim: int = 5
    action_dim: int = 4
    horizon: int = 21
    channels: int = 16
    grid: int = 17
    reach: float = 0.2
    substeps: int = 3
    camera: dict | None = None
    max_delta: tuple[float, float, float, float] = field(default_factory=lambda: EnvConfig().max_delta)
    workspace: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] = field(
        default_factory=lambda: EnvConfig().workspace)
    reflex_close_height: float = field(default_factory=lambda: EnvConfig().reflex_close_height)
    move_weight: float = 4.0
    held_weight: float = 1.0
    lr: float = 1e-3
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=lambda: {
        "VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.IDENTITY, "ACTION": NormalizationMode.IDENTITY})

    def __post_init__(self):
        super().__post_init__()
        c, h, w = self.image_shape
        if c != 3 or h < 8 or w < 8:
            raise ValueError(f"image_shape must be (3, H, W) with H, W >= 8, got {self.image_shape}")
        if self.state_dim < 5 or self.action_dim < 4:
            raise ValueError(f"the state must hold x, y, z, yaw, opening (state_dim >= 5) and an action dx, dy, dz, dyaw "
                             f"(action_dim >= 4), got {self.state_dim} and {self.action_dim}")
        if self.horizon < 1 or self.channels < 1 or self.substeps < 1:
            raise ValueError(f"horizon, channels and substeps must be >= 1, got {self.horizon}, {self.channels}, {self.substeps}")
        if self.grid < 3 or self.grid % 2 == 0:
            raise ValueError(f"grid must be odd and >= 3 (the fingers sit on its centre cell), got {self.grid}")
        if not self.reach > 0:
            raise ValueError(f"reach must be a positive distance (m), got {self.reach}")
        if self.move_weight < 0 or self.held_weight < 0:
            raise ValueError(f"move_weight and held_weight must be >= 0, got {self.move_weight} and {self.held_weight}")
        if not self.input_features:
            self.input_features = {IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, tuple(self.image_shape)),
                                   STATE_KEY: PolicyFeature(FeatureType.STATE, (self.state_dim,))}
        if not self.output_features:
            self.output_features = {ACTION_KEY: PolicyFeature(FeatureType.ACTION, (self.action_dim,))}

    # the Predictor protocol's constants: one context frame, one prediction per control step
    action_repeat = 1
    context_frames = 1

    @property
    def sequence_length(self) -> int:
        """Frames a training sequence spans: the start and one per step."""
        return self.horizon + 1

    @property
    def observation_delta_indices(self) -> list[int]:
        return [0]

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=self.lr, grad_clip_norm=10.0)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        pass


class CameraPlane(nn.Module):
    """The scene's camera in torch: table-plane points (..., 2) m <-> pixels (..., 2) (gvf_data.camera conventions)."""

    def __init__(self, camera: dict, size: tuple[int, int]):
        super().__init__()
        self.register_buffer("pos", torch.tensor(camera["pos"], dtype=torch.float32), persistent=False)
        self.register_buffer("rot", torch.tensor(camera["rot"], dtype=torch.float32).reshape(3, 3), persistent=False)
        self.h, self.w = size
        self.focal = 0.5 * self.h / float(np.tan(np.radians(camera["fovy"]) / 2))

    def rays(self, pixels: Tensor) -> tuple[Tensor, Tensor]:
        """(..., 2) pixels -> their rays (..., 3) in the world and how far along each (...,) it meets z = TABLE_Z."""
        u, v = pixels[..., 0], pixels[..., 1]
        ray = torch.stack([(u - self.w / 2) / self.focal, -(v - self.h / 2) / self.focal, -torch.ones_like(u)], -1) @ self.rot.T
        return ray, (TABLE_Z - self.pos[2]) / ray[..., 2]

    def to_table(self, pixels: Tensor) -> Tensor:
        """(..., 2) pixels -> (..., 2) x, y (m) where their rays meet z = TABLE_Z."""
        ray, t = self.rays(pixels)
        return (self.pos + t[..., None] * ray)[..., :2]

    def meets_table(self, pixels: Tensor) -> Tensor:
        """(..., 2) pixels -> (...,) whether each is finite and its ray meets the plane z = TABLE_Z in front of the camera."""
        return torch.isfinite(pixels).all(-1) & (self.rays(pixels)[1] > 0)

    def to_pixels(self, xy: Tensor) -> Tensor:
        """(..., 2) table-plane points (m) -> (..., 2) pixels."""
        p = torch.cat([xy, torch.full_like(xy[..., :1], TABLE_Z)], -1)
        cam = (p - self.pos) @ self.rot  # camera frame, looking along -z
        depth = -cam[..., 2]
        return torch.stack([self.w / 2 + self.focal * cam[..., 0] / depth, self.h / 2 - self.focal * cam[..., 1] / depth], -1)

    def grid(self, xy: Tensor) -> Tensor:
        """(..., 2) table points -> grid_sample coordinates in [-1, 1] (align_corners=False: pixel edges at +-1)."""
        uv = self.to_pixels(xy)
        return torch.stack([2 * uv[..., 0] / self.w - 1, 2 * uv[..., 1] / self.h - 1], -1)


def rotate(v: Tensor, yaw: Tensor) -> Tensor:
    """(..., 2) vectors rotated by yaw (...,) radians."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


@dataclass
class PointsRollout:
    """What the model predicts for B sequences of T actions and D points."""

    points: Tensor
    """(B, T, D, 2) the points' pixels after each step."""
    table: Tensor
    """(B, T, D, 2) the same on the table plane (m)."""
    path: Tensor
    """(B, T + 1, 4) the commanded fingertip path x, y, z, yaw (the start included)."""
    held: Tensor
    """(B, T) the chance the hand holds a tool during each step."""


class PointsModel(PreTrainedPolicy):
    """The points predictor as a LeRobot policy: `forward` = training loss, `rollout` = predictions."""

    config_class = PointsConfig
    name = "gvf_points"

    def __init__(self, config: PointsConfig, **kwargs):
        super().__init__(config)
        cfg = config
        h, w = cfg.image_shape[1:]
        if cfg.camera is None:  # the world the data were rendered in, saved with the model
            from gvf_data.camera import Camera

            cam = Camera.for_scene(h, w)
            cfg.camera = {"pos": cam.pos.tolist(), "rot": cam.rot.flatten().tolist(), "fovy": cam.fovy}
        self.camera = CameraPlane(cfg.camera, (h, w))
        self.commanded = CommandedMotion(cfg.max_delta, cfg.workspace)
        c = cfg.channels
        # dilations 1, 2, 4: a 15-pixel receptive field, enough to tell a tool's handle from a crumb beside it
        self.cnn = nn.Sequential(nn.Conv2d(5, c, 3, padding=1), nn.ReLU(), nn.Conv2d(c, c, 3, padding=2, dilation=2), nn.ReLU(),
                                 nn.Conv2d(c, c, 3, padding=4, dilation=4), nn.ReLU())
        self.tool_head = nn.Conv2d(c, 1, 1)
        # the hand-frame grid the footprint is sampled on (K x K cells, `reach` m each way), and the pads' 3 x 3 patch
        k = cfg.grid
        ticks = torch.linspace(-cfg.reach, cfg.reach, k)
        self.register_buffer("cells", torch.stack(torch.meshgrid(ticks, ticks, indexing="xy"), -1), persistent=False)  # (K, K, 2)
        pads = torch.linspace(-0.03, 0.03, 3)
        self.register_buffer("pads", torch.stack(torch.meshgrid(pads, pads, indexing="xy"), -1).reshape(-1, 2), persistent=False)
        self.grab = nn.Sequential(nn.Linear(9 * c + 2, 32), nn.ReLU(), nn.Linear(32, 1))
        nn.init.constant_(self.grab[2].bias, 2.0)  # a reflex that closes starts by catching what is there
        # what a held tool covers in the hand frame, before the image says which tool: logits added to the image's
        # tool-ness there; starts as a 4 cm disc round the fingers (the handle), the rest learned (the heads)
        self.held_prior = nn.Parameter(torch.where(self.cells.norm(dim=-1) < 0.04, 2.0, -2.0))
        # The robot's own parts are known, not learned: the bare fingers cover FINGER_REACH round the fingertip point,
        # and the reflex closes below its height (a 2 mm ramp for the servo's lag behind the commanded height). Learned,
        # both drifted into explaining a held tool's pushes: the threshold fell below the workspace's floor (no grasp ever),
        # and the fingers' footprint grew to cover the tool's head, so a bare hand passing a pile 'pushed' crumbs it
        # cannot reach (measured on proposal samples from the first frame: false motion in 25-50 % of them).
        self.register_buffer("fingers", (self.cells.norm(dim=-1) < FINGER_REACH).float(), persistent=False)  # (K, K)
        # contact gates, [tool held, bare fingers]: a logit of the point's own features (which pieces a tool or the bare
        # fingers can push) plus a step down in the hand's height (what is held is lifted off the pieces above a learned
        # height: 3 cm for a tool, 2 cm for the fingers at the start). Without the explicit height step the gate did not
        # learn it before the optimiser had switched the grasp off: pieces swept by a tool carried over them made the
        # held path costlier than none
        self.gates = nn.Sequential(nn.Linear(c, 32), nn.ReLU(), nn.Linear(32, 2))
        with torch.no_grad():  # a held tool meets what it covers; the bare fingers start by passing over a piece
            self.gates[2].bias.copy_(torch.tensor([0.0, -2.0]))
        self.contact_height = nn.Parameter(torch.tensor([0.03, 0.02]))

    # ---- LeRobot's policy interface ----------------------------------------------------------------

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self) -> None:
        pass

    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        raise NotImplementedError("a points predictor does not act; plan with it (gvf plan)")

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        raise NotImplementedError("a points predictor does not act; plan with it (gvf plan)")

    # ---- the model ---------------------------------------------------------------------------------

    def encode(self, image: Tensor) -> tuple[Tensor, Tensor]:
        """(B, 3, H, W) in [0, 1] -> features (B, C, H, W) and tool-ness logits (B, 1, H, W)."""
        b, _, h, w = image.shape
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=image.device), torch.linspace(-1, 1, w, device=image.device), indexing="ij")
        coords = torch.stack([xs, ys]).expand(b, 2, h, w)  # where in the image: the table's edges look alike elsewhere
        feats = self.cnn(torch.cat([image, coords], 1))
        return feats, self.tool_head(feats)

    def path(self, state: Tensor, actions: Tensor) -> Tensor:
        """state (B, S), actions (B, T, A) -> (B, T + 1, 4) the commanded x, y, z, yaw after each step (the env's rules)."""
        tip, yaw, out = state[:, :3], state[:, 3], [state[:, :4]]
        for t in range(actions.shape[1]):
            move, turn = self.commanded(tip, actions[:, t:t + 1])
            tip, yaw = tip + move, yaw + turn
            out.append(torch.cat([tip, yaw[:, None]], 1))
        return torch.stack(out, 1)

    def sample(self, maps: Tensor, xy: Tensor) -> Tensor:
        """maps (B, C, H, W), table points xy (B, N, 2) -> (B, N, C) bilinear samples (zeros off the image)."""
        out = F.grid_sample(maps, self.camera.grid(xy)[:, :, None], align_corners=False)  # (B, C, N, 1)
        return out[..., 0].transpose(1, 2)

    def rollout(self, image: Tensor | tuple[Tensor, Tensor], state: Tensor, actions: Tensor, pixels: Tensor) -> PointsRollout:
        """image (B, 3, H, W) in [0, 1] (or its `encode`), state (B, S), actions (B, T, A) data units, pixels (B, D, 2)
        the designated pixels -> the points after each of the T steps."""
        cfg = self.config
        feats, tool = self.encode(image) if isinstance(image, Tensor) else image
        b, t_steps, k = actions.shape[0], actions.shape[1], cfg.grid
        if feats.shape[0] != b:  # one encoded frame for every sample of a replan
            feats, tool = feats.expand(b, -1, -1, -1), tool.expand(b, -1, -1, -1)
        path = self.path(state, actions)  # (B, T + 1, 4)
        xy, z, yaw = path[..., :2], path[..., 2], path[..., 3]
        # -- grasp: the chance the reflex closes during step t (t = 0: closed at the start), and on a tool
        lowered = torch.sigmoid((cfg.reflex_close_height - z[:, 1:]) / CLOSE_RAMP)  # (B, T)
        closed = torch.sigmoid((CLOSED_OPENING - state[:, 4:5]) / 0.003)  # (B, 1)
        close = torch.cat([closed, lowered], 1)  # (B, T + 1)
        still_open = torch.cumprod(torch.cat([torch.ones_like(close[:, :1]), 1 - close[:, :-1]], 1), 1)
        pads = xy[:, :, None] + rotate(self.pads.expand(b, t_steps + 1, -1, -1), yaw[..., None])  # (B, T + 1, 9, 2)
        pad_feats = self.sample(feats, pads.reshape(b, -1, 2)).reshape(b, t_steps + 1, -1)  # (B, T + 1, 9 C)
        # the pads' gap: at t = 0 the measured one (closed on a handle, or on nothing: the empty hand shuts to 0), later
        # the open hand's, which the reflex then closes
        gap = torch.cat([state[:, 4:5], torch.full_like(z[:, 1:], OPEN_OPENING)], 1)  # (B, T + 1)
        grab = torch.sigmoid(self.grab(torch.cat([pad_feats, z[..., None] * 10, gap[..., None] * 10], -1)))[..., 0]  # (B, T + 1)
        w = close * still_open * grab  # (B, T + 1) the chance the hand closes on a tool at t
        # -- footprint: the tool under the hand at each t, in the hand frame; held[s] = what step s carries
        cells = xy[:, :, None, None] + rotate(self.cells.expand(b, t_steps + 1, k, k, 2), yaw[..., None, None])  # (B, T+1, K, K, 2)
        tool_logits = self.sample(tool, cells.reshape(b, -1, 2)).reshape(b, t_steps + 1, k, k)  # (B, T + 1, K, K)
        foot = torch.sigmoid(tool_logits + self.held_prior)
        held = torch.cumsum(w[..., None, None] * foot, 1)[:, :-1].clamp(max=1.0)  # (B, T, K, K) grasps before step s
        held_any = torch.cumsum(w, 1)[:, :-1].clamp(max=1.0)  # (B, T)
        # the bare fingers only where no tool is held: a hand sweeping with a short tool has the pieces it pushes near the
        # fingers, and the fingers took the credit (they learned to 'push' crumbs from 3.5 cm up, which they cannot reach)
        bare = self.fingers * (1 - held_any)[..., None, None]  # (B, T, K, K)
        maps = torch.stack([held, bare], 2)  # (B, T, 2, K, K): what the tool and the bare hand cover
        # -- the points: on the table, with their own features; moved step by step, substep by substep
        q = self.camera.to_table(pixels)  # (B, D, 2)
        piece_logits = self.gates(self.sample(feats, q))  # (B, D, 2) from each point's own features
        out = []
        for s in range(t_steps):
            low = (self.contact_height - torch.minimum(z[:, s], z[:, s + 1])[:, None, None]) / HEIGHT_RAMP  # (B, 1, 2)
            gates = torch.sigmoid(piece_logits + low)  # (B, D, 2)
            for j in range(cfg.substeps):
                f0, f1 = j / cfg.substeps, (j + 1) / cfg.substeps  # the hand's pose along the step, linearly
                p0, p1 = torch.lerp(xy[:, s], xy[:, s + 1], f0), torch.lerp(xy[:, s], xy[:, s + 1], f1)
                y0, y1 = torch.lerp(yaw[:, s], yaw[:, s + 1], f0), torch.lerp(yaw[:, s], yaw[:, s + 1], f1)
                r = rotate(q - p0[:, None], -y0[:, None])  # (B, D, 2) the point in the hand frame
                cover = F.grid_sample(maps[:, s], (r / cfg.reach)[:, :, None], align_corners=True)[..., 0]  # (B, 2, D)
                contact = 1 - (1 - gates[..., 0] * cover[:, 0]) * (1 - gates[..., 1] * cover[:, 1])  # (B, D)
                carried = p1[:, None] + rotate(r, y1[:, None])  # where the point goes if it moves with the hand
                q = q + contact[..., None] * (carried - q)
            out.append(q)
        table = torch.stack(out, 1)  # (B, T, D, 2)
        return PointsRollout(self.camera.to_pixels(table), table, path, held_any)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Training loss: image (B, 3, H, W), state (B, S), action (B, T, A), "pixels" (B, D, 2) the points at the start,
        "truth" (B, T, D, 2) where they are after each step, "valid" (B, T, D) which of them to score, optionally
        "held" (B, T) whether a tool is held after each step. A Huber loss (px) on every step of the open-loop rollout
        (the points that move count 1 + move_weight times), plus held_weight times the grasp's cross-entropy."""
        out = self.rollout(batch[IMAGE_KEY], batch[STATE_KEY], batch[ACTION_KEY], batch["pixels"])
        truth, valid = batch["truth"], batch["valid"].float()
        moved = ((truth - batch["pixels"][:, None]).norm(dim=-1) * valid).amax(1) > 1.0  # (B, D) moves > 1 px
        weight = valid * (1 + self.config.move_weight * moved.float())[:, None]  # (B, T, D)
        err = F.smooth_l1_loss(out.points, truth, reduction="none").sum(-1)  # (B, T, D)
        loss = (err * weight).sum() / weight.sum().clamp_min(1.0)
        px = (out.points - truth).norm(dim=-1)
        parts = {"error_px": ((px * valid).sum() / valid.sum().clamp_min(1)).item(),
                 "moving_error_px": ((px * valid * moved[:, None]).sum() / (valid * moved[:, None]).sum().clamp_min(1)).item()}
        if "held" in batch and self.config.held_weight > 0:  # out.held[s]: during step s, so against the tools after it
            held = F.binary_cross_entropy(out.held.clamp(1e-4, 1 - 1e-4), batch["held"])
            loss = loss + self.config.held_weight * held
            parts["held_loss"] = held.item()
        return loss, parts


class PointsPredictor:
    """The points model as the planner's `Predictor` (policies/prediction.py): the frame encoded once per context."""

    action_repeat = 1
    context_frames = 1

    def __init__(self, model: PointsModel):
        self.model, self.config = model.eval(), model.config
        self.device = next(model.parameters()).device

    @torch.no_grad()
    def set_context(self, context: PlanningContext) -> None:
        """The last context frame, the state and the designated pixels; refused where they are not of the model's world."""
        _, h, w = self.config.image_shape
        frames, designated = np.asarray(context.frames), np.asarray(context.designated, dtype=float).reshape(-1, 2)
        if frames.ndim != 4 or frames.shape[1:] != (h, w, 3):
            raise ValueError(f"the context frames must be (C, {h}, {w}, 3) images, the camera the points predictor was trained "
                             f"on; got an array of shape {frames.shape}")
        if len(np.asarray(context.state)) != self.config.state_dim:
            raise ValueError(f"the context state must have the model's {self.config.state_dim} values (x, y, z, yaw, opening); "
                             f"got {len(np.asarray(context.state))}")
        # A piece pushed past the image's edge during a run is still on the table, and the model works on the table: only
        # a pixel whose camera ray never meets the table (above the horizon, or not a number) is refused
        meets = self.model.camera.meets_table(torch.as_tensor(designated, dtype=torch.float32)).numpy()
        if not meets.all():
            raise ValueError(f"designated pixel(s) {designated[~meets].round(1).tolist()} do not look at the table: a designated "
                             f"pixel (u, v) must be finite and below the horizon (the {w}x{h} image itself lies on the table)")
        image = torch.as_tensor(frames[-1], device=self.device).permute(2, 0, 1)[None].float().div(255.0)  # (1, 3, H, W)
        self.encoded = self.model.encode(image)
        self.state = torch.as_tensor(context.state, dtype=torch.float32, device=self.device)[None]
        self.pixels = torch.as_tensor(np.asarray(context.designated), dtype=torch.float32, device=self.device).reshape(1, -1, 2)

    @torch.no_grad()
    def predict(self, actions: np.ndarray, images: bool = True) -> Prediction:
        """(M, T, A) action sequences -> the designated points after every step (no frames: the model predicts none)."""
        m = actions.shape[0]
        acts = torch.as_tensor(np.asarray(actions), dtype=torch.float32, device=self.device)
        out = self.model.rollout(self.encoded, self.state.expand(m, -1), acts, self.pixels.expand(m, -1, -1))
        opening = self.state[:, 4:].expand(m, out.path.shape[1] - 1, -1)  # the opening is not predicted: kept
        states = torch.cat([out.path[:, 1:], opening], -1)
        return Prediction(None, None, states.cpu().numpy(), out.points.cpu().numpy())

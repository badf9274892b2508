"""The action proposal model g_theta(a_1..a_T | I_1, s_1) (paper, 'Action proposal model training').

    a_0 = 0
    h_0, _ = LSTM(g_e(I_1, s_1), 0)                          t = 0
    h_t, (mu, Sigma, w)_t = LSTM(g_a(a_{t-1}), h_{t-1})      t > 0
    p(a_t) = sum_i w_t^i N(a_t; mu_t^i, Sigma_t^i)           10 diagonal Gaussians

g_e: three 3x3 convs with 32 filters, each with batch norm and ReLU, spatial soft-argmax feature points,
concatenated with s_1, a 50-unit fully connected layer. g_a: a 50-unit fully connected layer on the
previous action. The imitation baseline is the same network that also sees the goal image: the feature
points of both images and s_1 go through the 50-unit layer.

Optional, not in the paper (`grasp_weight` > 0): a linear head on the first frame's feature points predicts
where the fingertips will close in the demonstration (x, y and the yaw doubled, as cos/sin, since a two-finger
grasp is the same turned by 180 degrees), trained beside the NLL. The label is the demo's own proprioception at
its first grasp, nothing privileged; it is Levine et al. (2016)'s pose pretraining of spatial soft-argmax
points, made a running auxiliary loss, and it asks the feature points to say where the handle lies.

Optional, not in the paper (`pose_input`): every later LSTM step also reads the commanded fingertip pose,
s_1 plus the sum of the actions so far (x, y, z, yaw), so an open-loop sample knows where its hand is without
integrating its own actions in the LSTM. It is computed from s_1 and the actions alone, the same in training
and in sampling: the open-loop rollout needs no observation.

Optional, not in the paper (`points_input`): every later LSTM step also reads the first frame's feature points, so
where the pieces and the tool lie need not survive in the LSTM's memory from the first step to the sweep, 10-20
steps later (it is still the first frame: the open-loop rollout needs no observation either).

Optional, not in the paper (`pixels_input`): the task's designated pixels join the feature points as one more point, their
centroid in the same [-1, 1] image coordinates ("designated"), and with "task" also their goals' centroid: the planner
is given both at test time (the cost is the designated pixels' distance to their goals), and the proposal of the
paper reads neither. With "designated" it stays goal-blind but need not find the pile in the image itself; with
"task" it is told the push, as the imitation baseline is told it by the goal image.

Optional, not in the paper (`table_offsets`, with `pixels_input` and `pose_input`): every later LSTM step also reads
where the task's pixels lie on the table as seen from the commanded fingertips: each centroid's camera ray met with the
plane of the pieces' centres (the scene's fixed camera, kept as buffers), minus the pose's x, y. The carry behind the
pile and the push to the goals are moves relative to those points; from image coordinates a layer must learn the
perspective itself (a linear map from pixels to the table is 1.2 cm off at the median, 4.4 cm at worst, over the
workspace). Nothing is privileged: the pixels are the planner's, the camera the scene's, the pose s_1 plus the actions.

Optional (`point_temperature`): the spatial soft-argmax divides the feature maps by a learned temperature (one
scalar, started at 1), as Levine et al. (2016) learn theirs; the paper does not say. After batch norm and ReLU the
maps are O(1) over 48 x 64 positions, so each softmax spreads over much of the image and its expected position is
pulled towards the centre; a learned temperature can sharpen every point at once, faster than the batch norms' scales.

Optional, not in the paper (`plan_modes` Z > 1): a sequence-level mode z in 1..Z, drawn once per sequence from
p(z | I_1, s_1), whose learned embedding is added to the LSTM's first input, so

    p(a_1..T | I_1, s_1) = sum_z p(z | I_1, s_1) prod_t p(a_t | a_<t, I_1, s_1, z)

is trained by its exact likelihood (the T-step likelihoods of all Z modes, log-sum-exp). The per-step mixture can
switch modes between steps: an open-loop sample may carry the tool behind the pile for one push and then push
another way. A mode drawn once commits the whole sequence to one demo-like plan (a push direction, a face), as
the latent of a CVAE or ACT's style variable does, but with a discrete z the likelihood needs no bound.

Everything runs in normalised units (state and action standardised with the dataset's statistics, kept
as buffers so a checkpoint is self-contained). The head returns a torch.distributions object.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor
from torch.distributions import Categorical, Independent, MixtureSameFamily, Normal

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.optim.optimizers import AdamConfig
from lerobot.policies.pretrained import PreTrainedPolicy

from gvf_data.constants import ACTION_KEY, GOAL_KEY, IMAGE_KEY, INTENDED_KEY, STATE_KEY
from gvf.policies.normalize import Standardizer

GRASP_KEY = "grasp_target"  # (B, 3) training label: fingertips' x, y, yaw at the demo's first grasp (NaN: none)
PAD_KEY = "action_is_pad"  # (B, T) True where a window runs past its episode's end (LeRobot's name): left out of the NLL
GRASP_DIM = 4  # the head's output: standardised x, y, cos 2 yaw, sin 2 yaw
PIXELS_KEY = "task_pixels"  # (B, P) the designated pixels' centroid [and their goals'] in [-1, 1] (pixels_input)
PIXEL_INPUTS = {"none": 0, "designated": 2, "task": 4}  # pixels_input -> P, the numbers it adds to the feature points
TABLE_Z = 0.0025  # (m) the plane table_offsets meets the pixels' rays with: the crumbs' centres (a task's pixels are centres)
PILE_KEY = "pile_target"  # (B, 2) training label: x, y of the centroid of the pieces the demo moves (NaN: none moved)


@PreTrainedConfig.register_subclass("gvf_proposal")
@dataclass
class ProposalConfig(PreTrainedConfig):
    """Action proposal model (registered as `gvf_proposal`).

    Fields:
        image_shape: (channels, height, width) of the camera image.
        state_dim: size of observation.state.
        action_dim: size of the action.
        horizon: length T of the modelled action sequence (training subsequences; the paper uses 10).
        conv_channels: filters of each of the three convs.
        conv_kernel: their kernel size (odd; the paper's 3 sees 7 px through the three, a tool is 10-25 px long).
        embed_dim: units of the fully connected layers g_e and g_a (50 in the paper).
        hidden_dim: LSTM hidden size.
        num_components: Gaussians in the mixture (10 in the paper; 1 gives the unimodal ablation).
        min_std: floor on each component's standard deviation (normalised units).
        goal_conditioned: also encode the goal image (the imitation baseline).
        grasp_weight: weight of the auxiliary grasp-point loss (module docstring); 0 = the paper's model.
        pile_weight: weight of the auxiliary pile-position loss (module docstring); 0 = the paper's model.
        pose_input: feed the commanded pose (s_1 + the actions so far) to every later LSTM step (module docstring).
        points_input: feed the first frame's feature points to every later LSTM step (module docstring).
        point_temperature: learn the spatial soft-argmax's temperature (module docstring); False = a fixed 1.
        plan_modes: sequence-level modes Z drawn once per sequence (module docstring); 1 = the paper's model.
        pixels_input: none (the paper's model), designated, or task (designated and goal pixels; module docstring).
        table_offsets: feed every later LSTM step the task's pixels on the table relative to the commanded pose (module
            docstring; needs pixels_input and pose_input).
        lr: Adam learning rate.
    """

    image_shape: tuple[int, int, int] = (3, 48, 64)
    state_dim: int = 5
    action_dim: int = 4
    horizon: int = 10
    conv_channels: int = 32
    conv_kernel: int = 3
    embed_dim: int = 50
    hidden_dim: int = 128
    num_components: int = 10
    min_std: float = 0.01
    goal_conditioned: bool = False
    grasp_weight: float = 0.0
    pile_weight: float = 0.0
    pose_input: bool = False
    points_input: bool = False
    point_temperature: bool = False
    plan_modes: int = 1
    pixels_input: str = "none"
    table_offsets: bool = False
    lr: float = 1e-3
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=lambda: {
        "VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.MEAN_STD, "ACTION": NormalizationMode.MEAN_STD})

    def __post_init__(self):
        super().__post_init__()
        if self.num_components < 1:
            raise ValueError(f"num_components must be >= 1, got {self.num_components}")
        if self.plan_modes < 1:
            raise ValueError(f"plan_modes must be >= 1 (1 = no sequence-level mode), got {self.plan_modes}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1 step, got {self.horizon}")
        if len(self.image_shape) != 3 or self.image_shape[0] != 3:
            raise ValueError(f"image_shape must be (3, H, W), got {self.image_shape}")
        if self.conv_kernel < 1 or self.conv_kernel % 2 == 0:
            raise ValueError(f"conv_kernel must be an odd number of pixels (3 in the paper), got {self.conv_kernel}")
        if min(self.conv_channels, self.embed_dim, self.hidden_dim) < 1 or self.min_std <= 0:
            raise ValueError("conv_channels, embed_dim, hidden_dim and min_std must be positive")
        if not self.grasp_weight >= 0:
            raise ValueError(f"grasp_weight must be >= 0 (0 = no auxiliary grasp-point loss), got {self.grasp_weight}")
        if not self.pile_weight >= 0:
            raise ValueError(f"pile_weight must be >= 0 (0 = no auxiliary pile-position loss), got {self.pile_weight}")
        if self.pixels_input not in PIXEL_INPUTS:
            raise ValueError(f"pixels_input must be one of {', '.join(PIXEL_INPUTS)}, got {self.pixels_input!r}")
        if self.table_offsets and (self.pixels_input == "none" or not self.pose_input):
            raise ValueError("table_offsets places the task's pixels relative to the commanded pose: it needs pixels_input "
                             f"designated or task (got {self.pixels_input!r}) and pose_input (got {self.pose_input})")
        if self.pose_input and self.action_dim > self.state_dim:
            raise ValueError(f"pose_input adds the actions to the state's first entries: action_dim ({self.action_dim}) must be "
                             f"<= state_dim ({self.state_dim})")
        if not self.input_features:
            self.input_features = {IMAGE_KEY: PolicyFeature(FeatureType.VISUAL, tuple(self.image_shape)),
                                   STATE_KEY: PolicyFeature(FeatureType.STATE, (self.state_dim,))}
        if not self.output_features:
            self.output_features = {ACTION_KEY: PolicyFeature(FeatureType.ACTION, (self.action_dim,))}

    @property
    def observation_delta_indices(self) -> list[int]:
        return [0]  # conditioned on the first frame of the subsequence only

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=self.lr)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        if IMAGE_KEY not in self.input_features or "observation.state" not in self.input_features:
            raise ValueError(f"the proposal model needs {IMAGE_KEY} and observation.state inputs")

    def set_dataset_feature_metadata(self, features: dict) -> None:
        """The camera's, state's and action's sizes from a dataset's features (LeRobot's make_policy calls this under
        lerobot-train; `gvf train` gives them to the constructor)."""
        missing = [key for key in (IMAGE_KEY, STATE_KEY, ACTION_KEY) if key not in features]
        if missing:
            raise ValueError(f"the dataset has no {', '.join(missing)}: a gvf demonstration dataset (gvf collect --source demo) has them")
        h, w, _ = features[IMAGE_KEY]["shape"]
        self.image_shape, self.state_dim, self.action_dim = (3, h, w), features[STATE_KEY]["shape"][0], features[ACTION_KEY]["shape"][0]
        self.input_features, self.output_features = {}, {}
        self.__post_init__()  # the sizes checked and the features rebuilt from them


@PreTrainedConfig.register_subclass("gvf_imitation")
@dataclass
class ImitationConfig(ProposalConfig):
    """The imitation baseline (registered as `gvf_imitation`): ProposalConfig with the goal image as input."""

    goal_conditioned: bool = True


def image_batch(image) -> Tensor:
    """(H, W, 3) uint8 image -> (1, 3, H, W) float in [0, 1]."""
    return torch.as_tensor(image).permute(2, 0, 1)[None].float() / 255.0


def observation_batch(image, state, goal: Tensor | None = None, pixels: Tensor | None = None) -> dict[str, Tensor]:
    """One env observation, (H, W, 3) uint8 image and (S,) state (and a goal image_batch, and the task's pixels,
    ProposalPolicy.task_pixels), as a batch of one."""
    batch = {IMAGE_KEY: image_batch(image), STATE_KEY: torch.as_tensor(state, dtype=torch.float32)[None]}
    if goal is not None:
        batch[GOAL_KEY] = goal
    if pixels is not None:
        batch[PIXELS_KEY] = pixels
    return batch


def pixel_coordinates(pixels, size: tuple[int, int]) -> Tensor:
    """(2,) the centroid of (K, 2) (column, row) pixels of an image of `size` (H, W), in the spatial soft-argmax's
    coordinates: -1 at the first pixel's centre, 1 at the last's."""
    h, w = size
    x, y = np.asarray(pixels, dtype=np.float64).reshape(-1, 2).mean(0)
    return torch.tensor([2 * x / (w - 1) - 1, 2 * y / (h - 1) - 1], dtype=torch.float32)


def pixels_now(model: "ProposalPolicy", task, env, camera=None) -> Tensor | None:
    """The PIXELS_KEY input of `model` for `task` in `env` as it is now: the designated objects' pixels where they lie
    (and their goals'), seen by `camera` (default: the env's, built here); None for a model that reads none."""
    if model.config.pixels_input == "none":
        return None
    from gvf_data.camera import Camera
    from gvf_data.tasks import task_pixels

    camera = camera or Camera.from_model(env.model, env.config.scene.height, env.config.scene.width)
    return model.task_pixels(camera.project(env.object_centres()[list(task.designated)]), task_pixels(task, camera)[1])


class ChunkAgent:
    """Acts in the env with a proposal or imitation model through its `select_action` (ACT's action queue:
    sample a chunk from the current frame, and the goal image if the model takes one, play it out, repeat),
    seeded from `rng` so a run depends only on its seed. A model that reads the task's pixels needs `task` and `env`."""

    def __init__(self, model: "ProposalPolicy", rng: np.random.Generator, goal_image: np.ndarray | None = None,
                 task=None, env=None):
        model.reset()  # a model serves many episodes: no chunk carries over
        if model.config.pixels_input != "none" and (task is None or env is None):
            raise ValueError(f"this model reads the task's pixels (pixels_input={model.config.pixels_input!r}): it can act "
                             "only in a scene with a task")
        self.model, self.task, self.env, self.camera = model, task, env, None
        if model.config.pixels_input != "none":  # built once: it costs about an env step
            from gvf_data.camera import Camera

            self.camera = Camera.from_model(env.model, env.config.scene.height, env.config.scene.width)
        self.goal = None if goal_image is None else image_batch(goal_image)  # converted once, fed every step
        self.device = next(model.parameters()).device
        self.generator = torch.Generator(self.device).manual_seed(int(rng.integers(2**62)))

    def act(self, obs) -> np.ndarray:
        # The task's pixels only where select_action draws a chunk (its queue is empty): the others never read them.
        drawing = self.camera is not None and self.model.draws_next
        pixels = pixels_now(self.model, self.task, self.env, self.camera) if drawing else None
        batch = {k: v.to(self.device) for k, v in observation_batch(obs.image, obs.state, self.goal, pixels).items()}
        return self.model.select_action(batch, generator=self.generator)[0].cpu().numpy()


class SpatialSoftArgmax(nn.Module):
    """(B, C, H, W) feature maps -> (B, 2C) expected (x, y) of each channel's softmax, in [-1, 1]; with
    `learn_temperature` the maps are divided by a learned temperature first (a log-scalar, started at 1)."""

    def __init__(self, learn_temperature: bool = False):
        super().__init__()
        # Only then a parameter: checkpoints of the paper's model keep their exact parameters.
        self.log_temperature = nn.Parameter(torch.zeros(())) if learn_temperature else None

    def attention(self, x: Tensor) -> Tensor:
        """(B, C, H, W) -> (B, C, H*W): each channel's softmax over the positions."""
        if self.log_temperature is not None:
            x = x / self.log_temperature.exp()
        return F.softmax(x.flatten(2), dim=-1)

    def forward(self, x: Tensor) -> Tensor:
        b, c, h, w = x.shape
        attention = self.attention(x)  # (B, C, H*W)
        ys = torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")  # (H, W) each
        ex = (attention * grid_x.reshape(1, 1, -1)).sum(-1)  # (B, C)
        ey = (attention * grid_y.reshape(1, 1, -1)).sum(-1)
        return torch.cat([ex, ey], dim=-1)


class TableRay(nn.Module):
    """(B, 2K) points in the soft-argmax's [-1, 1] image coordinates -> (B, K, 2) x, y (m) where their camera rays meet
    the plane z = TABLE_Z: the scene's fixed camera (gvf_data.camera.Camera.unproject, in torch), kept as buffers."""

    def __init__(self, size: tuple[int, int]):
        super().__init__()
        from gvf_data.camera import Camera

        cam = Camera.for_scene(*size)
        self.register_buffer("pos", torch.tensor(cam.pos, dtype=torch.float32))  # (3,)
        self.register_buffer("rot", torch.tensor(cam.rot, dtype=torch.float32))  # (3, 3) columns: the camera's axes
        self.register_buffer("focal", torch.tensor(cam.focal, dtype=torch.float32))
        self.size = size

    def forward(self, coords: Tensor) -> Tensor:
        h, w = self.size
        xy = coords.reshape(coords.shape[0], -1, 2)  # (B, K, 2) in [-1, 1]
        u, v = (xy[..., 0] + 1) * (w - 1) / 2, (xy[..., 1] + 1) * (h - 1) / 2  # pixels (pixel_coordinates inverted)
        ray = torch.stack([(u - w / 2) / self.focal, -(v - h / 2) / self.focal, -torch.ones_like(u)], -1) @ self.rot.T
        t = (TABLE_Z - self.pos[2]) / ray[..., 2]  # (B, K) along each ray to the plane
        return (self.pos + t[..., None] * ray)[..., :2]


class ImageEncoder(nn.Module):
    """Three k x k convs (the paper's 3x3, 32 filters, batch norm, ReLU), then spatial soft-argmax feature points."""

    def __init__(self, channels: int, kernel: int = 3, learn_temperature: bool = False):
        super().__init__()
        layers, c_in = [], 3
        for _ in range(3):
            layers += [nn.Conv2d(c_in, channels, kernel, padding=kernel // 2), nn.BatchNorm2d(channels), nn.ReLU()]
            c_in = channels
        self.convs = nn.Sequential(*layers)
        self.points = SpatialSoftArgmax(learn_temperature)

    def forward(self, image: Tensor) -> Tensor:
        return self.points(self.convs(image))  # (B, 2 * channels)


class ProposalPolicy(PreTrainedPolicy):
    """g_theta as a LeRobot policy: `forward` = training loss, `sample` = M sequences in one batch."""

    config_class = ProposalConfig
    name = "gvf_proposal"

    def __init__(self, config: ProposalConfig, dataset_stats: dict | None = None, **kwargs):
        super().__init__(config)
        cfg = config
        self.encoder = ImageEncoder(cfg.conv_channels, cfg.conv_kernel, cfg.point_temperature)
        # The first frame's feature points (and the goal image's), and the task's pixels where the model reads them.
        n_points = 2 * cfg.conv_channels * (2 if cfg.goal_conditioned else 1) + PIXEL_INPUTS[cfg.pixels_input]
        self.g_e = nn.Linear(n_points + cfg.state_dim, cfg.embed_dim)
        # g_a reads a_{t-1}, with pose_input the commanded pose, with points_input the first frame's feature points.
        step_inputs = (cfg.action_dim * (2 if cfg.pose_input else 1) + (n_points if cfg.points_input else 0)
                       + (PIXEL_INPUTS[cfg.pixels_input] if cfg.table_offsets else 0))
        self.g_a = nn.Linear(step_inputs, cfg.embed_dim)
        self.lstm = nn.LSTMCell(cfg.embed_dim, cfg.hidden_dim)
        k, a = cfg.num_components, cfg.action_dim
        self.head = nn.Linear(cfg.hidden_dim, k + 2 * k * a)  # logits, means, log-stds
        if cfg.grasp_weight > 0:  # only then: checkpoints of the paper's model keep their exact parameters
            self.grasp_head = nn.Linear(2 * cfg.conv_channels, GRASP_DIM)
        if cfg.pile_weight > 0:
            self.pile_head = nn.Linear(2 * cfg.conv_channels, 2)
        if cfg.plan_modes > 1:  # p(z | I_1, s_1) from the first embedding, and each mode's offset to it
            self.mode_head = nn.Linear(cfg.embed_dim, cfg.plan_modes)
            self.mode_embed = nn.Embedding(cfg.plan_modes, cfg.embed_dim)
        self.norm = Standardizer(cfg.state_dim, cfg.action_dim)  # set from the dataset by the trainer
        if cfg.table_offsets:  # the scene's camera, saved with the weights: a checkpoint unprojects as it was trained
            self.table_ray = TableRay(cfg.image_shape[1:])
        if dataset_stats is not None:  # LeRobot's make_policy hands the dataset's stats to a new policy
            self.set_normalization(dataset_stats)
        self.reset()

    # ---- LeRobot's policy interface ----------------------------------------------------------------

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self) -> None:
        """Forget the queued actions of select_action (call at the start of an episode)."""
        self._queue: list[Tensor] = []

    def set_normalization(self, stats: dict) -> None:
        """Copy mean/std of observation.state and action from LeRobot dataset stats."""
        self.norm.set(stats)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Mean negative log-likelihood per action step of batch[ACTION_KEY] (B, T, A), or of batch[INTENDED_KEY] where it
        has one (DART demos: the demonstrator's choice after the executed actions before it), given the first frame (over the
        steps that are not padding, where the batch carries PAD_KEY), plus grasp_weight x the grasp-point error and
        pile_weight x the pile-position error where the batch carries GRASP_KEY and PILE_KEY labels."""
        points, embed = self.encode(batch)
        # The labels: the executed actions, or with DART demos what the demonstrator intended (the inputs stay executed).
        actions = self.norm.action(batch.get(INTENDED_KEY, batch[ACTION_KEY]))  # (B, T, A)
        b, z = actions.shape[0], self.config.plan_modes
        # Every mode's teacher-forced rollout in one batch of B*Z (mode-major: row m*B + i is mode m of window i).
        rows = {k: v.repeat(z, *[1] * (v.dim() - 1)) for k, v in batch.items() if k in (ACTION_KEY, STATE_KEY)}
        modes = torch.arange(z, device=embed.device).repeat_interleave(b)  # (B*Z,)
        dists = self.unroll(rows, self.start(embed.repeat(z, 1), modes), points.repeat(z, 1))
        targets = actions.repeat(z, 1, 1)  # (B*Z, T, A)
        # NLL (B*Z, T) with the log|det| of the standardisation: in the units of the data, comparable across models.
        nll = -torch.stack([d.log_prob(targets[:, t]) for t, d in enumerate(dists)], dim=1)
        nll = nll + torch.log(self.norm.action_std).sum()
        # The padded steps follow the real ones: causal, so they change no real step's NLL; they are left out.
        real = (~batch[PAD_KEY]).float() if PAD_KEY in batch else torch.ones_like(nll[:b])  # (B, T)
        if z == 1:
            loss = (nll * real).sum() / real.sum().clamp_min(1.0)
        else:  # the exact marginal over the modes, -log sum_z p(z) p(a_1..T | z), per real step
            seq = -(nll.reshape(z, b, -1) * real).sum(-1) + self.mode_prior(embed).log_softmax(-1).T  # (Z, B)
            loss = -torch.logsumexp(seq, dim=0).sum() / real.sum().clamp_min(1.0)
        out = {"nll": loss.item()}
        image_points = points[:, : 2 * self.config.conv_channels]  # the first frame's (not the goal's): what the heads read
        for name, weight, key, error in (("grasp", self.config.grasp_weight, GRASP_KEY, self.grasp_error),
                                         ("pile", self.config.pile_weight, PILE_KEY, self.pile_error)):
            if weight > 0 and key in batch:
                target = batch[key]
                labelled = ~target.isnan().any(-1)  # (B,) NaN rows must not enter the graph: 0 * NaN is NaN in backward
                if labelled.any():
                    term = error(image_points[labelled], target[labelled]).mean()
                    loss = loss + weight * term
                    out[name] = term.item()
        return loss, out

    def _standard_xy(self, xy: Tensor) -> Tensor:
        """(B, 2) table x, y (data units) standardised like the state's x, y."""
        return (xy - self.norm.state_mean[:2]) / self.norm.state_std[:2]

    def grasp_error(self, points: Tensor, target: Tensor) -> Tensor:
        """Squared error (B,) of the predicted grasp point from the first frame's feature points (B, 2C) against
        target (B, 3) = the fingertips' x, y, yaw at the demo's first grasp (data units).
        x, y are standardised like the state, the yaw compared as (cos 2 yaw, sin 2 yaw)."""
        xy = self._standard_xy(target[:, :2])
        yaw = 2 * target[:, 2:3]
        truth = torch.cat([xy, yaw.cos(), yaw.sin()], dim=-1)  # (B, GRASP_DIM)
        return (self.grasp_head(points) - truth).pow(2).sum(-1)

    @torch.no_grad()
    def predict_grasp(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, 3) the grasp point the auxiliary head reads from the first frame: x, y (data units), yaw in [-pi/2, pi/2)."""
        pred = self.grasp_head(self.encoder(batch[IMAGE_KEY]))  # (B, GRASP_DIM)
        xy = pred[:, :2] * self.norm.state_std[:2] + self.norm.state_mean[:2]
        return torch.cat([xy, 0.5 * torch.atan2(pred[:, 3:4], pred[:, 2:3])], dim=-1)

    def pile_error(self, points: Tensor, target: Tensor) -> Tensor:
        """Squared error (B,) of the predicted pile centroid from the first frame's feature points (B, 2C) against
        target (B, 2), its x, y (data units), both standardised like the state's x, y."""
        return (self.pile_head(points) - self._standard_xy(target)).pow(2).sum(-1)

    @torch.no_grad()
    def predict_pile(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, 2) x, y (data units) of the pile centroid the auxiliary head reads from the first frame."""
        return self.pile_head(self.encoder(batch[IMAGE_KEY])) * self.norm.state_std[:2] + self.norm.state_mean[:2]

    def task_pixels(self, designated: np.ndarray, goal: np.ndarray | None = None) -> Tensor | None:
        """The PIXELS_KEY input (1, P) from the task's designated pixels (K, 2) and their goals (K, 2), (column, row)
        camera pixels; None for a model that reads none (pixels_input="none")."""
        if self.config.pixels_input == "none":
            return None
        if self.config.pixels_input == "task" and goal is None:
            raise ValueError("this model reads the designated pixels' goals too (pixels_input='task'): give goal")
        parts = [designated] + ([goal] if self.config.pixels_input == "task" else [])
        return torch.cat([pixel_coordinates(p, self.config.image_shape[1:]) for p in parts])[None].to(self.norm.state_mean.device)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One sampled sequence (B, T, A) per batch element."""
        return self.sample(batch, num_samples=1, **kwargs)[:, 0]

    @property
    def draws_next(self) -> bool:
        """Whether the next select_action samples a new chunk (its queue is empty): only then does it read its batch."""
        return not self._queue

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Next action: samples a sequence of `horizon` actions and plays it out, then samples again."""
        if self.draws_next:
            self._queue = list(self.predict_action_chunk(batch, **kwargs).unbind(1))
        return self._queue.pop(0)

    # ---- the model ---------------------------------------------------------------------------------

    def encode(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(feature points (B, 2C, or 4C with the goal's, + P with the task's pixels), g_e(I_1, s_1) (B, embed));
        images (B, 3, H, W) in [0, 1], state (B, S)."""
        points = [self.encoder(batch[IMAGE_KEY])]
        if self.config.goal_conditioned:
            points.append(self.encoder(batch[GOAL_KEY]))
        if self.config.pixels_input != "none":
            if PIXELS_KEY not in batch:
                raise KeyError(f"this model reads the task's pixels (pixels_input={self.config.pixels_input!r}): give the batch "
                               f"{PIXELS_KEY!r}, observation_batch(..., pixels=model.task_pixels(designated, goal))")
            points.append(batch[PIXELS_KEY])
        points = torch.cat(points, dim=-1)
        state = self.norm.state(batch[STATE_KEY])
        return points, F.relu(self.g_e(torch.cat([points, state], dim=-1)))

    def mode_prior(self, embed: Tensor) -> Tensor:
        """(B, Z) logits of p(z | I_1, s_1)."""
        return self.mode_head(embed)

    def start(self, embed: Tensor, mode: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """(h_0, c_0) = LSTM(g_e(I_1, s_1) [+ the embedding of mode z (B,)], 0): the first step, whose output is discarded."""
        if self.config.plan_modes > 1:
            embed = embed + self.mode_embed(mode)
        return self.lstm(embed)

    def table_points(self, points: Tensor) -> Tensor | None:
        """(B, P/2, 2) x, y (m) on the table of the task's pixels (the last P entries of `points`) for table_offsets, once
        per rollout (they are the first frame's: the same at every step); None for a model without the option."""
        if not self.config.table_offsets:
            return None
        return self.table_ray(points[:, points.shape[1] - PIXEL_INPUTS[self.config.pixels_input]:])

    def step(self, prev_action: Tensor, hc: tuple[Tensor, Tensor], temperature: float = 1.0, pose: Tensor | None = None,
             points: Tensor | None = None, mode_temperature: float | None = None, table: Tensor | None = None):
        """One LSTM step on g_a(a_{t-1}) (normalised units; with pose_input, also the commanded pose (B, A) in
        data units; with points_input, also the first frame's feature points (B, 2C); with table_offsets, table_points
        (B, P/2, 2)) -> (mixture over a_t, new state)."""
        inputs = [prev_action]
        if self.config.pose_input:
            a = prev_action.shape[-1]
            inputs.append((pose - self.norm.state_mean[:a]) / self.norm.state_std[:a])
        if self.config.points_input:
            inputs.append(points)
        if self.config.table_offsets:  # the task's pixels on the table (table_points), from the fingertips
            offsets = table - pose[:, None, :2]  # (B, P/2, 2) metres
            inputs.append((offsets / self.norm.state_std[:2]).flatten(1))
        h, c = self.lstm(F.relu(self.g_a(torch.cat(inputs, dim=-1))), hc)
        return self.mixture(self.head(h), temperature, mode_temperature), (h, c)

    def mixture(self, out: Tensor, temperature: float = 1.0, mode_temperature: float | None = None) -> MixtureSameFamily:
        """Head output (B, K + 2KA) -> a mixture of K diagonal Gaussians over the normalised action."""
        k, a = self.config.num_components, self.config.action_dim
        logits, mean, log_std = out.split([k, k * a, k * a], dim=-1)
        std = F.softplus(log_std.reshape(-1, k, a)) + self.config.min_std
        # Temperature: sharper (<1) or flatter (>1) component weights and widths; 1 is the model itself.
        # mode_temperature, where given, sets the weights' apart: 1 keeps the demos' spread over modes (a push's
        # direction) while the widths are sharpened (how precisely each mode is followed).
        weights = Categorical(logits=logits / (temperature if mode_temperature is None else mode_temperature))
        components = Independent(Normal(mean.reshape(-1, k, a), std * temperature**0.5), 1)
        return MixtureSameFamily(weights, components)

    def distributions(self, batch: dict[str, Tensor], mode: Tensor | None = None) -> list[MixtureSameFamily]:
        """Teacher-forced p(a_t | a_<t, I_1, s_1 [, z = mode (B,)]) for t = 1..T of batch[ACTION_KEY] (B, T, A)."""
        if mode is None and self.config.plan_modes > 1:
            raise ValueError("a model with plan_modes > 1 has one distribution per mode: give mode (B,)")
        points, embed = self.encode(batch)
        return self.unroll(batch, self.start(embed, mode), points)

    def unroll(self, batch: dict[str, Tensor], hc: tuple[Tensor, Tensor], points: Tensor) -> list[MixtureSameFamily]:
        """The teacher-forced mixtures from the LSTM state after the first frame (and its feature points)."""
        raw = batch[ACTION_KEY]  # (B, T, A) data units
        actions = self.norm.action(raw)
        # Commanded pose before step t: s_1 plus the actions before it (B, T, A).
        pose = batch[STATE_KEY][:, None, : raw.shape[-1]] + torch.cumsum(raw, dim=1) - raw
        prev = torch.zeros_like(actions[:, 0])  # a_0 = 0 marks the start
        table = self.table_points(points)  # (B, P/2, 2) or None
        dists = []
        for t in range(actions.shape[1]):
            dist, hc = self.step(prev, hc, pose=pose[:, t], points=points, table=table)
            dists.append(dist)
            prev = actions[:, t]
        return dists

    @torch.no_grad()
    def sample(self, batch: dict[str, Tensor], num_samples: int, horizon: int | None = None, temperature: float = 1.0,
               generator: torch.Generator | None = None, noise: tuple[Tensor, Tensor] | None = None,
               mode_temperature: float | None = None, prefix: Tensor | None = None) -> Tensor:
        """(B, M, T, A) action sequences (data units): M samples per observation in one batched rollout; `temperature`
        scales the component weights and widths alike, unless `mode_temperature` sets the weights' (see mixture).
        `prefix` (B, P, A), data units: actions already taken from the first frame, fed as in training before the M
        samples continue them (the T steps are the ones after it; for diagnosis: how a model goes on from a demo's start).

        All randomness is drawn up front, `noise` = (uniform (B*M, T) for the component, normal (B*M, T, A)),
        so sample m of a batch equals a single rollout given the m-th slice of the same noise; with plan_modes > 1
        the uniform has one more column, T + 1, whose last entry draws the sequence's mode. Call in
        eval mode (batch norm uses its running statistics).
        """
        horizon = horizon or self.config.horizon
        if prefix is not None and self.config.plan_modes > 1:  # its mode would be drawn blind to the prefix
            raise ValueError("sample(prefix=) needs a model without plan modes: the mode is drawn from the first frame alone, "
                             "before the prefix, so it could contradict what the prefix did")
        points, embed = self.encode(batch)
        b, n, modes = embed.shape[0], embed.shape[0] * num_samples, self.config.plan_modes > 1
        if noise is None:  # (the same stream as before plan_modes existed, for a model without them)
            noise = (torch.rand(n, horizon + modes, generator=generator, device=embed.device),
                     torch.randn(n, horizon, self.config.action_dim, generator=generator, device=embed.device))
        uniform, normal = noise
        if uniform.shape[1] != horizon + modes:
            raise ValueError(f"noise: the uniform needs {horizon + modes} columns (the horizon{' and the mode' if modes else ''}), "
                             f"got {uniform.shape[1]}")
        if modes:  # one mode per sequence, by inverse CDF of p(z | I_1, s_1) at the temperature of the mixture weights
            embed = embed.repeat_interleave(num_samples, 0)  # (B*M, embed)
            logits = self.mode_prior(embed) / (temperature if mode_temperature is None else mode_temperature)
            hc = self.start(embed, self._pick(logits.softmax(-1), uniform[:, horizon]))  # (B*M, H) each
        else:
            hc = tuple(x.repeat_interleave(num_samples, 0) for x in self.start(embed))  # (B*M, H) each
        points = points.repeat_interleave(num_samples, 0)  # (B*M, 2C)
        table = self.table_points(points)  # (B*M, P/2, 2) or None
        prev = torch.zeros(n, self.config.action_dim, device=embed.device)
        pose = batch[STATE_KEY][:, : self.config.action_dim].repeat_interleave(num_samples, 0)  # (B*M, A) commanded, data units
        for taken in (prefix.to(embed.device).repeat_interleave(num_samples, 0).unbind(1) if prefix is not None else ()):  # (B*M, A) each
            _, hc = self.step(prev, hc, pose=pose, points=points, table=table)
            prev, pose = self.norm.action(taken), pose + taken
        out = []
        for t in range(horizon):
            dist, hc = self.step(prev, hc, temperature, pose, points, mode_temperature, table)
            prev = self._draw(dist, uniform[:, t], normal[:, t])  # (B*M, A)
            pose = pose + self.norm.unaction(prev)
            out.append(prev)
        actions = self.norm.unaction(torch.stack(out, dim=1))  # (B*M, T, A)
        return actions.reshape(b, num_samples, horizon, -1)

    @torch.no_grad()
    def sample_near_grasp(self, batch: dict[str, Tensor], num_samples: int, oversample: int, close_height: float,
                          max_delta, **kwargs) -> Tensor:
        """(B, M, T, A): the M of `oversample` * M samples (`sample(**kwargs)`) whose first descent lies nearest the
        grasp point the model's own head reads from the first frame (`predict_grasp`). A sample descends where its
        commanded fingertip height (s_1 plus its actions, each clipped to `max_delta` as the env clips them) first
        falls below `close_height` (the env's reflex height); a sample that never descends ranks last. Nearness is
        the distance in cm plus the yaw gap (mod 180 deg) in units of 10 deg. Needs a model with the grasp head."""
        if self.config.grasp_weight <= 0:
            raise ValueError("sample_near_grasp needs the grasp head: a model trained with --grasp-weight > 0")
        if oversample < 1:
            raise ValueError(f"oversample must be >= 1 (1 = plain sampling), got {oversample}")
        seqs = self.sample(batch, num_samples * oversample, **kwargs)  # (B, N, T, A) data units
        if oversample == 1:
            return seqs
        limit = torch.as_tensor(max_delta, dtype=seqs.dtype, device=seqs.device)
        pose = batch[STATE_KEY][:, None, None, : seqs.shape[-1]] + torch.maximum(torch.minimum(seqs, limit), -limit).cumsum(2)
        low = pose[..., 2] < close_height  # (B, N, T)
        first = low.to(torch.int64).argmax(-1)  # (B, N) the first low step (0 where none)
        at = pose.gather(2, first[..., None, None].expand(-1, -1, 1, pose.shape[-1])).squeeze(2)  # (B, N, A)
        grasp = self.predict_grasp(batch)[:, None]  # (B, 1, 3): x, y, yaw
        gap = torch.remainder(at[..., 3] - grasp[..., 2], torch.pi)
        gap = torch.minimum(gap, torch.pi - gap)  # (B, N) a two-finger grip turned a half turn is the same grip
        score = 100 * (at[..., :2] - grasp[..., :2]).norm(dim=-1) + torch.rad2deg(gap) / 10
        score = score.masked_fill(~low.any(-1), torch.inf)  # (B, N)
        keep = score.argsort(dim=1, stable=True)[:, :num_samples]  # (B, M)
        return seqs.gather(1, keep[..., None, None].expand(-1, -1, *seqs.shape[2:]))

    @staticmethod
    def _pick(probs: Tensor, uniform: Tensor) -> Tensor:
        """(N,) indices drawn from probs (N, K) by inverse CDF of uniform (N,)."""
        cdf = probs.cumsum(-1)  # (N, K)
        return torch.searchsorted(cdf, uniform[:, None].contiguous()).clamp_max(cdf.shape[-1] - 1).squeeze(-1)

    @classmethod
    def _draw(cls, dist: MixtureSameFamily, uniform: Tensor, normal: Tensor) -> Tensor:
        """A sample of the mixture from given noise: component by inverse CDF, then mean + std * normal."""
        k = cls._pick(dist.mixture_distribution.probs, uniform)  # (N,)
        comp = dist.component_distribution.base_dist
        rows = torch.arange(len(k), device=k.device)
        return comp.loc[rows, k] + comp.scale[rows, k] * normal


class ImitationPolicy(ProposalPolicy):
    """The imitation baseline: the proposal network conditioned on the goal image too."""

    config_class = ImitationConfig
    name = "gvf_imitation"


def make_gvf_proposal_pre_post_processors(config: ProposalConfig, dataset_stats: dict | None = None):
    """LeRobot's processors for this model (found here by LeRobot's naming convention; policies/lerobot_processor.py)."""
    from gvf.policies.lerobot_processor import make_processors

    return make_processors(config, dataset_stats)


make_gvf_imitation_pre_post_processors = make_gvf_proposal_pre_post_processors  # the same steps serve both

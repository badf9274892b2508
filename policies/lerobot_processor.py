"""The proposal and imitation models under LeRobot's own scripts (`lerobot-train --policy.type=gvf_imitation`).

LeRobot finds a policy type's parts by naming convention from its config's module (lerobot.policies.factory):
the `<X>Policy` class and `make_<type>_pre_post_processors` (policies/proposal.py holds both and hands the latter
here). Its sampler gives what the paper's model trains on: every frame of a demonstration as a window's start, the
first frame (`observation_delta_indices` [0], so each observation arrives with a time axis of one) and the next
`horizon` actions with `action_is_pad` where the episode ends. The one step added here drops that time axis: the
models read one frame, as `gvf train` and the planner give it.

No normalisation step: the models standardise state and action themselves with buffers in their weights (set from
the dataset's stats when LeRobot's make_policy builds them), so a checkpoint plans in `gvf eval` without LeRobot's
processor files.

What LeRobot's sampler cannot give, so a config that needs it is refused here (`gvf train proposal` gives each):
- the task's pixels (`pixels_input`): the designated pieces' centroid is followed through the privileged object poses
  from the episode's recorded task, not a frame's feature;
- the grasp-point and pile labels (`grasp_weight`, `pile_weight`): the state at the episode's first grasp and the
  moved pieces' centroid look ahead a varying number of frames, which fixed `delta_timestamps` cannot;
- the windows drawn from whole-window starts (`gvf train`'s early share): LeRobot draws every frame alike;
- DART's intended actions as labels: `delta_timestamps` reach only `action` and `observation.*`, and LeRobot's batch
  converter keeps no other key, so the executed actions are learnt.
The checkpoint averaging of `gvf train` is not LeRobot's either; lerobot-train's last checkpoint is the model.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

FRAME_DIMS = {"image": 4, "vector": 2}  # a frame's dims with its batch axis: (B, C, H, W) images, (B, D) vectors


@dataclass
@ProcessorStepRegistry.register(name="gvf_first_frame")
class FirstFrameStep(ObservationProcessorStep):
    """Observations sampled with a time axis of one frame, (B, 1, ...), become (B, ...): the proposal conditions on its
    window's first frame alone. Observations without the axis (an env's, batched) pass unchanged."""

    def observation(self, observation: dict) -> dict:
        return {key: self._first(key, value) for key, value in observation.items()}

    @staticmethod
    def _first(key: str, value):
        if not isinstance(value, Tensor):
            return value
        frame_dims = FRAME_DIMS["image"] if key.startswith("observation.images.") else FRAME_DIMS["vector"]
        if value.dim() == frame_dims + 1 and value.shape[1] == 1:
            return value[:, 0]
        return value

    def transform_features(self, features):
        return features  # a feature's shape is one frame's: unchanged


def refuse_what_lerobot_cannot_sample(config) -> None:
    """A ValueError naming each of `config`'s settings that LeRobot's sampler cannot feed (module docstring)."""
    needs = [f"{name}={value!r}" for name, value, off in (("pixels_input", config.pixels_input, "none"),
                                                         ("grasp_weight", config.grasp_weight, 0.0),
                                                         ("pile_weight", config.pile_weight, 0.0)) if value != off]
    if needs:
        raise ValueError(f"lerobot-train cannot give {config.type} with {', '.join(needs)}: LeRobot's sampler has no task pixels "
                         "or look-ahead grasp and pile labels (gvf's policies/lerobot_processor.py says why); keep them at "
                         "their defaults (pixels_input='none', grasp_weight=0, pile_weight=0) or train with `gvf train "
                         f"{'imitation' if config.goal_conditioned else 'proposal'}`")


def make_processors(config, dataset_stats: dict | None = None):
    """LeRobot's pre- and post-processor pipelines for a gvf proposal or imitation config: rename (none), batch, device,
    first frame in; to the CPU out (the model's actions are in the dataset's units already)."""
    refuse_what_lerobot_cannot_sample(config)
    steps = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, steps.to_device, FirstFrameStep()],
        output_steps=[steps.to_cpu])

"""Acting in the tabletop with any LeRobot policy (ACT, Diffusion, ...) trained by `lerobot-train` on gvf data.

LeRobot's own factory loads it (`get_policy_class(config.type).from_pretrained`) with the pre/post-processors
saved beside it (normalisation from the dataset's stats); each step the camera image and the robot state go in
under the dataset's feature names and one action comes out (the policy queues its own chunks). LeRobot makes every
observation.* feature of a dataset an input, the privileged observation.environment_state included, so a policy
must be trained with `--policy.input_features` naming the cameras and the state only (docs/data.md); one that is not is
refused. The goal camera (demos since manifest format 2) is fed the task's goal image when the policy takes it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from gvf_data.constants import GOAL_KEY, IMAGE_KEY, STATE_KEY, STATE_NAMES
from gvf.policies.factory import ModelError, model_folder
from gvf.policies.proposal import image_batch, observation_batch

INPUTS = (IMAGE_KEY, GOAL_KEY, STATE_KEY)  # what the robot observes; observation.environment_state is privileged
# lerobot-train's --policy.input_features for a gvf dataset (H, W: the image size)
INPUT_FEATURES = ('{' + f'"{IMAGE_KEY}": {{"type": "VISUAL", "shape": [3, H, W]}}, '
                  f'"{GOAL_KEY}": {{"type": "VISUAL", "shape": [3, H, W]}}, '
                  f'"{STATE_KEY}": {{"type": "STATE", "shape": [{len(STATE_NAMES)}]}}' + '}')


def observed_shapes() -> dict[str, tuple[int, ...]]:
    """The shape of each observation the env gives a policy: the camera and the goal image (3, H, W), the state."""
    from gvf_data.env import EnvConfig

    scene = EnvConfig().scene
    return {IMAGE_KEY: (3, scene.height, scene.width), GOAL_KEY: (3, scene.height, scene.width), STATE_KEY: (len(STATE_NAMES),)}


def load_lerobot_policy(path: Path, device: str = "cpu"):
    """(policy, preprocessor, postprocessor) from a folder lerobot-train wrote."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    folder = model_folder(path)
    config = PreTrainedConfig.from_pretrained(folder)
    extra = sorted(set(config.input_features) - set(INPUTS))
    if extra:  # LeRobot makes every observation.* feature an input unless told otherwise
        raise ModelError(f"{folder} was trained with inputs the robot does not observe here ({', '.join(extra)}; "
                         f"observation.environment_state is privileged): retrain with lerobot-train "
                         f"'--policy.input_features={INPUT_FEATURES}' (H, W: the image size)")
    given = observed_shapes()
    wrong = [f"{key} {list(feature.shape)} (the scene gives {list(given[key])})" for key, feature in config.input_features.items()
             if tuple(feature.shape) != given[key]]
    if wrong:
        raise ModelError(f"{folder} was trained on inputs of other shapes than this scene's: {'; '.join(wrong)}; retrain on "
                         f"data collected with the scene's camera ({given[IMAGE_KEY][1]} x {given[IMAGE_KEY][2]}) and state")
    config.device = device
    policy = get_policy_class(config.type).from_pretrained(folder, config=config).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(folder),
                                         preprocessor_overrides={"device_processor": {"device": device}})
    return policy, pre, post


class LeRobotAgent:
    """`act(obs)`: one action of a LeRobot policy for the current frame and state (and the task's goal image, if
    the policy was trained with the goal camera), in the env's units."""

    def __init__(self, loaded, rng: np.random.Generator, goal: np.ndarray | None = None):
        self.policy, self.pre, self.post = loaded
        self.policy.reset()  # no chunk left from another episode
        self.goal = image_batch(goal) if GOAL_KEY in self.policy.config.input_features else None  # converted once
        torch.manual_seed(int(rng.integers(2**62)))  # policies that sample (Diffusion's noise) depend on the run's seed

    @torch.no_grad()
    def act(self, obs) -> np.ndarray:
        action = self.post(self.policy.select_action(self.pre(observation_batch(obs.image, obs.state, self.goal))))  # (1, A)
        return action[0].cpu().numpy().astype(np.float32)

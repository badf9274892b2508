"""gvf's tabletop as a LeRobot env type: `lerobot-eval --env.type=gvf --env.task=TASK --policy.path=DIR`.

LeRobot's scripts import this distribution at start (its name begins with lerobot_env_), which registers `GvfEnv`
as the `gvf` choice of `EnvConfig`. It makes gvf's Gymnasium env (gvf_data/gym_env.py, `gvf/ToolUse-v0`) with LeRobot's
observation names (`pixels/front`, `pixels/goal`, `agent_pos`), which `features_map` maps back to the features a policy
trained on a gvf dataset reads (`observation.images.front`, `observation.images.goal`, `observation.state`). A step's
reward is its progress (the decrease of the pieces' mean distance to their goals, cm), so an episode's `sum_reward` is
the start distance minus the final one, and `success` is gvf's (every designated piece within 5 cm at the end).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE


@EnvConfig.register_subclass("gvf")
@dataclass
class GvfEnv(EnvConfig):
    """A gvf task as a LeRobot env: a suite task by name (`gvf tasks`), or a family drawn around a tool."""

    task: str | None = "choice_one_object"
    """A suite task's name (gvf tasks lists them); ignored with `family`."""
    fps: int = 5
    """The env's control rate (5 Hz, as the datasets)."""
    family: str | None = None
    """A task family (sweep, scrape, wipe, hook) drawn around `tool` or `tool_spec`, instead of a suite task."""
    tool: str | None = None
    """With `family`: a registered tool (gvf objects lists them)."""
    tool_spec: str | None = None
    """With `family`: a tool of your own (JSON/YAML)."""
    height: int = 48
    """Camera image height (pixels): the policy's training data's."""
    width: int = 64
    """Camera image width (pixels)."""
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=lambda: {
        ACTION: ACTION, "agent_pos": OBS_STATE, "pixels/front": f"{OBS_IMAGES}.front", "pixels/goal": f"{OBS_IMAGES}.goal"})

    def __post_init__(self):
        if not self.features:
            image = PolicyFeature(type=FeatureType.VISUAL, shape=(self.height, self.width, 3))
            self.features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,)),
                             "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(5,)),
                             "pixels/front": image, "pixels/goal": image}

    @property
    def package_name(self) -> str:
        return "gvf_data.gym_env"  # importing it registers gvf/ToolUse-v0

    @property
    def gym_id(self) -> str:
        return "gvf/ToolUse-v0"

    @property
    def gym_kwargs(self) -> dict:
        where = ({"family": self.family, "tool": self.tool, "tool_spec": self.tool_spec} if self.family is not None
                 else {"task": self.task})
        return {**where, "height": self.height, "width": self.width, "obs_type": "lerobot"}

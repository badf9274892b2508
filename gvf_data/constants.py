"""The names every layer shares: the dataset's feature keys and the robot's state and action components.

One definition each, imported wherever a dataset, a batch or a model config names a feature (LeRobot's
conventions: `observation.images.<camera>`, `observation.state`, `observation.environment_state`, `action`).
The world's sizes and limits (image size, action limits, workspace) are not here: they are the defaults of
`gvf_data.env.EnvConfig` and `gvf_data.scene.SceneConfig`, and are read from there.
"""

CAMERA = "front"
IMAGE_KEY = f"observation.images.{CAMERA}"
"""The camera frames (video)."""
GOAL_KEY = "observation.images.goal"
"""Demonstrations: the scene with the designated objects at their goals, every frame."""
STATE_KEY = "observation.state"
"""The robot's state (STATE_NAMES)."""
ENV_KEY = "observation.environment_state"
"""Privileged: the grasp flags and every object's pose (for metrics and tracked points, never a model's input)."""
ACTION_KEY = "action"
"""The commanded action (ACTION_NAMES): what the robot was sent."""
INTENDED_KEY = "intended_action"
"""Demonstrations with injected noise (DART): the demonstrator's own choice, before the noise that made `action`. Not
named `action.*`: LeRobot makes every such key an output of its stock policies."""

STATE_NAMES = ("x", "y", "z", "yaw", "opening")
ACTION_NAMES = ("dx", "dy", "dz", "dyaw")

"""The tabletop as a Gymnasium env: `gymnasium.make("gvf/ToolUse-v0", task=NAME)` runs a suite task, and
`make(..., family=FAMILY, tool=NAME | tool_spec=FILE)` a scene of a task family drawn around a tool (your own).

    import gymnasium, gvf_data.gym_env  # importing registers gvf/ToolUse-v0
    env = gymnasium.make("gvf/ToolUse-v0", task="seen_sweep_brush")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

It is the `TabletopEnv` that collects the datasets and that `gvf eval` scores, seen the same way:
- observations are named as the datasets' features: the camera (`observation.images.front`), the goal camera (the
  scene with the designated pieces at their goals, `observation.images.goal`) and the robot state (`observation.state`:
  fingertip x, y, z, yaw and the pads' opening);
  with `obs_type="lerobot"` they are named as LeRobot's envs name theirs (`pixels/front`, `pixels/goal`, `agent_pos`),
  which `lerobot-eval` maps to the same features (the `lerobot_env_gvf` plugin, plugins/);
- the action is the fingertip displacement [dx, dy, dz, dyaw], within `EnvConfig.max_delta` (the env clips as well);
- `info` has the task's metric after every step: `distance_cm` (the designated pieces' mean distance to their goals),
  `distances_cm`, `is_success` (all within 5 cm, LeRobot's key) and `tool_grasped` (a tool was lifted);
- the reward is the step's progress, the decrease of the mean distance in cm, so an episode's return is the start
  distance minus the final one; an episode never terminates early, it is truncated at the task's step budget, as
  `gvf eval` runs it (success is judged on the final state).

A suite task's scene is fixed by its name (`gvf tasks`), so `reset(seed=...)` gives the same scene whatever the seed;
a family's scene is drawn from the seed, the same seed giving the same scene.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium
import numpy as np
from gymnasium import spaces

from gvf_data.constants import GOAL_KEY, IMAGE_KEY, STATE_KEY
from gvf_data.env import EnvConfig, TabletopEnv
from gvf_data.scene import MAX_HALF_OPENING, SceneConfig
from gvf_data.tasks import FAMILIES, TaskInstance, draw_task, evaluate, family_tool_error, get_family, get_task, goal_image
from gvf_data.tools import ObjectSpec, get_object, load_tool_spec

ENV_ID = "gvf/ToolUse-v0"
OBS_TYPES = ("features", "lerobot")  # observation names: the datasets' features, or LeRobot's env convention


def family_tool(family: str, tool: str | None, tool_spec: str | Path | None) -> ObjectSpec:
    """The tool a family's scenes are drawn around, checked (gvf_data.tasks.family_tool_error names why one is refused)."""
    get_family(family)
    if (tool is None) == (tool_spec is None):
        raise ValueError(f"family {family!r} needs one tool: give tool=NAME (gvf objects lists them) or tool_spec=FILE "
                         f"(a tool of your own), not {'both' if tool else 'neither'}")
    spec = get_object(tool) if tool is not None else load_tool_spec(Path(tool_spec))
    if (why := family_tool_error(family, spec)) is not None:
        raise ValueError(why)
    return spec


class ToolUseEnv(gymnasium.Env):
    """One suite task, or a family's scenes around one tool, behind the Gymnasium API (see the module's doc)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, task: str | None = None, family: str | None = None, tool: str | None = None,
                 tool_spec: str | Path | None = None, height: int = 48, width: int = 64, render_mode: str | None = "rgb_array",
                 obs_type: str = "features"):
        if (task is None) == (family is None):
            raise ValueError(f"give task=NAME (a suite task: gvf tasks) or family=FAMILY (one of {', '.join(FAMILIES)}) "
                             f"with a tool, not {'both' if task else 'neither'}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r} is not supported; valid: rgb_array (the camera frame)")
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type {obs_type!r} is not one of {', '.join(OBS_TYPES)}")
        if task is not None and (tool is not None or tool_spec is not None):
            raise ValueError(f"task {task!r} has its own tool; tool= and tool_spec= are for family=")
        self.spec_task = get_task(task) if task is not None else None  # (TaskSpec) fixed scene
        self.tool = family_tool(family, tool, tool_spec) if family is not None else None
        self.family, self.render_mode, self.obs_type = family, render_mode, obs_type
        self._max_episode_steps = self.spec_task.steps if self.spec_task else TaskInstance.steps  # lerobot-eval reads it
        self.world = TabletopEnv(EnvConfig(scene=SceneConfig(height=height, width=width)))
        cfg = self.world.config
        image = spaces.Box(0, 255, (height, width, 3), np.uint8)
        (x0, x1), (y0, y1), (z0, z1) = cfg.workspace
        # the measured fingertips may pass their clipped target by a little (servo overshoot, contact): 5 cm of margin
        low = np.array([x0 - 0.05, y0 - 0.05, z0 - 0.05, -np.pi - 0.5, -0.01], np.float32)
        high = np.array([x1 + 0.05, y1 + 0.05, z1 + 0.05, np.pi + 0.5, 2 * MAX_HALF_OPENING + 0.01], np.float32)
        state = spaces.Box(low, high, dtype=np.float32)
        self.observation_space = (spaces.Dict({IMAGE_KEY: image, GOAL_KEY: image, STATE_KEY: state}) if obs_type == "features" else
                                  spaces.Dict({"pixels": spaces.Dict({"front": image, "goal": image}), "agent_pos": state}))
        limit = np.asarray(cfg.max_delta, np.float32)
        self.action_space = spaces.Box(-limit, limit, dtype=np.float32)
        self.task: TaskInstance | None = None

    def _draw(self) -> TaskInstance:
        if self.spec_task is not None:
            return self.spec_task.instance()
        return draw_task(self.family, self.tool, self.np_random)  # seeded by reset(seed=...)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.task = self._draw()
        obs = self.world.reset(self.task.layout, self.task.allowed_region)
        self.goal = goal_image(self.task, self.world)
        self.steps = 0
        info = self._info()
        self.distance = info["distance_cm"]
        return self._observation(obs), info

    def step(self, action):
        if self.task is None:
            raise RuntimeError("call reset() before step()")
        obs = self.world.step(np.asarray(action, dtype=np.float64))
        self.steps += 1
        info = self._info()
        progress, self.distance = self.distance - info["distance_cm"], info["distance_cm"]
        return self._observation(obs), progress, False, self.steps >= self.task.steps, info

    def _observation(self, obs) -> dict:
        state = obs.state.astype(np.float32)  # new arrays every call
        if self.obs_type == "lerobot":
            return {"pixels": {"front": obs.image, "goal": self.goal.copy()}, "agent_pos": state}
        return {IMAGE_KEY: obs.image, GOAL_KEY: self.goal.copy(), STATE_KEY: state}

    def _info(self) -> dict:
        metric = evaluate(self.world.object_positions(), self.task)
        return {"distance_cm": metric["mean_distance_cm"], "distances_cm": metric["distances_cm"],
                "is_success": metric["success"], "tool_grasped": self.world.tool_lifted, "steps": self.steps,
                "budget": self.task.steps, "family": self.task.family}

    def render(self):
        return self.world.render() if self.render_mode == "rgb_array" else None

    def close(self):
        self.world.close()


if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point="gvf_data.gym_env:ToolUseEnv")

"""The tabletop environment: a Cartesian gripper with a grasp reflex, stepped at 5 Hz, seen by one camera.

Action = fingertip displacement [dx, dy, dz, dyaw] (m, m, m, rad), clipped to `EnvConfig.max_delta`, added
to the servo target, and the target is kept inside the workspace box and the task's allowed region.
State = [x, y, z, yaw, opening]: the measured fingertip point, its yaw and the gap between the pads.

The grasp reflex (as in visual foresight): the fingers close by themselves as soon as the fingertips
come below `reflex_close_height`; they stay closed while the hand is low or holds something, and open
again once the hand is lifted above `reflex_open_height` with nothing in it.

`environment_state` is privileged (evaluation and viewing only, never a model input): two reflex flags,
then one slot per object [present, x, y, z, qw, qx, qy, qz], tools first.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np

from gvf_data.scene import FINGER_HALF_LENGTH, FINGER_OUTER, MAX_HALF_OPENING, Layout, SceneConfig, body_name, build_model

SLOT_FIELDS = ("present", "x", "y", "z", "qw", "qx", "qy", "qz")
REFLEX_WATCH_MARGIN = 0.005  # m: a control step that stays this far above the reflex height is stepped in one call
N_FLAGS = 2  # environment_state starts with reflex_closed and holding, then the object slots


def world_differences(recorded: dict, current: dict, prefix: str = "") -> list[str]:
    """'field: recorded vs current' for every (dotted) field where two EnvConfig records differ."""
    out = []
    for key in sorted(set(recorded) | set(current)):
        a, b = recorded.get(key), current.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += world_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a!r} vs {b!r}")
    return out


def env_slots(env_state: np.ndarray) -> np.ndarray:
    """(..., E) environment states -> (..., n_slots, len(SLOT_FIELDS)) object slots (tools first, then items)."""
    env_state = np.asarray(env_state)
    return env_state[..., N_FLAGS:].reshape(*env_state.shape[:-1], -1, len(SLOT_FIELDS))


@dataclass(frozen=True)
class EnvConfig:
    """Robot, control and observation settings shared by every episode of a dataset."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    """Physics, camera and image size."""
    control_hz: float = 5.0
    """Control (and recording) rate; the paper records at 5 Hz."""
    max_delta: tuple[float, float, float, float] = (0.05, 0.05, 0.05, 0.4)
    """Largest |dx|, |dy|, |dz| (m) and |dyaw| (rad) per control step; larger actions are clipped."""
    workspace: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] = ((-0.28, 0.28), (-0.22, 0.22), (0.006, 0.20))
    """Box the fingertip target stays in: x, y, z ranges (m); z = 0 is the table top. The fingertips keep 6 mm
    above the table (as a real gripper keeps a margin): a 5 mm crumb is out of their reach, not of a tool's."""
    reflex_close_height: float = 0.014
    """The reflex closes the fingers when the fingertips are below this height (m)."""
    reflex_open_height: float = 0.05
    """An empty closed hand reopens once its fingertips rise above this height (m)."""
    lift_height: float = 0.02
    """An object held by both fingers and raised this far above its resting height counts as lifted (m)."""
    max_tools: int = 2
    """Tool slots in environment_state."""
    max_objects: int = 8
    """Household and clutter slots in environment_state."""

    def __post_init__(self):
        substeps = 1.0 / (self.control_hz * self.scene.timestep)
        if self.control_hz <= 0 or abs(substeps - round(substeps)) > 1e-6:
            raise ValueError(f"control_hz {self.control_hz} must divide the physics rate 1/{self.scene.timestep} s into whole substeps")
        if len(self.max_delta) != 4 or any(d <= 0 for d in self.max_delta):
            raise ValueError(f"max_delta needs 4 positive limits (dx, dy, dz, dyaw), got {self.max_delta}")
        if any(lo >= hi for lo, hi in self.workspace):
            raise ValueError(f"workspace ranges must be (low, high) with low < high, got {self.workspace}")
        if not 0 < self.reflex_close_height < self.reflex_open_height:
            raise ValueError("need 0 < reflex_close_height < reflex_open_height")
        if self.max_tools < 1 or self.max_objects < 0:
            raise ValueError("max_tools must be >= 1 and max_objects >= 0")

    def record(self) -> dict:
        """This world as JSON (nested dicts and lists): saved with every dataset and model, compared by eval and plan."""
        return json.loads(json.dumps(asdict(self)))

    @property
    def substeps(self) -> int:
        return round(1.0 / (self.control_hz * self.scene.timestep))

    @property
    def env_state_names(self) -> list[str]:
        slots = [f"tool{i}" for i in range(self.max_tools)] + [f"object{i}" for i in range(self.max_objects)]
        return ["reflex_closed", "holding"] + [f"{s}.{f}" for s in slots for f in SLOT_FIELDS]


@dataclass
class Observation:
    """What the robot sees (image, state) and what only evaluation may see (env_state)."""

    image: np.ndarray
    """(H, W, 3) uint8 camera image."""
    state: np.ndarray
    """(5,) float32 [x, y, z, yaw, opening]."""
    env_state: np.ndarray
    """(2 + 8 * slots,) float32 privileged state, see EnvConfig.env_state_names."""


class TabletopEnv:
    """One scene at a time; `reset(layout)` rebuilds the model, `step(action)` advances one control step."""

    def __init__(self, config: EnvConfig | None = None):
        self.config = config or EnvConfig()
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self._renderer: mujoco.Renderer | None = None

    # ---- episode life cycle -------------------------------------------------------------------------

    def reset(self, layout: Layout, allowed_region: tuple[float, float, float, float] | None = None) -> Observation:
        """Build the scene of `layout`; `allowed_region` = (xmin, xmax, ymin, ymax) further limits the hand."""
        cfg = self.config
        if len(layout.tools) > cfg.max_tools or len(layout.items) > cfg.max_objects:
            raise ValueError(f"layout has {len(layout.tools)} tools and {len(layout.items)} other objects; "
                             f"the env has slots for {cfg.max_tools} and {cfg.max_objects}")
        self.close()
        self.layout, self.allowed_region = layout, allowed_region
        self.model = build_model(cfg.scene, layout)
        self.data = mujoco.MjData(self.model)
        self._renderer = mujoco.Renderer(self.model, cfg.scene.height, cfg.scene.width)
        self._ids()
        self.reflex_closed = False
        self.data.qpos[self._finger_q] = MAX_HALF_OPENING
        self.target = self._clip_target(np.asarray(layout.hand_start, dtype=np.float64))
        self.data.qpos[self._hand_q] = self.target
        self._apply_controls()
        mujoco.mj_forward(self.model, self.data)  # without it the first render is black
        self.rest_z = self.data.xpos[self._obj_bodies, 2].copy()
        self.holding: int | None = None  # index into layout.objects of a lifted object, if any
        self.ever_lifted: int | None = None
        return self.observe()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def _ids(self) -> None:
        m = self.model
        self._hand_q = np.array([m.joint(n).qposadr[0] for n in ("hand_x", "hand_y", "hand_z", "hand_yaw")])
        self._finger_q = np.array([m.joint(n).qposadr[0] for n in ("finger_left", "finger_right")])
        self._hand_act = np.array([m.actuator(n).id for n in ("hand_x", "hand_y", "hand_z", "hand_yaw")])
        self._finger_act = np.array([m.actuator(n).id for n in ("finger_left", "finger_right")])
        self._obj_bodies = np.array([m.body(body_name(i, p.spec)).id for i, p in enumerate(self.layout.objects)], dtype=int)
        self._finger_bodies = (m.body("finger_left").id, m.body("finger_right").id)

    # ---- control ------------------------------------------------------------------------------------

    def step(self, action: np.ndarray) -> Observation:
        """Apply one clipped displacement for 1/control_hz seconds, with the grasp reflex running."""
        self.advance(action)
        return self.observe()

    def advance(self, action: np.ndarray) -> None:
        """`step` without the observation (no rendering): for planners that only need where things went."""
        cfg = self.config
        action = np.clip(np.asarray(action, dtype=np.float64), -np.asarray(cfg.max_delta), cfg.max_delta)
        self.target = self._clip_target(self.target + action)
        self._apply_controls()
        z = self.data.qpos[self._hand_q[2]]
        if self.reflex_closed or min(z, self.target[2]) > cfg.reflex_close_height + REFLEX_WATCH_MARGIN:
            # Nothing can trigger the reflex during this step: the servo never dips below the lower of where
            # the hand is and where it goes (measured: 0.0 mm). One call for the step: 2-4x faster, and the
            # GIL is released for the whole step, so the oracle's threads run side by side.
            mujoco.mj_step(self.model, self.data, cfg.substeps)
        else:
            for _ in range(cfg.substeps):
                mujoco.mj_step(self.model, self.data)
                # The reflex watches every physics step: a fast descent must not pass the threshold unseen.
                if not self.reflex_closed and self.data.qpos[self._hand_q[2]] < cfg.reflex_close_height:
                    self.reflex_closed = True
                    self._apply_controls()
        self._update_grasp()
        if self.reflex_closed and self.holding is None and self.data.qpos[self._hand_q[2]] > cfg.reflex_open_height:
            self.reflex_closed = False
            self._apply_controls()

    def _clip_target(self, target: np.ndarray) -> np.ndarray:
        (x0, x1), (y0, y1), (z0, z1) = self.config.workspace
        if self.allowed_region is not None:
            # The whole hand stays in the region, not only the point between the fingertips: open fingers
            # reach 5.7 cm to each side, so the region shrinks by the fingers' footprint at the target's yaw.
            half_open = float(np.mean(self.data.qpos[self._finger_q])) if self.reflex_closed else MAX_HALF_OPENING
            c, s = abs(np.cos(target[3])), abs(np.sin(target[3]))
            across, along = half_open + FINGER_OUTER, FINGER_HALF_LENGTH  # along the hand's y and x axes
            hx, hy = s * across + c * along, c * across + s * along
            ax0, ax1, ay0, ay1 = self.allowed_region
            x0, x1, y0, y1 = max(x0, ax0 + hx), min(x1, ax1 - hx), max(y0, ay0 + hy), min(y1, ay1 - hy)
        out = target.copy()
        out[:3] = np.clip(target[:3], [x0, y0, z0], [x1, y1, z1])
        out[3] = np.clip(target[3], -np.pi, np.pi)
        return out

    def _apply_controls(self) -> None:
        self.data.ctrl[self._hand_act] = self.target
        self.data.ctrl[self._finger_act] = 0.0 if self.reflex_closed else MAX_HALF_OPENING

    def _update_grasp(self) -> None:
        """Which object (if any) is pinched by both fingers and raised above its resting height."""
        d = self.data
        pinched = self.touching(self._finger_bodies[0]) & self.touching(self._finger_bodies[1])
        self.holding = None
        if self.reflex_closed:
            for i, body in enumerate(self._obj_bodies):
                if body in pinched and d.xpos[body, 2] - self.rest_z[i] > self.config.lift_height:
                    self.holding = i
                    if self.ever_lifted is None:
                        self.ever_lifted = i
                    break

    def touching(self, body: int) -> set[int]:
        """Ids of the MuJoCo bodies in contact with `body` now."""
        pairs = self.model.geom_bodyid[self.data.contact.geom[: self.data.ncon]].reshape(-1, 2)  # (ncon, 2) bodies in contact
        return set(pairs[pairs[:, 0] == body, 1].tolist()) | set(pairs[pairs[:, 1] == body, 0].tolist())

    @property
    def tool_lifted(self) -> bool:
        """Whether the first object lifted this episode is a tool (what 'the tool was grasped' means everywhere)."""
        return self.ever_lifted is not None and self.layout.objects[self.ever_lifted].spec.kind == "tool"

    # ---- observation --------------------------------------------------------------------------------

    def observe(self) -> Observation:
        return Observation(self.render(), self.robot_state(), self.env_state())

    def hand_pose(self) -> np.ndarray:
        """(4,) float64 x, y, z, yaw of the fingertips (the hand's joint positions)."""
        return np.array(self.data.qpos[self._hand_q])

    def robot_state(self) -> np.ndarray:
        """(5,) the fingertips' x, y, z, yaw and the opening: what observation.state holds."""
        opening = 2.0 * float(np.mean(self.data.qpos[self._finger_q]))
        return np.array([*self.hand_pose(), opening], dtype=np.float32)

    def body_pose(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World position (3,), rotation (3, 3) and quaternion (4,) of the layout's object `index` (privileged)."""
        body = self._obj_bodies[index]
        return self.data.xpos[body].copy(), self.data.xmat[body].reshape(3, 3).copy(), self.data.xquat[body].copy()

    def render(self) -> np.ndarray:
        self._renderer.update_scene(self.data, camera="front")
        return self._renderer.render().copy()

    def env_state(self) -> np.ndarray:
        cfg, d = self.config, self.data
        slots = np.zeros((cfg.max_tools + cfg.max_objects, len(SLOT_FIELDS)), dtype=np.float32)
        n_tools = 0
        n_items = 0
        for i, place in enumerate(self.layout.objects):
            body = self._obj_bodies[i]
            if place.spec.kind == "tool":
                slot, n_tools = n_tools, n_tools + 1
            else:
                slot, n_items = cfg.max_tools + n_items, n_items + 1
            slots[slot] = [1.0, *d.xpos[body], *d.xquat[body]]
        flags = [float(self.reflex_closed), float(self.holding is not None)]
        return np.concatenate([np.asarray(flags, dtype=np.float32), slots.reshape(-1)])

    def object_positions(self) -> np.ndarray:
        """(n_objects, 3) world positions of the layout's objects, in layout order."""
        return self.data.xpos[self._obj_bodies].copy()

    def object_body(self, index: int) -> int:
        """The MuJoCo body id of the layout's object `index` (for `touching` and MjData's per-body arrays)."""
        return int(self._obj_bodies[index])

    def object_qpos_address(self, index: int) -> int:
        """Where the layout's object `index`'s free joint starts in qpos (x, y, z, then its quaternion)."""
        return int(self.model.jnt_qposadr[self.model.body_jntadr[self._obj_bodies[index]]])

    def object_centres(self) -> np.ndarray:
        """(n_objects, 3) world positions of each object's centre (ObjectSpec.centre in its body frame), layout order."""
        d = self.data
        return np.array([d.xpos[b] + d.xmat[b].reshape(3, 3) @ o.spec.centre()
                         for b, o in zip(self._obj_bodies, self.layout.objects)]).reshape(-1, 3)

    def render_arrangement(self, positions: dict[int, tuple[float, float]]) -> np.ndarray:
        """The camera image with objects (layout index -> world x, y) moved there; the state is left as it was.

        Used for goal images (the imitation baseline is conditioned on one)."""
        snap = self.snapshot()
        try:
            for index, xy in positions.items():
                adr = self.object_qpos_address(index)
                self.data.qpos[adr:adr + 2] = xy
            mujoco.mj_forward(self.model, self.data)
            return self.render()
        finally:
            self.restore(snap)

    # ---- exact save / restore (a planner's oracle branches from the current state) -------------------

    def snapshot(self) -> dict:
        """Everything that determines the future: MuJoCo's whole data and the controller's own state."""
        # The whole MjData, not mj_getState's integration state: which bodies sleep (and how soon the awake
        # ones may) is not part of that state, yet decides the future; a branch restored from it drifts.
        physics = mujoco.MjData(self.model)
        mujoco.mj_copyData(physics, self.model, self.data)
        return {"physics": physics, "target": self.target.copy(), "reflex_closed": self.reflex_closed,
                "holding": self.holding, "ever_lifted": self.ever_lifted, "rest_z": self.rest_z.copy()}

    def restore(self, snap: dict) -> None:
        """Return to a snapshot taken in this env or in another env reset with the same layout."""
        mujoco.mj_copyData(self.data, self.model, snap["physics"])
        self.target, self.reflex_closed = snap["target"].copy(), snap["reflex_closed"]
        self.holding, self.ever_lifted, self.rest_z = snap["holding"], snap["ever_lifted"], snap["rest_z"].copy()
        self._apply_controls()
        mujoco.mj_forward(self.model, self.data)

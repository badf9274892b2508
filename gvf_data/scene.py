"""The tabletop scene, built in code with MjSpec: table, Cartesian two-finger gripper, objects, camera.

`SceneConfig` holds what is fixed across episodes (physics, camera, sizes); `Layout` holds what varies
(which objects, where); `build_model(config, layout)` turns both into a compiled MjModel. Contact settings
follow measurements of a grasped rake's slip: elliptic cones, impratio 10 and stiff, high-priority finger
pads, so a grasped thin tool is held by friction (no weld) and keeps its pose in the hand while sweeping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from gvf_data.tools import ObjectSpec, Part

FINGER_LENGTH = 0.07  # m: from the fingertips (the hand frame origin) to the palm
MAX_HALF_OPENING = 0.045  # m: each finger slides this far out; the gap opens to 9 cm
FINGER_OUTER = 0.012  # m: from a finger's joint position to its outer face (across the gap)
FINGER_HALF_LENGTH = 0.011  # m: half the fingers' (and pads') extent along the hand's x axis
TABLE_HALF = (0.40, 0.32)  # m: the table top is 80 x 64 cm, top surface at z = 0
TIMESTEP_RANGE = (0.0005, 0.01)  # s: the physics steps a scene accepts


@dataclass(frozen=True)
class SceneConfig:
    """What stays the same across episodes of a dataset."""

    height: int = 48
    """Camera image height in pixels."""
    width: int = 64
    """Camera image width in pixels."""
    camera_pos: tuple[float, float, float] = (0.0, -0.48, 0.56)
    """Camera position (m); it looks down at the table at an angle."""
    camera_target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Point the camera looks at (m)."""
    fovy: float = 38.0
    """Vertical field of view (degrees); 38 frames the placement region with the workspace edges at the borders."""
    timestep: float = 0.002
    """Physics step (s)."""
    hand_kp: float = 2000.0
    """Stiffness of the x/y/z position servos (N/m)."""
    hand_kv: float = 80.0
    """Damping of the x/y/z servos (N s/m)."""
    grip_force: float = 20.0
    """Finger force limit (N); fingers are commanded fully closed so the grip equals this limit."""
    sleep: bool = True
    """MuJoCo's sleeping: a body at rest stops being simulated until something touches it. A pile of crumbs
    nobody touches then costs nothing: a control step of a pile scene is several times faster, which is
    what makes the sim oracle's M = 100 replans affordable."""

    def __post_init__(self):
        if not (8 <= self.height <= 1024 and 8 <= self.width <= 1024):
            raise ValueError(f"image size {self.height}x{self.width} is out of range; height and width must be 8..1024 pixels")
        if not 10 <= self.fovy <= 120:
            raise ValueError(f"fovy {self.fovy} must be between 10 and 120 degrees")
        if not TIMESTEP_RANGE[0] <= self.timestep <= TIMESTEP_RANGE[1]:
            raise ValueError(f"timestep {self.timestep} must be between {TIMESTEP_RANGE[0]} and {TIMESTEP_RANGE[1]} s")
        if self.grip_force <= 0 or self.hand_kp <= 0 or self.hand_kv < 0:
            raise ValueError("grip_force and hand_kp must be positive, hand_kv non-negative")


@dataclass(frozen=True)
class Placement:
    """One object of a layout, lying on the table."""

    spec: ObjectSpec
    """What the object is."""
    xy: tuple[float, float]
    """Position of the object frame on the table (m)."""
    yaw: float
    """Rotation about the vertical (rad)."""


@dataclass(frozen=True)
class Layout:
    """What varies per episode: the objects, where they lie, and where the hand starts."""

    objects: tuple[Placement, ...]
    """Tools first, then household items and clutter."""
    hand_start: tuple[float, float, float, float] = (0.0, -0.10, 0.12, 0.0)
    """Initial fingertip position (m) and yaw (rad)."""
    markers: tuple[Part, ...] = ()
    """Visual-only decorations on the table (goal areas); they never collide."""

    @property
    def tools(self) -> list[Placement]:
        return [p for p in self.objects if p.spec.kind == "tool"]

    @property
    def items(self) -> list[Placement]:
        return [p for p in self.objects if p.spec.kind != "tool"]


def body_name(index: int, spec: ObjectSpec) -> str:
    """MuJoCo body name of the index-th object of a layout."""
    return f"obj{index}_{spec.name}"


def build_model(config: SceneConfig, layout: Layout) -> mujoco.MjModel:
    """Compile the scene for one layout."""
    spec = mujoco.MjSpec()
    spec.modelname = "gvf_tabletop"
    _physics(spec, config)
    _table(spec)
    _camera(spec, config)
    _gripper(spec, config)
    for i, place in enumerate(layout.objects):
        _add_object(spec, i, place)
    for j, part in enumerate(layout.markers):
        _add_part(spec.worldbody, part, f"marker{j}", collide=False)
    return spec.compile()


def _physics(spec: mujoco.MjSpec, config: SceneConfig) -> None:
    spec.option.timestep = config.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC  # pyramidal cones let a thin tool slip 66 mm (measured)
    spec.option.impratio = 10
    if config.sleep:
        spec.option.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    # CPU rendering: shadows and multisampling cost 40x in frame rate (measured); neither helps a 48x64 image.
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.headlight.ambient = [0.45, 0.45, 0.45]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]


def _table(spec: mujoco.MjSpec) -> None:
    world = spec.worldbody
    world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[*TABLE_HALF, 0.02], pos=[0, 0, -0.02],
                   rgba=[0.62, 0.58, 0.52, 1], friction=[0.6, 0.005, 0.0001])
    # Darker floor far below, so the table edge is visible.
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1], pos=[0, 0, -0.75], rgba=[0.25, 0.25, 0.28, 1])
    world.add_light(name="top", pos=[0, 0, 1.5], dir=[0, 0.2, -1], diffuse=[0.5, 0.5, 0.5], castshadow=False)


def _camera(spec: mujoco.MjSpec, config: SceneConfig) -> None:
    pos, target = np.asarray(config.camera_pos), np.asarray(config.camera_target)
    forward = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    # MuJoCo cameras look along their -z axis, with +y up in the image.
    spec.worldbody.add_camera(name="front", pos=pos.tolist(), fovy=config.fovy,
                              quat=_quat(np.stack([right, up, -forward], axis=1)))


def _gripper(spec: mujoco.MjSpec, config: SceneConfig) -> None:
    """A Cartesian hand: slide x/y/z + yaw hinge, two fingers on slide joints, gravity compensated.

    The hand frame origin is the point between the fingertips, so the x/y/z joint values are the
    fingertip position in the world.
    """
    hand = spec.worldbody.add_body(name="hand", pos=[0, 0, 0], gravcomp=1)
    hand.mass, hand.inertia, hand.explicitinertial = 0.6, [0.003, 0.003, 0.003], True
    for axis, name in (([1, 0, 0], "hand_x"), ([0, 1, 0], "hand_y"), ([0, 0, 1], "hand_z")):
        hand.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis, armature=0.1, damping=5)
    hand.add_joint(name="hand_yaw", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], armature=0.01, damping=0.5)
    hand.add_site(name="tip", pos=[0, 0, 0], size=[0.004, 0, 0], rgba=[1, 0, 0, 0])
    hand.add_geom(name="palm", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.015, 0.062, 0.01], pos=[0, 0, FINGER_LENGTH + 0.01],
                  rgba=[0.25, 0.25, 0.3, 1])
    hand.add_geom(name="wrist", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.012, 0.015], pos=[0, 0, FINGER_LENGTH + 0.035],
                  rgba=[0.35, 0.35, 0.4, 1], contype=0, conaffinity=0)
    for name, sign in (("left", 1), ("right", -1)):
        finger = hand.add_body(name=f"finger_{name}", gravcomp=1)
        finger.mass, finger.inertia, finger.explicitinertial = 0.05, [1e-5, 1e-5, 1e-5], True
        finger.add_joint(name=f"finger_{name}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, sign, 0],
                         range=[0, MAX_HALF_OPENING], armature=0.01, damping=2)
        finger.add_geom(name=f"finger_{name}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.01, 0.004, FINGER_LENGTH / 2],
                        pos=[0, sign * (FINGER_OUTER - 0.004), FINGER_LENGTH / 2], rgba=[0.3, 0.3, 0.35, 1])
        # Pads: stiff, soft-contact-free, condim 4 (torsional friction) and priority over the tool's
        # contact parameters; these took the slip of a grasped rake from 13 mm to 3.5 mm (measured).
        finger.add_geom(name=f"pad_{name}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[FINGER_HALF_LENGTH, 0.002, 0.014],
                        pos=[0, sign * 0.002, 0.014], rgba=[0.1, 0.1, 0.1, 1], condim=4, friction=[1.5, 0.02, 0.001],
                        solref=[0.004, 1], solimp=[0.95, 0.99, 0.001, 0.5, 2], priority=1)
        spec.add_exclude(bodyname1="hand", bodyname2=f"finger_{name}")
    spec.add_exclude(bodyname1="finger_left", bodyname2="finger_right")

    for name in ("hand_x", "hand_y", "hand_z"):
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=config.hand_kp, kv=config.hand_kv)
        act.forcelimited, act.forcerange = True, [-150, 150]
    yaw = spec.add_actuator(name="hand_yaw", target="hand_yaw", trntype=mujoco.mjtTrn.mjTRN_JOINT)
    yaw.set_to_position(kp=40.0, kv=3.0)
    for name in ("left", "right"):
        act = spec.add_actuator(name=f"finger_{name}", target=f"finger_{name}", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        # kp x (any gap) exceeds the force range, so a closed grip pushes with exactly grip_force.
        act.set_to_position(kp=4000.0, kv=30.0)
        act.forcelimited, act.forcerange = True, [-config.grip_force, config.grip_force]


def _add_object(spec: mujoco.MjSpec, index: int, place: Placement) -> None:
    obj = place.spec
    body = spec.worldbody.add_body(name=body_name(index, obj), pos=[*place.xy, obj.rest_height() + 0.0005],
                                   quat=[math.cos(place.yaw / 2), 0, 0, math.sin(place.yaw / 2)])
    body.add_freejoint(name=body_name(index, obj))
    total = sum(p.volume() for p in obj.parts)
    for j, part in enumerate(obj.parts):
        _add_part(body, part, f"{body_name(index, obj)}_p{j}", mass=obj.mass * part.volume() / total, friction=obj.friction)


def _quat(rotation: np.ndarray) -> list[float]:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rotation, dtype=np.float64).reshape(9))
    return quat.tolist()


def _add_part(body, part: Part, name: str, mass: float | None = None, friction: float = 0.8, collide: bool = True) -> None:
    kind = {"box": mujoco.mjtGeom.mjGEOM_BOX, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
            "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE}[part.type]
    size = list(part.size) + [0.0] * (3 - len(part.size))
    geom = body.add_geom(name=name, type=kind, size=size, pos=list(part.pos), rgba=list(part.rgba),
                         friction=[friction, 0.005, 0.0001])
    geom.quat = _quat(part.rotation())
    if mass is not None:
        geom.mass = mass
    if not collide:
        geom.contype, geom.conaffinity = 0, 0

"""Objects of the tabletop: tools (train / novel), household items and clutter, in one registry.

Every object is a rigid body made of primitive parts (box, capsule, cylinder; spheres for items) lying
flat on the table. Coordinates are in the object's own frame, metres; `euler` is in degrees (MuJoCo's
default intrinsic xyz sequence). `size` follows MuJoCo: box = 3 half-extents, capsule/cylinder =
[radius, half-length] along the part's local z axis, sphere = [radius].

Tools name one part as the handle: the part a person (the scripted demonstrator) grasps. A user adds
a tool of their own with a JSON or YAML file (`load_tool_spec`), validated with messages that say what
to fix. The registry's lookups (`get_object`, `resolve_tools`) list the valid names on a miss.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PART_TYPES = {"box": 3, "capsule": 2, "cylinder": 2, "sphere": 1}  # type -> number of size values
KINDS = ("tool", "household", "clutter")
SPLITS = ("train", "novel", "custom", "none")
MAX_TOOL_EXTENT = 0.40  # m: a tool must fit in the workspace (and the camera's view)
MAX_HANDLE_WIDTH = 0.07  # m: the gripper opens to 9 cm; leave room for the fingers


class SpecError(ValueError):
    """A malformed object specification; the message says which field and what is valid."""


@functools.lru_cache(maxsize=4096)
def _euler_rotation(euler: tuple[float, float, float]) -> np.ndarray:
    """Part.rotation's matrix, made once per angle triple (scene drawing asks for it ~10^5 times)."""
    r = np.eye(3)
    for axis, deg in zip(range(3), euler):
        c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        m = np.eye(3)
        i, j = (axis + 1) % 3, (axis + 2) % 3  # cyclic order keeps every elementary rotation right-handed
        m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
        r = r @ m
    return r


@functools.lru_cache(maxsize=4096)
def _bounds(parts: tuple[Part, ...]) -> tuple[np.ndarray, np.ndarray]:
    """ObjectSpec.bounds of these parts, made once per object (the scene drawer asks for it at every placement try)."""
    lo = np.min([np.asarray(p.pos) - p.half_extent() for p in parts], axis=0)
    hi = np.max([np.asarray(p.pos) + p.half_extent() for p in parts], axis=0)
    return lo, hi


@dataclass(frozen=True)
class Part:
    """One primitive of an object."""

    type: str
    """Primitive: box, capsule, cylinder or sphere."""
    size: tuple[float, ...]
    """MuJoCo size: box half-extents (3), capsule/cylinder [radius, half-length] (2), sphere [radius]."""
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Centre in the object frame (m)."""
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Orientation in the object frame, degrees, intrinsic xyz."""
    rgba: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)
    """Colour, each channel in [0, 1]."""

    def __post_init__(self):
        if self.type not in PART_TYPES:
            raise SpecError(f"part type {self.type!r} is unknown; valid types: {', '.join(PART_TYPES)}")
        n = PART_TYPES[self.type]
        if len(self.size) != n or not all(_finite(s) and s > 0 for s in self.size):
            raise SpecError(f"a {self.type} part needs size = {n} positive numbers (MuJoCo convention), got {list(self.size)}")
        for name, value, length in (("pos", self.pos, 3), ("euler", self.euler, 3), ("rgba", self.rgba, 4)):
            if len(value) != length or not all(_finite(v) for v in value):
                raise SpecError(f"part {name} needs {length} finite numbers, got {list(value)}")
        if not all(0.0 <= c <= 1.0 for c in self.rgba):
            raise SpecError(f"part rgba values must lie in [0, 1], got {list(self.rgba)}")

    def rotation(self) -> np.ndarray:
        """3x3 rotation of the part in the object frame (intrinsic xyz Euler, degrees)."""
        return _euler_rotation(tuple(self.euler)).copy()

    def half_extent(self) -> np.ndarray:
        """Half-size of the part's axis-aligned bounding box in the object frame, (3,)."""
        r = self.rotation()
        if self.type == "box":
            return np.abs(r) @ np.asarray(self.size)
        if self.type == "sphere":
            return np.full(3, self.size[0])
        radius, half_len = self.size
        axis = np.abs(r[:, 2])  # the part's long axis in the object frame
        # A capsule's end caps are spheres; a cylinder's are discs of the radius across the axis.
        across = radius if self.type == "capsule" else radius * np.sqrt(np.clip(1 - axis**2, 0, 1))
        return axis * half_len + across

    def volume(self) -> float:
        if self.type == "box":
            return 8 * float(np.prod(self.size))
        if self.type == "sphere":
            return 4 / 3 * math.pi * self.size[0] ** 3
        radius, half_len = self.size
        caps = 4 / 3 * math.pi * radius**3 if self.type == "capsule" else 0.0
        return math.pi * radius**2 * 2 * half_len + caps


@dataclass(frozen=True)
class ObjectSpec:
    """A rigid object of the scene: a tool, a household item or a clutter piece."""

    name: str
    """Registry name (lowercase, digits, underscores)."""
    kind: str
    """tool, household or clutter."""
    family: str
    """Shape family (t_rake, l_hook, ... for tools; cup, ball, ... for items)."""
    split: str
    """train or novel for tools, custom for user tools, none for items and clutter."""
    parts: tuple[Part, ...]
    """The primitives, in the object frame."""
    mass: float
    """Total mass (kg), spread over the parts by volume."""
    handle: int | None = None
    """Index of the handle part (tools only): where the demonstrator grasps."""
    friction: float = 0.8
    """Sliding friction against the table and other objects."""

    def __post_init__(self):
        if not self.name or not all(c.isalnum() or c == "_" for c in self.name) or self.name != self.name.lower():
            raise SpecError(f"object name {self.name!r} must be non-empty lowercase letters, digits and underscores")
        if self.kind not in KINDS:
            raise SpecError(f"kind {self.kind!r} is unknown; valid kinds: {', '.join(KINDS)}")
        if self.split not in SPLITS:
            raise SpecError(f"split {self.split!r} is unknown; valid splits: {', '.join(SPLITS)}")
        if not self.parts:
            raise SpecError(f"{self.name}: an object needs at least one part")
        if not (_finite(self.mass) and 0.005 <= self.mass <= 2.0):
            raise SpecError(f"{self.name}: mass must be between 0.005 and 2 kg, got {self.mass}")
        if self.kind == "tool":
            if self.handle is None or not (0 <= self.handle < len(self.parts)):
                raise SpecError(f"{self.name}: handle must index one of the {len(self.parts)} parts (0..{len(self.parts) - 1}), got {self.handle}")
            if self.parts[self.handle].type == "sphere":
                raise SpecError(f"{self.name}: the handle must be a box, capsule or cylinder")
            width = self.handle_width()
            if width > MAX_HANDLE_WIDTH:
                raise SpecError(f"{self.name}: the handle is {width * 100:.1f} cm wide across its long axis; the gripper takes at most {MAX_HANDLE_WIDTH * 100:.0f} cm")
        lo, hi = self.bounds()
        if np.any(hi[:2] - lo[:2] > MAX_TOOL_EXTENT):
            raise SpecError(f"{self.name}: the object spans {np.round((hi - lo)[:2] * 100, 1).tolist()} cm; each side must be at most {MAX_TOOL_EXTENT * 100:.0f} cm")

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (lo, hi) of the object in its own frame, each (3,)."""
        lo, hi = _bounds(self.parts)
        return lo.copy(), hi.copy()

    def centre(self) -> np.ndarray:
        """Centre of the object's bounding box in its own frame, (3,)."""
        lo, hi = self.bounds()
        return 0.5 * (lo + hi)

    def rest_height(self) -> float:
        """Height of the object frame above the table when the object lies on it."""
        return float(-self.bounds()[0][2])

    def radius(self) -> float:
        """Radius of the object's footprint around its frame origin (for placement without overlap)."""
        lo, hi = self.bounds()
        return float(np.linalg.norm(np.maximum(np.abs(lo[:2]), np.abs(hi[:2]))))

    def handle_axis(self) -> np.ndarray:
        """Unit vector of the handle's long axis in the object frame, (3,)."""
        part = self.parts[self.handle]
        r = part.rotation()
        if part.type == "box":
            return r[:, int(np.argmax(part.size))]
        return r[:, 2]

    def handle_width(self) -> float:
        """Width of the handle across its long axis, in the table plane (what the fingers close on)."""
        part = self.parts[self.handle]
        if part.type != "box":
            return 2 * part.size[0]
        ext = sorted(part.size)
        return 2 * ext[1]  # the middle extent: a flat box is pinched across its width, not its height


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


# ----------------------------------------------------------------------------------------------------
# Builders for the families. Tools lie along the object x axis, handle toward +x, working end at -x.

WOOD, STEEL, PLASTIC = (0.72, 0.52, 0.30, 1.0), (0.70, 0.72, 0.75, 1.0), (0.15, 0.45, 0.80, 1.0)
HEAD_COLOURS = [(0.85, 0.25, 0.2, 1.0), (0.2, 0.7, 0.3, 1.0), (0.9, 0.75, 0.1, 1.0), (0.55, 0.3, 0.75, 1.0), (0.1, 0.65, 0.7, 1.0)]
ROD_R = 0.011  # m: handle radius; fingertip pads sit at 1 cm, the handle centre at 1.1 cm


def _rod(length: float, x0: float, r: float = ROD_R, rgba=WOOD, kind="capsule") -> Part:
    """A rod along x from x0 to x0 + length, lying on the table."""
    half = length / 2 - (r if kind == "capsule" else 0)
    return Part(kind, (r, half), (x0 + length / 2, 0.0, r), (0, 90, 0), rgba)


def _box(cx, cy, hx, hy, hz, rgba, yaw=0.0) -> Part:
    """A box resting on the table (bottom at z = 0)."""
    return Part("box", (hx, hy, hz), (cx, cy, hz), (0, 0, yaw), rgba)


def _tool(name, family, split, parts, mass, handle=0) -> ObjectSpec:
    return ObjectSpec(name, "tool", family, split, tuple(parts), mass, handle)


def _train_tools() -> list[ObjectSpec]:
    tools = []
    for i, width in enumerate((0.10, 0.14, 0.18, 0.22)):  # T-rakes: a bar across the end of a handle
        head = _box(-0.005, 0, 0.008, width / 2, 0.014, HEAD_COLOURS[i])
        tools.append(_tool(f"t_rake_{round(width * 100)}", "t_rake", "train", [_rod(0.20, 0.0), head], 0.12 + width * 0.3))
    for i, (length, side) in enumerate(((0.18, 1), (0.18, -1), (0.24, 1), (0.24, -1))):  # L-hooks
        arm = _box(-0.005, side * 0.045, 0.008, 0.05, 0.012, HEAD_COLOURS[i])
        tools.append(_tool(f"l_hook_{round(length * 100)}_{'left' if side > 0 else 'right'}", "l_hook", "train", [_rod(length, 0.0, rgba=STEEL), arm], 0.12))
    for i, (length, r) in enumerate(((0.16, 0.010), (0.22, 0.011), (0.28, 0.011), (0.22, 0.016))):  # sticks
        tools.append(_tool(f"stick_{round(length * 100)}_{round(r * 1000)}", "stick", "train", [_rod(length, -length / 2, r, HEAD_COLOURS[i], "cylinder")], 0.06 + length * 0.3))
    for i, (width, blade) in enumerate(((0.06, 0.05), (0.10, 0.05), (0.08, 0.035), (0.14, 0.03))):  # spatulas / scrapers
        family = "spatula" if blade >= 0.05 else "scraper"
        plate = _box(-blade, 0, blade, width / 2, 0.004, HEAD_COLOURS[i])
        tools.append(_tool(f"{family}_{round(width * 100)}", family, "train", [_rod(0.18, 0.0, rgba=PLASTIC), plate], 0.11))
    for i, (width, rows) in enumerate(((0.08, 2), (0.12, 2), (0.12, 3), (0.16, 3))):  # brushes: a back on bristle rows
        back = Part("box", (0.02, width / 2, 0.006), (-0.02, 0, 0.022), (0, 0, 0), WOOD)
        bristles = [_box(-0.035 + 0.03 * r / max(rows - 1, 1), 0, 0.004, width / 2 - 0.004, 0.008, HEAD_COLOURS[i]) for r in range(rows)]
        tools.append(_tool(f"brush_{round(width * 100)}_{rows}row", "brush", "train", [_rod(0.18, 0.0), back, *bristles], 0.14))
    for i, (width, teeth) in enumerate(((0.14, 4), (0.20, 6))):  # garden rakes: a bar with teeth
        bar = _box(0.0, 0, 0.006, width / 2, 0.012, HEAD_COLOURS[i + 2])
        tine = [_box(-0.02, -width / 2 + 0.006 + k * (width - 0.012) / (teeth - 1), 0.014, 0.004, 0.008, HEAD_COLOURS[i + 2]) for k in range(teeth)]
        tools.append(_tool(f"garden_rake_{round(width * 100)}", "garden_rake", "train", [_rod(0.20, 0.006, rgba=STEEL), bar, *tine], 0.15))
    return tools


def _novel_tools() -> list[ObjectSpec]:
    red, green, white, glass = (0.8, 0.15, 0.15, 1.0), (0.2, 0.6, 0.25, 1.0), (0.92, 0.92, 0.9, 1.0), (0.4, 0.75, 0.85, 1.0)
    yellow = (0.95, 0.85, 0.25, 1.0)
    return [
        # A water bottle lying on its side: grasp the body, sweep with its length.
        _tool("bottle", "bottle", "novel", [Part("cylinder", (0.03, 0.07), (0.0, 0, 0.03), (0, 90, 0), glass),
                                             Part("cylinder", (0.013, 0.025), (0.095, 0, 0.03), (0, 90, 0), white)], 0.20),
        # A kitchen knife: handle and a long thin blade standing on its edge.
        _tool("knife", "knife", "novel", [_rod(0.10, 0.0, 0.012, (0.1, 0.1, 0.1, 1.0)),
                                           Part("box", (0.08, 0.003, 0.015), (-0.08, 0, 0.015), (0, 0, 0), STEEL)], 0.10),
        # A sponge-like pad: the whole pad is the handle.
        _tool("sponge", "sponge", "novel", [_box(0, 0, 0.05, 0.03, 0.018, yellow), _box(0, 0, 0.05, 0.03, 0.004, green)], 0.04),
        _tool("spoon", "spoon", "novel", [_rod(0.16, 0.0, 0.008, STEEL), Part("cylinder", (0.028, 0.005), (-0.025, 0, 0.005), (0, 0, 0), STEEL)], 0.07),
        _tool("ladle", "ladle", "novel", [_rod(0.22, 0.0, 0.009, STEEL),
                                           Part("cylinder", (0.04, 0.012), (-0.038, 0, 0.012), (0, 0, 0), (0.5, 0.5, 0.55, 1.0))], 0.12),
        _tool("fork", "fork", "novel", [_rod(0.15, 0.0, 0.009, STEEL), _box(-0.005, 0, 0.006, 0.022, 0.005, STEEL),
                                         *[_box(-0.04, y, 0.03, 0.003, 0.005, STEEL) for y in (-0.018, -0.006, 0.006, 0.018)]], 0.07),
        _tool("y_stick", "y_shape", "novel", [_rod(0.15, 0.0, 0.011, green), _box(-0.04, 0.025, 0.045, 0.007, 0.011, green, yaw=35),
                                               _box(-0.04, -0.025, 0.045, 0.007, 0.011, green, yaw=-35)], 0.10),
        _tool("hammer", "hammer", "novel", [_rod(0.20, 0.0, 0.011, WOOD), Part("cylinder", (0.018, 0.05), (-0.01, 0, 0.018), (90, 0, 0), (0.3, 0.3, 0.3, 1.0))], 0.25),
        _tool("frying_pan", "pan", "novel", [_rod(0.14, 0.05, 0.012, (0.1, 0.1, 0.1, 1.0)),
                                              Part("cylinder", (0.055, 0.008), (-0.01, 0, 0.008), (0, 0, 0), (0.25, 0.25, 0.28, 1.0))], 0.30),
        _tool("zigzag", "zigzag", "novel", [_box(0.06, 0, 0.06, 0.009, 0.011, red), _box(-0.035, 0.035, 0.05, 0.009, 0.011, red, yaw=-45),
                                             _box(-0.075, 0.07, 0.009, 0.05, 0.011, red)], 0.10),
        _tool("plus_cross", "cross", "novel", [_box(0.02, 0, 0.09, 0.009, 0.011, white), _box(-0.04, 0, 0.009, 0.07, 0.011, white)], 0.09),
        _tool("square_frame", "frame", "novel", [_rod(0.12, 0.03, 0.01, red), _box(-0.005, 0, 0.035, 0.006, 0.01, red),
                                                 _box(-0.04, 0.05, 0.04, 0.006, 0.01, red), _box(-0.04, -0.05, 0.04, 0.006, 0.01, red),
                                                 _box(-0.08, 0, 0.006, 0.056, 0.01, red)], 0.10),
    ]


def _household() -> list[ObjectSpec]:
    def item(name, family, parts, mass, friction=0.8):
        return ObjectSpec(name, "household", family, "none", tuple(parts), mass, friction=friction)

    return [
        item("cup", "cup", [Part("cylinder", (0.03, 0.035), (0, 0, 0.035), rgba=(0.9, 0.9, 0.85, 1.0))], 0.08),
        item("mug", "cup", [Part("cylinder", (0.028, 0.03), (0, 0, 0.03), rgba=(0.2, 0.3, 0.7, 1.0)),
                            _box(0.035, 0, 0.008, 0.004, 0.02, (0.2, 0.3, 0.7, 1.0))], 0.10),
        item("tea_box", "box", [_box(0, 0, 0.045, 0.03, 0.025, (0.8, 0.4, 0.1, 1.0))], 0.06),
        item("cereal_box", "box", [_box(0, 0, 0.06, 0.025, 0.04, (0.9, 0.8, 0.2, 1.0))], 0.10),
        item("tennis_ball", "ball", [Part("sphere", (0.028,), (0, 0, 0.028), rgba=(0.8, 0.95, 0.2, 1.0))], 0.05, friction=1.0),
        item("toy_block", "block", [_box(0, 0, 0.025, 0.025, 0.025, (0.2, 0.5, 0.9, 1.0))], 0.04),
        item("long_block", "block", [_box(0, 0, 0.05, 0.015, 0.015, (0.9, 0.3, 0.5, 1.0))], 0.05),
        item("soda_can", "can", [Part("cylinder", (0.025, 0.04), (0, 0, 0.04), rgba=(0.8, 0.1, 0.1, 1.0))], 0.06),
        item("tape_roll", "can", [Part("cylinder", (0.035, 0.015), (0, 0, 0.015), rgba=(0.6, 0.6, 0.6, 1.0))], 0.05),
    ]


CLUTTER_COLOURS = [(0.9, 0.2, 0.2, 1.0), (0.2, 0.8, 0.2, 1.0), (0.2, 0.4, 0.95, 1.0), (0.95, 0.85, 0.15, 1.0), (0.9, 0.45, 0.1, 1.0), (0.7, 0.2, 0.8, 1.0)]
COLOUR_NAMES = ["red", "green", "blue", "yellow", "orange", "purple"]


def _clutter() -> list[ObjectSpec]:
    """3.2 cm cubes and cylinders, and 5 mm flat crumbs: lower than the fingertips can go (EnvConfig.workspace),
    so only something held, a tool, moves a crumb."""
    out = []
    for rgba, colour in zip(CLUTTER_COLOURS, COLOUR_NAMES):
        out.append(ObjectSpec(f"cube_{colour}", "clutter", "cube", "none", (_box(0, 0, 0.016, 0.016, 0.016, rgba),), 0.03, friction=0.5))
        out.append(ObjectSpec(f"cylinder_{colour}", "clutter", "cylinder", "none", (Part("cylinder", (0.016, 0.016), (0, 0, 0.016), rgba=rgba),), 0.03, friction=0.5))
        out.append(ObjectSpec(f"crumb_{colour}", "clutter", "crumb", "none", (_box(0, 0, 0.013, 0.013, 0.0025, rgba),), 0.01, friction=0.5))
    return out


REGISTRY: dict[str, ObjectSpec] = {o.name: o for o in _train_tools() + _novel_tools() + _household() + _clutter()}


def names(kind: str | None = None, split: str | None = None) -> list[str]:
    """Registered object names, optionally of one kind and split, in registry order."""
    return [n for n, o in REGISTRY.items() if (kind is None or o.kind == kind) and (split is None or o.split == split)]


def get_object(name: str) -> ObjectSpec:
    """The registered object `name`; an unknown name raises KeyError listing the valid ones."""
    if name not in REGISTRY:
        raise KeyError(f"unknown object {name!r}; valid tools: {', '.join(names('tool'))}; household: {', '.join(names('household'))}; clutter: {', '.join(names('clutter'))}")
    return REGISTRY[name]


def resolve_tools(selection: str, custom: list[ObjectSpec] = ()) -> list[ObjectSpec]:
    """Tool pool from a CLI selection: 'train', 'novel', 'all', 'custom' or comma-separated tool names.

    `custom` are user tools from --tool-spec files: they join any selection by name and form the
    'custom' pool.
    """
    by_name = {t.name: t for t in custom}
    selection = selection.strip()
    if selection in ("train", "novel"):
        return [REGISTRY[n] for n in names("tool", selection)] + list(custom)
    if selection == "all":
        return [REGISTRY[n] for n in names("tool")] + list(custom)
    if selection == "custom":
        if not custom:
            raise KeyError("--tools custom needs at least one --tool-spec FILE")
        return list(custom)
    pool = []
    for name in [s.strip() for s in selection.split(",") if s.strip()]:
        if name in by_name:
            pool.append(by_name[name])
        elif name in REGISTRY and REGISTRY[name].kind == "tool":
            pool.append(REGISTRY[name])
        else:
            valid = names("tool") + list(by_name)
            raise KeyError(f"unknown tool {name!r}; valid: train, novel, all, custom, or names from: {', '.join(valid)}")
    if not pool:
        raise KeyError("--tools is empty; give train, novel, all, custom or tool names")
    return pool + [t for t in custom if t not in pool]


# ----------------------------------------------------------------------------------------------------
# User tool files.

TOOL_SPEC_FIELDS = {"name", "family", "mass", "handle", "parts", "friction"}
PART_FIELDS = {"type", "size", "pos", "euler", "rgba"}


def load_tool_spec(path: str | Path) -> ObjectSpec:
    """Read a user tool from a JSON or YAML file; raise SpecError naming the file and the problem."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise SpecError(f"cannot read tool spec {path}: {e.strerror}") from None
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            raw = yaml.safe_load(text)
        else:
            raw = json.loads(text)
    except Exception as e:  # the parsers' own messages name line and column
        raise SpecError(f"{path}: not valid {'YAML' if path.suffix.lower() in ('.yaml', '.yml') else 'JSON'}: {e}") from None
    try:
        return tool_from_dict(raw)
    except SpecError as e:
        raise SpecError(f"{path}: {e}") from None


def tool_from_dict(raw) -> ObjectSpec:
    """Validate a parsed tool description (see docs/world.md, 'Your own tool') and build its ObjectSpec."""
    if not isinstance(raw, dict):
        raise SpecError("the tool spec must be a mapping with keys name, mass, handle, parts")
    unknown = set(raw) - TOOL_SPEC_FIELDS
    if unknown:
        raise SpecError(f"unknown keys {sorted(unknown)}; valid keys: {sorted(TOOL_SPEC_FIELDS)}")
    for key in ("name", "mass", "parts"):
        if key not in raw:
            raise SpecError(f"missing key {key!r} (required: name, mass, parts; optional: family, handle, friction)")
    if not isinstance(raw["parts"], list) or not raw["parts"]:
        raise SpecError("parts must be a non-empty list of {type, size, pos, euler, rgba}")
    parts = []
    for i, p in enumerate(raw["parts"]):
        if not isinstance(p, dict) or "type" not in p or "size" not in p:
            raise SpecError(f"parts[{i}] must be a mapping with at least type and size")
        bad = set(p) - PART_FIELDS
        if bad:
            raise SpecError(f"parts[{i}] has unknown keys {sorted(bad)}; valid: {sorted(PART_FIELDS)}")
        try:
            parts.append(Part(type=p["type"], **{k: tuple(_numbers(p[k], f"parts[{i}].{k}")) for k in ("size", "pos", "euler", "rgba") if k in p}))
        except SpecError as e:
            raise SpecError(f"parts[{i}]: {e}") from None
    handle = raw.get("handle", 0)
    if not isinstance(handle, int) or isinstance(handle, bool):
        raise SpecError(f"handle must be the integer index of a part, got {handle!r}")
    name = raw["name"]
    if not isinstance(name, str):
        raise SpecError(f"name must be a string, got {name!r}")
    if name in REGISTRY:
        raise SpecError(f"name {name!r} is taken by a registered object; choose another")
    mass = raw["mass"]
    if not _finite(mass):
        raise SpecError(f"mass must be a number in kg, got {mass!r}")
    friction = raw.get("friction", 0.8)
    if not _finite(friction) or not 0.05 <= friction <= 3:
        raise SpecError(f"friction must be a number between 0.05 and 3, got {friction!r}")
    return ObjectSpec(name, "tool", str(raw.get("family", "custom")), "custom", tuple(parts), float(mass), handle, float(friction))


def _numbers(value, where: str) -> list[float]:
    if not isinstance(value, (list, tuple)) or not all(_finite(v) and not isinstance(v, bool) for v in value):
        raise SpecError(f"{where} must be a list of numbers, got {value!r}")
    return [float(v) for v in value]


def tool_to_dict(tool: ObjectSpec) -> dict:
    """The inverse of tool_from_dict (for recording custom tools with the dataset)."""
    return {"name": tool.name, "family": tool.family, "mass": tool.mass, "handle": tool.handle, "friction": tool.friction,
            "parts": [{"type": p.type, "size": list(p.size), "pos": list(p.pos), "euler": list(p.euler), "rgba": list(p.rgba)} for p in tool.parts]}


# ----------------------------------------------------------------------------------------------------
# Working faces: how a tool can push (used to size task piles and by the scripted demonstrator).

FACE_DIRECTIONS = {"head": (-1.0, 0.0), "left": (0.0, 1.0), "right": (0.0, -1.0), "inner": (1.0, 0.0)}


@dataclass(frozen=True)
class Face:
    """A flat-enough side of a tool that can push objects, in the tool frame."""

    name: str
    """head (the -x end leads), left / right (a long side leads), inner (the head's side facing the handle)."""
    direction: tuple[float, float]
    """Unit push direction in the tool frame."""
    offset: float
    """Position of the face along `direction` (m)."""
    lateral: tuple[float, float]
    """Extent of the face across `direction` (m, along the direction rotated +90 degrees)."""

    @property
    def width(self) -> float:
        return self.lateral[1] - self.lateral[0]

    @property
    def centre(self) -> float:
        return 0.5 * (self.lateral[0] + self.lateral[1])


def faces(tool: ObjectSpec, depth: float = 0.012) -> dict[str, Face]:
    """The tool's pushing faces: parts within `depth` of the tool's extreme along each direction.

    The `inner` face uses only the parts other than the handle (a rake pulls with the back of its head).
    """
    out = {}
    for name, (ux, uy) in FACE_DIRECTIONS.items():
        u, n = np.array([ux, uy]), np.array([-uy, ux])
        parts = [p for i, p in enumerate(tool.parts) if name != "inner" or i != tool.handle]
        if not parts:
            continue
        boxes = []
        for p in parts:
            c, h = np.asarray(p.pos[:2]), p.half_extent()[:2]
            corners = c + np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * h
            boxes.append(corners)
        if name == "inner":  # the back of the head: the face nearest the handle among the far-end parts
            far = min(float((b @ -u).max()) for b in boxes)
            boxes = [b for b in boxes if float((b @ -u).max()) >= far - depth * 3]
        support = max(float((b @ u).max()) for b in boxes)
        front = [b for b in boxes if float((b @ u).max()) >= support - depth]
        across = np.concatenate([b @ n for b in front])
        out[name] = Face(name, (ux, uy), support, (float(across.min()), float(across.max())))
    return out

"""Tool-use tasks: scenes with designated objects and goal points, the suite, and the one metric.

A task instance is drawn from (family, tool, rng):
- sweep:  push a pile of 5 mm crumbs (up to 5, in one or two rows as wide as the tool's head) into a
          dustpan-like goal area;
- scrape: push a pile of crumbs off a cutting board (a flat region) to a goal beside it;
- wipe:   push a pile of crumbs off a plate to a goal beside it;
- hook:   the robot may not leave its allowed region (y <= y_max); one piece lies beyond it and must be
          pulled back into reach (rakes and hooks pull with the back of their head);
- push:   one cube, a short push: no tool needed (the hand does it).
Crumbs are why the tool is needed: a crumb is 5 mm tall and the fingertips keep 6 mm above the table
(EnvConfig.workspace), so only something held reaches it; a hook's piece lies beyond the hand's region.
Each designated object has its own goal point (the paper's goal interface: click an object, click where
it should go); a pile's goals keep each piece's offset across the push direction, so one straight sweep
can reach all of them. The metric is computed from privileged state: distance in cm from each designated
object to its goal, averaged; success when every one is within 5 cm.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from gvf_data.layouts import PLACE_REGION, footprint, rects_overlap
from gvf_data.scene import Layout, Placement
from gvf_data.seeds import stream
from gvf_data.tools import ObjectSpec, Part, faces, get_object, names

SUCCESS_CM = 5.0
PIECE_HALF = 0.016  # m: half-size of a clutter piece (the largest: cubes and cylinders; crumbs are 1.3 cm)
PILE_PITCH = 0.032  # m: least centre spacing of the pieces of a pile (crumbs are 2.6 cm), across and between rows


@dataclass(frozen=True)
class TaskInstance:
    """One concrete task: the scene, which objects go where, and the rules."""

    family: str
    """sweep, scrape, wipe, hook or push."""
    layout: Layout
    """The scene (tool first, then the pieces)."""
    designated: tuple[int, ...]
    """Indices into layout.objects of the objects to move."""
    goals: tuple[tuple[float, float], ...]
    """World (x, y) goal of each designated object (m)."""
    direction: tuple[float, float]
    """Unit direction from the pile to its goal (the push direction)."""
    allowed_region: tuple[float, float, float, float] | None = None
    """(xmin, xmax, ymin, ymax) the hand may not leave, or None."""
    steps: int = 30
    """Step budget (control steps at 5 Hz)."""
    use_tool: bool = True
    """Whether a tool pays off (False for push: one object, moved by hand)."""

    @property
    def tool(self) -> ObjectSpec | None:
        tools = self.layout.tools
        return tools[0].spec if tools else None


def without_tools(task: TaskInstance) -> TaskInstance:
    """The same task with its tools taken out of the scene (the hand-only control: can the fingers do it alone?)."""
    keep = [i for i, p in enumerate(task.layout.objects) if p.spec.kind != "tool"]
    index = {old: new for new, old in enumerate(keep)}
    layout = replace(task.layout, objects=tuple(task.layout.objects[i] for i in keep))
    return replace(task, layout=layout, designated=tuple(index[d] for d in task.designated))


def hook_reach(tool: ObjectSpec) -> float:
    """How far beyond the hand a tool's head reaches when grasped near the handle's end (m), 0 if it has no head."""
    inner = faces(tool).get("inner")
    return 0.0 if inner is None else float(tool.bounds()[1][0] - inner.offset - 0.05)


def can_hook(tool: ObjectSpec) -> bool:
    """Whether a tool has a head to pull with and the reach to do it (see _draw_pull)."""
    inner = faces(tool).get("inner")
    return inner is not None and inner.width >= 0.04 and hook_reach(tool) > 0.08


def goal_distances(positions: np.ndarray, task: TaskInstance) -> np.ndarray:
    """Distance (cm) of each designated object to its goal; `positions` = (n_objects, 3) world positions."""
    pos = np.asarray(positions)[list(task.designated), :2]
    return 100.0 * np.linalg.norm(pos - np.asarray(task.goals), axis=1)


def evaluate(positions: np.ndarray, task: TaskInstance) -> dict:
    """The metric every method is judged by: mean distance (cm) and success (all within 5 cm)."""
    d = goal_distances(positions, task)
    return {"distances_cm": [round(float(x), 2) for x in d], "mean_distance_cm": round(float(d.mean()), 2),
            "success": bool(np.all(d < SUCCESS_CM))}


# ---- drawing instances ---------------------------------------------------------------------------

def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def inside(points: np.ndarray, margin: float = 0.0, region=PLACE_REGION) -> bool:
    (x0, x1), (y0, y1) = region
    p = np.asarray(points).reshape(-1, 2)
    return bool(np.all((p[:, 0] >= x0 + margin) & (p[:, 0] <= x1 - margin) & (p[:, 1] >= y0 + margin) & (p[:, 1] <= y1 - margin)))


def _pieces(rng, n: int, family: str = "cube") -> list[ObjectSpec]:
    """n different clutter pieces of one family: crumb (a pile to sweep), or the taller cube and cylinder."""
    pool = [c for c in names("clutter") if (get_object(c).family == "crumb") == (family == "crumb")]
    return [get_object(pool[i]) for i in rng.choice(len(pool), n, replace=False)]


def _pile(rng, n_objects: int | None, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Lateral and depth offsets (n,) of a pile of crumbs as wide as a tool face of `width` allows, in rows."""
    half_spread = max(0.0, min(0.06, width / 2 - 0.025))
    per_row = 1 + int(2 * half_spread // (PILE_PITCH + 0.004))  # + the jitter of two neighbours
    n = n_objects if n_objects is not None else min(int(rng.integers(4, 6)), 2 * per_row)
    rows = -(-n // per_row)
    lateral, depth = [], []
    for r in range(rows):
        count = min(per_row, n - r * per_row) if r < rows - 1 else n - r * per_row
        across = np.linspace(-half_spread, half_spread, count) if count > 1 else rng.uniform(-half_spread, half_spread, 1)
        lateral += list(across + rng.uniform(-0.002, 0.002, count))
        depth += [(r - (rows - 1) / 2) * PILE_PITCH + rng.uniform(-0.001, 0.001) for _ in range(count)]
    return np.array(lateral), np.array(depth)


def _dustpan(centre: np.ndarray, yaw: float, size: float) -> tuple[Part, ...]:
    return (Part("box", (0.035, size, 0.0008), (float(centre[0]), float(centre[1]), 0.0008), (0, 0, yaw), (0.15, 0.15, 0.18, 1.0)),)


def _board(centre: np.ndarray, yaw: float, size: float) -> tuple[Part, ...]:
    return (Part("box", (size, size, 0.0008), (float(centre[0]), float(centre[1]), 0.0008), (0, 0, yaw), (0.55, 0.35, 0.2, 1.0)),)


def _plate(centre: np.ndarray, yaw: float, size: float) -> tuple[Part, ...]:
    return (Part("cylinder", (size, 0.0008), (float(centre[0]), float(centre[1]), 0.0008), (0, 0, 0), (0.93, 0.93, 0.95, 1.0)),)


def _draw_pile(family: Family, tool: ObjectSpec | None, rng: np.random.Generator, n_objects: int | None,
               hand_pieces: int) -> TaskInstance | None:
    """Pieces pushed along one straight line to goals beside them: a pile across the tool's widest pushing face,
    or a cube (n_objects cubes) the fingers push when the family is by_hand or there is no tool; the family's
    marker decorates the goal or the pile. None when this draw does not fit the table."""
    d = _unit(rng.uniform(-math.pi, math.pi))
    normal = np.array([-d[1], d[0]])
    if family.by_hand or tool is None:  # one cube (or n), pushed by the fingers
        n = n_objects if n_objects is not None else 1
        lateral, depth = np.linspace(-0.02 * (n - 1), 0.02 * (n - 1), n), np.zeros(n)
        hand_pieces = n
    else:  # a pile across the tool's widest pushing face
        lateral, depth = _pile(rng, n_objects, max(f.width for k, f in faces(tool).items() if k != "inner"))
        n = len(lateral)
    half_spread = float(np.abs(lateral).max())
    centre = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.09, 0.09)])
    pos = centre + lateral[:, None] * normal + depth[:, None] * d
    distance = rng.uniform(0.07, 0.12) if family.by_hand else rng.uniform(0.08, 0.14)
    goal_centre = centre + d * distance
    goals = pos + d * distance  # the pile moved as it is: each crumb's goal keeps its place in the pile
    if not (inside(pos, 0.02) and inside(goals, 0.02)):
        return None
    # The tool needs room behind the pile to be put down: keep that strip on the table too.
    if tool is not None and not family.by_hand and not inside(centre - d * 0.06, 0.0, ((-0.26, 0.26), (-0.2, 0.2))):
        return None
    hand_pieces = min(hand_pieces, n)
    pieces = _pieces(rng, hand_pieces, "cube") + _pieces(rng, n - hand_pieces, "crumb")
    placed = [Placement(p, (float(x), float(y)), float(rng.uniform(-math.pi, math.pi))) for p, (x, y) in zip(pieces, pos)]
    rects = [footprint(p.spec, p.xy, p.yaw, margin=0.005) for p in placed]
    # The swept corridor (pile to goal, plus the strip behind) stays free of the tool.
    corridor = strip(centre - d * 0.05, goal_centre + d * 0.02, half_spread + 0.03)
    objects = []
    if tool is not None:
        spot = _place_tool(rng, tool, rects + [corridor], ((-0.24, 0.24), (-0.19, 0.19)))
        if spot is None:
            return None
        objects.append(spot)
    objects += placed
    yaw = math.degrees(math.atan2(d[1], d[0]))
    markers = family.marker(goal_centre if family.marker_at_goal else centre, yaw, half_spread + 0.035) if family.marker else ()
    layout = Layout(tuple(objects), hand_start=_hand_start(rng, objects[0] if tool is not None else None), markers=markers)
    first = 1 if tool is not None else 0
    return TaskInstance(family.name, layout, tuple(range(first, first + n)), tuple(map(tuple, goals.round(4))),
                        tuple(d.round(6)), None, 30, not family.by_hand and tool is not None)


def _draw_pull(family: Family, tool: ObjectSpec | None, rng: np.random.Generator, n_objects: int | None,
               hand_pieces: int) -> TaskInstance | None:
    """One piece beyond the hand's allowed region (y <= y_max), to be pulled back into reach with the inner face
    of the tool's head (n_objects and hand_pieces do not apply). None without a tool that can hook, or when this
    draw does not fit the table."""
    if tool is None or not can_hook(tool):
        return None
    y_max = float(rng.uniform(0.03, 0.07))  # the hand may not go beyond y_max
    reach = hook_reach(tool)
    beyond = float(rng.uniform(0.04, min(0.10, reach - 0.04))) if reach > 0.08 else -1.0
    y_obj = y_max + beyond
    if beyond < 0.04 or y_obj > 0.19:
        return None
    x_obj = float(rng.uniform(-0.15, 0.15))
    goal = np.array([x_obj + rng.uniform(-0.02, 0.02), y_max - rng.uniform(0.03, 0.07)])
    piece = _pieces(rng, 1)[0]
    placed = Placement(piece, (x_obj, y_obj), float(rng.uniform(-math.pi, math.pi)))
    corridor = strip(np.array([x_obj, y_obj + 0.05]), goal - [0, 0.03], 0.09)
    region = ((-0.24, 0.24), (-0.2, y_max - 0.02))
    spot = _place_tool(rng, tool, [footprint(piece, placed.xy, placed.yaw, 0.005), corridor], region)
    if spot is None:
        return None
    allowed = (-0.28, 0.28, -0.22, y_max)
    layout = Layout((spot, placed), hand_start=_hand_start(rng, spot))
    return TaskInstance(family.name, layout, (1,), (tuple(goal.round(4)),), (0.0, -1.0), allowed, 30, True)


def strip(a: np.ndarray, b: np.ndarray, half_width: float) -> np.ndarray:
    """(4, 2) corners of the rectangle of half-width `half_width` around the segment a-b."""
    d = (b - a) / max(np.linalg.norm(b - a), 1e-9)
    n = np.array([-d[1], d[0]]) * half_width
    return np.array([a - n, b - n, b + n, a + n])


def _place_tool(rng, tool: ObjectSpec, keep_out: list[np.ndarray], region=PLACE_REGION, tries: int = 150) -> Placement | None:
    (x0, x1), (y0, y1) = region
    for _ in range(tries):
        yaw = float(rng.uniform(-math.pi, math.pi))
        xy = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)))
        rect = footprint(tool, xy, yaw, margin=0.01)
        if inside(rect, 0.0, region) and not any(rects_overlap(rect, k) for k in keep_out):
            return Placement(tool, xy, yaw)
    return None


def _hand_start(rng, tool: Placement | None = None) -> tuple[float, float, float, float]:
    # Low at the near edge of the table, on the side away from the tool: the first frame shows the scene
    # (the camera looks over the hand's shoulder), not the hand in front of the tool.
    side = -math.copysign(1.0, tool.xy[0]) if tool is not None else float(rng.choice([-1.0, 1.0]))
    return (side * float(rng.uniform(0.12, 0.22)), -0.21, float(rng.uniform(0.06, 0.08)), 0.0)


# ---- task families ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Family:
    """A kind of task: how an instance is drawn and described (one registry line each, FAMILIES).

    A new family is one registry line; one whose scene is not a pushed pile also brings its drawer (see draw)."""

    name: str
    """Registry name."""
    verb: str
    """What the tool does to the pieces (for the demos' task strings)."""
    where: str
    """Where the pieces go (for the task strings)."""
    demo_share: float
    """How often demonstrations draw this family."""
    marker: Callable[[np.ndarray, float, float], tuple[Part, ...]] | None = None
    """Visual-only decor (centre, yaw in degrees, size) -> parts: a dustpan at the goal, a board or plate under the pile."""
    marker_at_goal: bool = False
    """The marker sits at the goal (a dustpan), else under the pile."""
    pulls: bool = False
    """The piece lies beyond the hand's region and is pulled back with the tool's inner face (hooks)."""
    by_hand: bool = False
    """One piece moved by the fingers: no tool pays off."""
    draw: Callable[[Family, ObjectSpec | None, np.random.Generator, int | None, int], TaskInstance | None] = _draw_pile
    """(family, tool, rng, n_objects, hand_pieces) -> one try at an instance, None if it does not fit (draw_task
    tries again with the generator where it is, so a drawer's random calls fix every instance it draws)."""

    def usable(self, tool: ObjectSpec) -> bool:
        """Whether `tool` can do this family's task."""
        return can_hook(tool) if self.pulls else True

    def task_string(self, task: TaskInstance) -> str:
        """The demos' LeRobot task string of an instance: the family's verb and where, and the tool when one is used
        (a by_hand family's `where` says the hand does it)."""
        n = len(task.designated)
        what = "the piece" if n == 1 else f"the {n} pieces"
        text = f"{self.verb} {what} {self.where}"
        return f"{text} with the {task.tool.name.replace('_', ' ')}" if task.use_tool else text


FAMILIES: dict[str, Family] = {f.name: f for f in [
    Family("sweep", "sweep", "into the dustpan", 0.30, _dustpan, marker_at_goal=True),
    Family("scrape", "scrape", "off the board", 0.15, _board),
    Family("wipe", "wipe", "off the plate", 0.15, _plate),
    Family("hook", "hook", "back into reach", 0.25, pulls=True, draw=_draw_pull),
    Family("push", "push", "to the goal by hand", 0.15, by_hand=True),
]}


def get_family(name: str) -> Family:
    if name not in FAMILIES:
        raise KeyError(f"unknown task family {name!r}; valid: {', '.join(FAMILIES)}")
    return FAMILIES[name]


def draw_task(family: str, tool: ObjectSpec | None, rng: np.random.Generator, n_objects: int | None = None,
              tries: int = 200, hand_pieces: int = 0) -> TaskInstance:
    """A random instance of `family` with `tool` (None: no tool in the scene); deterministic given rng.

    hand_pieces: the first that many pieces of a pile are cubes the hand can push, the rest crumbs."""
    fam = get_family(family)
    for _ in range(tries):
        inst = fam.draw(fam, tool, rng, n_objects, hand_pieces)
        if inst is not None:
            return inst
    raise RuntimeError(f"could not draw a feasible {family} task with {tool.name if tool else 'no tool'}")


# ---- the evaluation suite --------------------------------------------------------------------------

@dataclass(frozen=True)
class TaskSpec:
    """A named evaluation task: everything needed to rebuild the same instance."""

    name: str
    """Registry name."""
    split: str
    """seen (a train tool) or novel (a novel tool)."""
    family: str
    """Task family."""
    tool: str | None
    """Tool in the scene (None: none)."""
    seed: int
    """Scene seed."""
    n_objects: int | None = None
    """Designated pieces (None: the family's default range)."""
    hand_pieces: int = 0
    """The first that many pieces are cubes the hand can push (the rest are crumbs, which need a tool)."""
    drop_last: bool = False
    """Remove the last piece (the tool-or-no-tool pair: same scene, one object fewer)."""
    steps: int = 30
    """Step budget."""
    tool_spec: ObjectSpec | None = None
    """A tool of the user's own (`--tool-spec FILE`), used instead of a registered `tool` (custom_task)."""

    def instance(self) -> TaskInstance:
        rng = stream(self.seed, "task")
        tool = self.tool_spec or (get_object(self.tool) if self.tool else None)
        inst = draw_task(self.family, tool, rng, self.n_objects, hand_pieces=self.hand_pieces)
        if self.drop_last:  # same scene with one object fewer: a short push by hand is enough
            inst = replace(inst, family="push", layout=replace(inst.layout, objects=inst.layout.objects[:-1]),
                           designated=inst.designated[:-1], goals=inst.goals[:-1], use_tool=False)
        return replace(inst, steps=self.steps)


SUITE: dict[str, TaskSpec] = {}
# Scene seeds were chosen so that the scripted demonstrator solves each task in 3 of 3 runs (`gvf eval
# --method scripted --suite all --seeds 3`); the tests check that this still holds.


def _register(*specs: TaskSpec) -> None:
    for s in specs:
        SUITE[s.name] = s


_register(
    TaskSpec("seen_sweep_t_rake", "seen", "sweep", "t_rake_14", 101),
    TaskSpec("seen_sweep_brush", "seen", "sweep", "brush_12_2row", 112),
    TaskSpec("seen_sweep_garden_rake", "seen", "sweep", "garden_rake_20", 103),
    TaskSpec("seen_sweep_stick", "seen", "sweep", "stick_28_11", 105),
    TaskSpec("seen_scrape_spatula", "seen", "scrape", "spatula_10", 105),
    TaskSpec("seen_scrape_scraper", "seen", "scrape", "scraper_14", 107),
    TaskSpec("seen_wipe_brush", "seen", "wipe", "brush_16_3row", 108),
    TaskSpec("seen_wipe_t_rake", "seen", "wipe", "t_rake_22", 110),
    TaskSpec("seen_hook_l_hook", "seen", "hook", "l_hook_24_left", 109),
    TaskSpec("seen_hook_t_rake", "seen", "hook", "t_rake_18", 111),
    TaskSpec("novel_sweep_bottle", "novel", "sweep", "bottle", 203),
    TaskSpec("novel_scrape_knife", "novel", "scrape", "knife", 202),
    TaskSpec("novel_wipe_sponge", "novel", "wipe", "sponge", 210),
    TaskSpec("novel_sweep_frying_pan", "novel", "sweep", "frying_pan", 211),
    TaskSpec("novel_hook_y_stick", "novel", "hook", "y_stick", 225),
    TaskSpec("novel_hook_cross", "novel", "hook", "plus_cross", 236),
    TaskSpec("novel_scrape_zigzag", "novel", "scrape", "zigzag", 219),
    TaskSpec("novel_wipe_square_frame", "novel", "wipe", "square_frame", 214),
    TaskSpec("novel_hook_hammer", "novel", "hook", "hammer", 211),
    TaskSpec("novel_sweep_ladle", "novel", "sweep", "ladle", 276),
    # The tool-or-no-tool pair: the same scene with a cube and a crumb (the tool is needed) and with the cube
    # alone (the hand pushes it; fetching the tool only costs steps).
    TaskSpec("choice_two_objects", "choice", "sweep", "t_rake_18", 304, n_objects=2, hand_pieces=1),
    TaskSpec("choice_one_object", "choice", "sweep", "t_rake_18", 304, n_objects=2, hand_pieces=1, drop_last=True),
)

SUITES = {"seen": ["seen"], "novel": ["novel"], "choice": ["choice"], "all": ["seen", "novel", "choice"]}


def scene_hash(task: TaskInstance) -> str:
    """A short hash of a drawn task (scene, goals, rules) and the physics it runs in (the default EnvConfig,
    what every method is evaluated in): results measured on another drawing or other physics do not apply."""
    from gvf_data.env import EnvConfig  # env imports the scene module this one does: imported late

    return hashlib.sha256((repr(task) + repr(EnvConfig())).encode()).hexdigest()[:12]


FIGURES_FILE = Path(__file__).with_name("suite_figures.json")


def suite_figures() -> dict[str, dict]:
    """Measured per-task figures (the scripted demonstrator's and the hand-only oracle's success), keyed by task
    name, for the tasks whose scene is still the one measured (experiments/suite_figures.py writes the file)."""
    if not FIGURES_FILE.exists():
        return {}
    data = json.loads(FIGURES_FILE.read_text())
    return {name: f for name, f in data["tasks"].items() if name in SUITE and f.get("scene") == scene_hash(SUITE[name].instance())}


def family_tool_error(family: str, tool: ObjectSpec) -> str | None:
    """Why `family`'s scenes cannot be drawn around `tool` (None: they can): a tool the family cannot use, or one whose
    scene does not fit (a draw is tried)."""
    fam = get_family(family)
    if tool.kind != "tool":
        return f"{tool.name!r} is a {tool.kind}, not a tool: a {family} scene needs a tool"
    if fam.by_hand:
        return (f"family {family!r} is done by hand and has no tool; give one of: "
                f"{', '.join(f for f, v in FAMILIES.items() if not v.by_hand)}")
    if not fam.usable(tool):
        return (f"tool {tool.name!r} cannot do the {family} task: a hook needs a hooked end reaching past the piece "
                f"(can_hook); give it to sweep, scrape or wipe")
    try:
        draw_task(family, tool, np.random.default_rng(0))
    except RuntimeError as e:
        return f"tool {tool.name!r} cannot be placed in a {family} scene ({e}): it must leave the pile, its goals and the hand's region room"
    return None


def custom_task(family: str, tool: ObjectSpec, seed: int = 0) -> TaskSpec:
    """A task of `family` drawn around a tool of the user's own (scene `seed`), named and reported like a suite task
    (split `custom`); a tool the family cannot use or place is refused naming why."""
    if (why := family_tool_error(family, tool)) is not None:
        raise ValueError(why)
    if seed < 0:
        raise ValueError(f"--scene-seed must be a non-negative integer, got {seed}")
    return TaskSpec(f"custom_{family}_{tool.name}" + (f"_{seed}" if seed else ""), "custom", family, tool.name, seed, tool_spec=tool)


def get_task(name: str) -> TaskSpec:
    if name not in SUITE:
        raise KeyError(f"unknown task {name!r}; valid tasks: {', '.join(SUITE)}")
    return SUITE[name]


def suite(name: str) -> list[TaskSpec]:
    """The tasks of a suite: seen, novel, choice (the tool-or-no-tool pair) or all."""
    if name not in SUITES:
        raise KeyError(f"unknown suite {name!r}; valid suites: {', '.join(SUITES)}")
    out = [t for t in SUITE.values() if t.split in SUITES[name]]
    if not out:
        raise KeyError(f"suite {name!r} has no tasks")
    return out


# ---- goals in pixels -------------------------------------------------------------------------------

def object_centres(task: TaskInstance) -> np.ndarray:
    """(n_objects, 3) world centres of the layout's objects where they start."""
    objs = task.layout.objects
    return np.array([[*o.xy, o.spec.centre()[2]] for o in objs]).reshape(-1, 3)


def task_points(task: TaskInstance) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3) start and (K, 3) goal points of the designated objects (goals at the object's centre height)."""
    start = object_centres(task)[list(task.designated)]
    goal = np.column_stack([np.asarray(task.goals).reshape(-1, 2), start[:, 2]])
    return start, goal


def goal_image(task: TaskInstance, env) -> np.ndarray:
    """The scene in `env` (a TabletopEnv reset to the task) with the designated objects at their goals: the demos'
    goal camera and the imitation baseline's input."""
    return env.render_arrangement({i: g for i, g in zip(task.designated, task.goals)})


def task_pixels(task: TaskInstance, camera) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) designated pixels and (K, 2) goal pixels of a task, seen by `camera`."""
    start, goal = task_points(task)
    return camera.project(start), camera.project(goal)


def designated_track(env_states: np.ndarray, designated_world, camera) -> np.ndarray:
    """(T, K, 2) pixels of a recorded episode's K designated pieces in each of its T frames (environment states, from
    the first): each piece is the object slot that lies at its recorded start point (`designated_world`, (K, 3), the
    task's `designated_world`) in the first frame, followed through the poses; its centre kept at its start height, as
    the task's points are. ValueError if a start point lies in no slot."""
    from gvf_data.env import env_slots

    slots = env_slots(env_states)  # (T, slots, fields): present, x, y, z, ...
    start = np.asarray(designated_world, dtype=np.float64).reshape(-1, 3)  # (K, 3)
    gap = np.linalg.norm(slots[0, None, :, 1:3] - start[:, None, :2], axis=-1)  # (K, slots)
    gap[:, slots[0, :, 0] < 0.5] = np.inf
    piece = gap.argmin(1)  # (K,)
    if gap[np.arange(len(piece)), piece].max() > 0.01:
        raise ValueError("a designated piece lies in no object slot of the episode's first frame")
    t, k = len(slots), len(piece)
    centres = np.concatenate([slots[:, piece, 1:3], np.broadcast_to(start[:, 2], (t, k))[..., None]], -1)  # (T, K, 3)
    return camera.project(centres.reshape(-1, 3)).reshape(t, k, 2)


def parse_pixel(text: str, height: int, width: int, what: str) -> tuple[float, float]:
    """'X,Y' (column, row) -> a pixel inside the image, or ValueError saying what is valid."""
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--{what} {text!r} must be X,Y (column,row in pixels), e.g. 32,20") from None
    if not (0 <= x < width and 0 <= y < height):
        raise ValueError(f"--{what} {x:g},{y:g} is outside the {width}x{height} image: X must be in [0, {width}), Y in [0, {height})")
    return x, y


def with_pixel_goals(task: TaskInstance, camera, designated: list[tuple[float, float]], goals: list[tuple[float, float]],
                     max_pixel_distance: float = 4.0) -> TaskInstance:
    """The task with its goal replaced by clicked pixels: each designated pixel picks the nearest object."""
    if len(designated) != len(goals) or not designated:
        raise ValueError(f"give as many --goal as --designated (got {len(designated)} and {len(goals)}), at least one of each")
    objects = task.layout.objects
    centres = object_centres(task)
    seen = camera.project(centres)
    movable = [i for i, o in enumerate(objects) if o.spec.kind != "tool"]
    chosen, points = [], []
    for pix, goal in zip(designated, goals):
        dist = np.linalg.norm(seen[movable] - np.asarray(pix), axis=1)
        k = int(np.argmin(dist))
        if dist[k] > max_pixel_distance:
            raise ValueError(f"no object within {max_pixel_distance:g} px of --designated {pix[0]:g},{pix[1]:g}; "
                             f"objects are at {', '.join(f'{u:.0f},{v:.0f}' for u, v in seen[movable])}")
        index = movable[k]
        if index in chosen:
            raise ValueError(f"--designated {pix[0]:g},{pix[1]:g} picks the same object as an earlier one")
        chosen.append(index)
        points.append(camera.unproject(np.asarray(goal), plane_z=centres[index, 2])[0, :2])
    points = np.array(points)
    shift = points.mean(axis=0) - centres[chosen, :2].mean(axis=0)
    direction = shift / max(np.linalg.norm(shift), 1e-9)
    use_tool = task.use_tool and len(chosen) > 1 or get_family(task.family).pulls
    return replace(task, designated=tuple(chosen), goals=tuple(map(tuple, points.round(4))), direction=tuple(direction),
                   use_tool=bool(use_tool and task.tool is not None))

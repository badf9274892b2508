"""Randomised scenes: which objects lie on the table and where, drawn from a numpy Generator.

Episode i of a collection uses `episode_rng(seed, i)`, so it depends only on (seed, i): a resumed run and
an uninterrupted one draw the same scenes. Objects are placed without overlap (oriented footprints,
separating-axis test) inside `PLACE_REGION`, tools first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gvf_data.scene import Layout, Placement
from gvf_data.seeds import stream
from gvf_data.tools import ObjectSpec, names, get_object

PLACE_REGION = ((-0.22, 0.22), (-0.17, 0.17))  # m: every object's footprint lies inside (the camera sees it all)
OBJECT_SETS = ("tools", "household", "mixed")


def episode_rng(seed: int, index: int, retry: int = 0) -> np.random.Generator:
    """The generator of episode `index` (its `retry`-th new draw): independent of every other episode and of the run's
    history (gvf_data/seeds.py)."""
    return stream(seed, "episode" if retry == 0 else f"retry{retry}", index)


@dataclass(frozen=True)
class LayoutSampler:
    """How random scenes are composed."""

    objects: str = "tools"
    """tools (1-2 tools + clutter), household (items + clutter) or mixed (a tool, items, clutter)."""
    tool_pool: tuple[ObjectSpec, ...] = ()
    """Tools to draw from (needed for tools and mixed)."""
    clutter: tuple[int, int] = (2, 6)
    """Inclusive range of clutter pieces for the tools set (fewer for the others)."""

    def __post_init__(self):
        if self.objects not in OBJECT_SETS:
            raise ValueError(f"unknown object set {self.objects!r}; valid: {', '.join(OBJECT_SETS)}")
        if self.objects in ("tools", "mixed") and not self.tool_pool:
            raise ValueError(f"object set {self.objects!r} needs a non-empty tool pool")
        if not 0 <= self.clutter[0] <= self.clutter[1] <= 6:
            raise ValueError(f"clutter range {self.clutter} must satisfy 0 <= low <= high <= 6")

    def sample(self, rng: np.random.Generator) -> Layout:
        """Draw one scene: the objects, their poses and the hand's start pose."""
        pool = list(self.tool_pool)
        household = [get_object(n) for n in names("household")]
        clutter = [get_object(n) for n in names("clutter")]
        lo, hi = self.clutter
        if self.objects == "tools":
            n_tools = 1 + int(rng.random() < 0.3 and len(pool) > 1)
            chosen = [pool[i] for i in rng.choice(len(pool), n_tools, replace=False)]
            chosen += [clutter[i] for i in rng.choice(len(clutter), rng.integers(lo, hi + 1), replace=False)]
        elif self.objects == "household":
            chosen = [household[i] for i in rng.choice(len(household), rng.integers(2, 5), replace=False)]
            chosen += [clutter[i] for i in rng.choice(len(clutter), rng.integers(0, min(hi, 3) + 1), replace=False)]
        else:
            chosen = [pool[rng.integers(len(pool))]]
            chosen += [household[i] for i in rng.choice(len(household), rng.integers(1, 3), replace=False)]
            chosen += [clutter[i] for i in rng.choice(len(clutter), rng.integers(lo // 2, min(hi, 4) + 1), replace=False)]
        placed = place_objects(rng, chosen)
        (x0, x1), (y0, y1) = PLACE_REGION
        hand = (rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(0.06, 0.12), rng.uniform(-math.pi / 2, math.pi / 2))
        return Layout(tuple(placed), hand_start=tuple(float(v) for v in hand))


def place_objects(rng: np.random.Generator, objects: list[ObjectSpec], tries: int = 60) -> list[Placement]:
    """Place objects in order without overlap; an object that finds no free spot in `tries` is left out."""
    placed: list[Placement] = []
    rects: list[np.ndarray] = []
    (x0, x1), (y0, y1) = PLACE_REGION
    for obj in objects:
        for _ in range(tries):
            yaw = float(rng.uniform(-math.pi, math.pi))
            xy = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)))
            rect = footprint(obj, xy, yaw, margin=0.01)
            inside = np.all((rect[:, 0] >= x0) & (rect[:, 0] <= x1) & (rect[:, 1] >= y0) & (rect[:, 1] <= y1))
            if inside and not any(rects_overlap(rect, other) for other in rects):
                placed.append(Placement(obj, xy, yaw))
                rects.append(rect)
                break
    return placed


def footprint(obj: ObjectSpec, xy, yaw: float, margin: float = 0.0) -> np.ndarray:
    """(4, 2) corners of the object's bounding rectangle on the table, grown by `margin`."""
    lo, hi = obj.bounds()
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    corners += np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * margin
    c, s = math.cos(yaw), math.sin(yaw)
    return corners @ np.array([[c, s], [-s, c]]) + np.asarray(xy)


def grip_yaw_gap(a, b):
    """Radians between two gripper yaws (scalars or arrays), in [0, pi/2]: a two-finger grip turned a half turn is
    the same grip, so yaws are compared mod pi."""
    gap = np.mod(np.asarray(a) - np.asarray(b), np.pi)
    return np.minimum(gap, np.pi - gap)


def rects_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex quadrilaterals given as (4, 2) corners."""
    for poly in (a, b):
        for k in range(4):
            edge = poly[(k + 1) % 4] - poly[k]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True

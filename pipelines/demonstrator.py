"""The scripted demonstrator: a stand-in for the paper's kinesthetic teaching.

It plays the human: it sees privileged state (tool pose, piece positions, what the hand holds) and
drives the fingertips through waypoints with human-like variation, decided per demonstration:
- grasp point along the handle, grasp yaw (either way round: the hand is symmetric);
- which face of the tool does the work (a stick sweeps with its side, a rake with its head, a hook pulls
  with the back of its head), chosen at random among the faces wide enough for the pile;
- a detour to the left or right of the pile (or none) while carrying the tool;
- speed, push speed, the gap left behind the pile, and Gaussian noise on every action.
The plan: approach the handle, descend (the reflex closes), lift, carry the tool behind the pieces,
lower it, sweep / scrape / wipe / hook them to the goal, lift away. A push task (one piece) is done by
hand: close the fingers on the table first, then push the piece with them.
Waypoints are computed when reached, from the state at that moment (a person watches what they do).
With DART noise (`DemoConfig.dart`, the `demo_dart` source) what is executed is perturbed after the choice, and the
choice is recorded as the label: the next step corrects the perturbation, as a person nudged off course would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from gvf_data.env import Observation, TabletopEnv
from gvf_data.layouts import footprint, rects_overlap
from gvf_data.tasks import PIECE_HALF, TaskInstance, get_family
from gvf_data.tools import Face, ObjectSpec, faces


@dataclass(frozen=True)
class DemoConfig:
    """How the scripted demonstrator moves."""

    carry_height: float = 0.065
    """Fingertip height while carrying a tool over the pieces (m); pieces are 3.2 cm tall."""
    speed: tuple[float, float] = (0.035, 0.05)
    """Range of the per-demo travel speed (m per step)."""
    push_speed: tuple[float, float] = (0.022, 0.034)
    """Range of the per-demo speed while pushing (m per step): fast pushes scatter pieces."""
    noise: float = 0.003
    """Standard deviation of the Gaussian noise on dx, dy, dz (m)."""
    yaw_noise: float = 0.03
    """Standard deviation of the noise on dyaw (rad)."""
    grasp_spread: float = 0.4
    """Grasp points spread over this fraction of the handle's half-length around its centre."""
    pull_grasp: tuple[float, float] = (0.3, 0.7)
    """Range of a pulling grasp's point, as a fraction of the handle's half-length towards its end away from the head."""
    face_temperature: float = 0.7
    """Softness (rad) of the choice of working face and grasp yaw by how far the hand turns; 0 takes the cheapest."""
    detour: float = 0.6
    """Probability of carrying the tool around the left or right of the pile instead of straight."""
    min_steps: int = 24
    """Demonstrations last at least this many steps (the paper: 24 to 30): the hand hovers once done."""
    dart_noise: float = 0.0
    """DART (Laskey et al. 2017): standard deviation (m) of noise added to dx, dy, dz of what is executed, after the
    demonstrator chose its action (its `intended` one, the label), on the steps that travel at full speed (not the
    last step onto a waypoint: a grasp or a push's end stays precise). The next step corrects it, so the demos show
    how to come back onto the plan from where an imperfect imitator's own actions lead. 0 = none."""
    dart_yaw_noise: float = 0.0
    """The same for dyaw (rad)."""

    def __post_init__(self):
        if not (0 < self.speed[0] <= self.speed[1] <= 0.05 and 0 < self.push_speed[0] <= self.push_speed[1] <= 0.05):
            raise ValueError("speed ranges must be (low, high) with 0 < low <= high <= 0.05 m per step (the action limit)")
        if self.carry_height <= 0.04:
            raise ValueError("carry_height must clear the 3.2 cm pieces: > 0.04 m")
        if not (0 <= self.grasp_spread <= 1 and 0 <= self.pull_grasp[0] <= self.pull_grasp[1] <= 1):
            raise ValueError("grasp_spread and the pull_grasp range (low, high) must lie in [0, 1] of the handle's half-length")
        if self.face_temperature < 0 or not 0 <= self.detour <= 1:
            raise ValueError("face_temperature must be >= 0 (0: the cheapest face) and detour a probability in [0, 1]")
        if not (0 <= self.dart_noise <= 0.02 and 0 <= self.dart_yaw_noise <= 0.2):
            raise ValueError(f"dart_noise must be in [0, 0.02] m and dart_yaw_noise in [0, 0.2] rad (0: none), got "
                             f"{self.dart_noise} and {self.dart_yaw_noise}")

    @property
    def injects_noise(self) -> bool:
        """Whether what is executed differs from what the demonstrator intends (DART)."""
        return self.dart_noise > 0 or self.dart_yaw_noise > 0

    @classmethod
    def dart(cls) -> "DemoConfig":
        """The default demonstrator with DART noise on its travel steps: about a third of a step's length."""
        return cls(dart_noise=0.01, dart_yaw_noise=0.1)

    @classmethod
    def steady(cls) -> "DemoConfig":
        """The same plan with its incidental choices fixed: what is left to vary is what the scene asks for.

        The grasp is at the handle's centre (a pull's halfway to its end), the face and grasp yaw are the ones the
        hand turns least to, the tool is carried straight, at one speed. Still drawn per demo: the push direction
        and distance (the goals), the gap behind the pile, a pulled piece's side of the hook, the action noise.
        """
        return cls(speed=(0.0425, 0.0425), push_speed=(0.028, 0.028), grasp_spread=0.0, pull_grasp=(0.5, 0.5),
                   face_temperature=0.0, detour=0.0)


@dataclass
class Waypoint:
    """A fingertip target (x, y, z, yaw) and how to reach it."""

    target: np.ndarray
    speed: float
    tol: float = 0.004
    max_steps: int = 10


def _rot(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


class ScriptedDemonstrator:
    """A policy with privileged access to the env; `act(obs)` returns the next action."""

    def __init__(self, task: TaskInstance, env: TabletopEnv, rng: np.random.Generator, config: DemoConfig | None = None):
        self.task, self.env, self.rng = task, env, rng
        self.cfg = config or DemoConfig()
        self.speed = float(rng.uniform(*self.cfg.speed))
        self.push_speed = float(rng.uniform(*self.cfg.push_speed))
        self.choices: dict = {}  # what this demo decided (recorded with the episode)
        self.intended: np.ndarray | None = None  # the last action as chosen, before DART noise (None: none injected)
        self.reset()

    def reset(self) -> None:
        self._plan: Iterator[Waypoint] = self._script()
        self._wp: Waypoint | None = None
        self._wp_steps = 0
        self.done = False

    # ---- privileged views -----------------------------------------------------------------------------

    def _hand(self) -> np.ndarray:
        return self.env.hand_pose()  # x, y, z, yaw of the fingertips

    def _pose(self, index: int) -> tuple[np.ndarray, float, float]:
        """Top-view position, yaw and height of the layout's object `index`."""
        pos, _, q = self.env.body_pose(index)
        return pos[:2], 2 * math.atan2(q[3], q[0]), float(pos[2])

    def _pieces(self) -> np.ndarray:
        return np.array([self._pose(i)[0] for i in self.task.designated])

    # ---- acting ---------------------------------------------------------------------------------------

    def act(self, obs: Observation) -> np.ndarray:
        while True:
            if self._wp is None or self._reached() or self._wp_steps >= self._wp.max_steps:
                self._wp, self._wp_steps = next(self._plan, None), 0
                if self._wp is None:
                    self.done = True
                    return self._execute(np.concatenate([self.rng.normal(0, self.cfg.noise / 2, 3), [0.0]]).astype(np.float32))
                if self._reached():
                    continue
            break
        self._wp_steps += 1
        delta = self._wp.target - self.env.target
        delta[3] = self._wp.target[3] - self.env.target[3]  # no wrap: the yaw joint lives in [-pi, pi]
        dist = np.linalg.norm(delta[:3])
        travelling = dist > self._wp.speed
        if travelling:
            delta[:3] *= self._wp.speed / dist
        delta[3] = np.clip(delta[3], -0.35, 0.35)
        delta[:3] += self.rng.normal(0, self.cfg.noise, 3)
        delta[3] += self.rng.normal(0, self.cfg.yaw_noise)
        return self._execute(delta.astype(np.float32), travelling)

    def _execute(self, intended: np.ndarray, travelling: bool = False) -> np.ndarray:
        """What is sent to the robot: the intended action, plus DART noise on travel steps (clipped as the env clips)."""
        if not self.cfg.injects_noise:
            return intended
        self.intended = intended
        if not travelling:  # (drawn only then: a demo without travel steps draws as one without DART)
            return intended.copy()
        noise = np.concatenate([self.rng.normal(0, self.cfg.dart_noise, 3), [self.rng.normal(0, self.cfg.dart_yaw_noise)]])
        limit = np.asarray(self.env.config.max_delta)
        return np.clip(intended + noise, -limit, limit).astype(np.float32)

    def _reached(self) -> bool:
        err = self._wp.target - self._hand()
        return bool(np.linalg.norm(err[:3]) < self._wp.tol and abs(err[3]) < 0.08)

    # ---- the plan -------------------------------------------------------------------------------------

    def _script(self) -> Iterator[Waypoint]:
        if self.task.use_tool:
            yield from self._tool_script()
        else:
            yield from self._hand_script()

    def _tool_script(self) -> Iterator[Waypoint]:
        cfg, tool = self.cfg, self.task.tool
        pulling = get_family(self.task.family).pulls
        for attempt in range(2):
            grasp_xy, grasp_yaw = self._choose_grasp(tool, pulling)
            yield Waypoint(np.array([*grasp_xy, cfg.carry_height, grasp_yaw]), self.speed, tol=0.006, max_steps=10)
            yield Waypoint(np.array([*grasp_xy, -0.01, grasp_yaw]), self.speed, tol=0.012, max_steps=3)
            yield Waypoint(np.array([*grasp_xy, cfg.carry_height, grasp_yaw]), self.speed, tol=0.01, max_steps=3)
            if self.env.holding == 0:
                break
        else:
            return  # no grasp: the demo fails and is not kept
        # The tool's pose in the hand, as it ended up.
        hand = self._hand()
        t_xy, t_yaw, t_z = self._pose(0)
        rel_xy = _rot(-hand[3]) @ (t_xy - hand[:2])
        rel_yaw, rel_z = t_yaw - hand[3], t_z - hand[2]
        face, contact = self.choices["face_obj"], self.choices["contact"]
        d = np.asarray(self.task.direction)
        nrm = np.array([-d[1], d[0]])
        u = np.asarray(face.direction)
        tool_yaw = math.atan2(d[1], d[0]) - math.atan2(u[1], u[0])
        hand_yaw = _wrap(tool_yaw - rel_yaw)
        pieces = self._pieces()
        s, lat = pieces @ d, pieces @ nrm
        gap = float(self.rng.uniform(0.015, 0.03))
        lateral = (lat.min() + lat.max()) / 2 + float(self.rng.uniform(-0.006, 0.006))
        face_start = (s.min() - PIECE_HALF - gap) * d + lateral * nrm
        n_u = np.array([-u[1], u[0]])
        face_point = face.offset * u + contact * n_u  # tool frame
        tool_start = face_start - _rot(tool_yaw) @ face_point
        hand_start = tool_start - _rot(hand_yaw) @ rel_xy
        goal_s = float(np.mean(np.asarray(self.task.goals) @ d))
        travel = goal_s - s.min() + gap + float(self.rng.uniform(0.0, 0.01))
        hand_end = hand_start + travel * d
        press = -rel_z - 0.004  # fingertip height that puts the tool on the table, pressed a little
        detour = self.choices["detour"]
        if detour:
            mid = 0.5 * (hand[:2] + hand_start) + detour * nrm
            yield Waypoint(np.array([*mid, cfg.carry_height, 0.5 * (hand[3] + hand_yaw)]), self.speed, tol=0.02, max_steps=5)
        yield Waypoint(np.array([*hand_start, cfg.carry_height, hand_yaw]), self.speed, tol=0.006, max_steps=10)
        yield Waypoint(np.array([*hand_start, press, hand_yaw]), self.speed, tol=0.015, max_steps=3)
        yield Waypoint(np.array([*hand_end, press, hand_yaw]), self.push_speed, tol=0.006, max_steps=9)
        yield Waypoint(np.array([*hand_end, press + 0.04, hand_yaw]), self.speed, tol=0.01, max_steps=2)

    def _choose_grasp(self, tool: ObjectSpec, pulling: bool) -> tuple[np.ndarray, float]:
        """Grasp point and yaw; also decides the working face so the hand turns as little as it can."""
        cfg = self.cfg
        t_xy, t_yaw, _ = self._pose(0)
        handle = tool.parts[tool.handle]
        axis = tool.handle_axis()[:2]
        axis = axis / np.linalg.norm(axis)
        half = handle.half_extent()[:2] @ np.abs(axis)
        # Pulling reaches farthest grasping near the handle's end away from the head.
        u = self.rng.uniform(*cfg.pull_grasp) if pulling else self.rng.uniform(-cfg.grasp_spread, cfg.grasp_spread)
        if pulling and axis[0] < 0:
            u = -u
        grasp_local = np.asarray(handle.pos[:2]) + axis * u * max(half - 0.015, 0.0)
        grasp_xy = t_xy + _rot(t_yaw) @ grasp_local
        axis_yaw = t_yaw + math.atan2(axis[1], axis[0])
        d = np.asarray(self.task.direction)
        pieces = self._pieces()
        spread = float(np.ptp(pieces @ np.array([-d[1], d[0]])) if len(pieces) > 1 else 0.0)
        options, costs = [], []
        for name, face in faces(tool).items():
            if (name == "inner") != pulling:
                continue
            if not pulling and face.width < min(spread + 2 * PIECE_HALF + 0.01, max(f.width for k, f in faces(tool).items() if k != "inner")):
                continue
            tool_yaw = math.atan2(d[1], d[0]) - math.atan2(face.direction[1], face.direction[0])
            for k in (-2, -1, 0, 1, 2):
                g = axis_yaw + k * math.pi
                if not -math.pi <= g <= math.pi:
                    continue
                hand_push = _wrap(tool_yaw - (t_yaw - g))
                options.append((name, face, g))
                costs.append(abs(g - self._hand()[3]) + abs(hand_push - g))
        costs = np.asarray(costs) - min(costs)
        p = np.exp(-costs / cfg.face_temperature) if cfg.face_temperature > 0 else (costs == 0).astype(float)
        name, face, g = options[self.rng.choice(len(options), p=p / p.sum())]
        contact = self._contact(tool, face, pulling)
        side = self.rng.choice([-1.0, 0.0, 1.0], p=[cfg.detour / 2, 1 - cfg.detour, cfg.detour / 2])
        self.choices.update(face=name, face_obj=face, contact=contact, grasp_u=round(float(u), 3),
                            detour=float(side * self.rng.uniform(0.05, 0.09)))
        return grasp_xy, float(g)

    def _contact(self, tool: ObjectSpec, face: Face, pulling: bool) -> float:
        """Where along the face the pile is met (tool-frame lateral coordinate)."""
        if not pulling:
            return face.centre
        # A pulled piece must stay clear of the handle, which runs along the tool's x axis at y = 0.
        clear = tool.handle_width() / 2 + PIECE_HALF + 0.004
        lo, hi = face.lateral[0] + 0.008, face.lateral[1] - 0.008
        sides = [s for s in ((max(lo, clear), hi), (lo, min(hi, -clear))) if s[0] <= s[1]]
        if not sides:
            return face.centre
        a, b = sides[self.rng.integers(len(sides))]
        return float(self.rng.uniform(a, b))

    def _hand_script(self) -> Iterator[Waypoint]:
        """One piece, no tool: close the fingers on a free patch of table, then push the piece with them."""
        hand = self._hand()
        d = np.asarray(self.task.direction)
        piece = self._pieces()[0]
        gap = float(self.rng.uniform(0.015, 0.025))
        behind = piece - d * (PIECE_HALF + 0.012 + gap)
        yaw = float(np.clip(hand[3] + self.rng.normal(0, 0.2), -math.pi, math.pi))
        spot = self._free_spot(hand[:2])
        self.choices.update(face="fingers", detour=0.0)
        low, travel_z = 0.008, 0.042  # closed fingertips clear the 3.2 cm pieces at 4.2 cm, below the reopen height
        yield Waypoint(np.array([*spot, travel_z + 0.02, yaw]), self.speed, tol=0.008, max_steps=6)
        yield Waypoint(np.array([*spot, -0.01, yaw]), self.speed, tol=0.012, max_steps=4)
        yield Waypoint(np.array([*spot, travel_z, yaw]), self.speed, tol=0.008, max_steps=3)
        yield Waypoint(np.array([*behind, travel_z, yaw]), self.speed, tol=0.006, max_steps=10)
        yield Waypoint(np.array([*behind, low, yaw]), self.speed, tol=0.006, max_steps=3)
        goal_s = float(np.asarray(self.task.goals[0]) @ d)
        end = behind + (goal_s - piece @ d + gap) * d
        yield Waypoint(np.array([*end, low, yaw]), self.push_speed, tol=0.006, max_steps=9)
        yield Waypoint(np.array([*end, travel_z, yaw]), self.speed, tol=0.01, max_steps=2)

    def _free_spot(self, near: np.ndarray, clearance: float = 0.06) -> np.ndarray:
        """The table point nearest `near` at least `clearance` from every object (the open hand is 9 cm wide)."""
        rects = [footprint(p.spec, self._pose(i)[0], self._pose(i)[1]) for i, p in enumerate(self.task.layout.objects)]
        square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * clearance
        grid = [near + np.array([dx, dy]) for r in np.arange(0, 0.3, 0.02) for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)
                for dx, dy in [(r * math.cos(a), r * math.sin(a))]]
        for point in grid:
            if abs(point[0]) < 0.26 and abs(point[1]) < 0.2 and not any(rects_overlap(square + point, r) for r in rects):
                return point
        return near

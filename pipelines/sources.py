"""The registry of data sources for `gvf collect`: how each draws a scene and acts in it.

A source draws an episode's setting from the episode's generator (`setup`), builds the policy that acts
in it (`policy`), names the task string, and says whether an attempt is kept. Sources that solve tasks
(demo) retry an episode with fresh draws until an attempt succeeds, so episode i still depends only on
(seed, i).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from gvf_data.env import TabletopEnv
from gvf_data.layouts import LayoutSampler
from gvf_data.scene import Layout
from gvf_data.tasks import FAMILIES, TaskInstance, draw_task, get_family
from gvf_data.tools import ObjectSpec
from gvf.pipelines.demonstrator import DemoConfig, ScriptedDemonstrator
from gvf.pipelines.random_source import RandomPolicy, RandomPolicyConfig


@dataclass(frozen=True)
class Setting:
    """What an episode is played in."""

    layout: Layout
    allowed_region: tuple[float, float, float, float] | None = None
    task: TaskInstance | None = None


@dataclass(frozen=True)
class Source:
    """A registered data source."""

    name: str
    """Registry name (the value of --source)."""
    description: str
    """Paragraph for the dataset card: what the data are and how they vary."""
    setup: Callable[[np.random.Generator, tuple[ObjectSpec, ...], str], Setting]
    """(rng, tool pool, object set) -> the episode's setting."""
    policy: Callable[[np.random.Generator, TabletopEnv, Setting, object], object]
    """(rng, env, setting, model) -> the acting policy (`act(obs)`, optional `done` and `choices`)."""
    task_string: Callable[[Setting, str], str]
    """LeRobot task string of an episode."""
    min_steps: int = 0
    """A policy that is `done` may end the episode once it has this many frames (0: never early)."""
    keep_only_successes: bool = False
    """Attempts that fail are retried with a new draw (unless --keep-failures)."""
    needs_model: bool = False
    """Acts with a trained model given by --policy CKPT."""
    needs_predictor: bool = False
    """Plans with a trained predictor given by --predictor CKPT (the --policy model guides it)."""
    goal_camera: bool = False
    """Episodes have a task: record its goal image as the camera observation.images.goal."""
    demo: DemoConfig | None = None
    """How the scripted demonstrator moves, for the sources that are one."""

    @property
    def records_intended(self) -> bool:
        """Its episodes carry the demonstrator's intended actions beside the executed ones (INTENDED_KEY)."""
        return self.demo is not None and self.demo.injects_noise


def _random_setup(rng, pool, objects) -> Setting:
    return Setting(LayoutSampler(objects, tuple(pool)).sample(rng))


def _demo_setup(rng, pool, objects) -> Setting:
    families = list(FAMILIES.values())
    p = np.array([f.demo_share for f in families])
    usable = [[t for t in pool if f.usable(t)] for f in families]
    p[[not tools for tools in usable]] = 0.0  # a pool without any hook-capable tool simply has no hook demos
    for _ in range(20):  # a tool too big for the drawn family's scene: draw family and tool again
        k = rng.choice(len(families), p=p / p.sum())
        try:
            task = draw_task(families[k].name, usable[k][rng.integers(len(usable[k]))], rng)
        except RuntimeError:
            continue
        return Setting(task.layout, task.allowed_region, task)
    raise RuntimeError(f"no feasible demonstration scene for the tools {[t.name for t in pool]}")


def _demo_task_string(setting: Setting, objects: str) -> str:
    return get_family(setting.task.family).task_string(setting.task)  # the family words it (Family.task_string)


def _demo_source(name: str, description: str, config: DemoConfig) -> Source:
    """A source of scripted demonstrations that move as `config` says."""
    return Source(
        name, description, _demo_setup,
        lambda rng, env, setting, model: ScriptedDemonstrator(setting.task, env, rng, config),
        _demo_task_string,
        min_steps=config.min_steps,
        keep_only_successes=True,
        goal_camera=True,
        demo=config,
    )


SOURCES: dict[str, Source] = {
    "random": Source(
        "random",
        "Autonomous interaction: Gaussian random fingertip displacements with the grasp reflex (paper, "
        "'Autonomous data collection'). The vertical component is biased by the gripper's own state: while "
        "the fingers are open the hand drifts down toward the table so the reflex gets chances to close, and "
        "while they are closed and low it drifts up, lifting what it caught; horizontal moves and yaw are "
        "zero-mean Gaussian, smoothed over time. No object positions are used and no grasp is scripted.",
        _random_setup,
        lambda rng, env, setting, model: RandomPolicy(RandomPolicyConfig(), rng),
        lambda setting, objects: f"random interaction with {objects} on the table",
    ),
    "demo": _demo_source(
        "demo",
        "Teleop-style demonstrations of tool use (a scripted stand-in for the paper's kinesthetic teaching, "
        "with privileged state): approach the tool's handle, descend so the grasp reflex closes, lift, carry "
        "the tool behind the pieces, lower it and sweep, scrape, wipe or hook them to per-episode goals; a "
        "one-piece push is done by hand. 24 to 30 steps at 5 Hz. Only successful demos are kept (all "
        "designated pieces within 5 cm of their goals) unless --keep-failures. **Multi-modal on purpose:** "
        "for the same tool and scene, demos differ in which face does the work (a rake's head or a stick's "
        "left or right side), which way round the handle is grasped (the hand turns either way), whether "
        "the tool is carried around the left or the right of the pile or straight over it, the grasp point "
        "along the handle, speed and noise. These modes are far apart in action space (e.g. a detour of +-5 "
        "to 9 cm, yaw targets pi apart), so a unimodal policy averaging them would carry the tool through "
        "the pile or turn it halfway; `meta/gvf_episodes.jsonl` records each demo's choices.",
        DemoConfig(),
    ),
    "demo_steady": _demo_source(
        "demo_steady",
        "The same scripted demonstrations of tool use as the `demo` source, with their incidental choices fixed "
        "(`DemoConfig.steady`): the handle is grasped at its centre (a hook halfway to its end), the working face "
        "and the grasp's way round are the ones the hand turns least to, the tool is carried straight over the "
        "pile, at one speed. What still varies is what the scene asks for: the push direction and distance (the "
        "per-episode goals), the gap left behind the pile, the side of a hook a pulled piece is met on, and the "
        "Gaussian noise on every action. Only successful demos are kept unless --keep-failures.",
        DemoConfig.steady(),
    ),
    "demo_dart": _demo_source(
        "demo_dart",
        "The same scripted demonstrations of tool use as the `demo` source, with DART noise (Laskey et al. 2017, "
        "`DemoConfig.dart`): on every step that travels at full speed, Gaussian noise (1 cm on dx, dy, dz, 0.1 rad on "
        "dyaw) is added to what is executed after the demonstrator chose its action, and the next step corrects it. "
        "`action` is what was executed (what moved the world), `intended_action` the demonstrator's choice (the label "
        "an imitator learns, so that it learns to come back onto the plan). The last step onto each waypoint is not "
        "perturbed, so grasps and pushes end where the plan says. Only successful demos are kept unless --keep-failures.",
        DemoConfig.dart(),
    ),
    "proposal": Source(
        "proposal",
        "On-policy data (paper, 'Autonomous data collection'): samples of the learned action proposal model "
        "rolled out in demonstration-like scenes with tools present. Every `horizon` steps the model is "
        "conditioned on the current image and state and one action sequence is sampled; all episodes are "
        "kept, successful or not, so the video predictor sees what really happens when the proposed grasps "
        "miss (the paper's fix for over-optimistic predictions).",
        _demo_setup,
        lambda rng, env, setting, model: chunk_agent(model, rng, task=setting.task, env=env),
        lambda setting, objects: "on-policy rollout of the action proposal model",
        needs_model=True,
        goal_camera=True,
    ),
    "planner": Source(
        "planner",
        "On-policy data of the planner: the guided visual MPC agent (`gvf eval --method gvf`: CEM whose first "
        "iteration samples the proposal model, ranked by the learned predictor) acting in demonstration-like scenes "
        "with tools present. All episodes are kept, successful or not: where the planner chose a sequence the "
        "predictor got wrong (a grasp predicted to hold that missed, pieces predicted swept that stayed), the "
        "episode shows what really happened, so a predictor trained on it is corrected where the planner exploits it "
        "(the data-aggregation loop of model-based control, as in DAgger).",
        _demo_setup,
        lambda rng, env, setting, models: planner_agent(models, rng, setting.task, env),
        lambda setting, objects: "on-policy rollout of the guided visual MPC planner",
        needs_model=True,
        needs_predictor=True,
        goal_camera=True,
    ),
}


def chunk_agent(model, rng: np.random.Generator, goal_image: np.ndarray | None = None, task=None, env=None):
    """The proposal model acting through its action queue (imported here: torch only when a model acts)."""
    from gvf.policies.proposal import ChunkAgent

    return ChunkAgent(model, rng, goal_image, task, env)


def planner_agent(models: tuple, rng: np.random.Generator, task, env):
    """The guided planner with (proposal, predictor) at `gvf eval`'s defaults (imported here: torch only when a model acts)."""
    from gvf.policies.factory import planning_predictor
    from gvf.policies.mpc import MPCConfig, VisualMPC

    proposal, predictor = models
    return VisualMPC(task, env, rng, planning_predictor(predictor), MPCConfig(), proposal)


def get_source(name: str) -> Source:
    """The registered source `name`; an unknown name lists the valid ones."""
    if name not in SOURCES:
        raise KeyError(f"unknown source {name!r}; valid sources: {', '.join(SOURCES)}")
    return SOURCES[name]

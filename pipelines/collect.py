"""`gvf collect`: run a data source in the tabletop and write a crash-safe LeRobot dataset.

A source (registered in SOURCES by name) turns an episode generator into an action per step. Everything
is validated before the root is touched; then episodes missing from the journal are simulated and
committed one by one, and the journal is written out as a LeRobot dataset with its card.
"""

from __future__ import annotations

import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from gvf_data import card as cards
from gvf_data.dataset import DatasetError, EpisodeJournal, EpisodeRecord, features
from gvf_data.env import EnvConfig, TabletopEnv
from gvf_data.layouts import OBJECT_SETS, LayoutSampler, episode_rng
from gvf_data.scene import SceneConfig
from gvf_data.tools import ObjectSpec, load_tool_spec, resolve_tools, tool_to_dict
from pipelines.random_source import RandomPolicy, RandomPolicyConfig


@dataclass(frozen=True)
class Source:
    """A registered data source: how its episodes act, and how its dataset card describes it."""

    name: str
    """Registry name (the value of --source)."""
    description: str
    """One paragraph for the dataset card."""
    make_policy: Callable[[np.random.Generator], object]
    """Builds the episode's policy (with `reset()` and `act(obs)`) from the episode's generator."""
    task: Callable[[str], str]
    """Task string of an episode, given the object set."""


SOURCES: dict[str, Source] = {
    "random": Source(
        "random",
        "Autonomous interaction: Gaussian random fingertip displacements with the grasp reflex (paper, "
        "'Autonomous data collection'). The vertical component is biased by the gripper's own state: while "
        "the fingers are open the hand drifts down toward the table so the reflex gets chances to close, and "
        "while they are closed and low it drifts up, lifting what it caught; horizontal moves and yaw are "
        "zero-mean Gaussian, smoothed over time. No object positions are used and no grasp is scripted.",
        lambda rng: RandomPolicy(RandomPolicyConfig(), rng),
        lambda objects: f"random interaction with {objects} on the table",
    ),
}


def get_source(name: str) -> Source:
    if name not in SOURCES:
        raise KeyError(f"unknown source {name!r}; valid sources: {', '.join(SOURCES)}")
    return SOURCES[name]


@dataclass(frozen=True)
class CollectConfig:
    """One `gvf collect` run."""

    source: str
    """Registered data source (see SOURCES)."""
    episodes: int
    """Number of episodes the dataset must hold at the end (existing ones are kept: resume / extend)."""
    root: Path
    """Dataset directory."""
    seed: int = 0
    """Episode i depends only on (seed, i)."""
    objects: str = "tools"
    """Object set: tools, household or mixed."""
    tools: str = "train"
    """Tool pool: train, novel, all, custom, or comma-separated tool names."""
    tool_specs: tuple[Path, ...] = ()
    """User tool files (JSON/YAML) added to the pool."""
    steps: int = 30
    """Frames per episode (the paper's demonstrations have 24-30 at 5 Hz)."""
    height: int = 48
    """Image height (pixels)."""
    width: int = 64
    """Image width (pixels)."""
    use_videos: bool = False
    """Store frames as MP4 video (smaller, lossy) instead of PNG images (exact)."""
    repo_id: str | None = None
    """LeRobot repo id recorded in the dataset; default local/<root name>."""
    command: str = field(default_factory=lambda: shlex.join(["gvf", *sys.argv[1:]]))
    """The command line recorded with the dataset."""

    def __post_init__(self):
        get_source(self.source)
        if self.episodes <= 0:
            raise ValueError(f"--episodes must be a positive number of episodes, got {self.episodes}")
        if self.objects not in OBJECT_SETS:
            raise KeyError(f"unknown object set {self.objects!r}; valid: {', '.join(OBJECT_SETS)}")
        if not 1 <= self.steps <= 1000:
            raise ValueError(f"--steps must be between 1 and 1000 frames per episode, got {self.steps}")
        if self.seed < 0:
            raise ValueError(f"--seed must be a non-negative integer, got {self.seed}")


@dataclass
class Summary:
    """What `gvf collect` reports (the --json output)."""

    episodes: int
    frames: int
    grasp_fraction: float
    tool_grasp_fraction: float
    new_episodes: int
    root: str
    seconds: float

    def line(self) -> str:
        return (f"{self.episodes} episodes ({self.new_episodes} new), {self.frames} frames; grasped and lifted "
                f"something in {self.grasp_fraction:.1%} (a tool in {self.tool_grasp_fraction:.1%}); "
                f"{self.seconds:.1f} s -> {self.root}")


class Collection:
    """A validated collection: `run()` fills the journal and writes the LeRobot dataset."""

    def __init__(self, cfg: CollectConfig):
        self.cfg = cfg
        self.source = get_source(cfg.source)
        custom: list[ObjectSpec] = [load_tool_spec(p) for p in cfg.tool_specs]
        self.tool_pool = resolve_tools(cfg.tools, custom)
        self.sampler = LayoutSampler(cfg.objects, tuple(self.tool_pool))
        self.env_config = EnvConfig(scene=SceneConfig(height=cfg.height, width=cfg.width))
        self.features = features(self.env_config, cfg.use_videos)
        self.fps = round(self.env_config.control_hz)
        self.repo_id = cfg.repo_id or f"local/{Path(cfg.root).resolve().name}"
        # Everything that shapes the episodes: a root made with other values is refused.
        self.identity = {
            "format": 1, "source": cfg.source, "seed": cfg.seed, "objects": cfg.objects, "steps": cfg.steps,
            "tools": [t.name for t in self.tool_pool], "tool_specs": [tool_to_dict(t) for t in custom],
            "height": cfg.height, "width": cfg.width, "fps": self.fps, "use_videos": cfg.use_videos,
            "features": {k: {**v, "shape": list(v["shape"])} for k, v in self.features.items()}, "repo_id": self.repo_id,
        }
        self.journal = EpisodeJournal(Path(cfg.root), self.identity)
        self.journal.check_compatible()
        done = self.journal.committed()
        if done and done[-1] >= cfg.episodes:
            raise DatasetError(f"{cfg.root} already holds {len(done)} episodes (up to index {done[-1]}); "
                               f"--episodes {cfg.episodes} would drop some. Ask for at least {done[-1] + 1}.")

    def run(self, progress: Callable[[int, int], None] | None = None) -> Summary:
        """Collect the missing episodes, then materialise the LeRobot dataset. `progress(done, total)`."""
        cfg, t0 = self.cfg, time.time()
        self.journal.start()
        todo = [i for i in range(cfg.episodes) if i not in set(self.journal.committed())]
        env = TabletopEnv(self.env_config)
        try:
            for k, index in enumerate(todo):
                self.journal.commit(index, self.episode(env, index))
                if progress:
                    progress(cfg.episodes - len(todo) + k + 1, cfg.episodes)
        finally:
            env.close()
        infos = self.journal.infos(cfg.episodes)
        if todo or not self.journal.is_complete(cfg.episodes):
            provenance = {**self.identity, "command": cfg.command, "versions": cards.package_versions()}
            card = cards.render_card(self.repo_id, cfg.source, self.source.description, provenance, infos,
                                     frames=cfg.episodes * cfg.steps)
            self.journal.materialize(cfg.episodes, self.repo_id, self.fps, self.features, cfg.use_videos, card)
        n = cfg.episodes
        return Summary(episodes=n, frames=n * cfg.steps, grasp_fraction=sum(i["grasped"] for i in infos) / n,
                       tool_grasp_fraction=sum(i["grasped_kind"] == "tool" for i in infos) / n,
                       new_episodes=len(todo), root=str(cfg.root), seconds=round(time.time() - t0, 2))

    def episode(self, env: TabletopEnv, index: int) -> EpisodeRecord:
        """Simulate episode `index`; it depends only on (seed, index) and the collection's settings."""
        cfg = self.cfg
        rng = episode_rng(cfg.seed, index)
        layout = self.sampler.sample(rng)
        policy = self.source.make_policy(rng)
        policy.reset()
        obs = env.reset(layout)
        frames = {"images": [], "state": [], "action": [], "env_state": []}
        for _ in range(cfg.steps):
            action = np.asarray(policy.act(obs), dtype=np.float32)
            for key, value in (("images", obs.image), ("state", obs.state), ("action", action), ("env_state", obs.env_state)):
                frames[key].append(value)
            obs = env.step(action)
        lifted = layout.objects[env.ever_lifted].spec if env.ever_lifted is not None else None
        info = {
            "seed": cfg.seed, "source": cfg.source, "objects": cfg.objects,
            "tools": [p.spec.name for p in layout.tools], "tool_families": [p.spec.family for p in layout.tools],
            "tool_splits": [p.spec.split for p in layout.tools], "items": [p.spec.name for p in layout.items],
            "grasped": lifted is not None, "grasped_object": lifted.name if lifted else None,
            "grasped_kind": lifted.kind if lifted else None,
        }
        return EpisodeRecord(np.stack(frames["images"]), np.stack(frames["state"]), np.stack(frames["action"]),
                             np.stack(frames["env_state"]), self.source.task(cfg.objects), info)

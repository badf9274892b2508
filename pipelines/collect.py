"""`gvf collect`: run a data source in the tabletop and write a crash-safe LeRobot dataset.

A source (pipelines/sources.py, registered by name) draws each episode's setting and acts in it.
Everything is validated before the root is touched; then episodes missing from the journal are simulated
and committed one by one, and the journal is written out as a LeRobot dataset with its card. With
`workers` > 1, that many processes simulate disjoint episodes (every workers-th missing one) and commit them
to the same journal; since episode i depends only on (seed, i), the dataset is the one a single process
writes. A worker dies with its parent (PR_SET_PDEATHSIG); a worker that dies lets the others finish their
share, then the run fails naming it, and the same command resumes from what was committed. `backend="ray"`
runs the workers as Ray actors instead, on a local Ray or a cluster (pipelines/collect_ray.py).
"""

from __future__ import annotations

import ctypes
import hashlib
import multiprocessing as mp
import os
import shlex
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from gvf_data import card as cards
from gvf_data.camera import Camera
from gvf_data.dataset import PUBLISH_EVERY, DatasetError, EpisodeJournal, EpisodeRecord, features
from gvf_data.env import EnvConfig, TabletopEnv
from gvf_data.layouts import OBJECT_SETS, episode_rng
from gvf_data.scene import SceneConfig
from gvf_data.seeds import MAX_RETRIES
from gvf_data.tasks import evaluate, goal_image, task_points
from gvf_data.tools import ObjectSpec, load_tool_spec, resolve_tools, tool_to_dict
from gvf.pipelines.sources import Setting, get_source

MAX_ATTEMPTS = 1 + MAX_RETRIES  # draws per episode for sources that keep only successes
BACKENDS = ("local", "ray")  # where --workers run: local processes, or Ray actors (pipelines/collect_ray.py)


class WorkerError(RuntimeError):
    """A collection worker died; what it committed is kept, and the same command resumes."""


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
    keep_failures: bool = False
    """Keep failed attempts of task sources (marked success = false) instead of retrying them."""
    policy: Path | None = None
    """Trained proposal model (gvf train proposal --out DIR) for --source proposal and planner."""
    predictor: Path | None = None
    """Trained predictor (gvf train predictor --out DIR) for --source planner."""
    workers: int = 1
    """Processes (local) or Ray actors (ray) simulating episodes in parallel (the data does not depend on it)."""
    backend: str = "local"
    """Where the workers run: local processes, or Ray actors (a local Ray, or the cluster at ray_address)."""
    ray_address: str | None = None
    """An existing Ray cluster (ray://HOST:10001 or HOST:6379) for backend ray; none: a local Ray just for this run."""
    publish_every: int = PUBLISH_EVERY
    """Episodes per batch made readable (published to the LeRobot files) while the dataset grows."""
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
        if self.publish_every < 1:
            raise ValueError(f"--publish-every must be a positive number of episodes, got {self.publish_every}")
        if not 1 <= self.workers <= 64:
            raise ValueError(f"--workers must be between 1 and 64 processes, got {self.workers}")
        if self.backend not in BACKENDS:
            raise KeyError(f"unknown backend {self.backend!r}; valid backends: {', '.join(BACKENDS)}")
        if self.ray_address is not None and self.backend != "ray":
            raise ValueError(f"--ray-address is for --backend ray (got --backend {self.backend})")
        if get_source(self.source).needs_model != (self.policy is not None):
            raise ValueError(f"--policy CKPT is {'required' if get_source(self.source).needs_model else 'only for --source proposal or planner'}"
                             f" (got --source {self.source}{' --policy ' + str(self.policy) if self.policy else ''})")
        if get_source(self.source).needs_predictor != (self.predictor is not None):
            raise ValueError(f"--predictor CKPT is {'required' if get_source(self.source).needs_predictor else 'only for --source planner'}"
                             f" (got --source {self.source}{' --predictor ' + str(self.predictor) if self.predictor else ''})")
        if get_source(self.source).goal_camera and self.objects != "tools":
            raise ValueError(f"--objects does not apply to --source {self.source}: it uses task scenes (a tool and pieces)")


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
    success_rate: float | None = None
    mean_distance_cm: float | None = None

    def line(self) -> str:
        task = "" if self.success_rate is None else (f"; {self.success_rate:.1%} of attempts succeeded, final distance "
                                                     f"{self.mean_distance_cm:.1f} cm on average")
        return (f"{self.episodes} episodes ({self.new_episodes} new), {self.frames} frames; grasped and lifted "
                f"something in {self.grasp_fraction:.1%} (a tool in {self.tool_grasp_fraction:.1%}){task}; "
                f"{self.seconds:.1f} s -> {self.root}")


class Collection:
    """A validated collection: `run()` fills the journal and writes the LeRobot dataset."""

    def __init__(self, cfg: CollectConfig, journal: bool = True):
        """`journal=False`: only simulate (a Ray actor, maybe on a node without the root; the driver commits)."""
        self.cfg = cfg
        self.source = get_source(cfg.source)
        custom: list[ObjectSpec] = [load_tool_spec(p) for p in cfg.tool_specs]
        self.tool_pool = resolve_tools(cfg.tools, custom)
        self.env_config = EnvConfig(scene=SceneConfig(height=cfg.height, width=cfg.width))
        self.features = features(self.env_config, cfg.use_videos, self.source.goal_camera, self.source.records_intended)
        self.fps = round(self.env_config.control_hz)
        self.repo_id = cfg.repo_id or f"local/{Path(cfg.root).resolve().name}"
        # Everything that shapes the episodes: a root made with other values is refused.
        self.identity = {
            "format": 2,  # 2: task sources record the goal camera
            "source": cfg.source, "seed": cfg.seed, "objects": cfg.objects, "steps": cfg.steps,
            "keep_failures": cfg.keep_failures,
            "tools": [t.name for t in self.tool_pool], "tool_specs": [tool_to_dict(t) for t in custom],
            "height": cfg.height, "width": cfg.width, "fps": self.fps, "use_videos": cfg.use_videos,
            "features": {k: {**v, "shape": list(v["shape"])} for k, v in self.features.items()}, "repo_id": self.repo_id,
        }
        self.model = None
        if self.source.needs_model:
            from gvf.policies.factory import PROPOSERS, load_model, model_folder

            self.model = load_model(cfg.policy, PROPOSERS)
            weights = model_folder(cfg.policy) / "model.safetensors"
            self.identity["policy_sha256"] = hashlib.sha256(weights.read_bytes()).hexdigest()[:16]
        if self.source.needs_predictor:  # the planner: the proposal guides, the predictor ranks
            from gvf.policies.factory import PREDICTOR, load_model, model_folder

            self.model = (self.model, load_model(cfg.predictor, PREDICTOR))
            weights = model_folder(cfg.predictor) / "model.safetensors"
            self.identity["predictor_sha256"] = hashlib.sha256(weights.read_bytes()).hexdigest()[:16]
        if not journal:
            return
        if cfg.ray_address is not None:  # before the root is touched
            from gvf.pipelines.collect_ray import check_reachable

            check_reachable(cfg.ray_address)
        self.journal = EpisodeJournal(Path(cfg.root), self.identity, self.env_config.record())
        self.journal.check_compatible()
        done = self.journal.committed()
        if done and done[-1] >= cfg.episodes:
            raise DatasetError(f"{cfg.root} already holds {len(done)} episodes (up to index {done[-1]}); "
                               f"--episodes {cfg.episodes} would drop some. Ask for at least {done[-1] + 1}.")

    def run(self, progress: Callable[[int, int], None] | None = None) -> Summary:
        """Collect the missing episodes, publishing them to the LeRobot dataset in batches of `publish_every` as
        they complete a gap-free run from episode 0, and the rest at the end. `progress(done, total)`."""
        cfg, t0 = self.cfg, time.time()
        self.journal.start()
        done = set(self.journal.committed())  # one directory listing, not one per episode
        todo = [i for i in range(cfg.episodes) if i not in done]

        def report(k: int) -> None:
            if progress:
                progress(cfg.episodes - len(todo) + k, cfg.episodes)
            batch = self.journal.contiguous() // cfg.publish_every * cfg.publish_every
            if batch > self.journal.published():
                self.journal.publish(batch, self.repo_id, self.fps, self.features, cfg.use_videos)

        if cfg.backend == "ray" and todo:
            from gvf.pipelines.collect_ray import simulate_on_ray

            simulate_on_ray(self, todo, report)
        elif cfg.workers > 1 and len(todo) > 1:
            self.simulate_in_workers(todo, report)
        else:
            self.simulate(todo, report)
        complete = not todo and self.journal.is_complete(cfg.episodes)
        if not complete:
            self.journal.publish(cfg.episodes, self.repo_id, self.fps, self.features, cfg.use_videos)
        infos = self.journal.infos(cfg.episodes)
        frames = sum(i["frames"] for i in infos)
        if not complete:
            provenance = {**self.identity, "command": cfg.command, "versions": cards.package_versions()}
            self.journal.finish(cfg.episodes, cards.render_card(self.repo_id, cfg.source, self.source.description, provenance,
                                                                infos, frames=frames))
        n = cfg.episodes
        summary = Summary(episodes=n, frames=frames, grasp_fraction=sum(i["grasped"] for i in infos) / n,
                          tool_grasp_fraction=sum(i["grasped_kind"] == "tool" for i in infos) / n,
                          new_episodes=len(todo), root=str(cfg.root), seconds=round(time.time() - t0, 2))
        if all("task" in i for i in infos):
            summary.success_rate = round(sum(i["task"]["success"] for i in infos) / sum(i["attempts"] for i in infos), 4)
            summary.mean_distance_cm = round(float(np.mean([i["task"]["mean_distance_cm"] for i in infos])), 2)
        return summary

    def simulate(self, indices: list[int], committed: Callable[[int], None]) -> None:
        """Simulate and commit `indices` in this process; `committed(k)` after the k-th."""
        env = TabletopEnv(self.env_config)
        try:
            for k, index in enumerate(indices, 1):
                self.journal.commit(index, self.episode(env, index))
                committed(k)
        finally:
            env.close()

    def simulate_in_workers(self, todo: list[int], committed: Callable[[int], None]) -> None:
        """Simulate `todo` in cfg.workers processes (spawned: no forked MuJoCo or EGL state), each every n-th index.

        Progress is read off the journal (no queue a killed worker could leave locked); a worker that dies does
        not stop the others: their episodes are committed, then the run fails naming the dead worker."""
        n = min(self.cfg.workers, len(todo))
        ctx = mp.get_context("spawn")
        procs = [ctx.Process(target=_worker, args=(self.cfg, todo[w::n]), name=f"worker {w}", daemon=True) for w in range(n)]
        for p in procs:
            p.start()
        wanted, k = set(todo), 0
        try:
            while True:
                finished = all(p.exitcode is not None for p in procs)
                now = len(wanted.intersection(self.journal.committed()))
                if now > k:
                    k = now
                    committed(k)
                if finished:
                    break
                time.sleep(0.25)
        finally:
            for p in procs:  # on an exception here (Ctrl-C), stop the workers
                if p.is_alive():
                    p.kill()
                p.join()
        if k < len(todo):
            dead = ", ".join(f"{p.name} {_exit_reason(p.exitcode)}" for p in procs if p.exitcode != 0)
            raise WorkerError(f"a collection worker died ({dead}); {len(self.journal.committed())} of {self.cfg.episodes} "
                               "episodes are committed: run the same command again to resume")

    def episode(self, env: TabletopEnv, index: int) -> EpisodeRecord:
        """Simulate episode `index`; it depends only on (seed, index) and the collection's settings.

        Sources that keep only successes draw again (a new, fixed stream per attempt) until one succeeds.
        """
        retry = self.source.keep_only_successes and not self.cfg.keep_failures
        for attempt in range(MAX_ATTEMPTS if retry else 1):
            record = self.play(env, episode_rng(self.cfg.seed, index, attempt))
            record.info["attempts"] = attempt + 1
            if not retry or record.info["task"]["success"]:
                break
        return record

    def play(self, env: TabletopEnv, rng: np.random.Generator) -> EpisodeRecord:
        """One episode in a fresh setting drawn from `rng`, recorded in memory."""
        cfg, source = self.cfg, self.source
        setting: Setting = source.setup(rng, tuple(self.tool_pool), cfg.objects)
        obs = env.reset(setting.layout, setting.allowed_region)
        goal = goal_image(setting.task, env) if source.goal_camera else None  # the goal a stock policy can read
        policy = source.policy(rng, env, setting, self.model)
        frames = {"images": [], "state": [], "action": [], "env_state": [], "intended": []}
        for t in range(cfg.steps):
            action = np.asarray(policy.act(obs), dtype=np.float32)
            for key, value in (("images", obs.image), ("state", obs.state), ("action", action), ("env_state", obs.env_state)):
                frames[key].append(value)
            if source.records_intended:
                frames["intended"].append(policy.intended)
            obs = env.step(action)
            if source.min_steps and getattr(policy, "done", False) and t + 1 >= source.min_steps:
                break
        layout = setting.layout
        lifted = layout.objects[env.ever_lifted].spec if env.ever_lifted is not None else None
        info = {
            "seed": cfg.seed, "source": cfg.source, "objects": cfg.objects, "frames": len(frames["action"]),
            "tools": [p.spec.name for p in layout.tools], "tool_families": [p.spec.family for p in layout.tools],
            "tool_splits": [p.spec.split for p in layout.tools], "items": [p.spec.name for p in layout.items],
            "grasped": lifted is not None, "grasped_object": lifted.name if lifted else None,
            "grasped_kind": lifted.kind if lifted else None,
        }
        if setting.task is not None:
            info["task"] = task_info(env, setting.task)
            info["choices"] = {k: v for k, v in getattr(policy, "choices", {}).items() if isinstance(v, (int, float, str))}
        return EpisodeRecord(np.stack(frames["images"]), np.stack(frames["state"]), np.stack(frames["action"]),
                             np.stack(frames["env_state"]), source.task_string(setting, cfg.objects), info, goal,
                             intended=np.stack(frames["intended"]) if source.records_intended else None)


def task_info(env: TabletopEnv, task) -> dict:
    """The goal of a task in world and pixel coordinates, and how the episode ended (the one metric)."""
    cam = Camera.from_model(env.model, env.config.scene.height, env.config.scene.width)
    start, goal = task_points(task)
    return {"family": task.family, "designated": list(task.designated), "use_tool": task.use_tool,
            "designated_world": start.round(4).tolist(), "goals_world": goal.round(4).tolist(),
            "designated_pixels": cam.project(start).round(2).tolist(), "goal_pixels": cam.project(goal).round(2).tolist(),
            "allowed_region": list(task.allowed_region) if task.allowed_region else None,
            **evaluate(env.object_positions(), task)}


def die_with_parent(sig: int = signal.SIGKILL) -> None:
    """Have the kernel send this process `sig` when its parent dies, even by SIGKILL (PR_SET_PDEATHSIG; Linux only): a
    worker, or a server started for a command, never outlives the command. Also usable as a Popen preexec_fn."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, sig)  # 1 = PR_SET_PDEATHSIG


def _worker(cfg: CollectConfig, indices: list[int]) -> None:
    """A collection worker: simulate and commit `indices`."""
    die_with_parent()
    become_worker(cfg)
    collection = Collection(cfg)
    collection.simulate(indices, lambda k: None)


def become_worker(cfg: CollectConfig) -> None:
    """Settings of a process that simulates for a publishing parent (a local worker, a Ray actor). It yields the CPU to
    the parent (nice 5): the parent publishes what the workers commit, and starved of a core it was the run's critical
    path (2 workers: 1.46x one worker at equal priority, 1.68x niced; benchmarks/results/collect_workers_publish.json).
    A worker that runs a model uses one torch thread: side-by-side torch processes oversubscribe the cores otherwise."""
    os.nice(5)
    if get_source(cfg.source).needs_model:
        import torch

        torch.set_num_threads(1)


def _exit_reason(code: int | None) -> str:
    if code is None:
        return "still running"
    return f"killed by {signal.Signals(-code).name}" if code < 0 else f"exit code {code}"

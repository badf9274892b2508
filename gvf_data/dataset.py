"""Crash-safe LeRobot v3.0 datasets: a per-episode journal, materialised with LeRobot's own writer.

LeRobot's writer keeps its parquet files open until `finalize()`; a process killed before that leaves
every episode of the session unreadable (seen with lerobot 0.4.4 and 0.6.1; huggingface/lerobot#2495). So a collection
commits each finished episode on its own to `ROOT/.gvf/episodes/episode_NNNNNN.npz` (temp file, fsync,
`os.replace`: an episode file is either complete or absent). Once all N episodes are committed, the
journal is written out as a LeRobot dataset with `LeRobotDataset.create / add_frame / save_episode /
finalize` into `ROOT/.gvf/build`, which is then moved into ROOT. The journal is the source of truth: a
run killed at any moment loses at most the episode in progress, and the next run resumes from the
journal and rebuilds the LeRobot files (derived data) if they were not marked complete.

Layout of ROOT:
    meta/ data/ [videos/]       the LeRobot dataset (read it with `open_dataset`)
    meta/gvf_episodes.jsonl     one JSON object per episode: tools, families, split, seed, grasp, ...
    README.md                   the dataset card (rendered from dataset_cards/)
    .gvf/manifest.json          what made the dataset; a rerun with other settings is refused
    .gvf/episodes/              the journal
    .gvf/complete.json          written last: the LeRobot files match the journal
"""

from __future__ import annotations

import io
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gvf_data.env import ACTION_NAMES, STATE_NAMES, EnvConfig

CAMERA = "front"
IMAGE_KEY = f"observation.images.{CAMERA}"
GOAL_KEY = "observation.images.goal"  # demos: the scene with the designated objects at their goals, every frame
INFO_FILE = "meta/gvf_episodes.jsonl"


class DatasetError(RuntimeError):
    """A root that cannot be used as asked; the message says why and what to do."""


@dataclass
class EpisodeRecord:
    """One finished episode, as committed to the journal."""

    images: np.ndarray
    """(T, H, W, 3) uint8 camera frames."""
    state: np.ndarray
    """(T, 5) float32 robot state."""
    action: np.ndarray
    """(T, 4) float32 actions; action t is taken after observing frame t."""
    env_state: np.ndarray
    """(T, D) float32 privileged state."""
    task: str
    """Task string of the episode (LeRobot's per-frame 'task')."""
    info: dict
    """Per-episode facts (JSON-serialisable): tools, families, split, seed, source, grasped, ..."""
    goal: np.ndarray | None = None
    """(H, W, 3) uint8 goal image of a task episode (stored once, written as the goal camera of every frame)."""

    def __post_init__(self):
        t = len(self.images)
        if t == 0 or not all(len(a) == t for a in (self.state, self.action, self.env_state)):
            raise ValueError("an episode needs T >= 1 frames and the same T for images, state, action and env_state")


def features(env_config: EnvConfig, use_videos: bool, goal_camera: bool = False) -> dict:
    """LeRobot feature spec of a gvf dataset (with the goal as a second camera for task sources)."""
    scene = env_config.scene
    camera = {"dtype": "video" if use_videos else "image", "shape": (scene.height, scene.width, 3),
              "names": ["height", "width", "channels"]}
    return {
        IMAGE_KEY: camera,
        **({GOAL_KEY: dict(camera)} if goal_camera else {}),
        "observation.state": {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
        "action": {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
        "observation.environment_state": {"dtype": "float32", "shape": (len(env_config.env_state_names),),
                                          "names": env_config.env_state_names},
    }


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))


def write_atomic(path: Path, data: bytes) -> None:
    """Write a file so that it is either complete or absent, even if the process is killed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files; datasets are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def check_writable(root: Path) -> None:
    """Refuse a root that cannot be created or written, before anything is written."""
    root = Path(root)
    probe = root
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise DatasetError(f"cannot create {root}: {probe} is a file, not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise DatasetError(f"cannot write to {probe}: permission denied; choose a root you can write to")


class EpisodeJournal:
    """The committed episodes of one dataset root, and the manifest that says what made them."""

    def __init__(self, root: Path, manifest: dict):
        """`manifest` = everything that shapes the episodes (source, seed, objects, features, fps, ...)."""
        self.root = Path(root)
        self.manifest = _jsonable(manifest)
        self.dir = self.root / ".gvf"
        self.episodes_dir = self.dir / "episodes"

    # ---- checks before anything is written ----------------------------------------------------------

    def check_compatible(self) -> None:
        """Refuse a root holding something else: another dataset, or one made with other settings."""
        check_writable(self.root)
        manifest_path = self.dir / "manifest.json"
        if manifest_path.exists():
            old = json.loads(manifest_path.read_text())
            diffs = sorted(k for k in set(old) | set(self.manifest) if old.get(k) != self.manifest.get(k))
            if diffs:
                detail = "; ".join(f"{k}: existing {old.get(k)!r} vs requested {self.manifest.get(k)!r}" for k in diffs[:4])
                raise DatasetError(f"{self.root} already holds a dataset made with other settings ({detail}). "
                                   "Use the same settings to resume or extend it, or choose another --root.")
        elif self.root.exists() and any(self.root.iterdir()):
            what = "a LeRobot dataset not made by gvf" if (self.root / "meta" / "info.json").exists() else "other files"
            raise DatasetError(f"{self.root} is not empty and holds {what}; choose a new or empty --root")

    # ---- the journal --------------------------------------------------------------------------------

    def committed(self) -> list[int]:
        """Indices of the committed episodes, sorted."""
        if not self.episodes_dir.exists():
            return []
        return sorted(int(p.stem.split("_")[1]) for p in self.episodes_dir.glob("episode_*.npz"))

    def start(self) -> None:
        """Record the manifest (once); from here on the root belongs to this dataset."""
        if not (self.dir / "manifest.json").exists():
            write_atomic(self.dir / "manifest.json", json.dumps(self.manifest, indent=2).encode())
        for leftover in self.episodes_dir.glob(".*.tmp") if self.episodes_dir.exists() else ():
            leftover.unlink()  # a half-written episode of a killed run

    def commit(self, index: int, record: EpisodeRecord) -> None:
        buf = io.BytesIO()
        goal = {} if record.goal is None else {"goal": record.goal}
        np.savez_compressed(buf, images=record.images, state=record.state, action=record.action,
                            env_state=record.env_state, task=np.array(record.task),
                            info=np.array(json.dumps(_jsonable(record.info))), **goal)
        write_atomic(self.episodes_dir / f"episode_{index:06d}.npz", buf.getvalue())
        (self.dir / "complete.json").unlink(missing_ok=True)  # the LeRobot files no longer cover the journal

    def load(self, index: int) -> EpisodeRecord:
        with np.load(self.episodes_dir / f"episode_{index:06d}.npz") as z:
            return EpisodeRecord(z["images"], z["state"], z["action"], z["env_state"], str(z["task"]), json.loads(str(z["info"])),
                                 z["goal"] if "goal" in z.files else None)

    def infos(self, n: int) -> list[dict]:
        """Per-episode facts of episodes 0..n-1 (reads only the small 'info' member of each file)."""
        out = []
        for i in range(n):
            with np.load(self.episodes_dir / f"episode_{i:06d}.npz") as z:
                out.append(json.loads(str(z["info"])))
        return out

    # ---- the LeRobot dataset ------------------------------------------------------------------------

    def is_complete(self, n: int) -> bool:
        path = self.dir / "complete.json"
        return path.exists() and json.loads(path.read_text()).get("episodes") == n

    def materialize(self, n: int, repo_id: str, fps: int, feature_spec: dict, use_videos: bool, card: str | None = None) -> None:
        """Write episodes 0..n-1 of the journal as a LeRobot dataset in ROOT (replacing older LeRobot files)."""
        import datasets
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        datasets.disable_progress_bars()  # one rich bar per collection is enough
        build = self.dir / "build"
        shutil.rmtree(build, ignore_errors=True)
        ds = LeRobotDataset.create(repo_id, fps, feature_spec, root=build, use_videos=use_videos, video_backend="pyav",
                                   robot_type="gvf_cartesian_gripper")
        infos = []
        for i in range(n):
            ep = self.load(i)
            goal = {GOAL_KEY: ep.goal} if GOAL_KEY in feature_spec else {}
            for t in range(len(ep.images)):
                ds.add_frame({IMAGE_KEY: ep.images[t], "observation.state": ep.state[t], "action": ep.action[t],
                              "observation.environment_state": ep.env_state[t], "task": ep.task, **goal})
            ds.save_episode()
            infos.append({"episode_index": i, **ep.info})
        ds.finalize()
        (build / INFO_FILE).write_text("".join(json.dumps(info) + "\n" for info in infos))
        # Swap the LeRobot folders in. Not atomic as a whole, which is why complete.json is written last:
        # a run killed in between finds no marker and rebuilds from the journal.
        (self.dir / "complete.json").unlink(missing_ok=True)
        for name in ("meta", "data", "videos", "images"):
            shutil.rmtree(self.root / name, ignore_errors=True)
            if (build / name).exists():
                os.replace(build / name, self.root / name)
        shutil.rmtree(build, ignore_errors=True)
        if card is not None:
            write_atomic(self.root / "README.md", card.encode())
        write_atomic(self.dir / "complete.json", json.dumps({"episodes": n}).encode())


# ---- reading -----------------------------------------------------------------------------------------

def open_dataset(root: Path, **kwargs):
    """The LeRobotDataset at `root` (decoded with PyAV: torchcodec lacks FFmpeg libraries here)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    if not (root / "meta" / "info.json").exists():
        hint = " (collection not finished: run the same gvf collect command again)" if (root / ".gvf").exists() else ""
        raise DatasetError(f"{root} holds no LeRobot dataset{hint}")
    repo_id = json.loads((root / ".gvf" / "manifest.json").read_text()).get("repo_id", f"local/{root.name}") \
        if (root / ".gvf" / "manifest.json").exists() else f"local/{root.name}"
    return LeRobotDataset(repo_id, root=root, video_backend="pyav", **kwargs)


def episode_infos(root: Path) -> list[dict]:
    """Per-episode facts (tool names, families, split, seed, source, grasped, ...), in episode order."""
    path = Path(root) / INFO_FILE
    if not path.exists():
        raise DatasetError(f"{path} is missing: {root} is not a finished gvf dataset")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]

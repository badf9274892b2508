"""Crash-safe LeRobot v3.0 datasets: a per-episode journal, published in batches as LeRobot's files.

LeRobot's writer keeps its parquet files open until `finalize()`; a process killed before that leaves
every episode of the session unreadable (seen with lerobot 0.4.4 and 0.6.1; huggingface/lerobot#2495). So a collection
commits each finished episode on its own to `ROOT/.gvf/episodes/episode_NNNNNN.npz` (temp file, fsync,
`os.replace`: an episode file is either complete or absent). Every `publish_every` episodes (and at the end) the
committed episodes that follow the published ones without a gap are *published*: appended (image datasets by
gvf_data/episode_writer.py, which writes LeRobot's files from whole episodes with LeRobot's own metadata writer and
stats, 14x faster than LeRobot's frame-by-frame writer; video datasets by LeRobot's writer: `LeRobotDataset.create`
or `.resume`, add_frame / save_episode / finalize) to a staging copy of ROOT's dataset (`ROOT/.gvf/merge`: `meta/` copied, the data and video files hard-linked: a
resumed writer starts new files and never rewrites old ones), which is then moved into ROOT; their journal
files are then deleted, so at the end ROOT holds the LeRobot files and little else. A dataset is therefore
readable by `LeRobotDataset` while it grows, one batch at a time, and a batch costs what its own episodes cost.

Crash safety: ROOT's LeRobot files change only by the move, which starts once `.gvf/publishing.json` names what to
move in and the new episode count; a run killed before that finds the old files intact (the half-built stage
is thrown away and rebuilt from the journal), a run killed after it finishes the move first (every step of it
can be repeated). So a kill at any moment loses at most the episodes in progress.

Layout of ROOT:
    meta/ data/ [videos/]       the LeRobot dataset (read it with `open_dataset`): episodes 0..published-1
    meta/gvf_episodes.jsonl     one JSON object per episode: tools, families, split, seed, grasp, ...
    README.md                   the dataset card (rendered from dataset_cards/), written at the end
    .gvf/manifest.json          what made the dataset; a rerun with other settings is refused
    .gvf/world.json             the world the episodes were simulated in (EnvConfig.record()): models trained on
                                the dataset carry it, and evaluation refuses a model from another world
    .gvf/episodes/              the journal: committed episodes not yet published
    .gvf/published.json         how many episodes the LeRobot files hold
    .gvf/complete.json          written last: all N asked for are published and the card is written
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

from gvf_data.constants import ACTION_KEY, ACTION_NAMES, ENV_KEY, GOAL_KEY, IMAGE_KEY, INTENDED_KEY, STATE_KEY, STATE_NAMES
from gvf_data.env import EnvConfig
INFO_FILE = "meta/gvf_episodes.jsonl"
PUBLISH_EVERY = 50  # episodes per batch that becomes readable while a dataset grows
LEROBOT_DIRS = ("meta", "data", "videos", "images")  # what LeRobot writes under a dataset root
ROBOT_TYPE = "gvf_cartesian_gripper"  # LeRobot's robot_type of every gvf dataset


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
    png: list[bytes] | None = None
    """The camera frames PNG-encoded, once they are (the journal holds them so: the worker that simulated the
    episode encodes them, and the LeRobot files take the same bytes)."""
    intended: np.ndarray | None = None
    """(T, 4) float32 the demonstrator's intended actions, where noise was injected into what it executed (DART)."""

    def __post_init__(self):
        t = len(self.images)
        if t == 0 or not all(len(a) == t for a in (self.state, self.action, self.env_state)):
            raise ValueError("an episode needs T >= 1 frames and the same T for images, state, action and env_state")
        if self.intended is not None and len(self.intended) != t:
            raise ValueError(f"an episode of {t} frames needs {t} intended actions, got {len(self.intended)}")
        if self.png is not None and len(self.png) != t:
            raise ValueError(f"an episode of {t} frames needs {t} PNG frames, got {len(self.png)}")


def png(image: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG bytes (lossless). OpenCV's default settings: 4x faster than LeRobot's PIL at level
    6 and about a third larger (2.7 against 2.0 kB a frame here)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))  # OpenCV writes BGR
    if not ok:
        raise RuntimeError(f"OpenCV could not PNG-encode an image of shape {image.shape}")
    return buf.tobytes()


def features(env_config: EnvConfig, use_videos: bool, goal_camera: bool = False, intended: bool = False) -> dict:
    """LeRobot feature spec of a gvf dataset (with the goal as a second camera for task sources, and the intended
    actions beside the executed ones for sources that inject noise)."""
    scene = env_config.scene
    camera = {"dtype": "video" if use_videos else "image", "shape": (scene.height, scene.width, 3),
              "names": ["height", "width", "channels"]}
    return {
        IMAGE_KEY: camera,
        **({GOAL_KEY: dict(camera)} if goal_camera else {}),
        STATE_KEY: {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
        ACTION_KEY: {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
        **({INTENDED_KEY: {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)}} if intended else {}),
        ENV_KEY: {"dtype": "float32", "shape": (len(env_config.env_state_names),), "names": env_config.env_state_names},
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

    def __init__(self, root: Path, manifest: dict, world: dict | None = None):
        """`manifest` = everything that shapes the episodes (source, seed, objects, features, fps, ...); `world` = the
        EnvConfig record they are simulated in."""
        self.root = Path(root)
        self.manifest = _jsonable(manifest)
        self.world = world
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

    def journalled(self) -> list[int]:
        """Indices of the committed episodes still in the journal (not yet published), sorted."""
        if not self.episodes_dir.exists():
            return []
        return sorted(int(p.stem.split("_")[1]) for p in self.episodes_dir.glob("episode_*.npz"))

    def committed(self) -> list[int]:
        """Indices of the committed episodes (published or in the journal), sorted."""
        return sorted(set(range(self.published())) | set(self.journalled()))

    def contiguous(self) -> int:
        """How many episodes, from episode 0 on, are committed without a gap."""
        done, k = set(self.committed()), 0
        while k in done:
            k += 1
        return k

    def published(self) -> int:
        """The LeRobot files in ROOT hold episodes 0..published-1."""
        path = self.dir / "published.json"
        if path.exists():
            return json.loads(path.read_text())["episodes"]
        # A dataset written whole before publication in batches: its journal still holds every episode.
        legacy = self.dir / "complete.json"
        return json.loads(legacy.read_text())["episodes"] if legacy.exists() else 0

    def start(self) -> None:
        """Record the manifest (once); from here on the root belongs to this dataset."""
        if not (self.dir / "manifest.json").exists():
            if self.world is not None:  # with a new dataset only: an older one's episodes may come from another world
                write_atomic(self.dir / "world.json", json.dumps(self.world, indent=2).encode())
            write_atomic(self.dir / "manifest.json", json.dumps(self.manifest, indent=2).encode())
        for leftover in self.episodes_dir.glob(".*.tmp") if self.episodes_dir.exists() else ():
            leftover.unlink()  # a half-written episode of a killed run
        self.recover()

    def commit(self, index: int, record: EpisodeRecord) -> None:
        """Episode `index` into the journal: its frames as the PNG bytes the LeRobot files will hold (encoded here,
        in the process that simulated it) and as raw pixels (for the stats: decoding them costs the publisher more
        than reading 0.3 MB), the rest as arrays. Uncompressed: the journal only holds episodes until they are published."""
        encoded = {}
        if not self.manifest.get("use_videos"):  # (video datasets are encoded by LeRobot's writer)
            frames = record.png if record.png is not None else [png(image) for image in record.images]
            encoded = {"png": np.frombuffer(b"".join(frames), np.uint8), "png_sizes": np.array([len(f) for f in frames])}
        buf = io.BytesIO()
        optional = {key: value for key, value in (("goal", record.goal), ("intended", record.intended)) if value is not None}
        np.savez(buf, **encoded, images=record.images, state=record.state, action=record.action, env_state=record.env_state,
                 task=np.array(record.task), info=np.array(json.dumps(_jsonable(record.info))), **optional)
        write_atomic(self.episodes_dir / f"episode_{index:06d}.npz", buf.getvalue())
        (self.dir / "complete.json").unlink(missing_ok=True)  # the LeRobot files no longer cover the journal

    def load(self, index: int) -> EpisodeRecord:
        with np.load(self.episodes_dir / f"episode_{index:06d}.npz") as z:
            frames = None  # a video dataset's, or an older gvf's (the frames as a compressed array only)
            if "png" in z.files:
                blob, ends = z["png"].tobytes(), np.cumsum(z["png_sizes"])
                frames = [blob[a:b] for a, b in zip(np.concatenate([[0], ends[:-1]]), ends)]
            return EpisodeRecord(z["images"], z["state"], z["action"], z["env_state"], str(z["task"]), json.loads(str(z["info"])),
                                 z["goal"] if "goal" in z.files else None, frames,
                                 z["intended"] if "intended" in z.files else None)

    def infos(self, n: int) -> list[dict]:
        """Per-episode facts of episodes 0..n-1: the published ones' from ROOT, the others' from the small 'info'
        member of their journal files."""
        p = min(self.published(), n)
        out = [{k: v for k, v in info.items() if k != "episode_index"} for info in episode_infos(self.root)[:p]] if p else []
        for i in range(p, n):
            with np.load(self.episodes_dir / f"episode_{i:06d}.npz") as z:
                out.append(json.loads(str(z["info"])))
        return out

    # ---- the LeRobot dataset ------------------------------------------------------------------------

    def is_complete(self, n: int) -> bool:
        path = self.dir / "complete.json"
        return path.exists() and json.loads(path.read_text()).get("episodes") == n and self.published() == n

    def publish(self, upto: int, repo_id: str, fps: int, feature_spec: dict, use_videos: bool) -> None:
        """Append the committed episodes published..upto-1 (no gap among them) to the LeRobot dataset in ROOT.

        `write_lerobot` appends them (resuming the dataset: new data and episode files, old ones never rewritten) to a
        staging copy of ROOT's dataset: `meta/` copied (small), `data/` and `videos/` hard
        links to ROOT's files. So a batch costs what its own episodes cost, whatever the dataset's size."""
        self.recover()
        start = self.published()
        if upto <= start:
            return
        stage = self.dir / "merge"
        shutil.rmtree(stage, ignore_errors=True)
        if start > 0:
            stage.mkdir(parents=True)
            shutil.copytree(self.root / "meta", stage / "meta")
            for name in ("data", "videos"):
                if (self.root / name).exists():
                    shutil.copytree(self.root / name, stage / name, copy_function=_link_or_copy)
        write_lerobot(stage, ((i, self.load(i)) for i in range(start, upto)), repo_id, fps, feature_spec, use_videos,
                      resume=start > 0)
        write_atomic(self.dir / "publishing.json", json.dumps({"from": stage.name, "episodes": upto}).encode())
        self.recover()

    def recover(self) -> None:
        """Finish what a publication left: with its marker, move the new LeRobot files in (each step repeatable),
        record the count and drop the published episodes' journal files; a half-built stage goes."""
        marker = self.dir / "publishing.json"
        if marker.exists():
            todo = json.loads(marker.read_text())
            source = self.dir / todo["from"]
            for name in LEROBOT_DIRS:
                if (source / name).exists():  # not moved yet (a kill may have come between the two lines)
                    shutil.rmtree(self.root / name, ignore_errors=True)
                    os.replace(source / name, self.root / name)
            write_atomic(self.dir / "published.json", json.dumps({"episodes": todo["episodes"]}).encode())
        published = self.published()
        if (self.dir / "published.json").exists():  # (a dataset written whole keeps its journal)
            for i in self.journalled():
                if i < published:
                    (self.episodes_dir / f"episode_{i:06d}.npz").unlink()
        for half in ("merge", "build"):  # build: a dataset written whole by an older gvf, killed
            shutil.rmtree(self.dir / half, ignore_errors=True)
        marker.unlink(missing_ok=True)

    def finish(self, n: int, card: str | None) -> None:
        """After the last publication: the card, then the marker that all n episodes are there."""
        if card is not None:
            write_atomic(self.root / "README.md", card.encode())
        write_atomic(self.dir / "complete.json", json.dumps({"episodes": n}).encode())


def write_lerobot(out: Path, episodes, repo_id: str, fps: int, feature_spec: dict, use_videos: bool, resume: bool = False,
                  file_mb: int | None = None, frame_by_frame: bool = False) -> None:
    """`episodes` ((index, EpisodeRecord), ...) written as a new LeRobot dataset at `out`, or (resume) appended to the
    one there; their facts go to INFO_FILE. Image datasets: gvf_data/episode_writer.py (the same files, written from
    the episodes in memory); video datasets, or any with `frame_by_frame` (the reference the tests compare against):
    LeRobot's own writer. `file_mb`: LeRobot's `data_files_size_in_mb` of a new dataset (None: LeRobot's default)."""
    if not resume:
        shutil.rmtree(out, ignore_errors=True)
    infos = []

    def records():
        for index, ep in episodes:
            infos.append({"episode_index": index, **ep.info})
            yield ep

    write = _write_frame_by_frame if use_videos or frame_by_frame else _write_whole_episodes
    write(out, records(), repo_id, fps, feature_spec, use_videos, resume, file_mb)
    with open(out / INFO_FILE, "a") as f:
        f.write("".join(json.dumps(info) + "\n" for info in infos))


def _write_whole_episodes(out: Path, records, repo_id: str, fps: int, feature_spec: dict, use_videos: bool,
                          resume: bool, file_mb: int | None) -> None:
    from gvf_data.episode_writer import EpisodeWriter

    writer = EpisodeWriter(out, repo_id, fps, feature_spec, ROBOT_TYPE, resume, file_mb)
    for ep in records:
        writer.add(ep)
    writer.finalize()


def _write_frame_by_frame(out: Path, records, repo_id: str, fps: int, feature_spec: dict, use_videos: bool,
                          resume: bool, file_mb: int | None) -> None:
    """LeRobot's own writer: add_frame / save_episode / finalize."""
    import datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    datasets.disable_progress_bars()  # one rich bar per collection is enough
    if resume:
        ds = LeRobotDataset.resume(repo_id, root=out, video_backend="pyav")
    else:
        ds = LeRobotDataset.create(repo_id, fps, feature_spec, root=out, use_videos=use_videos, video_backend="pyav",
                                   robot_type=ROBOT_TYPE, data_files_size_in_mb=file_mb)
    datasets.disable_progress_bars()  # again: LeRobot's loaders switch them back on when they finish
    for ep in records:
        goal = {GOAL_KEY: ep.goal} if GOAL_KEY in feature_spec else {}
        for t in range(len(ep.images)):
            intended = {INTENDED_KEY: ep.intended[t]} if INTENDED_KEY in feature_spec else {}
            ds.add_frame({IMAGE_KEY: ep.images[t], STATE_KEY: ep.state[t], ACTION_KEY: ep.action[t],
                          ENV_KEY: ep.env_state[t], "task": ep.task, **goal, **intended})
        ds.save_episode()
    ds.finalize()


def _link_or_copy(src: str, dst: str) -> None:
    """A hard link where the filesystem allows one (the staging copy costs nothing), else a copy."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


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


def dataset_world(root: Path) -> dict | None:
    """The world (EnvConfig record) the dataset's episodes were simulated in; None for a dataset made before it was recorded."""
    path = Path(root) / ".gvf" / "world.json"
    return json.loads(path.read_text()) if path.exists() else None

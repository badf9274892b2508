"""SIGKILL a real `gvf collect` at different moments; the rerun must end with the uninterrupted dataset."""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import GVF, collect_json
from test_dataset import frames
from gvf_data.dataset import episode_infos, open_dataset
from gvf.pipelines.training import load_episodes

ARGS = ["--source", "random", "--episodes", "6", "--steps", "10", "--seed", "21"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("ref") / "ds"
    collect_json(*ARGS, "--root", root)
    return frames(root)


def kill_when(root, ready, extra=(), victim=lambda proc: proc.pid, timeout=300):
    """Start the collection, SIGKILL `victim(proc)` (the collection itself by default) as soon as `ready(root)`
    holds; return the finished process, its stderr in `stderr_text`."""
    log = Path(root).parent / "stderr.txt"
    proc = subprocess.Popen([GVF, "collect", *ARGS, *extra, "--root", str(root)], stdout=subprocess.DEVNULL, stderr=log.open("w"))
    t0 = time.time()
    try:
        while not ready(root):
            assert proc.poll() is None, "the collection ended before the moment to kill it"
            assert time.time() - t0 < timeout
            time.sleep(0.002)
        os.kill(victim(proc), signal.SIGKILL)
    finally:
        proc.wait(timeout=timeout)
        proc.stderr_text = log.read_text()
    return proc


def workers_of(proc) -> list[int]:
    """PIDs of a collection's worker processes (multiprocessing spawn children; not its resource tracker)."""
    kids = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
    return [int(k) for k in kids if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes()]


def committed(root):
    """Episodes committed: published to the LeRobot files, or waiting in the journal. A union, as the journal counts
    them: a kill between recording a publication and deleting its journal files leaves episodes in both."""
    d = root / ".gvf" / "episodes"
    journal = {int(p.stem.split("_")[1]) for p in d.glob("episode_*.npz")} if d.exists() else set()
    return len(set(range(published(root))) | journal)


def published(root) -> int:
    path = root / ".gvf" / "published.json"
    return json.loads(path.read_text())["episodes"] if path.exists() else 0


BATCHES = ("--publish-every", "2")  # 6 episodes published 2 at a time: created, then appended to twice


@pytest.mark.parametrize("moment", ["mid-collection", "during-lerobot-write", "mid-batch"])
def test_sigkill_then_rerun_gives_the_uninterrupted_dataset(tmp_path, reference, moment):
    root = tmp_path / "ds"
    if moment == "mid-collection":
        assert kill_when(root, lambda r: committed(r) >= 3).returncode == -signal.SIGKILL
        assert 3 <= committed(root) < 6
        assert not (root / "meta" / "info.json").exists()
    elif moment == "during-lerobot-write":  # the one batch, at the end
        assert kill_when(root, lambda r: (r / ".gvf" / "merge").exists()).returncode == -signal.SIGKILL
        assert committed(root) == 6
        assert not (root / ".gvf" / "complete.json").exists()
    else:  # while LeRobot's writer appends the second batch to the staging copy of the first
        ready = lambda r: published(r) == 2 and (r / ".gvf" / "merge").exists()
        assert kill_when(root, ready, extra=BATCHES).returncode == -signal.SIGKILL
        assert published(root) == 2 and open_dataset(root).num_episodes == 2, "the published batch is intact and readable"
        assert all(np.array_equal(a, b[:20]) for a, b in zip(frames(root), reference))
    done = committed(root)
    summary = collect_json(*ARGS, "--root", root, *(BATCHES if moment.startswith("mid-") else ()))
    assert summary["episodes"] == 6 and summary["new_episodes"] == 6 - done
    got = frames(root)
    assert all(np.array_equal(a, b) for a, b in zip(got, reference)), "resumed content equals the uninterrupted run"
    assert not list((root / ".gvf").rglob("*.tmp")) and not list(root.rglob("*.npz"))
    assert not any((root / ".gvf" / d).exists() for d in ("merge", "publishing.json"))


def test_a_growing_dataset_is_readable_batch_by_batch(tmp_path, reference):
    """Stopped (SIGSTOP) after a batch is published, the dataset opens in LeRobot, gvf view and gvf's training
    loader with the published episodes, equal to the finished dataset's first ones; the run then ends as usual."""
    root = tmp_path / "ds"
    proc = subprocess.Popen([GVF, "collect", *ARGS, *BATCHES, "--root", str(root)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while True:  # stop it between publications, never within one
            assert proc.poll() is None, "the collection ended before a batch was seen"
            if 2 <= published(root) < 6 and not (root / ".gvf" / "publishing.json").exists():
                os.kill(proc.pid, signal.SIGSTOP)
                if not (root / ".gvf" / "publishing.json").exists():
                    break
                os.kill(proc.pid, signal.SIGCONT)
            time.sleep(0.002)
        n = published(root)
        assert open_dataset(root).num_episodes == n and len(episode_infos(root)) == n
        assert all(np.array_equal(a, b[:10 * n]) for a, b in zip(frames(root), reference))
        assert load_episodes((root,), 5).starts.size == n  # training accepts it
        view = subprocess.run([GVF, "view", "--root", str(root), "--episode", str(n - 1), "--save", str(tmp_path / "last.rrd")],
                              capture_output=True, text=True, timeout=300)
        assert view.returncode == 0 and (tmp_path / "last.rrd").stat().st_size > 10_000, view.stderr[-2000:]
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        proc.wait(timeout=300)
    assert proc.returncode == 0 and all(np.array_equal(a, b) for a, b in zip(frames(root), reference))


def test_two_workers_write_the_dataset_one_process_writes(tmp_path, reference):
    root = tmp_path / "ds"
    summary = collect_json(*ARGS, "--root", root, "--workers", 2)
    assert summary["episodes"] == 6 and summary["new_episodes"] == 6
    assert all(np.array_equal(a, b) for a, b in zip(frames(root), reference)), "bit-identical to --workers 1"


def test_sigkill_of_the_parent_stops_its_workers_and_the_rerun_resumes(tmp_path, reference):
    root = tmp_path / "ds"
    assert kill_when(root, lambda r: committed(r) >= 2, extra=("--workers", "2")).returncode == -signal.SIGKILL
    done = committed(root)
    time.sleep(3)  # orphaned workers would go on committing episodes
    assert committed(root) == done < 6, "the workers died with their parent"
    summary = collect_json(*ARGS, "--root", root, "--workers", 2)
    assert summary["new_episodes"] == 6 - done
    assert all(np.array_equal(a, b) for a, b in zip(frames(root), reference))


def test_a_killed_worker_fails_the_run_keeps_the_others_episodes_and_the_rerun_resumes(tmp_path, reference):
    root = tmp_path / "ds"
    proc = kill_when(root, lambda r: committed(r) >= 1, extra=("--workers", "2"), victim=lambda p: workers_of(p)[0])
    message = " ".join(proc.stderr_text.split())
    assert proc.returncode == 2 and "worker" in message and "SIGKILL" in message and "run the same command again" in message, message
    done = committed(root)
    assert 3 <= done < 6, "the other worker finished its share"
    assert not (root / "meta" / "info.json").exists()
    summary = collect_json(*ARGS, "--root", root, "--workers", 2)
    assert summary["new_episodes"] == 6 - done
    assert all(np.array_equal(a, b) for a, b in zip(frames(root), reference))


# ---- the Ray backend: a local Ray with 2 actors (real Ray, started by the command) -------------------------

RAY = ("--backend", "ray", "--workers", "2")


def ray_workers() -> list[int]:
    """PIDs of live Ray collection actors (their processes are named after the actor class)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and (proc / "cmdline").read_bytes().startswith(b"ray::EpisodeWorker"):
                pids.append(int(proc.name))
        except OSError:  # gone meanwhile
            pass
    return pids


def test_ray_backend_survives_a_killed_driver_and_resumes_to_the_single_process_dataset(tmp_path, reference):
    root = tmp_path / "ds"
    assert kill_when(root, lambda r: committed(r) >= 2, extra=RAY).returncode == -signal.SIGKILL
    done = committed(root)
    deadline = time.time() + 30
    while ray_workers() and time.time() < deadline:  # Ray ends the actors of an owner that died
        time.sleep(0.5)
    assert not ray_workers(), "the actors outlived the driver"
    assert committed(root) == done < 6 and not (root / "meta" / "info.json").exists()
    summary = collect_json(*ARGS, "--root", root, *RAY)
    assert summary["episodes"] == 6 and summary["new_episodes"] == 6 - done
    assert all(np.array_equal(a, b) for a, b in zip(frames(root), reference)), "bit-identical to --workers 1"


def test_a_killed_ray_worker_fails_the_run_keeps_the_others_episodes_and_the_rerun_resumes(tmp_path, reference):
    root = tmp_path / "ds"
    proc = kill_when(root, lambda r: committed(r) >= 1 and len(ray_workers()) == 2, extra=RAY, victim=lambda p: ray_workers()[0])
    message = " ".join(proc.stderr_text.split())
    assert proc.returncode == 2 and "Ray collection worker failed" in message and "run the same command again" in message, message
    done = committed(root)
    assert done == 5, "the other actor finished every episode but the one lost with the killed actor"
    assert not (root / "meta" / "info.json").exists()
    summary = collect_json(*ARGS, "--root", root, *RAY)
    assert summary["new_episodes"] == 1
    assert all(np.array_equal(a, b) for a, b in zip(frames(root), reference))

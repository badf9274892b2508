"""SIGKILL a real `gvf collect` at different moments; the rerun must end with the uninterrupted dataset."""

import os
import signal
import subprocess
import time

import numpy as np
import pytest

from conftest import GVF, collect_json
from test_dataset import frames

ARGS = ["--source", "random", "--episodes", "6", "--steps", "10", "--seed", "21"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("ref") / "ds"
    collect_json(*ARGS, "--root", root)
    return frames(root)


def kill_when(root, ready, timeout=300):
    """Start the collection, SIGKILL it as soon as `ready(root)` holds; return how many episodes were committed."""
    proc = subprocess.Popen([GVF, "collect", *ARGS, "--root", str(root)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    try:
        while not ready(root):
            assert proc.poll() is None, "the collection ended before the moment to kill it"
            assert time.time() - t0 < timeout
            time.sleep(0.002)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    return len(list((root / ".gvf" / "episodes").glob("episode_*.npz")))


def committed(root):
    d = root / ".gvf" / "episodes"
    return len(list(d.glob("episode_*.npz"))) if d.exists() else 0


@pytest.mark.parametrize("moment", ["mid-collection", "during-lerobot-write"])
def test_sigkill_then_rerun_gives_the_uninterrupted_dataset(tmp_path, reference, moment):
    root = tmp_path / "ds"
    if moment == "mid-collection":
        done = kill_when(root, lambda r: committed(r) >= 3)
        assert 3 <= done < 6
        assert not (root / "meta" / "info.json").exists()
    else:
        done = kill_when(root, lambda r: (r / ".gvf" / "build").exists())
        assert done == 6
        assert not (root / ".gvf" / "complete.json").exists()
    summary = collect_json(*ARGS, "--root", root)
    assert summary["episodes"] == 6 and summary["new_episodes"] == 6 - done
    got = frames(root)
    assert all(np.array_equal(a, b) for a, b in zip(got, reference)), "resumed content equals the uninterrupted run"
    assert not list((root / ".gvf").rglob("*.tmp")) and not (root / ".gvf" / "build").exists()

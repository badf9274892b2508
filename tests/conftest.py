"""Shared helpers: the real `gvf` console script in subprocesses, and small real datasets on disk."""

import json
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco
os.environ.setdefault("HF_HUB_OFFLINE", "1")
if os.environ.get("PYTEST_XDIST_WORKER"):  # test processes side by side share the cores: one thread each (and their
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # subprocesses inherit it); oversubscribed OpenMP ran 3x slower

import pytest

GVF = str(Path(sys.executable).parent / "gvf")


def run_gvf(*args, timeout=600, check=True, **kwargs) -> subprocess.CompletedProcess:
    """Run the installed `gvf` console script; with check, fail the test with its stderr on error."""
    proc = subprocess.run([GVF, *map(str, args)], capture_output=True, text=True, timeout=timeout, **kwargs)
    if check and proc.returncode != 0:
        pytest.fail(f"gvf {' '.join(map(str, args))} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return proc


def refuse_here(*args) -> subprocess.CompletedProcess:
    """The same `gvf` app run in this test process (typer's CliRunner): the CLI's own parsing and checks, for tables
    of refused settings, without a fresh interpreter's ~10 s of importing torch, datasets and LeRobot per case. Every
    command keeps at least one refusal checked through run_gvf in a real subprocess (exit status, stderr, nothing written).
    Only for input refused before any work starts: a run that simulates or trains belongs in a subprocess."""
    from typer.testing import CliRunner

    from gvf.cli.main import app

    result = CliRunner().invoke(app, [str(a) for a in args])
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception  # a crash, not a refusal: show its traceback
    return subprocess.CompletedProcess(["gvf", *map(str, args)], result.exit_code, result.stdout, result.stderr)


def collect_json(*args, **kwargs) -> dict:
    return json.loads(run_gvf("collect", *args, "--json", **kwargs).stdout.strip().splitlines()[-1])


def tree(root: Path) -> dict[str, tuple[int, int]]:
    """Every file under root with (size, mtime_ns): equal trees mean nothing was written or changed."""
    root = Path(root)
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def small_random_dataset(tmp_path_factory) -> Path:
    """A real random-source dataset (4 episodes x 10 frames), collected once per test session."""
    root = tmp_path_factory.mktemp("ds") / "random"
    collect_json("--source", "random", "--episodes", 4, "--steps", 10, "--root", root, "--seed", 3)
    return root


@pytest.fixture(scope="session")
def tiny_demo_dataset(tmp_path_factory) -> Path:
    """A real demonstration dataset of 3 episodes, collected once per test session."""
    root = tmp_path_factory.mktemp("demo") / "demo"
    summary = collect_json("--source", "demo", "--episodes", 3, "--root", root, "--seed", 5)
    (root.parent / "collect_summary.json").write_text(json.dumps(summary))  # beside the dataset, for the tests of it
    return root

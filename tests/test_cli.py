"""The `gvf` console script end to end, in subprocesses: collect, view, objects, bad input."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import collect_json, refuse_here, run_gvf, tree
from gvf_data.dataset import episode_infos, open_dataset
from gvf_data.tools import get_object

RERUN = str(Path(sys.executable).parent / "rerun")


def test_collect_json_summary_and_grasps(tmp_path):
    root = tmp_path / "house"
    s = collect_json("--source", "random", "--episodes", 5, "--steps", 30, "--objects", "household", "--root", root, "--seed", 0)
    assert set(s) >= {"episodes", "frames", "grasp_fraction", "root", "seconds"}
    assert s["episodes"] == 5 and s["frames"] == 150 and s["root"] == str(root)
    infos = episode_infos(root)
    assert s["grasp_fraction"] == pytest.approx(sum(i["grasped"] for i in infos) / 5)
    assert all(i["tools"] == [] and i["items"] for i in infos)


def test_collect_with_named_novel_tools_and_a_tool_spec(tmp_path):
    spec = tmp_path / "paddle.yaml"
    spec.write_text("name: paddle\nmass: 0.1\nhandle: 0\nparts:\n"
                    "  - {type: capsule, size: [0.011, 0.08], pos: [0.09, 0, 0.011], euler: [0, 90, 0]}\n"
                    "  - {type: cylinder, size: [0.045, 0.006], pos: [-0.03, 0, 0.006], rgba: [0.9, 0.2, 0.6, 1]}\n")
    root = tmp_path / "custom"
    collect_json("--source", "random", "--episodes", 3, "--steps", 5, "--tool-spec", spec, "--root", root)
    assert all(i["tools"] == ["paddle"] and i["tool_splits"] == ["custom"] for i in episode_infos(root))
    manifest = json.loads((root / ".gvf" / "manifest.json").read_text())
    assert manifest["tool_specs"][0]["name"] == "paddle"
    root2 = tmp_path / "named"
    collect_json("--source", "random", "--episodes", 3, "--steps", 5, "--tools", "knife,bottle", "--root", root2)
    assert all(set(i["tools"]) <= {"knife", "bottle"} and i["tool_splits"][0] == "novel" for i in episode_infos(root2))


@pytest.mark.parametrize("args, message", [
    (["--source", "teleport"], "valid sources: random"),
    (["--episodes", "0"], "positive number of episodes"),
    (["--objects", "furniture"], "valid: tools, household, mixed"),
    (["--tools", "lightsaber"], "unknown tool 'lightsaber'; valid: train, novel"),
    (["--tools", "custom"], "needs at least one --tool-spec"),
    (["--tool-spec", "{spec}"], "handle must index one of the 1 parts"),
    (["--root", "{file}/sub"], "is a file, not a directory"),
    (["--workers", "0"], "--workers must be between 1 and 64"),
    (["--publish-every", "0"], "--publish-every must be a positive number of episodes"),
    (["--backend", "dask"], "unknown backend 'dask'; valid backends: local, ray"),
    (["--ray-address", "127.0.0.1:1"], "--ray-address is for --backend ray"),
    (["--backend", "ray", "--ray-address", "127.0.0.1:1"], "no Ray cluster answers at 127.0.0.1:1"),
])
def test_bad_input_is_refused_clearly_and_writes_nothing(tmp_path, args, message):
    bad_spec = tmp_path / "bad.json"
    bad_spec.write_text(json.dumps({"name": "x", "mass": 0.1, "handle": 3, "parts": [{"type": "box", "size": [0.05, 0.01, 0.01]}]}))
    a_file = tmp_path / "file"
    a_file.write_text("")
    base = {"--source": "random", "--episodes": "2", "--root": str(tmp_path / "out")}
    for flag, value in zip(args[::2], args[1::2]):
        base[flag] = value.format(spec=bad_spec, file=a_file)
    before = tree(tmp_path)
    argv = ["collect", *[x for kv in base.items() for x in kv]]
    # one case in a real subprocess, and the one that tries to reach a Ray cluster; the rest through the same app here
    proc = run_gvf(*argv, check=False) if args[0] == "--source" or args[:2] == ["--backend", "ray"] else refuse_here(*argv)
    assert proc.returncode == 2, proc.stderr
    assert message in " ".join(proc.stderr.split()), proc.stderr
    assert "Traceback" not in proc.stderr
    assert tree(tmp_path) == before and not (tmp_path / "out").exists()


@pytest.mark.parametrize("args, message", [
    ([], "give --save FILE.rrd to write a recording, or --web to serve the viewer"),
    (["--web", "--web-port", "7000", "--grpc-port", "7000"], "--web-port and --grpc-port are both 7000"),
    (["--web", "--grpc-port", "70000"], "--grpc-port 70000 is not a port; give 1..65535"),
])
def test_view_refuses_a_recording_with_nowhere_to_go(small_random_dataset, args, message):
    proc = refuse_here("view", "--root", small_random_dataset, "--episode", 0, *args)  # a subprocess refusal: below
    assert proc.returncode == 2 and message in " ".join(proc.stderr.split()) and "Traceback" not in proc.stderr, proc.stderr


def test_view_writes_a_verified_recording_with_the_episode(small_random_dataset, tmp_path):
    out = tmp_path / "ep1.rrd"
    run_gvf("view", "--root", small_random_dataset, "--episode", 1, "--save", out)
    assert out.stat().st_size > 10_000
    verify = subprocess.run([RERUN, "rrd", "verify", str(out)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    from rerun.experimental import RrdReader

    store = RrdReader(str(out)).store()
    paths = set(store.schema().entity_paths())
    assert {"/observation.images.front", "/action", "/state", "/gripper/opening", "/events"} <= paths
    rows = {line.split()[0]: int(line.split("rows=")[1].split()[0]) for line in str(store.summary()).splitlines()
            if "static=False" in line}
    assert rows["/observation.images.front"] == rows["/state"] == rows["/action"] == 10  # one per frame
    # the objects as their own parts (static, in the object's frame), each object's pose once a frame
    info = episode_infos(small_random_dataset)[1]
    tool = f"/world/objects/0_{info['tools'][0]}"
    assert {f"{tool}/part{j}" for j in range(len(get_object(info["tools"][0]).parts))} <= paths and rows[tool] == 10
    objects = [p for p in paths if p.startswith("/world/objects/") and p.count("/") == 3]
    assert len(objects) == len(info["tools"]) + len(info["items"]) and all(rows[p] == 10 for p in objects)
    chunks = rrd_chunks(out)  # entity -> its record batches (static: the series' names; per frame: the values)
    state = next(b for b in chunks["/state"] if "timestamp" in b.schema.names)
    assert str(state.schema.field("timestamp").type) == "duration[ns]"  # seconds from the start, not a date
    names = {e: next(b for b in chunks[e] if "SeriesLines:names" in b.schema.names).to_pylist()[0]["SeriesLines:names"]
             for e in ("/action", "/state")}  # with the data, so any view names the series, not only the blueprint's
    assert names == {"/action": ["dx", "dy", "dz", "dyaw"], "/state": ["x", "y", "z", "yaw", "opening"]}
    bad = run_gvf("view", "--root", small_random_dataset, "--episode", 7, "--save", tmp_path / "x.rrd", check=False)
    assert bad.returncode == 2 and "holds episodes 0..3" in bad.stderr and not (tmp_path / "x.rrd").exists()


def rrd_chunks(path: Path) -> dict[str, list]:
    """entity path -> its record batches in a .rrd (static ones and per-frame ones)."""
    from rerun.experimental import RrdReader

    chunks = {}
    for c in RrdReader(str(path)).store().stream().to_chunks():
        batch = c.to_record_batch()
        chunks.setdefault(batch.schema.metadata[b"rerun:entity_path"].decode(), []).append(batch)
    return chunks


def test_view_shows_the_task_on_the_camera_and_a_dart_demos_intended_actions(tmp_path):
    """A demo's goal pixels (static) and its designated pieces' pixels (each frame, from the recorded start pixels on
    along the demo's push); a DART demo's intended actions beside the executed ones, which its noise made differ."""
    root = tmp_path / "dart"
    collect_json("--source", "demo_dart", "--episodes", 1, "--root", root, "--seed", 3)
    out = tmp_path / "dart.rrd"
    run_gvf("view", "--root", root, "--episode", 0, "--save", out)
    chunks = rrd_chunks(out)
    task, frames = episode_infos(root)[0]["task"], episode_infos(root)[0]["frames"]
    column = lambda entity, name: [r for b in chunks[entity] if name in b.schema.names for r in b.column(name).to_pylist()]
    goals = column("/observation.images.front/goals", "Points2D:positions")
    assert np.allclose(goals[0], task["goal_pixels"])
    designated = np.array(column("/observation.images.front/designated", "Points2D:positions"))  # (T, K, 2)
    assert designated.shape == (frames, len(task["designated"]), 2)
    np.testing.assert_allclose(designated[0], task["designated_pixels"], atol=0.02)  # recorded rounded to 0.01 px
    to_goal = lambda t: np.linalg.norm(designated[t].mean(0) - np.mean(task["goal_pixels"], 0))
    assert task["success"] and to_goal(-1) < 0.6 * to_goal(0), (to_goal(0), to_goal(-1))
    executed = np.array(column("/action", "Scalars:scalars"))
    intended = np.array(column("/action/intended", "Scalars:scalars"))
    assert executed.shape == intended.shape == (frames, 4) and not np.allclose(executed, intended)


def test_lerobot_dataset_viz_opens_it_without_conversion(small_random_dataset, tmp_path):
    ds = open_dataset(small_random_dataset)
    proc = subprocess.run([str(Path(sys.executable).parent / "lerobot-dataset-viz"), "--repo-id", ds.repo_id,
                           "--root", str(small_random_dataset), "--episode-index", "0", "--save", "1",
                           "--output-dir", str(tmp_path), "--num-workers", "0"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert list(tmp_path.glob("*.rrd"))


def test_objects_lists_the_registry():
    rows = json.loads(run_gvf("objects", "--json").stdout)
    assert sum(r["split"] == "train" for r in rows) >= 20 and sum(r["split"] == "novel" for r in rows) >= 10
    bad = run_gvf("objects", "--kind", "weapon", check=False)
    assert bad.returncode == 2 and "tool, household, clutter" in bad.stderr


def test_the_package_installs_under_one_namespace_and_no_top_level_cli_policies_or_pipelines(tmp_path):
    """Another distribution's `cli`, `policies` or `pipelines` must not clash with ours: ours are gvf.cli, ..."""
    probe = ("import importlib.util, gvf.cli.main, gvf.policies.proposal, gvf.pipelines.evaluate, gvf.experiments, gvf_data.env; "
             "print([importlib.util.find_spec(n) is None for n in ('cli', 'policies', 'pipelines', 'experiments')], "
             "gvf.policies.proposal.__file__)")
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True, timeout=300, check=True).stdout
    assert out.startswith("[True, True, True, True]"), out
    assert Path(out.split()[-1]).parent == Path(__file__).resolve().parents[1] / "policies", "the folder keeps its name"

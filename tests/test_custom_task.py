"""Your own tool in a task: `--family FAMILY --tool-spec FILE` makes a task of a family's scene drawn around it, which
`gvf tasks show`, `gvf eval` and `gvf plan` take like a suite task; a tool the family cannot use, or a half-given
option, is refused naming why, with nothing written."""

import json

from conftest import refuse_here, run_gvf, tree

# a T-shaped paddle (a handle with a flat head across it): it sweeps, and its head's inner face can pull a piece back
PADDLE = {"name": "paddle", "mass": 0.1, "handle": 0, "parts": [
    {"type": "capsule", "size": [0.011, 0.08], "pos": [0.09, 0, 0.011], "euler": [0, 90, 0]},
    {"type": "box", "size": [0.01, 0.06, 0.012], "pos": [0.0, 0, 0.012]}]}
# a stick with a short spur at its far end: no face to pull with within reach
SPUR = {"name": "spur", "mass": 0.1, "handle": 0, "parts": [
    {"type": "box", "size": [0.12, 0.008, 0.01], "pos": [0.0, 0, 0.01]},
    {"type": "box", "size": [0.008, 0.04, 0.01], "pos": [0.128, 0.032, 0.01]}]}


def test_your_tool_is_a_task_that_eval_plan_and_show_take(tiny_demo_dataset, tmp_path):
    paddle, spur = tmp_path / "paddle.json", tmp_path / "spur.yaml"
    paddle.write_text(json.dumps(PADDLE))
    spur.write_text(json.dumps(SPUR))  # JSON is YAML
    for family in ("sweep", "hook"):  # the demonstrator solves both with it: the scenes are drawn to be solvable
        report = json.loads(run_gvf("eval", "--method", "scripted", "--family", family, "--tool-spec", paddle, "--seeds", 2,
                                    "--out", tmp_path / family, "--json").stdout)
        row = report["tasks"][0]
        assert row["task"] == f"custom_{family}_paddle" and row["split"] == "custom" and row["tool"] == "paddle"
        assert row["success_rate"] == 1.0 and row["tool_grasped"] == 1.0 and row["start_distance_cm"] > 5
        assert "### Your own tools" in (tmp_path / family / "table.md").read_text()
    # the planner plans with it (a tiny points model: the run, not its quality, is what is checked here)
    points = tmp_path / "points"
    run_gvf("train", "predictor", "--dataset", tiny_demo_dataset, "--out", points, "--steps", 3, "--batch-size", 4)
    result = json.loads(run_gvf("plan", "--family", "sweep", "--tool-spec", paddle, "--method", "vmpc", "--predictor", points,
                                "--samples", 8, "--elites", 2, "--iterations", 1, "--save", tmp_path / "plan.rrd", "--json").stdout)
    assert result["steps"] == 30 and (tmp_path / "plan.rrd").stat().st_size > 1000
    run_gvf("tasks", "show", "--family", "scrape", "--tool-spec", paddle, "--scene-seed", 3, "--save", tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 1000
    before = tree(tmp_path)
    for args, said in (
            (["eval", "--method", "scripted", "--family", "hook", "--tool-spec", spur], "tool 'spur' cannot do the hook task"),
            (["eval", "--method", "scripted", "--family", "push", "--tool-spec", paddle], "family 'push' is done by hand"),
            (["eval", "--method", "scripted", "--family", "sweep"], "--family and --tool-spec go together"),
            (["eval", "--method", "scripted", "--family", "sweep", "--tool-spec", paddle, "--task", "seen_sweep_brush"],
             "--task seen_sweep_brush is a suite task with its own tool"),
            (["plan", "--method", "scripted", "--save", tmp_path / "x.rrd"], "give --task NAME (gvf tasks lists them), or --family"),
            (["tasks", "show", "--family", "nope", "--tool-spec", paddle, "--save", tmp_path / "x.png"],
             "unknown task family 'nope'; valid: sweep, scrape, wipe, hook, push")):
        bad = refuse_here(*args)
        assert bad.returncode == 2 and said in bad.stderr, bad.stderr
    assert tree(tmp_path) == before, "a refused command writes nothing"

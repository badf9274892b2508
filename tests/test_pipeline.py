"""The whole chain on the tiny preset (real collection, training and planning in subprocesses), gvf plan, gvf eval's table."""

import json
import shutil
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import GVF, refuse_here, run_gvf
from gvf_data.env import EnvConfig
from gvf.pipelines.pipeline import get_preset, stages

TINY_METHODS = ["gvf", "vmpc", "imitation", "gvf-nodemo", "gvf-video"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("pipeline") / "tiny"
    t0 = time.time()
    proc = run_gvf("pipeline", "run", "--preset", "tiny", "--run", run, timeout=1200)
    return run, proc, time.time() - t0


def test_tiny_pipeline_runs_every_stage_and_writes_the_table(tiny_run):
    run, proc, _ = tiny_run
    names = [s.name for s in stages(get_preset("tiny"), run)]
    assert all(f"{n} done" in proc.stderr for n in names), proc.stderr[-2000:]
    report = json.loads((run / "eval" / "report.json").read_text())
    assert [m["method"] for m in report["methods"]] == TINY_METHODS
    for m in report["methods"]:
        assert [t["task"] for t in m["tasks"]] == ["choice_two_objects", "choice_one_object"]
        assert all(0 <= t["mean_distance_cm"] < 60 and t["runs"][0]["steps"] == 30 for t in m["tasks"])
        # the split mean is the mean of the task rows
        assert m["splits"]["choice"]["mean_distance_cm"] == pytest.approx(np.mean([t["mean_distance_cm"] for t in m["tasks"]]), abs=0.01)
    table = (run / "eval" / "table.md").read_text()
    assert "| task | start | gvf | vmpc | imitation | gvf-nodemo | gvf-video |" in table and "Tool or no tool" in table and "(hand)" in table
    gvf_row = [line for line in table.splitlines() if line.startswith("| choice_two_objects")][0]
    assert f"{report['methods'][0]['tasks'][0]['mean_distance_cm']:.1f}" in gvf_row.split("|")[3]
    from gvf_data.tasks import evaluate, get_task
    task = get_task("choice_two_objects").instance()
    start = evaluate(np.array([[*o.xy, 0.0] for o in task.layout.objects]), task)["mean_distance_cm"]
    assert gvf_row.split("|")[2].strip() == f"{start:.1f}" and start > 5, "doing nothing leaves the pieces where they were"
    chart = cv2.imread(str(run / "eval" / "chart.png"))
    assert chart is not None and chart.shape[1] == 120 * 5 + 120 and chart.std() > 10
    # every stage recorded its command; datasets and checkpoints recorded theirs
    record = json.loads((run / "stages" / "predictor.json").read_text())
    assert record["command"][:3] == ["gvf", "train", "predictor"]
    assert not any(str(run) in a for a in record["command"]) and "models/predictor" in record["command"], "paths relative to the run"
    info = json.loads((run / "models" / "predictor" / "train_info.json").read_text())
    assert info["kind"] == "points" and len(info["datasets"]) == 4 and info["weights"] == [1.0, 0.5, 1.0, 0.5]
    nodemo = json.loads((run / "models" / "predictor_nodemo" / "train_info.json").read_text())
    assert nodemo["kind"] == "points" and [d["root"] for d in nodemo["datasets"]] == ["data/random", "data/random_household"]
    video = json.loads((run / "models" / "predictor_video" / "train_info.json").read_text())
    assert video["kind"] == "predictor" and video["preset"] == "tiny" and video["weights"] == [1.0, 0.5, 1.0, 0.5]


def test_eval_refuses_a_model_trained_in_another_world(tiny_run, tmp_path):
    run, _, _ = tiny_run
    world = EnvConfig().record()
    assert json.loads((run / "data" / "demo" / ".gvf" / "world.json").read_text()) == world
    assert all(json.loads((run / "models" / m / "train_info.json").read_text())["world"] == world for m in ("proposal", "imitation", "predictor"))
    other = tmp_path / "imitation"  # the same model, as if its data had been recorded at twice the action limits
    shutil.copytree(run / "models" / "imitation", other)
    info_path = other / "pretrained_model" / "train_info.json"
    info = json.loads(info_path.read_text())
    info["world"]["max_delta"] = [2 * d for d in world["max_delta"]]
    info_path.write_text(json.dumps(info))
    bad = run_gvf("eval", "--method", "imitation", "--task", "choice_one_object", "--imitation", other, "--out", tmp_path / "ev", check=False)
    assert bad.returncode == 2 and "--imitation" in bad.stderr and "was trained in another world" in " ".join(bad.stderr.split())
    assert "max_delta: [0.1, 0.1, 0.1, 0.8] vs [0.05, 0.05, 0.05, 0.4]" in " ".join(bad.stderr.split()) and not (tmp_path / "ev").exists()


def test_a_second_run_skips_every_complete_stage_and_a_changed_preset_is_refused(tiny_run):
    run, _, first_seconds = tiny_run
    before = (run / "eval" / "runs" / "gvf.jsonl").read_text()
    t0 = time.time()
    again = run_gvf("pipeline", "run", "--preset", "tiny", "--run", run)
    assert "done" not in again.stderr.split("pipeline tiny:")[1] and again.stderr.count("complete, skipped") == len(stages(get_preset("tiny"), run))
    assert (run / "eval" / "runs" / "gvf.jsonl").read_text() == before, "cached task results are reused, not rerun"
    assert time.time() - t0 < first_seconds
    bad = run_gvf("pipeline", "run", "--preset", "small", "--run", run, check=False)
    assert bad.returncode == 2 and "holds a 'tiny' pipeline run" in bad.stderr
    bad = refuse_here("pipeline", "run", "--preset", "huge", "--run", run)
    assert bad.returncode == 2 and "valid presets: small, paper, tiny" in bad.stderr


def test_gvf_plan_logs_the_cem_iterations_and_the_best_prediction(tiny_run, tmp_path):
    run, _, _ = tiny_run
    # the points predictor draws where the points go over the camera; the video model its predicted video and map
    for method, flag, model, predicted in (("gvf", "--predictor", "predictor", ("/camera/predicted",)),
                                           ("gvf-video", "--predictor-video", "predictor_video", ("/prediction/image", "/prediction/pixel_map"))):
        rrd = tmp_path / f"{method}.rrd"
        proc = run_gvf("plan", "--task", "choice_one_object", "--method", method, "--proposal", run / "models" / "proposal",
                       flag, run / "models" / model, "--samples", 8, "--iterations", 2, "--replan-every", 15, "--save", rrd, "--json")
        result = json.loads(proc.stdout.strip().splitlines()[-1])
        assert result["steps"] == 30 and result["mean_distance_cm"] >= 0
        verify = subprocess.run([str(Path(GVF).with_name("rerun")), "rrd", "verify", str(rrd)], capture_output=True, text=True)
        assert verify.returncode == 0, verify.stderr
        printed = subprocess.run([str(Path(GVF).with_name("rerun")), "rrd", "print", "--verbose", str(rrd)], capture_output=True, text=True).stdout
        for entity in ("/camera/image", "/camera/goal", "/plan/iteration_0/costs", "/plan/iteration_1/paths", "/plan/iteration_0/elites",
                       "/plan/iteration_1/closes", *predicted, "/metrics/distance_cm/object_0"):
            assert entity in printed, (method, entity)
    bad = refuse_here("plan", "--task", "choice_one_object", "--method", "gvf", "--save", tmp_path / "x.rrd")
    assert bad.returncode == 2 and "needs --proposal" in bad.stderr and not (tmp_path / "x.rrd").exists()


def test_eval_cache_is_not_reused_for_other_settings(tiny_run, tmp_path):
    run, _, _ = tiny_run
    out = tmp_path / "ev"
    args = ["eval", "--method", "vmpc", "--task", "choice_one_object", "--predictor", run / "models" / "predictor",
            "--samples", 6, "--iterations", 1, "--replan-every", 15, "--out", out, "--json"]
    first = json.loads(run_gvf(*args).stdout)
    again = json.loads(run_gvf(*args).stdout)
    assert again["tasks"][0]["runs"] == first["tasks"][0]["runs"] and len((out / "runs" / "vmpc.jsonl").read_text().splitlines()) == 1
    fresh = json.loads(run_gvf(*args[:-3], "--out", tmp_path / "fresh", "--json").stdout)
    assert fresh["tasks"][0]["runs"] == first["tasks"][0]["runs"], "the planner is deterministic given the seed"
    other = json.loads(run_gvf(*args[:-3], "--elites", 3, "--out", out, "--json").stdout)
    assert len((out / "runs" / "vmpc.jsonl").read_text().splitlines()) == 2 and other["tasks"][0]["task"] == "choice_one_object"


def test_eval_predictor_measures_what_planning_needs_and_draws_the_learning_curve(tiny_run, tmp_path):
    run, _, _ = tiny_run
    out = tmp_path / "quality.json"
    # a dataset with a held-out episode (recorded relative to the run, where training ran)
    held = run / json.loads((run / "models" / "predictor_video" / "train_info.json").read_text())["held_out"][0][0]
    report = json.loads(run_gvf("eval", "predictor", "--checkpoint", run / "models" / "predictor_video", "--dataset", held,
                                "--proposal", run / "models" / "proposal", "--suite", "choice", "--samples", 6, "--curve",
                                "--out", out, "--json").stdout)
    assert report["transforms"] == ["hand"] and report["push"] is True and report["supervision"] == "pixels"
    assert report["which"].startswith("held-out"), "found from another directory than the one training ran in"
    last = report["per_step"][-1]
    assert report["tracking_ratio_last"] == pytest.approx(last["tracking_px"] / last["tracking_px_copy"], rel=1e-3)
    # shuffled actions need two sequences (the values themselves: test_predictor)
    assert report["action_sensitivity"]["sequences"] == (report["sequences"] if report["sequences"] > 1 else 0) and report["sequences"] >= 1
    ranking = report["ranking"]
    assert sorted(ranking["tasks"]) == ["choice_one_object", "choice_two_objects"] and ranking["samples"] == 6
    assert ranking["after"] == 12 and ranking["start_steps"] == {t: 12 for t in ranking["tasks"]} and ranking["tasks_left_out"] == []
    assert all(-1 <= t["spearman"] <= 1 and t["oracle_cost_std"] >= 0 for t in ranking["tasks"].values())
    assert ranking["mean_spearman"] == pytest.approx(np.mean([t["spearman"] for t in ranking["tasks"].values()]), abs=1e-3)
    assert all(t["elite_gain"] <= 1 for t in ranking["tasks"].values())
    assert ranking["mean_elite_gain"] == pytest.approx(np.mean([t["elite_gain"] for t in ranking["tasks"].values()]), abs=1e-3)
    curve = report["learning_curve"]
    assert [p["step"] for p in curve["points"]] == sorted(p["step"] for p in curve["points"]) and len(curve["points"]) >= 1
    png = cv2.imread(curve["png"])
    assert png is not None and png.std() > 5 and json.loads(out.read_text())["ranking"] == ranking
    bad = refuse_here("eval", "predictor", "--checkpoint", run / "models" / "predictor_video", "--dataset", run / "data" / "demo",
                      "--samples", 1)
    assert bad.returncode == 2 and "--samples must be at least 2" in bad.stderr
    # the other starting points of the ranking, through the function the command calls (the command ran above)
    from gvf.pipelines.eval_predictor import evaluate_predictor

    ranking_args = dict(checkpoint=run / "models" / "predictor_video", dataset=held, max_episodes=1, proposal=run / "models" / "proposal",
                        suite_name="choice", samples=4)
    start = evaluate_predictor(**ranking_args, ranking_after="0")["ranking"]
    assert start["after"] == 0 and start["samples"] == 4 and all(-1 <= t["spearman"] <= 1 for t in start["tasks"].values())
    grasp = evaluate_predictor(**ranking_args, ranking_after="grasp", horizon=12)["ranking"]
    assert grasp["after"] == "grasp" and grasp["horizon"] == 12
    assert sorted([*grasp["tasks"], *grasp["tasks_left_out"]]) == ["choice_one_object", "choice_two_objects"]
    assert all(1 <= grasp["start_steps"][t] <= 12 for t in grasp["tasks"]), "the proposal's own steps up to its lift"
    for wrong in (-1, "nowhere"):
        bad = refuse_here("eval", "predictor", "--checkpoint", run / "models" / "predictor_video", "--dataset", held, "--ranking-after", wrong)
        assert bad.returncode == 2 and "--ranking-after must be a number of demonstrator steps >= 0 or 'grasp'" in bad.stderr
    bad = refuse_here("eval", "predictor", "--checkpoint", run / "models" / "predictor_video", "--dataset", held, "--horizon", 20)
    assert bad.returncode == 2 and "--horizon must be a positive multiple of the predictor's action_repeat (3" in bad.stderr


def test_oracle_controls_run_with_a_small_sample_count(tiny_run, tmp_path):
    """oracle-hand plays the task with the tool taken out; --oracle-samples below the default elites just works."""
    run, _, _ = tiny_run
    args = ["eval", "--task", "choice_two_objects", "--oracle-samples", 4, "--oracle-iterations", 1, "--replan-every", 15, "--json"]
    hand = json.loads(run_gvf(*args, "--method", "oracle-hand").stdout)
    assert hand["tasks"][0]["tool_grasped"] == 0 and hand["tasks"][0]["runs"][0]["tool_grasp_step"] is None
    gauss = json.loads(run_gvf(*args, "--method", "oracle-vmpc").stdout)
    assert 0 <= gauss["tasks"][0]["mean_distance_cm"] < 60
    row = gauss["tasks"][0]
    assert row["runs"][0]["replans"] == -(-row["runs"][0]["steps"] // 15), "one plan per 15 executed steps"
    assert 0 < row["seconds_per_replan"] <= row["seconds"] and gauss["splits"]["choice"]["seconds_per_replan"] == row["seconds_per_replan"]
    bad = refuse_here(*args[:-1], "--method", "oracle-vmpc", "--oracle-samples", 1)
    assert bad.returncode == 2 and "--oracle-samples must be at least 2" in bad.stderr
    coarse = json.loads(run_gvf(*args, "--method", "oracle-vmpc", "--oracle-timestep", 0.004).stdout)["tasks"][0]
    assert 0 <= coarse["mean_distance_cm"] < 60 and coarse["runs"][0]["replans"] == row["runs"][0]["replans"]
    bad = refuse_here(*args[:-1], "--method", "oracle-vmpc", "--oracle-timestep", 0.003)
    assert bad.returncode == 2 and "--oracle-timestep 0.003 s must split the 0.2 s control step" in " ".join(bad.stderr.split())
    bad = refuse_here(*args[:-1], "--method", "oracle-vmpc", "--oracle-recheck", 5)
    assert bad.returncode == 2 and "give --oracle-timestep too" in " ".join(bad.stderr.split())
    bad = refuse_here(*args[:-1], "--method", "oracle", "--temperature", 0)
    assert bad.returncode == 2 and "--temperature must be positive" in bad.stderr
    bad = refuse_here(*args[:-1], "--method", "oracle", "--near-grasp", 0)
    assert bad.returncode == 2 and "--near-grasp must be at least 1" in bad.stderr
    # a proposal without a grasp head and --near-grasp > 1: tests/test_defaults.py (the pipeline's has one by default)


def test_gvf_view_predictor_shows_each_transformation(tiny_run, tmp_path):
    from gvf.policies.predictor import PredictorConfig, VideoPredictor

    run, _, _ = tiny_run
    # the trained default (hand, contact prior) and an untrained cdna + hand model, for the kernels
    cdna = tmp_path / "cdna"
    VideoPredictor(PredictorConfig.preset("tiny", transforms=("cdna", "hand"), push=False, device="cpu", push_to_hub=False)).save_pretrained(cdna)
    for model, entities in ((run / "models" / "predictor_video", ("/transform/hand_0/motion", "/transform/hand_1/mask")),
                            (cdna, ("/transform/cdna_0/kernel", "/transform/cdna_1/motion", "/transform/hand_1/mask"))):
        rrd = tmp_path / "pred.rrd"
        run_gvf("view", "--root", run / "data" / "demo", "--episode", 0, "--predictor", model, "--save", rrd)
        printed = subprocess.run([str(Path(GVF).with_name("rerun")), "rrd", "print", "--verbose", str(rrd)], capture_output=True, text=True).stdout
        for entity in ("/truth/image", "/prediction/image", "/pixel_map/image", *entities, "/transform/previous/mask", "/transform/first/mask"):
            assert entity in printed, (model, entity)


def test_planned_paths_follow_the_commanded_fingertips_and_mark_where_the_reflex_closes():
    from gvf_data.env import EnvConfig
    from gvf.pipelines.plan import planned_paths

    down = np.tile([0.01, 0.0, -0.05, 0.0], (4, 1))  # 1 cm right and 5 cm down a step: the floor stops it
    level = np.tile([0.0, 0.02, 0.0, 0.0], (4, 1))
    paths, closes = planned_paths(np.stack([down, level]), np.array([0.0, 0.0, 0.12]), EnvConfig())
    assert paths.shape == (2, 5, 2) and np.allclose(paths[0, :, 0], [0, 0.01, 0.02, 0.03, 0.04]) and np.allclose(paths[1, -1], [0, 0.08])
    assert closes.tolist() == [3, -1], "z 0.07, 0.02, then 0.006 (the floor): below the reflex at the third step"


def test_presets_name_their_quality_stages_and_refuse_a_pair_that_is_not_trained(tmp_path):
    from dataclasses import replace

    small, tiny = get_preset("small"), get_preset("tiny")
    assert [s.name for s in stages(small, tmp_path) if s.name.startswith("quality_")] == [
        "quality_predictor_random", "quality_predictor_demo", "quality_predictor_nodemo_random", "quality_predictor_nodemo_demo",
        "quality_predictor_video_demo"]
    quality = [s for s in stages(tiny, tmp_path) if s.name.startswith("quality_")]
    assert [s.name for s in quality] == ["quality_predictor_demo"]
    assert quality[0].args == ("eval", "predictor", "--checkpoint", "models/predictor", "--dataset", "data/demo",
                               "--out", "eval/predictor_quality_predictor_demo.json")
    for bad in ((), (("predictor", "household"),), (("world_model", "demo"),), ("predictor", "demo"),
                (("predictor", "demo"), ("predictor", "demo")), (("predictor", "demo", "x"),)):
        with pytest.raises(ValueError, match="quality must name at least one"):
            replace(tiny, quality=bad)

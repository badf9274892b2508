"""The defaults are the measured best and the paper is one flag away: `gvf train proposal` trains the recipe unless
`--preset paper`, `gvf eval` / `gvf plan` plan with the best row's settings unless `--preset paper`, and the CLI's
planner defaults are the configs' own."""

import json

import pytest

from conftest import refuse_here, run_gvf
from gvf.pipelines.train_proposal import PRESETS, TrainConfig
from gvf.policies import mpc
from gvf.policies.cem import CEMConfig
from gvf.policies.mpc import MPCConfig

PAPER_MODEL = {"window": 10, "grasp_weight": 0.0, "conv_kernel": 3, "pose_input": False, "points_input": False,
               "pixels_input": "none", "table_offsets": False, "early_share": 1.0}


def test_the_recipe_is_the_default_and_the_paper_a_preset(tmp_path):
    recipe = TrainConfig(datasets=(tmp_path,), out=tmp_path / "o")
    assert (recipe.window, recipe.grasp_weight, recipe.conv_kernel, recipe.pixels_input) == (24, 1.0, 5, "task")
    assert recipe.pose_input and recipe.points_input and recipe.table_offsets and recipe.every_start and recipe.early_share == 0.5
    assert recipe.averaged_from == 2000, "3000 steps, checkpoints every 500: the last third averaged"
    assert TrainConfig(datasets=(tmp_path,), out=tmp_path, steps=30).averaged_from is None, "one checkpoint: nothing to average"
    paper = TrainConfig.preset("paper", datasets=(tmp_path,), out=tmp_path)
    assert {k: getattr(paper, k) for k in PAPER_MODEL} == PAPER_MODEL and paper.averaged_from is None
    assert TrainConfig.preset("paper", datasets=(tmp_path,), out=tmp_path, window=30).window == 30, "a given value wins"
    assert not paper.every_start, "the paper's windows: only where a whole window follows"
    with pytest.raises(KeyError, match="unknown proposal preset 'fast'; valid presets: recipe, paper"):
        TrainConfig.preset("fast", datasets=(tmp_path,), out=tmp_path)
    assert set(PRESETS) == {"recipe", "paper"}


def test_the_cli_trains_the_preset_it_is_given(tiny_demo_dataset, tmp_path):
    info = json.loads(run_gvf("train", "proposal", "--dataset", tiny_demo_dataset, "--out", tmp_path / "paper", "--preset", "paper",
                              "--steps", 2, "--batch-size", 4, "--json").stdout)
    assert {k: info[k] for k in PAPER_MODEL} == PAPER_MODEL
    info = json.loads(run_gvf("train", "proposal", "--dataset", tiny_demo_dataset, "--out", tmp_path / "recipe", "--early-share", 1,
                              "--steps", 2, "--batch-size", 4, "--json").stdout)
    assert info["window"] == 24 and info["grasp_weight"] == 1.0 and info["early_share"] == 1.0, "the recipe, but the given option"
    # the paper's proposal has no grasp head: the default planner (near-grasp 4) says how to plan with it
    bad = refuse_here("eval", "--method", "gvf", "--task", "choice_one_object", "--proposal", tmp_path / "paper",
                      "--predictor", tmp_path / "paper")
    assert bad.returncode == 2 and "give --near-grasp 1 (or --preset paper" in bad.stderr, bad.stderr
    bad = refuse_here("train", "proposal", "--dataset", tiny_demo_dataset, "--out", tmp_path / "x", "--preset", "fast")
    assert bad.returncode == 2 and "valid presets: recipe, paper" in bad.stderr and not (tmp_path / "x").exists()


def test_the_planner_defaults_are_the_best_rows_and_the_paper_is_a_preset(tmp_path):
    out = tmp_path / "eval"
    run_gvf("eval", "--method", "scripted", "--task", "choice_one_object", "--out", out)
    meta = json.loads((out / "report.json").read_text())["meta"]["mpc"]
    assert (meta["temperature"], meta["near_grasp"], meta["replan_every"], meta["proposal_share"]) == (0.5, 4, 3, 1.0)
    run_gvf("eval", "--method", "scripted", "--task", "choice_one_object", "--preset", "paper", "--temperature", "0.7", "--out", out)
    meta = json.loads((out / "report.json").read_text())["meta"]["mpc"]
    assert (meta["temperature"], meta["near_grasp"], meta["proposal_share"]) == (0.7, 1, 0.5), "paper's, the given one wins"
    bad = refuse_here("plan", "--task", "choice_one_object", "--method", "scripted", "--save", tmp_path / "p.rrd", "--preset", "fast")
    assert bad.returncode == 2 and "unknown planner preset 'fast'; valid presets: paper" in bad.stderr
    assert not (tmp_path / "p.rrd").exists()


def test_the_clis_planner_defaults_are_the_configs():
    from gvf.cli import main

    cem, mpc_cfg = CEMConfig(), MPCConfig()
    assert (main.SAMPLES.default, main.ITERATIONS.default, main.HORIZON.default, main.ELITES.default) == \
        (cem.samples, cem.iterations, cem.horizon, cem.elites)
    assert main.REPLAN_EVERY.default == mpc_cfg.replan_every
    assert set(mpc.PAPER) <= {"temperature", "near_grasp", "proposal_share"} and mpc.PAPER["temperature"] != mpc_cfg.temperature

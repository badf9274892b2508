"""`gvf eval --workers N [--backend ray]`: the task x seed runs spread over processes or Ray actors give the one-process
results bit for bit, and a cached evaluation resumes with workers as without."""

import json

from conftest import refuse_here, run_gvf

TASKS = ["--task", "seen_sweep_brush", "--task", "choice_one_object"]
PLANNER = ["--samples", 16, "--elites", 4, "--iterations", 2, "--seeds", 2]


def rows(report: dict) -> list[dict]:
    """The report's rows without their wall times (the only thing a worker changes)."""
    return [{k: v for k, v in r.items() if k not in ("seconds", "seconds_per_replan")} for r in report["tasks"]]


def test_workers_give_the_one_process_results_and_resume_from_the_cache(tiny_demo_dataset, tmp_path):
    points = tmp_path / "points"
    run_gvf("train", "predictor", "--dataset", tiny_demo_dataset, "--out", points, "--steps", 3, "--batch-size", 4)
    args = ["eval", "--method", "vmpc", "--predictor", points, *PLANNER, "--json"]
    one = json.loads(run_gvf(*args, *TASKS).stdout)
    two = json.loads(run_gvf(*args, *TASKS, "--workers", 2, "--out", tmp_path / "eval").stdout)
    assert rows(one) == rows(two) and [r["task"] for r in two["tasks"]] == ["seen_sweep_brush", "choice_one_object"]
    ray = json.loads(run_gvf(*args, *TASKS, "--workers", 2, "--backend", "ray").stdout)  # Ray actors on a local Ray
    assert rows(ray) == rows(one)
    assert len({json.dumps(r["runs"]) for r in two["tasks"]}) == 2 and all(len(r["runs"]) == 2 for r in two["tasks"])
    # the cache: a rerun with one more task runs only that one; the two cached rows come back as they were
    cache = tmp_path / "eval" / "runs" / "vmpc.jsonl"
    cached = cache.read_text().splitlines()
    more = json.loads(run_gvf(*args, *TASKS, "--task", "seen_scrape_spatula", "--workers", 2, "--out", tmp_path / "eval").stdout)
    assert more["tasks"][:2] == two["tasks"] and cache.read_text().splitlines()[:2] == cached
    assert len(cache.read_text().splitlines()) == 3
    bad = refuse_here("eval", "--method", "scripted", "--task", "seen_sweep_brush", "--workers", 0)
    assert bad.returncode == 2 and "--workers must be between 1 and 64 processes, got 0" in bad.stderr
    bad = refuse_here("eval", "--method", "scripted", "--task", "seen_sweep_brush", "--ray-address", "localhost:1")
    assert bad.returncode == 2 and "--ray-address is for --backend ray" in bad.stderr
    bad = refuse_here("eval", "--method", "scripted", "--task", "seen_sweep_brush", "--backend", "slurm")
    assert bad.returncode == 2 and "unknown backend 'slurm'; valid backends: local, ray" in bad.stderr

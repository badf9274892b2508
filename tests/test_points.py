"""The points predictor (policies/points.py): it learns a push, ranks by it, reloads, plans, and refuses bad input."""

import json

import numpy as np
import pytest
import torch

from conftest import collect_json, refuse_here, run_gvf, tree
from gvf_data.dataset import episode_infos, open_dataset
from gvf_data.constants import ACTION_KEY, IMAGE_KEY, STATE_KEY
from gvf.policies.factory import POINTS_PREDICTOR, load_model
from gvf.policies.points import PointsConfig, PointsModel, PointsPredictor
from gvf.policies.prediction import PlanningContext

STEP = 0.02  # m the hand moves along +x per step in the synthetic push
HEIGHT = 0.02  # m: low enough for the fingers to meet a piece, above the reflex's height (no grasp)


def push_batch(model: PointsModel, n: int, rng: np.random.Generator, t: int = 6) -> dict:
    """A synthetic push on a blank table: the hand sweeps +x at fingertip height; of two points, one lies on its path
    (pushed ahead of the fingers, 1 cm in front, once they reach it) and one 8 cm to the side (never touched)."""
    x0, y0 = rng.uniform(-0.15, -0.05, n), rng.uniform(-0.1, 0.1, n)
    hand_x = x0[:, None] + STEP * np.arange(1, t + 1)[None]  # (n, T) after each step
    on = np.stack([x0 + rng.uniform(0.03, 0.07, n), y0], 1)  # (n, 2) ahead of the hand, on its path
    off = np.stack([x0 + rng.uniform(0.03, 0.07, n), y0 + 0.08], 1)
    pushed_x = np.maximum(on[:, None, 0], hand_x + 0.01)  # (n, T)
    truth_xy = np.stack([np.stack([pushed_x, np.repeat(on[:, None, 1], t, 1)], -1), np.repeat(off[:, None], t, 1)], 2)  # (n, T, 2, 2)
    state = np.stack([x0, y0, np.full(n, HEIGHT), np.zeros(n), np.full(n, 0.09)], 1)
    actions = np.tile([STEP, 0.0, 0.0, 0.0], (n, t, 1))
    to_px = lambda xy: model.camera.to_pixels(torch.as_tensor(xy, dtype=torch.float32))
    return {IMAGE_KEY: torch.full((n, 3, 48, 64), 0.5), STATE_KEY: torch.as_tensor(state, dtype=torch.float32),
            ACTION_KEY: torch.as_tensor(actions, dtype=torch.float32), "pixels": to_px(np.stack([on, off], 1)),
            "truth": to_px(truth_xy), "valid": torch.ones(n, t, 2, dtype=torch.bool)}


@pytest.fixture(scope="module")
def pusher() -> PointsModel:
    """A tiny points model trained on the synthetic push for 150 steps (a few seconds)."""
    torch.manual_seed(0)
    model = PointsModel(PointsConfig(horizon=6, channels=4, grid=9, reach=0.06, device="cpu"))
    opt = torch.optim.Adam(model.parameters(), 1e-2)
    rng = np.random.default_rng(0)
    for _ in range(150):
        loss, _ = model(push_batch(model, 16, rng))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


def test_a_tiny_model_learns_a_push_and_leaves_untouched_points_in_place(pusher):
    b = push_batch(pusher, 64, np.random.default_rng(1))
    with torch.no_grad():
        out = pusher.rollout(b[IMAGE_KEY], b[STATE_KEY], b[ACTION_KEY], b["pixels"])
    err = (out.points - b["truth"]).norm(dim=-1)[:, -1]  # (B, 2) at the last step
    travel = (b["truth"][:, -1] - b["pixels"]).norm(dim=-1)
    assert travel[:, 0].mean() > 4.0, "the pushed point travels several pixels in the truth"
    assert err[:, 0].mean() < 0.35 * travel[:, 0].mean(), f"the pushed point is followed ({err[:, 0].mean():.2f} px off)"
    assert err[:, 1].max() < 0.5, f"a point the hand never meets stays within 0.5 px ({err[:, 1].max():.3f})"
    # before training, the same inputs leave the pushed point far behind: the push was learned, not built in
    fresh = PointsModel(PointsConfig(horizon=6, channels=4, grid=9, reach=0.06, device="cpu"))
    with torch.no_grad():
        before = (fresh.rollout(b[IMAGE_KEY], b[STATE_KEY], b[ACTION_KEY], b["pixels"]).points - b["truth"]).norm(dim=-1)[:, -1, 0]
    assert before.mean() > 2 * err[:, 0].mean()


def test_it_ranks_a_sequence_that_pushes_the_piece_to_its_goal_first(pusher):
    """Two sequences from one situation: the hand sweeps through the piece towards its goal, or beside it."""
    x0, y0 = -0.1, 0.0
    piece = np.array([[x0 + 0.04, y0]])
    goal = piece + [0.08, 0.0]
    px = lambda xy: pusher.camera.to_pixels(torch.as_tensor(xy, dtype=torch.float32)).numpy()
    pred = PointsPredictor(pusher)
    pred.set_context(PlanningContext(np.full((1, 48, 64, 3), 128, np.uint8), np.array([x0, y0, HEIGHT, 0.0, 0.09], np.float32),
                                     np.zeros((0, 4), np.float32), px(piece), px(piece)))
    through = np.tile([STEP, 0.0, 0.0, 0.0], (6, 1))
    beside = np.concatenate([[[0.0, 0.05, 0.0, 0.0]], np.tile([STEP, 0.0, 0.0, 0.0], (5, 1))])  # first steps aside, then +x
    prediction = pred.predict(np.stack([through, beside]), images=False)
    cost = prediction.cost(px(goal))
    assert cost[0] < cost[1], f"the push towards the goal must cost less: {cost}"
    assert prediction.points.shape == (2, 6, 1, 2) and prediction.images is None
    assert prediction.states[0, -1, 0] == pytest.approx(x0 + 6 * STEP, abs=1e-6), "the state follows the commanded path"


def test_save_reload_through_the_factory_predicts_the_same(pusher, tmp_path):
    pusher.save_pretrained(tmp_path / "pretrained_model")
    again = load_model(tmp_path, POINTS_PREDICTOR, device="cpu")
    assert isinstance(again, PointsModel) and again.config.camera == pusher.config.camera
    b = push_batch(pusher, 8, np.random.default_rng(2))
    with torch.no_grad():
        a = pusher.rollout(b[IMAGE_KEY], b[STATE_KEY], b[ACTION_KEY], b["pixels"]).points
        c = again.rollout(b[IMAGE_KEY], b[STATE_KEY], b[ACTION_KEY], b["pixels"]).points
    torch.testing.assert_close(a, c, rtol=0, atol=0)


def test_the_planner_replans_with_it_in_a_real_task(pusher):
    """One VisualMPC replan in a suite task: keeping still is predicted to leave the pieces where they are, so its cost
    is the horizon times their summed distance to the goals, and the plan chosen costs no more."""
    from gvf_data.env import TabletopEnv
    from gvf_data.tasks import get_task
    from gvf.policies.cem import CEMConfig
    from gvf.policies.mpc import MPCConfig, VisualMPC

    task = get_task("choice_one_object").instance()
    env = TabletopEnv()
    try:
        obs = env.reset(task.layout, task.allowed_region)
        cfg = MPCConfig(CEMConfig(samples=8, horizon=6, iterations=2, elites=2), replan_every=3)
        mpc = VisualMPC(task, env, np.random.default_rng(0), PointsPredictor(pusher), cfg, record=True)
        action = mpc.act(obs)
        step, designated, result, best = mpc.plans[0]
        start = np.linalg.norm(designated - mpc.goal_pixels, axis=-1).sum()
        assert mpc.replans == 1 and action.shape == (4,) and np.all(np.abs(action) <= np.asarray(env.config.max_delta) + 1e-6)
        assert result.costs[0][8] == pytest.approx(6 * start, rel=1e-5), "keeping still (the first fixed candidate) moves nothing"
        assert result.best_cost <= result.costs[0][8] + 1e-6 and best.points.shape == (1, 6, len(task.designated), 2)
    finally:
        env.close()


def test_bad_context_is_refused_naming_what_is_valid(pusher):
    pred = PointsPredictor(pusher)
    frame, state = np.zeros((1, 48, 64, 3), np.uint8), np.zeros(5, np.float32)
    with pytest.raises(ValueError, match=r"\[\[32.0, -500.0\]\] do not look at the table: a designated pixel \(u, v\) must be finite "
                                         r"and below the horizon"):
        pred.set_context(PlanningContext(frame, state, np.zeros((0, 4)), np.array([[32.0, -500.0]]), np.array([[32.0, -500.0]])))
    with pytest.raises(ValueError, match="do not look at the table"):
        pred.set_context(PlanningContext(frame, state, np.zeros((0, 4)), np.array([[np.nan, 10.0]]), np.array([[np.nan, 10.0]])))
    # a piece pushed just past the image's edge during a run is still on the table: planned with, not refused
    pred.set_context(PlanningContext(frame, state, np.zeros((0, 4)), np.array([[64.4, 31.5]]), np.array([[64.4, 31.5]])))
    assert pred.predict(np.zeros((1, 6, 4))).points[0, -1, 0] == pytest.approx([64.4, 31.5], abs=1e-3)
    with pytest.raises(ValueError, match=r"must be \(C, 48, 64, 3\) images"):
        pred.set_context(PlanningContext(np.zeros((1, 24, 32, 3), np.uint8), state, np.zeros((0, 4)), np.ones((1, 2)), np.ones((1, 2))))
    with pytest.raises(ValueError, match="must have the model's 5 values"):
        pred.set_context(PlanningContext(frame, np.zeros(3), np.zeros((0, 4)), np.ones((1, 2)), np.ones((1, 2))))
    with pytest.raises(ValueError, match="grid must be odd"):
        PointsConfig(grid=8)


def test_cli_trains_evaluates_and_refuses_bad_kinds(tiny_demo_dataset, tmp_path):
    out = tmp_path / "points"
    args = ["train", "predictor", "--kind", "points", "--dataset", tiny_demo_dataset, "--out", out, "--batch-size", 4, "--save-every", 2]
    info = json.loads(run_gvf(*args, "--steps", 4, "--json").stdout)
    assert info["kind"] == "points" and info["saves"] == 2 and info["command"].startswith("gvf train predictor --kind points")
    assert "point tracker" in info["supervision"] and np.isfinite(info["validation"]["moving_px"])
    model = load_model(out, POINTS_PREDICTOR, device="cpu")
    assert model.config.horizon == info["horizon"] == 21
    report = json.loads(run_gvf("eval", "predictor", "--checkpoint", out, "--dataset", tiny_demo_dataset, "--json").stdout)
    assert report["kind"] == "points" and report["which"].startswith("held-out") and len(report["per_step"]) == 21
    assert all(r["tracking_px"] >= 0 and r["still_point_drift_px"] >= 0 for r in report["per_step"])
    rrd = tmp_path / "points.rrd"  # gvf view --predictor takes it as it takes the video model
    run_gvf("view", "--root", tiny_demo_dataset, "--episode", 0, "--predictor", out, "--save", rrd)
    assert rrd.stat().st_size > 1000
    before = tree(tmp_path)
    bad = run_gvf("train", "predictor", "--kind", "pixels", "--dataset", tiny_demo_dataset, "--out", tmp_path / "x", check=False)
    assert bad.returncode == 2 and "valid kinds: video, points" in bad.stderr
    bad = refuse_here("train", "predictor", "--dataset", tiny_demo_dataset, "--out", tmp_path / "y", "--preset", "tiny")
    assert bad.returncode == 2 and "--preset: option(s) of --kind video, not of --kind points" in bad.stderr
    bad = refuse_here("train", "proposal", "--kind", "video", "--dataset", tiny_demo_dataset, "--out", tmp_path / "z")
    assert bad.returncode == 2 and "No such option: --kind" in bad.stderr
    assert tree(tmp_path) == before, "a refused command writes nothing"


def test_the_planner_collects_on_policy_data_with_it(tiny_demo_dataset, tmp_path):
    """`gvf collect --source planner`: the guided planner (a tiny proposal and a tiny points model) acts in task scenes
    and its episodes, failures kept, make a readable dataset, the same from the same seed; the source's models are
    required and refused where they do not belong, with nothing written."""
    prop, points = tmp_path / "prop", tmp_path / "points"
    run_gvf("train", "proposal", "--dataset", tiny_demo_dataset, "--out", prop, "--steps", 3, "--batch-size", 4, "--grasp-weight", 1)
    run_gvf("train", "predictor", "--dataset", tiny_demo_dataset, "--out", points, "--steps", 3, "--batch-size", 4)
    runs = []
    for name in ("a", "b"):
        s = collect_json("--source", "planner", "--policy", prop, "--predictor", points, "--episodes", 1, "--steps", 6,
                         "--root", tmp_path / name, "--seed", 3)
        assert s["episodes"] == 1 and s["success_rate"] is not None
        runs.append(open_dataset(tmp_path / name).hf_dataset.with_format("numpy")[:]["action"])
    assert runs[0].shape == (6, 4) and np.isfinite(runs[0]).all() and np.abs(runs[0]).max() > 0, "the planner moved the hand"
    np.testing.assert_array_equal(runs[0], runs[1], err_msg="planner data are reproducible from the seed")
    assert all(i["source"] == "planner" and "task" in i for i in episode_infos(tmp_path / "a"))
    before = tree(tmp_path)
    for args, said in ((("--source", "planner", "--policy", prop), "--predictor CKPT is required"),
                       (("--source", "random", "--predictor", points), "--predictor CKPT is only for --source planner")):
        bad = refuse_here("collect", *args, "--episodes", 1, "--root", tmp_path / "z")
        assert bad.returncode == 2 and said in bad.stderr, bad.stderr
    assert tree(tmp_path) == before, "a refused collection writes nothing"


def test_the_false_movers_diagnostic_switches_one_path_off_and_restores_the_model(pusher):
    """experiments/false_movers.py: the synthetic push is the bare fingers' (no tool on the table), so with the fingers
    switched off the pushed point barely moves (what is left is the tiny model's small grasp chance on the blank table),
    with the tool path off it is pushed as far (the fingers then count fully), and switching back restores the learned
    values exactly."""
    from gvf.experiments.false_movers import switched

    b = push_batch(pusher, 32, np.random.default_rng(2))
    keep = {"contact_height": pusher.contact_height.detach().clone(), "grab_bias": pusher.grab[2].bias.detach().clone()}
    travel = {}
    with torch.no_grad():
        for path in ("whole", "no_fingers", "no_tool"):
            switched(pusher, path, keep)
            out = pusher.rollout(b[IMAGE_KEY], b[STATE_KEY], b[ACTION_KEY], b["pixels"])
            travel[path] = (out.points[:, -1, 0] - b["pixels"][:, 0]).norm(dim=-1).mean().item()
    switched(pusher, "whole", keep)
    assert travel["whole"] > 4.0 and travel["no_tool"] > 0.9 * travel["whole"], travel
    assert travel["no_fingers"] < 0.1 * travel["whole"], f"no fingers, (almost) no push ({travel})"
    assert torch.equal(pusher.contact_height, keep["contact_height"]) and torch.equal(pusher.grab[2].bias, keep["grab_bias"])

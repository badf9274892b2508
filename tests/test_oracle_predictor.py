"""The sim-oracle predictor: exact branching from the real env, and pixel maps at the true projections."""

import numpy as np

from gvf_data.camera import Camera
from gvf_data.env import TabletopEnv
from gvf_data.tasks import get_task, task_pixels
from gvf.pipelines.demonstrator import ScriptedDemonstrator
from gvf.policies.oracle_predictor import SimOraclePredictor
from gvf.policies.prediction import PlanningContext


def demo_actions(task, steps):
    """The scripted demonstrator's actions on the task (they move the designated piece)."""
    env = TabletopEnv()
    obs = env.reset(task.layout, task.allowed_region)
    demo = ScriptedDemonstrator(task, env, np.random.default_rng(0))
    actions = []
    for _ in range(steps):
        actions.append(demo.act(obs))
        obs = env.step(actions[-1])
    env.close()
    return np.array(actions, dtype=np.float32)


def test_oracle_predicts_exactly_what_then_happens_and_tracks_the_objects():
    task = get_task("choice_one_object").instance()  # one piece, pushed by hand
    pushing = demo_actions(task, 20)
    env = TabletopEnv()
    env.reset(task.layout, task.allowed_region)
    cam = Camera.from_model(env.model, 48, 64)
    start_px, _ = task_pixels(task, cam)
    oracle = SimOraclePredictor(env)
    oracle.set_context(PlanningContext.of_pixels(start_px))
    rng = np.random.default_rng(0)
    actions = np.stack([pushing, rng.normal(0, 0.03, pushing.shape).astype(np.float32)])  # (M=2, T=20, 4)
    before = env.snapshot()
    pred = oracle.predict(actions)
    after = env.snapshot()["physics"]
    for field in ("qpos", "qvel", "tree_asleep"):
        assert np.array_equal(getattr(before["physics"], field), getattr(after, field)), f"predicting leaves the real env's {field} untouched"
    assert pred.images.shape == (2, 20, 48, 64, 3) and pred.pixel_maps.shape == (2, 20, 1, 48, 64)
    np.testing.assert_allclose(pred.pixel_maps.sum(axis=(-2, -1)), 1.0)
    piece = task.designated[0]
    start = env.object_positions()[piece].copy()
    # Play the push for real: the prediction is the future bit for bit, and the map sits on the piece.
    for j in range(20):
        obs = env.step(actions[0, j])
        assert np.array_equal(obs.image, pred.images[0, j]) and np.array_equal(obs.state, pred.states[0, j])
        u, v = cam.project((env.object_positions()[piece] + [0, 0, 0.016])[None])[0]
        assert np.unravel_index(pred.pixel_maps[0, j, 0].argmax(), (48, 64)) == (int(v), int(u))
    assert np.linalg.norm(env.object_positions()[piece] - start) > 0.04, "the push moved the piece"
    first, last = (np.unravel_index(pred.pixel_maps[0, j, 0].argmax(), (48, 64)) for j in (0, 19))
    assert first != last, "the tracked pixel moved with the piece"
    oracle.close()
    env.close()


def test_parallel_cost_only_predictions_equal_one_worker_rendering():
    task = get_task("choice_one_object").instance()
    env = TabletopEnv()
    env.reset(task.layout, task.allowed_region)
    start_px, goal_px = task_pixels(task, Camera.from_model(env.model, 48, 64))
    actions = np.random.default_rng(1).normal(0, 0.03, (5, 6, 4)).astype(np.float32)
    one, two = SimOraclePredictor(env, workers=1), SimOraclePredictor(env, workers=2)
    for o in (one, two):
        o.set_context(PlanningContext.of_pixels(start_px))
    full, fast = one.predict(actions), two.predict(actions, images=False)
    assert fast.images is None and fast.pixel_maps is None and full.images.shape == (5, 6, 48, 64, 3)
    np.testing.assert_array_equal(full.points, fast.points)  # the same physics, whichever thread ran it
    np.testing.assert_array_equal(full.states, fast.states)
    expected = np.linalg.norm(fast.points - goal_px[None, None], axis=-1).sum(axis=(1, 2))
    np.testing.assert_allclose(fast.cost(goal_px), expected)
    # the points are exact, the maps their pixel: the two costs agree to within the quantisation
    from gvf.policies.cem import pixel_cost
    assert np.abs(pixel_cost(full.pixel_maps, goal_px) - expected).max() < 6 * 0.71 + 1e-6
    for o in (one, two):
        o.close()
    env.close()


def test_a_coarser_rollout_step_predicts_nearly_what_happens_and_leaves_the_world_as_it_is():
    """--oracle-timestep 0.004: the rollouts take 50 physics steps a control step where the world takes 100; a push
    is predicted to within a pixel or two of what the world does, yet not bit for bit (the option changes the model)."""
    import pytest

    from gvf_data.env import EnvConfig
    from gvf.policies.oracle_predictor import rollout_config

    task = get_task("choice_one_object").instance()
    pushing = demo_actions(task, 20)[None]  # (1, 20, 4)
    env = TabletopEnv()
    env.reset(task.layout, task.allowed_region)
    start_px, _ = task_pixels(task, Camera.from_model(env.model, 48, 64))
    exact, coarse = SimOraclePredictor(env, workers=1), SimOraclePredictor(env, workers=1, timestep=0.004)
    assert coarse.sims[0].config.substeps == 50 and coarse.sims[0].model.opt.timestep == 0.004
    assert env.config.substeps == 100 and env.model.opt.timestep == 0.002, "the world keeps its own step"
    for o in (exact, coarse):
        o.set_context(PlanningContext.of_pixels(start_px))
    a, b = (o.predict(pushing, images=False).points for o in (exact, coarse))  # (1, 20, 1, 2)
    moved = np.linalg.norm(a[0, -1, 0] - a[0, 0, 0])
    assert moved > 3, "the push moves the piece several pixels"
    gap = np.linalg.norm(a - b, axis=-1)
    assert gap.max() < 2.0 and gap.max() > 0, f"the coarse rollout follows the exact one to within 2 px, not exactly ({gap.max():.3f})"
    for o in (exact, coarse):
        o.close()
    env.close()
    with pytest.raises(ValueError, match=r"--oracle-timestep 0.003 s must split the 0.2 s control step"):
        rollout_config(EnvConfig(), 0.003)
    with pytest.raises(ValueError, match=r"from the world's own 0.002 s"):
        rollout_config(EnvConfig(), 0.001)


def test_setup_key_is_the_earlier_one_unless_the_oracle_timestep_or_recheck_is_set():
    """Caches written before --to-budget, --oracle-timestep and --oracle-recheck existed keep their key (the key of a
    repr without those fields); a run with either oracle option gets its own."""
    import hashlib
    import json
    from dataclasses import replace

    from gvf.pipelines.evaluate import EvalSetup, setup_key

    setup = EvalSetup()
    mpc = repr(setup.mpc).replace(", to_budget=False", "").replace(", recheck=0", "")
    assert "recheck" not in mpc and "to_budget" not in mpc
    before = hashlib.sha256(json.dumps({"method": "oracle-vmpc", "mpc": mpc, "oracle": [None, None]}, sort_keys=True).encode()).hexdigest()[:12]
    assert setup_key("oracle-vmpc", setup) == before
    coarse = replace(setup, oracle_timestep=0.004)
    rechecked = replace(coarse, mpc=replace(setup.mpc, recheck=10))
    assert len({before, setup_key("oracle-vmpc", coarse), setup_key("oracle-vmpc", rechecked)}) == 3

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

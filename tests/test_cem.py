"""The CEM planner: a known quadratic, the pixel cost's closed form and batching, and an easy push with the oracle."""

from dataclasses import replace

import numpy as np
import pytest

from gvf_data import tools
from gvf_data.camera import Camera
from gvf_data.env import TabletopEnv
from gvf_data.scene import Layout, Placement
from gvf_data.tasks import TaskInstance, evaluate, task_pixels
from gvf.policies.cem import CEMConfig, pixel_cost, plan
from gvf.policies.oracle_predictor import SimOraclePredictor
from gvf.policies.prediction import PlanningContext


def test_cem_finds_the_minimum_of_a_quadratic():
    target = np.random.default_rng(0).uniform(-0.03, 0.03, (5, 4))
    cost = lambda s: ((s - target) ** 2).sum(axis=(1, 2))
    cfg = CEMConfig(samples=200, horizon=5, iterations=12, elites=20, init_std=(0.03,) * 4)
    result = plan(cost, cfg, np.random.default_rng(1))
    # The covariance floor keeps exploring at ~3 mm per dimension, which bounds the precision.
    np.testing.assert_allclose(result.best, target, atol=6e-3)
    assert result.best_cost < 0.03 * cost(np.zeros((1, 5, 4)))[0]
    assert result.costs[-1].min() <= result.costs[0].min() and len(result.samples) == 12
    again = plan(cost, cfg, np.random.default_rng(1))
    assert np.array_equal(again.best, result.best), "deterministic given a seed"


def test_proposal_samples_fill_iteration_zero():
    cfg = CEMConfig(samples=10, horizon=3, iterations=1, elites=2, proposal_share=0.5)
    marker = np.full((3, 4), 0.01)
    result = plan(lambda s: np.zeros(len(s)), cfg, np.random.default_rng(0), proposal=lambda n: np.stack([marker] * n))
    first = result.samples[0]
    assert np.array_equal(first[:5], np.stack([marker] * 5)) and not np.any(np.all(first[5:] == marker, axis=(1, 2)))


def test_pixel_cost_closed_form_and_batching():
    maps = np.zeros((3, 2, 1, 10, 10), np.float32)
    maps[0, :, 0, 2, 3] = 1.0  # pixel (row 2, col 3): centre at (3.5, 2.5)
    maps[1, 0, 0, 0, 0], maps[1, 0, 0, 0, 4] = 0.5, 0.5
    maps[1, 1, 0, 6, 6] = 1.0
    maps[2] = 1.0 / 100  # uniform
    goal = np.array([[6.5, 6.5]])
    cost = pixel_cost(maps, goal)
    assert cost[0] == pytest.approx(2 * 5.0, rel=1e-6)  # a 3-4-5 triangle at both steps
    assert cost[1] == pytest.approx(0.5 * np.hypot(6, 6) + 0.5 * np.hypot(2, 6) + 0.0, rel=1e-6)
    loop = np.array([pixel_cost(maps[i:i + 1], goal)[0] for i in range(3)])
    np.testing.assert_allclose(cost, loop, rtol=1e-6)


def test_oracle_guided_cem_solves_an_easy_push():
    cube = tools.get_object("cube_red")
    layout = Layout((Placement(cube, (0.0, 0.0), 0.0),), hand_start=(0.0, -0.045, 0.012, 0.0))
    task = TaskInstance("push", layout, (0,), ((0.0, 0.07),), (0.0, 1.0), use_tool=False)
    env = TabletopEnv()
    env.reset(task.layout)
    cam = Camera.from_model(env.model, 48, 64)
    start_px, goal_px = task_pixels(task, cam)
    oracle = SimOraclePredictor(env)
    cfg = CEMConfig(samples=24, horizon=4, iterations=3, elites=5, init_std=(0.02, 0.02, 0.005, 0.05))
    rng = np.random.default_rng(0)
    mean = np.zeros((4, 4))
    for _ in range(4):  # MPC: plan, execute 2 steps, replan from the new state
        designated = cam.project((env.object_positions()[0] + [0, 0, 0.016])[None])
        oracle.set_context(PlanningContext.of_pixels(designated))
        result = plan(lambda s: oracle.predict(s, images=False).cost(goal_px), cfg, rng, mean=mean)
        for action in result.best[:2]:
            env.step(action)
        mean = np.concatenate([result.best[2:], np.zeros((2, 4))])  # warm start: the plan shifted
    r = evaluate(env.object_positions(), task)
    assert r["success"], r
    oracle.close()
    env.close()


def test_action_repeat_holds_gaussian_actions_and_still_finds_a_blocky_optimum():
    target = np.repeat(np.random.default_rng(2).uniform(-0.03, 0.03, (3, 4)), 3, axis=0)  # (9, 4), constant in blocks of 3
    cost = lambda s: ((s - target) ** 2).sum(axis=(1, 2))
    # 15 iterations: within 4.3e-3 of the optimum for each of 12 seeds (10 gave 3e-3 to 9e-3: on the tolerance's edge, so a
    # CPU that sums in another order failed it)
    cfg = CEMConfig(samples=150, horizon=9, iterations=15, elites=15, init_std=(0.03,) * 4, action_repeat=3)
    free = np.random.default_rng(3).normal(0, 0.01, (9, 4))  # inside the action limits
    result = plan(cost, replace(cfg, proposal_share=0.1), np.random.default_rng(1), proposal=lambda n: np.stack([free] * n))
    gauss = result.samples[0][15:]  # after the proposal's 15 samples
    assert np.array_equal(gauss[:, 0::3], gauss[:, 1::3]) and np.array_equal(gauss[:, 0::3], gauss[:, 2::3])
    assert np.array_equal(result.samples[0][0], free), "proposal samples are not forced into blocks"
    np.testing.assert_allclose(result.best, target, atol=6e-3)
    with pytest.raises(ValueError, match="must divide the horizon"):
        CEMConfig(horizon=10, action_repeat=3)


def test_fixed_candidates_make_the_plan_never_predicted_worse_than_keeping_still():
    """Every sample moves away from a cost that is lowest at rest: the plan must be the keep-still candidate."""
    cost = lambda s: np.abs(s).sum(axis=(1, 2))  # doing nothing is optimal
    cfg = CEMConfig(samples=8, horizon=6, iterations=2, elites=3)
    proposal = lambda n: np.full((n, 6, 4), 0.02)
    result = plan(cost, cfg, np.random.default_rng(0), proposal=proposal, candidates=[np.zeros((6, 4))])
    assert result.best_cost == 0.0 and np.array_equal(result.best, np.zeros((6, 4)))
    assert len(result.samples[0]) == 9 and len(result.samples[1]) == 8, "candidates join iteration 0 only"
    without = plan(cost, cfg, np.random.default_rng(0), proposal=proposal)
    assert without.best_cost > 0


class CountingOracle(SimOraclePredictor):
    """The real sim oracle, noting how many steps of each batch it is asked to predict."""

    def predict(self, actions, images=True):
        self.asked = getattr(self, "asked", []) + [np.asarray(actions).shape[1]]
        return super().predict(actions, images)


def test_to_budget_scores_only_the_steps_the_episode_has_left():
    """A 10-step task, H = 6, replanning every 3 (at steps 0, 3, 6, 9): with to_budget the replans score 6, 6, 4 and 1
    steps (H where the budget allows, then what is left), each sample's cost that of its first steps alone; without it,
    6 every time."""
    from gvf.policies.mpc import MPCConfig, VisualMPC

    cube = tools.get_object("cube_red")
    layout = Layout((Placement(cube, (0.0, 0.0), 0.0),), hand_start=(0.0, -0.045, 0.012, 0.0))
    task = TaskInstance("push", layout, (0,), ((0.0, 0.07),), (0.0, 1.0), use_tool=False, steps=10)
    cfg = CEMConfig(samples=6, horizon=6, iterations=1, elites=2, action_repeat=1)
    asked = {}
    for to_budget in (False, True):
        env = TabletopEnv()
        obs = env.reset(task.layout)
        oracle = CountingOracle(env, workers=1)
        mpc = VisualMPC(task, env, np.random.default_rng(0), oracle, MPCConfig(cfg, replan_every=3, to_budget=to_budget),
                        record=True)
        for _ in range(task.steps):
            obs = env.step(mpc.act(obs))
        asked[to_budget] = oracle.asked[::2]  # each replan asks for its CEM batch, then (record) for its best sequence whole
        if to_budget:  # the last replan's costs are those of its samples' first step, predicted whole
            step, designated, result, _ = mpc.plans[-1]
            assert step == 9
            whole = oracle.predict(result.samples[0], images=False)
            np.testing.assert_allclose(result.costs[0], np.linalg.norm(whole.points[:, :1] - mpc.goal_pixels[None, None], axis=-1).sum(axis=(1, 2)))
            assert not np.allclose(result.costs[0], whole.cost(mpc.goal_pixels))
        oracle.close()
        env.close()
    assert asked == {False: [6, 6, 6, 6], True: [6, 6, 4, 1]}


def test_recheck_chooses_by_the_truer_cost_among_the_best_and_the_candidates():
    """A cheap cost that ranks backwards: without a recheck the plan is the truly worst sample; with one, the best by
    the truth of the cheap cost's top K and the candidates (here keeping still, truly best)."""
    true = lambda s: np.abs(s).sum(axis=(1, 2))
    backwards = lambda s: -true(s)
    cfg = CEMConfig(samples=12, horizon=4, iterations=2, elites=3)
    rng = lambda: np.random.default_rng(0)
    still = np.zeros((4, 4))
    plain = plan(backwards, cfg, rng(), candidates=[still])
    assert true(plain.best[None])[0] > 0 and plain.rechecked is None
    asked = []
    checked = plan(backwards, cfg, rng(), candidates=[still], recheck=lambda s: asked.append(len(s)) or true(s), recheck_top=3)
    assert np.array_equal(checked.best, still) and checked.best_cost == 0.0, "keeping still is always rechecked"
    assert asked == [4], "the 3 lowest by the cheap cost and the one candidate"
    idx, costs = checked.rechecked
    pool = np.concatenate(checked.samples)
    np.testing.assert_allclose(costs, true(pool[idx]))
    assert set(np.argsort(np.concatenate(checked.costs), kind="stable")[:3]) <= set(idx)
    # without candidates the recheck picks the truly best of the top 3 by the cheap cost
    top = plan(backwards, cfg, rng(), recheck=true, recheck_top=3)
    pooled = np.concatenate(top.samples)
    best3 = pooled[np.argsort(np.concatenate(top.costs), kind="stable")[:3]]
    assert top.best_cost == pytest.approx(true(best3).min())


def test_a_coarse_oracle_rechecked_by_the_exact_one_plans_in_the_real_world():
    """VisualMPC with a coarse oracle (0.004 s) ranking and the exact one rechecking: each replan asks the exact oracle
    for its K best sequences and the two candidates, and the plan it executes is the best of them by the exact oracle."""
    from gvf.policies.mpc import MPCConfig, VisualMPC

    cube = tools.get_object("cube_red")
    layout = Layout((Placement(cube, (0.0, 0.0), 0.0),), hand_start=(0.0, -0.045, 0.012, 0.0))
    task = TaskInstance("push", layout, (0,), ((0.0, 0.07),), (0.0, 1.0), use_tool=False, steps=6)
    cfg = CEMConfig(samples=8, horizon=6, iterations=2, elites=3, action_repeat=1)
    env = TabletopEnv()
    obs = env.reset(task.layout)
    coarse, exact = SimOraclePredictor(env, workers=1, timestep=0.004), CountingOracle(env, workers=1)
    mpc = VisualMPC(task, env, np.random.default_rng(0), coarse, MPCConfig(cfg, replan_every=3, recheck=4), record=True,
                    exact=exact)
    for _ in range(task.steps):
        obs = env.step(mpc.act(obs))
    assert mpc.replans == 2 and len(exact.asked) == 2
    for step, designated, result, _ in mpc.plans:
        idx, costs = result.rechecked
        assert 5 <= len(idx) <= 6, "4 best and the candidates (keeping still; the previous plan from the second replan on)"
        pool = np.concatenate(result.samples)
        assert np.array_equal(result.best, pool[idx[np.argmin(costs)]]) and result.best_cost == costs.min()
        np.testing.assert_allclose(np.array(mpc.actions[step:step + 3]), result.best[:3], atol=1e-7)  # what was executed
        still = len(result.samples[0]) - (1 if step == 0 else 2)  # the keep-still candidate's row
        assert still in idx
    mpc.close()
    env.close()

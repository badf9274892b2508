"""The diagnostic helpers of gvf.experiments behind docs/experiments/ (the scripts themselves run for minutes)."""

import numpy as np
import pytest

from gvf.experiments.proposal_pool import expected_solved
from gvf.experiments.proposal_quality import (closed_loop, demo_prefix_continuations, first_frame_samples, goal_blind,
                                              imitator_best_of_m, play, pooled_samples, sweep_summary)
from gvf.experiments.ranking_diagnosis import auc, diagnose
from gvf_data.env import TabletopEnv
from gvf_data.tasks import get_family, get_task


def test_goal_blind_goals_are_drawn_as_the_demos_draw_them():
    """A pile keeps its shape and goes 8-14 cm in one direction, the directions spread all round; a hook's piece is
    pulled to 3-7 cm inside the hand's region, within 2 cm across; the scene itself is untouched."""
    rng = np.random.default_rng(0)
    pile = get_task("seen_sweep_t_rake").instance()
    pos = np.array([pile.layout.objects[i].xy for i in pile.designated])
    angles = []
    for _ in range(40):
        alt = goal_blind(pile, rng)
        shift = np.asarray(alt.goals) - pos  # (n, 2): one vector for the whole pile
        assert np.abs(shift - shift[0]).max() < 2e-4 and 0.08 - 1e-4 <= np.linalg.norm(shift[0]) <= 0.14 + 1e-4
        np.testing.assert_allclose(np.asarray(alt.direction), shift[0] / np.linalg.norm(shift[0]), atol=1e-3)
        assert alt.layout == pile.layout and alt.designated == pile.designated
        angles.append(np.arctan2(shift[0, 1], shift[0, 0]))
    assert np.ptp(np.unwrap(np.sort(angles))) > np.pi  # all round, not one mode
    hook = get_task("seen_hook_l_hook").instance()
    assert get_family(hook.family).pulls
    piece, y_max = hook.layout.objects[hook.designated[0]].xy, hook.allowed_region[3]
    for _ in range(20):
        (gx, gy), = goal_blind(hook, rng).goals
        assert abs(gx - piece[0]) <= 0.02 + 1e-4 and y_max - 0.07 - 1e-4 <= gy <= y_max - 0.03 + 1e-4


def test_the_demonstrator_moves_the_pile_towards_its_goals_and_the_summary_says_which_way():
    """Played by the scripted demonstrator, a sweep moves the pile over 3 cm within 30 deg of the goals; the summary
    counts samples aimed at the goals, and tells samples all one way (heading_alike 1) from samples spread all round."""
    from gvf.pipelines.demonstrator import ScriptedDemonstrator

    task = get_task("seen_sweep_t_rake").instance()
    env = TabletopEnv()
    try:
        demo = ScriptedDemonstrator(task, env, np.random.default_rng(0))
        played = play(env, task, lambda obs, t: demo.act(obs))
    finally:
        env.close()
    assert played["tool_grasped"] and played["moved_cm"] > 3 and played["aim_off_deg"] < 30, played
    start = np.array([task.layout.objects[i].xy for i in task.designated]).mean(0)  # as laid out, before settling
    dx, dy = np.asarray(task.goals).mean(0) - start
    off = np.angle(np.exp(1j * (played["heading"] - np.arctan2(dy, dx))))  # wrapped to (-pi, pi]
    assert abs(off) == pytest.approx(np.radians(played["aim_off_deg"]), abs=0.02)

    def sample(heading_deg, aim_off_deg, moved=6.0, grasped=True):
        return {"tool_grasped": grasped, "moved_cm": moved, "heading": np.radians(heading_deg), "aim_off_deg": aim_off_deg}

    one_way = sweep_summary([sample(40, 10), sample(40, 10), sample(40, 10), sample(0, 50, moved=1.0)])
    assert one_way["moved_3cm"] == 0.75 and one_way["aimed_moved"] == 0.75 and one_way["heading_alike"] == pytest.approx(1.0)
    spread = sweep_summary([sample(a, abs(a - 90) % 360) for a in (0, 90, 180, 270)] + [sample(0, 0, grasped=False, moved=0.5)])
    assert spread["heading_alike"] == pytest.approx(0.0, abs=1e-9) and spread["aimed_moved"] == 0.2
    assert spread["moved_3cm_grasped"] == 1.0 and spread["moved_3cm"] == 0.8
    assert sweep_summary([sample(0, 0, moved=1.0)])["heading_alike"] is None  # no two movers, no spread to tell


def test_samples_continue_the_demos_own_prefixes_from_the_same_start():
    """--after-grasp: the demos cut after their grasp are the goal-blind demonstrator's own (the imitator's first draws at
    the same seed), replayed exactly up to the cut before a real (untrained) proposal continues them."""
    import torch
    from gvf.policies.proposal import ProposalConfig, ProposalPolicy

    torch.manual_seed(0)
    policy = ProposalPolicy(ProposalConfig(device="cpu", num_components=2, pose_input=True, push_to_hub=False)).eval()
    task = get_task("seen_hook_t_rake").instance()
    env = TabletopEnv()
    try:
        # Cut at the last step: each continuation is its demo but for the last action.
        whole = demo_prefix_continuations(policy, task, samples=3, seed=4, env=env, after=100, prefixes=2)
        out = demo_prefix_continuations(policy, task, samples=3, seed=4, env=env, after=0, prefixes=2)
        demos = imitator_best_of_m(task, 2, 4, env)
    finally:
        env.close()
    assert out["demo"] == {k: demos[k] for k in out["demo"]} and out["demo_sample_success"] == demos["sample_success"]
    assert whole["demo"] == out["demo"] and out["demo"]["moved_3cm"] == 1.0 and demos["sample_success"] == 1.0
    assert whole["grasp_rate"] == 1.0 and whole["moved_3cm"] == 1.0
    assert out["sample_success"] < 1.0, "an untrained model does not go on as the demos do"


def test_a_closed_loop_sample_draws_its_next_chunk_from_the_frame_it_reached():
    """--replan-every K: every K steps one sequence of K actions is drawn from the frame reached, from the rollout's own
    stream: the same as sampling those frames by hand with one generator."""
    import torch
    from gvf.policies.proposal import ProposalConfig, ProposalPolicy, observation_batch, pixels_now

    torch.manual_seed(0)  # a model that reads the task's pixels: each chunk reads them where the pieces lie then
    policy = ProposalPolicy(ProposalConfig(device="cpu", num_components=2, pose_input=True, pixels_input="task",
                                           push_to_hub=False)).eval()
    task = get_task("seen_sweep_brush").instance()
    env = TabletopEnv()
    try:
        act, seen, played = closed_loop(policy, 3, 0.5, None, 7, task, env), [], []
        obs = env.reset(task.layout, task.allowed_region)
        for t in range(7):
            seen.append((obs, pixels_now(policy, task, env)))
            played.append(act(obs, t))
            obs = env.step(played[-1])
    finally:
        env.close()
    g = torch.Generator().manual_seed(7)
    for start in (0, 3, 6):
        frame, pixels = seen[start]
        chunk = policy.sample(observation_batch(frame.image, frame.state, pixels=pixels), 1, horizon=3, temperature=0.5,
                              generator=g)[0, 0].numpy()
        np.testing.assert_array_equal(np.array(played[start:start + 3]), chunk[: len(played[start:start + 3])])
    assert not np.allclose(played[0], played[3])


def test_a_pool_splits_the_samples_and_one_model_draws_as_without_a_pool():
    """--pool: M = 5 between two models is 3 + 2, each model from a stream of its own (the second's seed + 7919);
    one model alone draws from the seed itself, so a report without --pool is what it was before pools existed."""
    import torch
    from gvf.policies.proposal import ProposalConfig, ProposalPolicy, observation_batch, pixels_now

    models = []
    for init in (0, 1):  # two "training seeds": the same config, different weights
        torch.manual_seed(init)
        models.append(ProposalPolicy(ProposalConfig(device="cpu", num_components=2, pixels_input="task",
                                                    push_to_hub=False)).eval())
    task = get_task("seen_sweep_brush").instance()
    env = TabletopEnv()
    try:
        pooled = pooled_samples(models, task, 5, 3, env, 0.5, None, 1)  # (5, T, A)
        alone = pooled_samples(models[:1], task, 5, 3, env, 0.5, None, 1)
        obs = env.reset(task.layout, task.allowed_region)
        by_hand = models[0].sample(observation_batch(obs.image, obs.state, pixels=pixels_now(models[0], task, env)), 5,
                                   horizon=task.steps, temperature=0.5, generator=torch.Generator().manual_seed(3))[0].numpy()
        parts = [first_frame_samples(models[0], task, 3, 3, env, 0.5, None, 1),
                 first_frame_samples(models[1], task, 2, 3 + 7919, env, 0.5, None, 1)]
    finally:
        env.close()
    assert pooled.shape == alone.shape == (5, task.steps, 4)
    np.testing.assert_array_equal(alone, by_hand)
    np.testing.assert_array_equal(pooled, np.concatenate(parts))
    assert not np.allclose(pooled, alone), "the pool draws other samples than one model"


def test_a_pools_expected_successes_multiply_the_members_misses():
    """Best of M over independent samples: a task whose samples succeed with p is solved with 1 - (1 - p)^M; pooled,
    the members' misses multiply; a task no member ever solves stays unsolved."""
    a, b = np.array([0.5, 0.0, 1.0]), np.array([0.0, 0.0, 0.2])
    assert expected_solved([a], [1]) == pytest.approx(1.5)
    assert expected_solved([a], [2]) == pytest.approx(0.75 + 0 + 1)
    assert expected_solved([a, b], [1, 1]) == pytest.approx(0.5 + 0 + 1)
    assert expected_solved([a, b], [0, 2]) == pytest.approx(0 + 0 + 1 - 0.8 ** 2)


def test_auc_is_one_for_a_perfect_score_half_for_ties_and_none_for_one_class():
    labels = np.array([True, True, False, False])
    assert auc(np.array([3.0, 2.0, 1.0, 0.0]), labels) == 1.0
    assert auc(np.array([0.0, 1.0, 2.0, 3.0]), labels) == 0.0
    assert auc(np.ones(4), labels) == 0.5
    assert auc(np.ones(4), np.ones(4, bool)) is None


def test_the_noisy_perception_oracle_is_the_truth_at_zero_noise_and_leaves_the_env_as_it_was():
    """At sigma 0 the jittered simulator's cost is the oracle's own, sample for sample; with noise the pieces start
    elsewhere (so the cost can differ) and the env is restored afterwards."""
    from gvf.experiments.ranking_ceiling import jitter_pieces, noisy_costs
    from gvf_data.camera import Camera
    from gvf_data.env import TabletopEnv
    from gvf_data.tasks import task_pixels
    from gvf.policies.oracle_predictor import SimOraclePredictor
    from gvf.policies.prediction import PlanningContext

    task = get_task("seen_sweep_t_rake").instance()
    env = TabletopEnv()
    try:
        env.reset(task.layout, task.allowed_region)
        camera = Camera.from_model(env.model, env.config.scene.height, env.config.scene.width)
        _, goals = task_pixels(task, camera)
        pieces = list(task.designated)
        rng = np.random.default_rng(0)
        samples = rng.normal(0, 0.03, (4, 6, 4)).astype(np.float32)
        before = env.object_centres()
        oracle = SimOraclePredictor(env, workers=1)
        oracle.set_context(PlanningContext.of_pixels(camera.project(before[pieces])))
        truth = oracle.predict(samples, images=False).cost(goals)
        np.testing.assert_allclose(noisy_costs(oracle, pieces, samples, goals, 0.0, rng), truth, rtol=1e-9)
        np.testing.assert_array_equal(env.object_centres(), before)
        noisy_costs(oracle, pieces, samples, goals, 0.01, rng)
        np.testing.assert_array_equal(env.object_centres(), before)
        oracle.close()
        jitter_pieces(env, pieces, 0.01, rng)
        moved = np.linalg.norm(env.object_centres()[pieces, :2] - before[pieces, :2], axis=1)
        assert (moved > 1e-4).all() and moved.max() < 0.05
    finally:
        env.close()
    # a case whose recorded situation the replay does not reach is refused, not scored
    from gvf.experiments.ranking_ceiling import ceiling

    wrong = {"task": "seen_sweep_t_rake", "history": ([], [], [], [camera.project(before[pieces]) + 5.0]), "samples": samples,
             "goals": goals, "oracle_cost": truth}
    with pytest.raises(RuntimeError, match="put the pieces elsewhere"):
        ceiling([wrong], {"seen_sweep_t_rake": get_task("seen_sweep_t_rake")}, [0.0], 1)


class _StillPredictor:
    """A predictor whose designated-pixel maps stay where they start, one-hot on each point's pixel."""

    action_repeat, context_frames = 3, 2

    class model:
        class config:
            action_dim = 4

    def set_context(self, context):
        self.pixels = np.asarray(context.designated)

    def predict(self, actions, images=False):
        from gvf.policies.prediction import Prediction
        from gvf.policies.warp import point_maps

        m, t = len(actions), len(actions[0]) // 3
        maps = point_maps(np.repeat(self.pixels[None], m, 0), 48, 64).numpy()  # (M, D, H, W)
        return Prediction(None, np.repeat(maps[:, None], t, 1), np.zeros((m, t, 5), np.float32))


def test_the_diagnosis_measures_a_map_that_stays_put_as_no_motion():
    """Points off their pixels' centres by up to 0.45 px: a prediction that moves nothing has 0 false motion, though
    its maps' expected positions are the pixel centres (the first diagnosis reported 0.6 px here)."""
    pixels = np.array([[10.05, 20.95], [30.5, 12.1]])
    samples = np.zeros((4, 6, 4), np.float32)
    truth = np.repeat(np.repeat(pixels[None, None], 4, 0), 2, 1)  # (M, T, D, 2): nothing moves
    truth[0, :, 0] += [3.0, 0.0]  # but sample 0 pushes the first piece 3 px
    case = {"history": ([np.zeros((48, 64, 3), np.uint8)] * 4, [np.zeros(5, np.float32)] * 4, [np.zeros(4, np.float32)] * 3,
                        [pixels] * 4), "goals": np.array([[40.0, 20.0], [40.0, 20.0]]), "samples": samples,
            "oracle_cost": np.array([1.0, 2.0, 2.0, 2.0]), "oracle_points": truth}
    row = diagnose(_StillPredictor(), case)
    assert row["moved"] == 0.25 and row["false_motion_px"] == 0.0 and row["predicted_motion_px"] == 0.0
    assert row["true_motion_px"] == 3.0 and row["detection_auc"] == 0.5  # it cannot tell the mover apart


def test_the_imitator_plays_a_registered_demonstrator_and_names_the_valid_ones():
    """`--demo-source` takes the demonstrator of a registered demo source; a source that is no demonstrator, or no
    source at all, is refused naming the valid ones, before anything runs."""
    import subprocess
    import sys

    for bad, said in (("random", "is not a scripted demonstrator; give one of: demo, demo_steady, demo_dart"),
                      ("nope", "unknown source 'nope'; valid sources: random, demo, demo_steady, demo_dart, proposal, planner")):
        out = subprocess.run([sys.executable, "-m", "gvf.experiments.proposal_quality", "--imitator", "--demo-source", bad], capture_output=True, text=True)
        assert out.returncode == 2 and said in out.stderr, out.stderr


def test_first_replan_tells_sequences_that_lift_the_tool_from_those_that_do_not():
    """The scripted demonstrator's actions on the two-piece choice task, replayed from the first frame's snapshot in
    a second simulator up to its lift, lift the tool; keeping still and the demo's first 5 steps (before any descent) do not."""
    from gvf.experiments.first_replan import lifts_tool
    from gvf.pipelines.demonstrator import ScriptedDemonstrator

    task = get_task("choice_two_objects").instance()
    env, sim = TabletopEnv(), TabletopEnv()
    try:
        obs = env.reset(task.layout, task.allowed_region)
        snap = env.snapshot()
        demo, actions = ScriptedDemonstrator(task, env, np.random.default_rng(0)), []
        for _ in range(task.steps):  # up to the step the demo lifts the tool (object 0)
            actions.append(demo.act(obs))
            obs = env.step(actions[-1])
            if env.ever_lifted is not None:
                break
        assert env.ever_lifted == 0 and len(actions) > 5
        sim.reset(task.layout, task.allowed_region)
        seq = np.asarray(actions)
        assert lifts_tool(sim, snap, seq)
        assert not lifts_tool(sim, snap, np.zeros_like(seq)) and not lifts_tool(sim, snap, seq[:5])
    finally:
        env.close(), sim.close()


def test_validation_scenes_are_other_solvable_scenes_of_the_suites_tasks():
    """select_proposal's held-out scenes: the suite task's family and tool at other scene seeds (none the suite's,
    drawn again alike), other layouts, each one the scripted demonstrator solves."""
    from gvf.experiments.select_proposal import VALIDATION_SEED, validation_scenes
    from gvf.pipelines.demonstrator import ScriptedDemonstrator

    spec = get_task("seen_scrape_scraper")
    env = TabletopEnv()
    try:
        scenes = validation_scenes(env, [spec], 2)
        assert [s[:2] for s in validation_scenes(env, [spec], 2)] == [s[:2] for s in scenes]
        suite_layout = spec.instance().layout
        for name, seed, task in scenes:
            assert name == spec.name and seed >= VALIDATION_SEED and task.family == "scrape"
            assert task.layout.objects[0].spec.name == spec.tool and task.layout != suite_layout
            demo = ScriptedDemonstrator(task, env, np.random.default_rng(seed))
            assert play(env, task, lambda obs, t: demo.act(obs))["success"]
        assert scenes[0][2].layout != scenes[1][2].layout
    finally:
        env.close()


def test_the_candidates_are_the_checkpoints_then_the_final_model(tmp_path):
    """select_proposal scores the checkpoints asked for, then the run's final model, labelled by how it was made."""
    import json
    from gvf.experiments.select_proposal import candidates

    (tmp_path / "train_info.json").write_text(json.dumps({"steps": 6000, "average_from": 4000}))
    assert candidates(tmp_path, [3000, 5500]) == [
        ("step 3000", tmp_path / "checkpoints" / "003000" / "pretrained_model"),
        ("step 5500", tmp_path / "checkpoints" / "005500" / "pretrained_model"),
        ("average from 4000", tmp_path / "pretrained_model")]
    (tmp_path / "train_info.json").write_text(json.dumps({"steps": 6000, "average_from": None}))
    assert candidates(tmp_path, [])[-1][0] == "step 6000"


def test_the_pick_is_the_most_held_out_scenes_solved_and_the_summary_ranks_it_against_the_suite():
    from gvf.experiments.select_proposal import summary

    def row(run, label, solved, sample, suite):
        return {"run": run, "label": label, "validation": {"solved": solved, "sample_success": sample, "grasp_rate": solved},
                "test": [{"solved": s, "grasp_rate": s} for s in suite]}

    rows = [row("a", "step 5000", 0.3, 0.05, [0.2, 0.4]), row("a", "step 6000", 0.4, 0.01, [0.5, 0.5]),
            row("a", "average", 0.4, 0.02, [0.3, 0.3]), row("b", "step 6000", 0.1, 0.0, [0.1, 0.1])]
    out = summary(rows)
    assert out["runs"]["a"] == {"validation_pick": {"label": "average", "test_solved": 0.3, "test_grasp_rate": 0.3},
                                "final": {"label": "average", "test_solved": 0.3, "test_grasp_rate": 0.3},
                                "test_best": {"label": "step 6000", "test_solved": 0.5, "test_grasp_rate": 0.5}}
    assert out["runs"]["b"]["validation_pick"]["label"] == "step 6000"
    assert 0.5 < out["spearman_solved"] < 1.0  # the two ties at 0.4 split 0.5 and 0.3 on the suite
    assert summary([{**r, "test": []} for r in rows])["runs"]["a"] == {"validation_pick": {"label": "average"},
                                                                       "final": {"label": "average"}}


def test_make_bench_runs_each_benchmark_script_that_exists_and_refuses_an_unknown_name(tmp_path):
    """benchmarks/run_all.py (`make bench`): each registered benchmark is a script here, with a headline for its
    result; an unknown --only name is refused naming the valid ones, before anything runs."""
    import importlib.util
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("run_all", root / "benchmarks" / "run_all.py")
    run_all = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run_all)
    table = run_all.benchmarks(tmp_path)
    assert set(table) == set(run_all.HEADLINES) == {"collect", "render_threads", "loader", "plan", "physics_cost", "eval_workers"}
    assert all(Path(cmd[1]).exists() and cmd[cmd.index("--out") + 1] == str(tmp_path / f"{name}.json") for name, cmd in table.items())
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "run_all.py"), "--out", str(tmp_path / "b"), "--only", "loader,nope"],
                         capture_output=True, text=True)
    assert out.returncode != 0 and "unknown benchmark(s) nope; valid: collect, render_threads" in out.stderr
    assert not (tmp_path / "b").exists(), "nothing written"

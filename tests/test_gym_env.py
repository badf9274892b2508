"""The Gymnasium env (gvf_data/gym_env.py): it passes Gymnasium's checker, it is the world gvf eval scores (the same
frames, the same metric, the scripted demonstrator solves a suite task through it), a family's scene is drawn around a
tool of the user's own, reproducibly from the seed, and bad options are refused naming what is valid."""

import json

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gvf_data.gym_env  # noqa: F401  (registers gvf/ToolUse-v0)
from gvf_data.constants import GOAL_KEY, IMAGE_KEY, STATE_KEY
from gvf_data.env import TabletopEnv
from gvf_data.seeds import stream
from gvf_data.tasks import evaluate, get_task, goal_image
from gvf.pipelines.demonstrator import ScriptedDemonstrator

PADDLE = {"name": "paddle", "mass": 0.1, "handle": 0, "parts": [
    {"type": "capsule", "size": [0.011, 0.08], "pos": [0.09, 0, 0.011], "euler": [0, 90, 0]},
    {"type": "box", "size": [0.01, 0.06, 0.012], "pos": [-0.0, 0, 0.012]}]}


def test_a_suite_task_passes_the_checker_and_is_the_world_gvf_eval_scores():
    env = gymnasium.make("gvf/ToolUse-v0", task="seen_sweep_brush")
    check_env(env.unwrapped, skip_render_check=False)
    obs, info = env.reset(seed=0)
    task = get_task("seen_sweep_brush").instance()
    world = TabletopEnv()
    try:
        first = world.reset(task.layout, task.allowed_region)
        assert np.array_equal(obs[IMAGE_KEY], first.image) and np.array_equal(obs[STATE_KEY], first.state)
        assert np.array_equal(obs[GOAL_KEY], goal_image(task, world))
        assert info["distance_cm"] == evaluate(world.object_positions(), task)["mean_distance_cm"] > 5
        rng = np.random.default_rng(1)
        first_distance, total = info["distance_cm"], 0.0
        for k in range(4):  # the same actions move both alike: the same frames, the same metric
            total += reward if k else 0.0
            a = rng.uniform(-1, 1, 4).astype(np.float32) * env.action_space.high
            obs, reward, terminated, truncated, info = env.step(a)
            raw = world.step(a)
        assert np.array_equal(obs[IMAGE_KEY], raw.image)
        assert info["distance_cm"] == evaluate(world.object_positions(), task)["mean_distance_cm"]
        assert not terminated and not truncated
        assert np.isclose(total + reward, first_distance - info["distance_cm"]), "the return: the start distance minus now"
        assert np.array_equal(env.render(), raw.image)
    finally:
        world.close()
        env.close()


def test_the_scripted_demonstrator_solves_a_task_through_it_and_the_episode_ends_at_the_budget():
    env = gymnasium.make("gvf/ToolUse-v0", task="seen_scrape_spatula")
    obs, info = env.reset(seed=0)
    inner = env.unwrapped
    demo = ScriptedDemonstrator(inner.task, inner.world, stream(0, "planner"))
    steps, truncated = 0, False
    while not truncated:
        obs, _, terminated, truncated, info = env.step(demo.act(inner.world.observe()))
        steps += 1
        assert not terminated
    assert steps == info["budget"] == 30, "truncated at the task's step budget, as gvf eval runs it"
    assert info["is_success"] and info["tool_grasped"] and info["distance_cm"] < 5
    env.close()


def test_lerobots_observation_names_carry_the_same_frames():
    env = gymnasium.make("gvf/ToolUse-v0", task="seen_sweep_brush", obs_type="lerobot")
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    plain, _ = gymnasium.make("gvf/ToolUse-v0", task="seen_sweep_brush").reset(seed=0)
    assert np.array_equal(obs["pixels"]["front"], plain[IMAGE_KEY]) and np.array_equal(obs["pixels"]["goal"], plain[GOAL_KEY])
    assert np.array_equal(obs["agent_pos"], plain[STATE_KEY]) and env.unwrapped._max_episode_steps == 30


def test_a_family_scene_is_drawn_around_your_own_tool_reproducibly(tmp_path):
    spec = tmp_path / "paddle.json"
    spec.write_text(json.dumps(PADDLE))
    env = gymnasium.make("gvf/ToolUse-v0", family="sweep", tool_spec=str(spec))
    check_env(env.unwrapped)
    a, info = env.reset(seed=5)
    assert env.unwrapped.task.tool.name == "paddle" and info["family"] == "sweep" and info["distance_cm"] > 5
    b, _ = env.reset(seed=5)
    c, _ = env.reset(seed=6)
    assert np.array_equal(a[IMAGE_KEY], b[IMAGE_KEY]) and not np.array_equal(a[IMAGE_KEY], c[IMAGE_KEY])
    env.close()


@pytest.mark.parametrize("options, said", [
    ({}, "give task=NAME (a suite task: gvf tasks) or family=FAMILY"),
    ({"task": "nope"}, "unknown task 'nope'; valid tasks: seen_sweep_t_rake"),
    ({"family": "nope", "tool": "brush_12_2row"}, "unknown task family 'nope'; valid: sweep, scrape, wipe, hook, push"),
    ({"family": "sweep"}, "family 'sweep' needs one tool"),
    ({"family": "push", "tool": "brush_12_2row"}, "family 'push' is done by hand and has no tool; give one of: sweep"),
    ({"family": "sweep", "tool": "mug"}, "'mug' is a household, not a tool"),
    ({"task": "seen_sweep_brush", "tool": "stick_28_11"}, "has its own tool"),
    ({"task": "seen_sweep_brush", "obs_type": "pixels"}, "obs_type 'pixels' is not one of features, lerobot"),
    ({"task": "seen_sweep_brush", "render_mode": "ansi"}, "render_mode 'ansi' is not supported; valid: rgb_array"),
])
def test_bad_options_are_refused_naming_what_is_valid(options, said):
    with pytest.raises((ValueError, KeyError), match=said.replace("(", r"\(").replace(")", r"\)")):
        gymnasium.make("gvf/ToolUse-v0", **options)

"""Tasks, the metric, pixel goals, the scripted demonstrator, and demo datasets (real physics, real disk)."""

import json

import numpy as np
import pytest

from gvf_data import tools
from gvf_data.camera import Camera
from gvf_data.dataset import episode_infos, open_dataset
from gvf_data.env import TabletopEnv
from gvf_data.env import EnvConfig
from gvf_data.scene import Layout, Placement, SceneConfig, build_model
from gvf_data.tasks import (FAMILIES, SUITE, TaskInstance, can_hook, draw_task, evaluate, get_task, goal_distances,
                            parse_pixel, suite, task_pixels, with_pixel_goals)
from gvf.pipelines.evaluate import evaluate_suite, get_method, run_task
from conftest import collect_json, refuse_here, run_gvf


def test_metric_on_hand_placed_states():
    cube = tools.get_object("cube_red")
    layout = Layout((Placement(cube, (0.0, 0.0), 0.0), Placement(cube, (0.1, 0.0), 0.0)))
    task = TaskInstance("sweep", layout, (0, 1), ((0.03, 0.04), (0.1, -0.02)), (1.0, 0.0))
    positions = np.array([[0.0, 0.0, 0.016], [0.1, 0.0, 0.016]])
    np.testing.assert_allclose(goal_distances(positions, task), [5.0, 2.0])  # a 3-4-5 triangle, then 2 cm
    r = evaluate(positions, task)
    assert r["mean_distance_cm"] == 3.5 and r["success"] is False  # 5.0 is not within 5 cm
    r = evaluate(np.array([[0.03, 0.0401, 0.0], [0.1, -0.02, 0.0]]), task)
    assert r["distances_cm"] == [0.01, 0.0] and r["success"] is True


def test_camera_projection_matches_the_render():
    env = TabletopEnv()
    cube = tools.get_object("cube_red")
    for xy in [(0.1, 0.05), (-0.2, 0.15), (0.2, -0.15)]:
        obs = env.reset(Layout((Placement(cube, xy, 0.0),), hand_start=(-0.25, -0.21, 0.06, 0.0)))
        cam = Camera.from_model(env.model, 48, 64)
        uv = cam.project(np.array([[*xy, 0.016]]))[0]
        img = obs.image.astype(int)
        red = (img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)
        rows, cols = np.nonzero(red)
        assert abs(cols.mean() + 0.5 - uv[0]) < 0.8 and abs(rows.mean() + 0.5 - uv[1]) < 0.8
        np.testing.assert_allclose(cam.unproject(uv[None], 0.016)[0], [*xy, 0.016], atol=1e-9)
    env.close()


@pytest.mark.parametrize("family", FAMILIES)
def test_draws_are_deterministic_and_goals_in_view(family):
    tool = tools.get_object("t_rake_14")
    a = draw_task(family, tool, np.random.default_rng(3))
    b = draw_task(family, tool, np.random.default_rng(3))
    assert a == b
    cam = Camera.from_model(build_model(SceneConfig(), a.layout), 48, 64)
    start, goal = task_pixels(a, cam)
    assert cam.inside(start).all() and cam.inside(goal).all()
    if FAMILIES[family].pulls:
        assert a.allowed_region is not None and all(a.layout.objects[i].xy[1] > a.allowed_region[3] for i in a.designated)
        assert all(g[1] < a.allowed_region[3] for g in a.goals), "hook goals lie back in reach"


@pytest.mark.parametrize("tool", ["t_rake_14", "brush_12_2row", "l_hook_18_right", "stick_22_11", "spatula_10", "garden_rake_14"])
def test_demonstrator_succeeds_on_train_tools(tool):
    """A sample of train tools, sweep and hook, real physics: most demos succeed (>= 80% is the target)."""
    env = TabletopEnv()
    results = []
    for family in ("sweep", "hook"):
        spec = tools.get_object(tool)
        if family == "hook" and not can_hook(spec):
            continue
        for k in range(2):
            task = draw_task(family, spec, np.random.default_rng([11, k]))
            results.append(run_task(task, get_method("scripted"), seed=k, env=env))
    env.close()
    assert np.mean([r["success"] for r in results]) >= 0.5
    assert all(r["tool_grasped"] for r in results), "every tool demo grasps its tool"


def hook_tool_demos(config, on_action=None) -> list[tuple]:
    """Six demos with the L-hook (sweep and hook scenes alternately), real physics: (family, the demonstrator, whether
    the tool was lifted, success) each; `on_action(demo, action)` sees every action before it is executed."""
    from gvf.pipelines.demonstrator import ScriptedDemonstrator

    env, runs = TabletopEnv(), []
    for k in range(6):
        family = ("sweep", "hook")[k % 2]
        task = draw_task(family, tools.get_object("l_hook_18_right"), np.random.default_rng([12, k]))
        demo = ScriptedDemonstrator(task, env, np.random.default_rng(k), config)
        obs = env.reset(task.layout, task.allowed_region)
        for _ in range(task.steps):
            action = demo.act(obs)
            if on_action is not None:
                on_action(demo, action)
            obs = env.step(action)
        runs.append((family, demo, env.tool_lifted, evaluate(env.object_positions(), task)["success"]))
    env.close()
    return runs


def test_the_steady_demonstrator_fixes_its_incidental_choices_and_still_succeeds():
    """`demo_steady`: the grasp at the handle's centre (a pull's halfway out), no detour, one speed, the face the hand
    turns least to; only what the scene asks for still varies. Real physics, the same scenes as the varied source."""
    from gvf.pipelines.demonstrator import DemoConfig, ScriptedDemonstrator
    from gvf.pipelines.sources import get_source

    steady = get_source("demo_steady").demo
    assert steady == DemoConfig.steady() and get_source("demo").demo == DemoConfig()
    runs = [(family, demo.choices, demo.speed, success) for family, demo, _, success in hook_tool_demos(steady)]
    assert all(c["detour"] == 0.0 and speed == 0.0425 for _, c, speed, _ in runs)
    assert {c["grasp_u"] for f, c, _, _ in runs if f == "sweep"} == {0.0}
    assert {abs(c["grasp_u"]) for f, c, _, _ in runs if f == "hook"} == {0.5}
    assert sum(ok for *_, ok in runs) >= 4, runs
    # The cheapest face is the only choice: the same scene gives the same face and the same grasp whatever the seed.
    task = draw_task("sweep", tools.get_object("t_rake_14"), np.random.default_rng(5))
    env = TabletopEnv()
    chosen = set()
    for seed in range(4):
        env.reset(task.layout, task.allowed_region)
        demo = ScriptedDemonstrator(task, env, np.random.default_rng(seed), steady)
        demo.act(None)
        chosen.add((demo.choices["face"], demo.choices["grasp_u"]))
    env.close()
    assert len(chosen) == 1, chosen
    with pytest.raises(ValueError, match="face_temperature"):
        DemoConfig(face_temperature=-1.0)
    with pytest.raises(ValueError, match="pull_grasp"):
        DemoConfig(pull_grasp=(0.7, 0.3))


def test_the_dart_demonstrator_perturbs_its_travel_steps_labels_its_own_choice_and_still_succeeds():
    """`demo_dart`: noise is added to what is executed on the steps that travel at full speed, after the choice (the
    label); the next choice corrects it, so the demos still grasp and succeed. Real physics."""
    from gvf.pipelines.demonstrator import DemoConfig
    from gvf.pipelines.sources import get_source

    dart = get_source("demo_dart").demo
    assert dart == DemoConfig.dart() and get_source("demo_dart").records_intended
    assert not get_source("demo").records_intended and not DemoConfig().injects_noise
    limit = np.asarray(EnvConfig().max_delta)
    gaps = []

    def check(demo, action):
        if np.any(action != demo.intended):
            assert np.all(np.abs(action) <= limit + 1e-7), "a perturbed action is clipped as the env clips it"
        gaps.append(action - demo.intended)

    runs = [(grasped, success) for _, _, grasped, success in hook_tool_demos(dart, check)]
    gaps = np.array(gaps)
    perturbed = np.abs(gaps).sum(1) > 0
    assert 0.3 < perturbed.mean() < 0.9, "the travel steps are perturbed, the last step onto a waypoint is not"
    assert np.all(gaps[~perturbed] == 0)
    assert 0.007 < gaps[perturbed, :3].std() < 0.012 and 0.07 < gaps[perturbed, 3].std() < 0.12
    assert all(grasped for grasped, _ in runs) and sum(ok for _, ok in runs) >= 4, runs
    with pytest.raises(ValueError, match="dart_noise must be in"):
        DemoConfig(dart_noise=-0.01)


def test_every_suite_task_resets_deterministically_and_is_solved():
    specs = suite("all")
    assert len([t for t in specs if t.split == "seen"]) == 10 and len([t for t in specs if t.split == "novel"]) == 10
    assert {t.family for t in specs} >= {"sweep", "scrape", "wipe", "hook"}
    a, b = specs[0].instance(), specs[0].instance()
    assert a == b
    env1, env2 = TabletopEnv(), TabletopEnv()
    o1, o2 = env1.reset(a.layout, a.allowed_region), env2.reset(b.layout, b.allowed_region)
    assert np.array_equal(o1.image, o2.image) and np.array_equal(o1.env_state, o2.env_state)
    env1.close(), env2.close()
    report = evaluate_suite(specs, "scripted", seeds=1)
    assert report["success_rate"] == 1.0, [(r["task"], r["mean_distance_cm"]) for r in report["tasks"] if r["success_rate"] < 1]
    by_name = {r["task"]: r for r in report["tasks"]}
    assert by_name["choice_two_objects"]["tool_grasped"] == 1.0 and by_name["choice_one_object"]["tool_grasped"] == 0.0
    # How far the tool travelled (its use even when pushed, not lifted): carried to the pile, or left where it lay.
    assert by_name["choice_two_objects"]["runs"][0]["tool_moved_cm"] > 5 and by_name["choice_one_object"]["runs"][0]["tool_moved_cm"] < 0.5


def test_pixel_goals_pick_the_clicked_object():
    task = get_task("seen_sweep_t_rake").instance()
    env = TabletopEnv()
    env.reset(task.layout)
    cam = Camera.from_model(env.model, 48, 64)
    start, goal = task_pixels(task, cam)
    clicked = with_pixel_goals(task, cam, [tuple(start[1])], [tuple(goal[1])])
    assert clicked.designated == (task.designated[1],)
    np.testing.assert_allclose(clicked.goals[0], task.goals[1], atol=2e-4)
    with pytest.raises(ValueError, match="no object within"):
        with_pixel_goals(task, cam, [(1.0, 1.0)], [(10.0, 10.0)])
    with pytest.raises(ValueError, match="outside the 64x48 image"):
        parse_pixel("70,3", 48, 64, "goal")
    with pytest.raises(ValueError, match="must be X,Y"):
        parse_pixel("7;3", 48, 64, "goal")
    env.close()


def test_demo_dataset_round_trip_with_goal_metadata(tiny_demo_dataset):
    root = tiny_demo_dataset  # the session's demos (gvf collect --source demo --episodes 3 --json)
    s = json.loads((root.parent / "collect_summary.json").read_text())  # what that command printed
    ds = open_dataset(root)
    infos = episode_infos(root)
    assert ds.num_episodes == s["episodes"] == 3 and len(ds) == s["frames"] == sum(i["frames"] for i in infos)
    # failed attempts are retried and left out: the success rate is over every attempt, the distance over those kept
    assert s["success_rate"] == pytest.approx(3 / sum(i["attempts"] for i in infos), abs=1e-3) and s["mean_distance_cm"] < 5.0
    for e, info in enumerate(infos):
        t = info["task"]
        assert 24 <= info["frames"] <= 30 and t["success"] and max(t["distances_cm"]) < 5.0
        assert len(t["designated_pixels"]) == len(t["goal_pixels"]) == len(t["designated"]) == len(t["goals_world"])
        lo, hi = int(ds.meta.episodes["dataset_from_index"][e]), int(ds.meta.episodes["dataset_to_index"][e])
        first, last = ds[lo], ds[hi - 1]
        slots = first["observation.environment_state"].numpy()[2:].reshape(-1, 8)
        k = t["designated"][0]  # layout index; tools have their own slots, pieces fill the object slots in order
        slot = EnvConfig().max_tools + k - len(info["tools"])
        np.testing.assert_allclose(slots[slot, 1:3], t["designated_world"][0][:2], atol=2e-3)
        assert first["task"] == last["task"] and first["task"].split()[0] in ("sweep", "scrape", "wipe", "hook", "push")
    card = (root / "README.md").read_text()
    assert "Multi-modal on purpose" in card and "successful episodes | 3 of 3" in card


def test_keep_failures_marks_them(tmp_path):
    root = tmp_path / "all"
    s = collect_json("--source", "demo", "--episodes", 3, "--root", root, "--keep-failures", "--seed", 2)
    infos = episode_infos(root)
    assert all(i["attempts"] == 1 and isinstance(i["task"]["success"], bool) for i in infos)
    # the summary is the episodes' own record
    assert s["episodes"] == 3 and s["frames"] == sum(i["frames"] for i in infos)
    assert s["success_rate"] == pytest.approx(np.mean([i["task"]["success"] for i in infos]), abs=1e-3)
    assert s["mean_distance_cm"] == pytest.approx(np.mean([i["task"]["mean_distance_cm"] for i in infos]), abs=0.005)


def test_tasks_and_eval_cli(tmp_path):
    listed = json.loads(run_gvf("tasks", "--json").stdout)
    assert len(listed) == len(SUITE) and {"name", "split", "family", "tool"} <= set(listed[0])
    table = refuse_here("tasks").stdout  # the table as a pipe gets it (80 columns): every name a user types, whole
    assert all(t["name"] in table and (t["tool"] or "-") in table for t in listed), table
    png = tmp_path / "task.png"
    run_gvf("tasks", "show", "seen_hook_l_hook", "--save", png)
    import cv2
    img = cv2.imread(str(png))
    assert img.shape == (384, 512, 3) and img.std() > 20
    report = json.loads(run_gvf("eval", "--method", "scripted", "--task", "seen_sweep_t_rake", "--task", "novel_hook_hammer",
                                "--json").stdout)
    assert [r["task"] for r in report["tasks"]] == ["seen_sweep_t_rake", "novel_hook_hammer"]
    assert report["success_rate"] == 1.0 and set(report["splits"]) == {"seen", "novel"}
    for args, message in [(["eval", "--method", "telepathy"], "valid methods: gvf, vmpc, imitation, gvf-nodemo, gvf-video, oracle, oracle-vmpc, oracle-hand, lerobot, scripted"),
                          (["eval", "--method", "gvf"], "method gvf needs --proposal DIR"),
                          (["eval", "--method", "vmpc", "--predictor", str(tmp_path)], "holds no trained model"),
                          (["eval", "--suite", "easy"], "valid suites: seen, novel, choice, all"),
                          (["eval", "--task", "nope"], "unknown task 'nope'"),
                          (["eval", "--task", "seen_sweep_t_rake", "--designated", "99,3", "--goal", "1,1"], "outside the 64x48 image"),
                          (["tasks", "show", "seen_sweep_t_rake", "--save", str(tmp_path / "x.png"), "--designated", "1,1", "--goal", "2,2"], "no object within")]:
        proc = run_gvf(*args, check=False) if args[2] == "telepathy" else refuse_here(*args)  # one in a real subprocess
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not (tmp_path / "x.png").exists()


def test_eval_cache_survives_a_line_cut_short_by_a_kill(tmp_path):
    cache = tmp_path / "runs" / "scripted.jsonl"
    specs = [get_task("seen_sweep_t_rake")]
    first = evaluate_suite(specs, "scripted", cache=cache)
    whole = cache.read_text()
    cache.write_text(whole + whole[: len(whole) // 2])  # a second task's line, half written when the process died
    again = evaluate_suite(specs + [get_task("novel_hook_hammer")], "scripted", cache=cache)
    assert again["tasks"][0] == first["tasks"][0], "the complete line is reused"
    lines = cache.read_text().splitlines()
    assert len(lines) == 3 and json.loads(lines[2])["task"] == "novel_hook_hammer", "the cut line is ended, not extended"
    stale = json.loads(lines[0])
    cache.write_text(json.dumps({**stale, "scene": "drawn-before", "mean_distance_cm": 99.0}) + "\n")  # a task drawn by older code
    fresh = evaluate_suite(specs, "scripted", cache=cache)
    assert fresh["tasks"][0]["mean_distance_cm"] == first["tasks"][0]["mean_distance_cm"] != 99.0, "a changed scene runs again"


def test_without_tools_keeps_the_pieces_and_their_goals():
    from gvf_data.tasks import without_tools

    task = get_task("seen_sweep_t_rake").instance()
    bare = without_tools(task)
    assert task.layout.tools and not bare.layout.tools and len(bare.layout.objects) == len(task.layout.objects) - len(task.layout.tools)
    assert [bare.layout.objects[i].spec.name for i in bare.designated] == [task.layout.objects[i].spec.name for i in task.designated]
    assert bare.goals == task.goals and [bare.layout.objects[i].xy for i in bare.designated] == [task.layout.objects[i].xy for i in task.designated]


def test_the_fingers_cannot_move_a_crumb_so_piles_need_a_tool():
    """The lever that makes sweeping need a tool: a crumb is lower than the fingertips may go, so a hand that
    sweeps through a pile at its lowest leaves every crumb where it was (the demonstrator's tool moves them:
    test_every_suite_task_resets_deterministically_and_is_solved)."""
    crumb = tools.get_object("crumb_red")
    assert crumb.bounds()[1][2] < EnvConfig().workspace[2][0]
    env = TabletopEnv()
    pile = [Placement(tools.get_object(f"crumb_{c}"), (0.0, y), 0.3) for c, y in (("red", -0.04), ("green", 0.0), ("blue", 0.04))]
    cube = Placement(tools.get_object("cube_red"), (0.1, 0.07), 0.0)  # on the way of the third move
    env.reset(Layout((*pile, cube), hand_start=(-0.1, 0.0, 0.05, 0.0)))
    before = env.object_positions()
    for action in [[0, 0, -0.05, 0]] * 2 + [[0.04, 0, -0.02, 0]] * 5 + [[0, 0.05, 0, 0]] * 3 + [[-0.04, 0, 0, 0.3]] * 5:
        obs = env.step(np.array(action, dtype=np.float32))
        assert obs.state[2] < 0.012 or action[2] < 0, "the sweep runs at the fingertips' lowest"
    moved = np.linalg.norm(env.object_positions() - before, axis=1)
    env.close()
    assert np.all(moved[:3] < 0.002), f"crumbs moved {moved[:3]}"
    assert moved[3] > 0.02, "the same sweep pushes a cube"
    for spec in suite("all"):
        task = spec.instance()
        if task.family in ("sweep", "scrape", "wipe") and spec.hand_pieces == 0:
            assert all(task.layout.objects[i].spec.family == "crumb" for i in task.designated), spec.name


def test_demos_carry_their_goal_as_a_second_camera(tiny_demo_dataset, small_random_dataset):
    from gvf_data.constants import GOAL_KEY

    ds = open_dataset(tiny_demo_dataset)
    assert ds.meta.camera_keys == ["observation.images.front", GOAL_KEY]
    bounds = list(zip(ds.meta.episodes["dataset_from_index"], ds.meta.episodes["dataset_to_index"]))
    goals = [(ds[int(a)][GOAL_KEY], ds[int(b) - 1][GOAL_KEY]) for a, b in bounds]
    assert all(np.array_equal(first, last) for first, last in goals), "constant over an episode"
    assert not np.array_equal(goals[0][0], goals[1][0]), "each demo its own goal"
    first_frame = ds[int(bounds[0][0])]["observation.images.front"]
    changed = (goals[0][0] - first_frame).abs().sum(0) > 0.1  # (H, W): the pixels the goal arrangement changes
    assert 0 < changed.float().mean() < 0.2, "the same scene with the designated objects moved"
    assert GOAL_KEY not in open_dataset(small_random_dataset).meta.camera_keys, "random data has no task, no goal camera"


def test_a_new_task_family_is_one_registry_line(monkeypatch):
    """A family is one typed object in gvf_data.tasks.FAMILIES: drawing, decor, task strings and the
    demonstrator read it from there (mujoco_playground's one-file-one-registry-line rule)."""
    from gvf_data.tasks import FAMILIES, Family, _board
    from gvf.pipelines.sources import _demo_task_string, Setting

    monkeypatch.setitem(FAMILIES, "clear", Family("clear", "clear", "off the tray", 0.0, _board))
    env = TabletopEnv()
    solved = []
    for k in range(3):
        task = draw_task("clear", tools.get_object("t_rake_18"), np.random.default_rng([21, k]))
        assert task.family == "clear" and task.use_tool and len(task.layout.markers) == 1
        solved.append(run_task(task, get_method("scripted"), seed=k, env=env)["success"])
    env.close()
    assert sum(solved) >= 2, "the demonstrator pushes a new pile family like the others"
    assert _demo_task_string(Setting(task.layout, task.allowed_region, task), "tools").startswith("clear the ")
    with pytest.raises(KeyError, match="valid: sweep, scrape, wipe, hook, push, clear"):
        draw_task("polish", None, np.random.default_rng(0))


def test_a_family_brings_its_own_drawer_and_words(monkeypatch):
    """Family.draw is the whole of how a family's scene is drawn (draw_task only retries it), and
    Family.task_string words the demos' task: no family name is special-cased anywhere."""
    from gvf_data.tasks import Family, _draw_pull
    from gvf.pipelines.sources import _demo_task_string, Setting

    monkeypatch.setitem(FAMILIES, "fetch", Family("fetch", "fetch", "back into reach", 0.0, pulls=True, draw=_draw_pull))
    rake = tools.get_object("t_rake_18")
    task = draw_task("fetch", rake, np.random.default_rng(5))
    hook = draw_task("hook", rake, np.random.default_rng(5))
    assert task.family == "fetch" and task.allowed_region is not None
    assert task == TaskInstance(**{**hook.__dict__, "family": "fetch"}), "the same drawer, the same random calls"
    assert _demo_task_string(Setting(task.layout, task.allowed_region, task), "tools") == "fetch the piece back into reach with the t rake 18"
    push = draw_task("push", rake, np.random.default_rng(5))
    assert not push.use_tool and _demo_task_string(Setting(push.layout, None, push), "tools") == "push the piece to the goal by hand"


def test_the_measured_figures_cover_the_suite_as_it_is_and_say_it_needs_tools():
    """gvf_data/suite_figures.json (experiments/suite_figures.py, from real gvf eval runs) is what `gvf tasks` and
    docs/experiments/tasks.md quote: every task's figures must have been measured on the scene the suite draws today."""
    from gvf_data.tasks import suite_figures

    figures = suite_figures()
    stale = sorted({t.name for t in suite("all")} - set(figures))
    assert not stale, f"re-measure (docs/experiments/tasks.md): {stale}"
    for name, f in figures.items():
        assert f["scripted"]["success_rate"] == 1.0 and f["scripted"]["seeds"] >= 3, name
        assert f["hand_only"]["seeds"] >= 3, f"{name}: the hand-only figure is over {f['hand_only']['seeds']} runs, not 3"
        if SUITE[name].drop_last:  # the hand's task of the pair
            continue
        assert f["hand_only"]["success_rate"] <= 0.2, f"{name}: the hand alone solves it"
    out = json.loads(run_gvf("tasks", "--suite", "choice", "--json").stdout)
    assert [t["hand_only"]["success_rate"] for t in out] == [figures[t["name"]]["hand_only"]["success_rate"] for t in out]

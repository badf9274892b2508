"""The tabletop with real MuJoCo physics and rendering: smoke, determinism, limits, the grasp reflex."""

import numpy as np
import pytest

from gvf_data import tools
from gvf_data.env import EnvConfig, TabletopEnv
from gvf_data.layouts import LayoutSampler, episode_rng, footprint, grip_yaw_gap, place_objects, rects_overlap
from gvf_data.scene import Layout, Placement


@pytest.fixture(scope="module")
def env():
    e = TabletopEnv()
    yield e
    e.close()


def drive(env, obs, target, steps=25, tol=0.003):
    """Proportional moves of the fingertip to `target` (x, y, z), as a person teleoperating would."""
    for _ in range(steps):
        delta = np.zeros(4)
        delta[:3] = np.asarray(target) - obs.state[:3]
        obs = env.step(delta)
        if np.abs(np.asarray(target) - obs.state[:3]).max() < tol:
            break
    return obs


@pytest.mark.parametrize("name", tools.names("tool"))
def test_every_tool_scene_steps_cleanly(env, name):
    clutter = [tools.get_object(n) for n in ("cube_red", "cylinder_blue", "cube_yellow")]
    layout = Layout(tuple(place_objects(np.random.default_rng(0), [tools.get_object(name), *clutter])),
                    hand_start=(0.1, -0.1, 0.08, 0.3))
    obs = env.reset(layout)
    rest = env.object_positions()
    assert obs.image.shape == (48, 64, 3) and obs.image.dtype == np.uint8
    assert obs.image.std() > 10, "image looks blank"
    rng = np.random.default_rng(1)
    for _ in range(6):
        obs = env.step(rng.normal(0, 0.03, 4))
        assert np.isfinite(obs.state).all() and np.isfinite(obs.env_state).all()
    # Objects the hand did not reach stay where they were put: nothing explodes or sinks.
    moved = np.linalg.norm(env.object_positions() - rest, axis=1)
    assert np.all((moved < 0.002) | (np.linalg.norm(rest[:, :2] - obs.state[:2], axis=1) < 0.25))
    assert obs.env_state[2] == 1.0 and np.allclose(obs.env_state[3:6], env.object_positions()[0], atol=1e-6)


def test_household_and_mixed_scenes_render_every_object(env):
    for objects in ("household", "mixed"):
        layout = LayoutSampler(objects, tuple(tools.resolve_tools("novel"))).sample(episode_rng(0, 1))
        obs = env.reset(layout)
        n = len(layout.objects)
        present = obs.env_state[2:].reshape(-1, 8)[:, 0]
        assert present.sum() == n and np.isfinite(obs.state).all()


def test_placements_do_not_overlap():
    rng = np.random.default_rng(5)
    objs = [tools.get_object(n) for n in ("t_rake_22", "cup", "cube_red", "cube_blue", "cylinder_green", "tennis_ball")]
    placed = place_objects(rng, objs)
    rects = [footprint(p.spec, p.xy, p.yaw) for p in placed]
    assert len(placed) >= 5
    assert not any(rects_overlap(a, b) for i, a in enumerate(rects) for b in rects[i + 1:])
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    assert rects_overlap(square, square + 0.5) and not rects_overlap(square, square + [1.5, 0])


def test_a_grip_turned_a_half_turn_is_the_same_grip():
    assert grip_yaw_gap(0.3, 0.3 + np.pi) == pytest.approx(0.0, abs=1e-12)
    assert grip_yaw_gap(0.1, -0.1) == pytest.approx(0.2)
    assert grip_yaw_gap(np.pi - 0.1, 0.1) == pytest.approx(0.2)  # across the wrap, not the long way round
    gaps = grip_yaw_gap(np.linspace(-7, 7, 101), 0.5)
    assert gaps.shape == (101,) and gaps.min() >= 0 and gaps.max() <= np.pi / 2 + 1e-12


def test_same_layout_and_actions_give_identical_frames():
    actions = np.random.default_rng(7).normal(0, 0.03, (12, 4))
    layout = LayoutSampler("tools", tuple(tools.resolve_tools("train"))).sample(episode_rng(11, 0))
    runs = []
    for _ in range(2):
        env = TabletopEnv()
        obs = [env.reset(layout)] + [env.step(a) for a in actions]
        runs.append(obs)
        env.close()
    for a, b in zip(*runs):
        assert np.array_equal(a.image, b.image) and np.array_equal(a.state, b.state) and np.array_equal(a.env_state, b.env_state)


def test_actions_are_clipped_and_the_hand_stays_in_its_region():
    env = TabletopEnv(EnvConfig())
    layout = Layout((), hand_start=(0.0, 0.0, 0.10, 0.0))
    obs = env.reset(layout, allowed_region=(-0.1, 0.1, -0.05, 0.2))
    obs = env.step([1.0, 0.0, 0.0, 0.0])  # asks for a metre, gets max_delta
    assert obs.state[0] == pytest.approx(0.05, abs=0.004)
    for _ in range(6):
        obs = env.step([0.05, -0.05, 0.05, 0.4])
    # the region's edges, less the open fingers' footprint at this yaw (the whole hand stays inside)
    c, s = abs(np.cos(obs.state[3])), abs(np.sin(obs.state[3]))
    hx, hy = s * 0.057 + c * 0.011, c * 0.057 + s * 0.011
    assert obs.state[0] == pytest.approx(0.1 - hx, abs=0.004)  # allowed region's x edge
    assert obs.state[1] == pytest.approx(-0.05 + hy, abs=0.004)  # allowed region's y edge
    assert obs.state[2] == pytest.approx(0.20, abs=0.004)  # workspace top
    env.close()


def test_reflex_closes_low_and_reopens_when_lifted_empty():
    env = TabletopEnv()
    obs = env.reset(Layout((), hand_start=(0.0, 0.0, 0.08, 0.0)))
    assert obs.state[4] == pytest.approx(0.09, abs=0.002) and not env.reflex_closed
    obs = drive(env, obs, (0.0, 0.0, 0.0), steps=4)
    assert env.reflex_closed and obs.env_state[0] == 1.0
    obs = env.step(np.zeros(4))
    assert obs.state[4] < 0.005, "fingers close on nothing"
    obs = drive(env, obs, (0.0, 0.0, 0.10), steps=5)
    assert not env.reflex_closed and env.ever_lifted is None
    obs = env.step(np.zeros(4))
    assert obs.state[4] > 0.08, "an empty hand reopens once lifted"
    env.close()


def test_grasped_rake_keeps_its_pose_while_raking_six_objects():
    """Friction grasp, no weld: the rake must stay put in the hand while it drags six cubes 22 cm."""
    rake = tools.get_object("t_rake_14")
    cubes = [tools.get_object(f"cube_{c}") for c in tools.COLOUR_NAMES]
    # Two columns of three, left and right of the handle's line (a flat handle would ride over a middle one).
    spots = [(x, y) for x in (-0.11, -0.07, -0.035) for y in (0.005, 0.095)]
    layout = Layout((Placement(rake, (0.0, 0.05), 0.0), *[Placement(c, xy, 0.0) for c, xy in zip(cubes, spots)]),
                    hand_start=(0.12, 0.05, 0.08, 0.0))
    env = TabletopEnv()
    obs = env.reset(layout)
    start_cubes = env.object_positions()[1:]
    obs = drive(env, obs, (0.12, 0.05, 0.0), steps=6)  # descend on the handle: the reflex closes
    obs = drive(env, obs, (0.12, 0.05, 0.05), steps=6)  # lift
    assert env.holding == 0 and 0.018 < obs.state[4] < 0.026, "pads closed on the 2.2 cm handle"

    def tool_in_hand():
        body = env.object_body(0)
        yaw = float(obs.state[3])
        c, s = np.cos(yaw), np.sin(yaw)
        rel = env.data.xpos[body] - obs.state[:3]
        qw, qz = env.data.xquat[body][[0, 3]]
        return np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]]), 2 * np.arctan2(qz, qw) - yaw

    pos0, yaw0 = tool_in_hand()
    obs = drive(env, obs, (-0.025, 0.05, 0.05))  # carry the head behind the cubes
    obs = drive(env, obs, (-0.025, 0.05, 0.004))  # lower it to the table
    obs = drive(env, obs, (0.20, 0.05, 0.004), steps=40)  # rake back 22.5 cm
    pos1, yaw1 = tool_in_hand()
    moved = env.object_positions()[1:, 0] - start_cubes[:, 0]
    assert np.all(moved > 0.10), f"every cube is raked toward the robot, moved {np.round(moved, 3)}"
    slip = np.linalg.norm(pos1 - pos0)
    assert slip < 0.008, f"rake slipped {slip * 1000:.1f} mm in the hand"
    assert abs(np.degrees(yaw1 - yaw0)) < 5
    assert env.ever_lifted == 0
    env.close()


def test_the_whole_hand_stays_in_the_allowed_region_open_fingers_included():
    """An allowed region binds the fingers, not only the point between the fingertips: open fingers reach
    5.7 cm to each side, enough to hook a piece beyond the line without a tool."""
    from gvf_data.scene import FINGER_OUTER, MAX_HALF_OPENING

    env = TabletopEnv()
    y_max = 0.05
    env.reset(Layout((Placement(tools.get_object("cube_red"), (0.2, -0.1), 0.0),), hand_start=(0.0, 0.0, 0.08, 0.0)),
              allowed_region=(-0.28, 0.28, -0.22, y_max))
    for yaw in (0.0, np.pi / 2):  # fingers across y, then along it
        for _ in range(8):
            obs = env.step(np.array([0.0, 0.05, 0.0, np.clip(yaw - env.target[3], -0.4, 0.4)]))
        reach = np.abs(np.cos(obs.state[3])) * (MAX_HALF_OPENING + FINGER_OUTER)
        finger_y = max(env.data.geom_xpos[env.model.geom(f"finger_{n}").id][1] for n in ("left", "right")) + 0.004
        assert finger_y <= y_max + 0.003, f"yaw {yaw:.2f}: a finger reaches y = {finger_y:.3f}"
        assert obs.state[1] <= y_max - reach + 0.012 + 0.003, "the fingertip point keeps the fingers' footprint away"
    env.close()


def demo_run(task_name: str, steps: int, seed: int = 0):
    """The scripted demonstrator's actions on a suite task, and the env it played them in (left open)."""
    from gvf_data.tasks import get_task
    from gvf.pipelines.demonstrator import ScriptedDemonstrator

    task = get_task(task_name).instance()
    env = TabletopEnv()
    obs = env.reset(task.layout, task.allowed_region)
    demo = ScriptedDemonstrator(task, env, np.random.default_rng(seed))
    actions = []
    for _ in range(steps):
        actions.append(np.asarray(demo.act(obs)))
        obs = env.step(actions[-1])
    return task, env, actions


def test_a_snapshot_taken_while_bodies_sleep_replays_bit_for_bit_in_another_env():
    """Bodies at rest sleep (SceneConfig.sleep), and which ones sleep is not in MuJoCo's state vector: restoring
    only mj_setState's state here leaves the sleep flags as the other env's history left them and the branch
    drifts (0.3 mm at this step, measured); a snapshot copies them too."""
    task, env, actions = demo_run("choice_one_object", 30)  # the hand pushes the cube
    truth = env.data.qpos.copy()
    env.close()
    task, env, _ = demo_run("choice_one_object", 0)
    for a in actions[:20]:
        env.advance(a)
    snap = env.snapshot()
    other = TabletopEnv()
    other.reset(task.layout, task.allowed_region)
    rng = np.random.default_rng(2)
    for _ in range(25):  # another history first: other bodies asleep and awake than at the snapshot
        other.advance(rng.normal(0, 0.03, 4))
    assert not np.array_equal(other.data.tree_asleep, env.data.tree_asleep), "the histories differ in what sleeps"
    other.restore(snap)
    assert np.array_equal(other.data.tree_asleep, env.data.tree_asleep)
    for a in actions[20:]:
        other.advance(a)
    assert np.array_equal(other.data.qpos, truth)
    other.close()
    env.close()


def test_stepping_a_control_step_in_one_call_changes_nothing(monkeypatch):
    """advance() steps a control step in one mj_step call when the reflex cannot fire in it; forcing the
    per-physics-step watch everywhere must give the same episode bit for bit, grasp and all."""
    import gvf_data.env as env_module

    _, fast, actions = demo_run("seen_sweep_t_rake", 24)
    assert fast.ever_lifted is not None, "the demo grasped and lifted its tool: descents are covered"
    monkeypatch.setattr(env_module, "REFLEX_WATCH_MARGIN", np.inf)  # never one call: watch every physics step
    task, slow, _ = demo_run("seen_sweep_t_rake", 0)
    for a in actions:
        slow.advance(a)
    assert np.array_equal(slow.data.qpos, fast.data.qpos) and slow.ever_lifted == fast.ever_lifted
    fast.close()
    slow.close()

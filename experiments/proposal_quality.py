"""Quality of a trained proposal model, for diagnosis (privileged: nothing here is a method).

    .venv/bin/python -m gvf.experiments.proposal_quality --policy OUT [--compare OUT1] [--samples 16] [--suite seen]
        [--temperature 1.0] [--mode-temperature T] [--replan-every K | --after-grasp E [--prefixes 2]] [--pool OUT2 ...]
        [--out FILE.json]

- held-out NLL of --policy next to --compare (e.g. the 1-component model trained the same way);
- open loop: for each task of the suite, M sequences of the task's step budget are sampled from the first
  frame and each is played in the simulator: how often the tool gets grasped, and the mean final distance
  when the best of the M is picked by privileged cost (an oracle ranking: the planner's upper bound when
  it has a perfect predictor and only the proposal's samples).
- `--imitator` (no --policy): the ceiling of any proposal that imitates the demos without seeing the goal. The demos'
  goals are drawn per episode (a push direction all round, 8-14 cm; a hook's piece pulled back into reach), so for a
  task's first frame the best such a proposal can do is the demonstrator itself aiming at goals drawn as the demos
  draw them for that scene (`goal_blind`); the best of M of those, scored against the task's own goals, is what the
  demos' spread of modes leaves to the oracle ranking. `--demo-source demo_steady` plays the steady demonstrator (its
  incidental choices fixed) here and in the descent reference.
- where grasps fail: at each sample's first descent (the step the reflex closes) the fingertips' distance
  across the handle's axis, how far past the handle's ends along it, and the yaw off the axis (mod 180 deg);
  the same for the scripted demonstrator on the same tasks as the reference (`--demos N`, 0 to skip).
- `--pool OUT2`: an ensemble, open loop: the M samples split between --policy and each --pool proposal (the best of M
  then ranks them together), as a planner would sample several training seeds of one recipe.
- `--replan-every K`: the M samples in closed loop instead, each re-sampled (one sequence of K actions) from the frame
  it has reached every K steps, as the planner's replans and on-policy collection re-condition the model.
- `--after-grasp E`: how the model goes on from a demo's start. Goal-blind demos of each scene are cut E steps after
  their first close, and the M samples continue each cut (`demo_prefix_continuations`), beside the demos' own
  continuations: whether the model fails before its grasp or after it, with the grasp given.
- where sweeps fail: how far the designated pieces' centroid moved in the samples that grasped the tool (median, and
  the share that moved it over 3 cm), beside the same for the goal-blind demonstrator (`--imitator`); and which way:
  the share of all samples that moved it over 3 cm towards the task's goals (within 30 deg, `aimed_moved`), and how
  alike the headings of the samples that moved it are (`heading_alike`, the mean resultant length: 1 all one way).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

from gvf_data.env import TabletopEnv
from gvf_data.layouts import footprint, grip_yaw_gap, rects_overlap
from gvf_data.tasks import evaluate, get_family, inside, strip, suite
from gvf.policies.factory import PROPOSERS, load_model
from gvf.policies.proposal import observation_batch, pixels_now
from gvf.pipelines.sources import SOURCES, get_source


def handle_frame(env: TabletopEnv, task) -> tuple[int, np.ndarray, np.ndarray, float]:
    """The first tool's layout index, its handle's centre and unit axis in the world plane, and half-length."""
    k = next(i for i, o in enumerate(task.layout.objects) if o.spec.kind == "tool")
    tool = task.layout.objects[k].spec
    handle = tool.parts[tool.handle]
    axis = tool.handle_axis()[:2]
    axis = axis / np.linalg.norm(axis)
    half = float(handle.half_extent()[:2] @ np.abs(axis))
    pos, rot, _ = env.body_pose(k)
    return k, pos[:2] + rot[:2, :2] @ np.asarray(handle.pos[:2]), rot[:2, :2] @ axis, half


def descent_errors(env: TabletopEnv, task, state: np.ndarray) -> dict:
    """Fingertips (state x, y, yaw) against the tool's handle at the moment the reflex closed."""
    _, centre, axis, half = handle_frame(env, task)
    rel = state[:2] - centre
    along, across = float(rel @ axis), float(rel @ np.array([-axis[1], axis[0]]))
    return {"across_cm": 100 * abs(across), "past_end_cm": 100 * max(0.0, abs(along) - half),
            "yaw_off_deg": float(np.degrees(grip_yaw_gap(state[3], np.arctan2(axis[1], axis[0]))))}


def play(env: TabletopEnv, task, act) -> dict:
    """Play `act(obs, t)` for the task's budget; what happened, with the descent errors at the first close."""
    obs = env.reset(task.layout, task.allowed_region)
    pieces = list(task.designated)
    start = env.object_positions()[pieces, :2].mean(axis=0)
    descent = None
    for t in range(task.steps):
        obs = env.step(act(obs, t))
        if descent is None and env.reflex_closed:
            descent = {"step": t, **descent_errors(env, task, obs.state)}
    end = env.object_positions()
    shift = end[pieces, :2].mean(axis=0) - start  # (2,) the pieces' centroid, start to end
    wanted = np.asarray(task.goals).mean(axis=0) - start  # (2,) where the goals lie from it
    heading = float(np.arctan2(shift[1], shift[0]))
    aim_off = abs((heading - np.arctan2(wanted[1], wanted[0]) + np.pi) % (2 * np.pi) - np.pi)
    return {**evaluate(end, task), "tool_grasped": env.tool_lifted, "descent": descent,
            "moved_cm": 100 * float(np.linalg.norm(shift)), "heading": heading, "aim_off_deg": float(np.degrees(aim_off))}


MOVED_CM, AIMED_DEG = 3.0, 30.0  # a sample "moved" the pile past 3 cm; it "aimed" within 30 deg of the goals


def sweep_summary(results: list[dict]) -> dict:
    """Where the samples moved the pieces' centroid. Of the samples that grasped the tool: the median distance and
    the share over 3 cm. Of all samples: the share that moved it over 3 cm towards the goals (within 30 deg), and
    how alike the directions of those that moved it over 3 cm are (the mean resultant length of their headings:
    1 all one way, near 0 spread all round, as goal-blind samples of a scene whose goals vary should be)."""
    moved = [r["moved_cm"] for r in results if r["tool_grasped"]]
    movers = [r for r in results if r["moved_cm"] > MOVED_CM]
    headings = np.array([r["heading"] for r in movers])
    return {"moved_cm_grasped": round(float(np.median(moved)), 2) if moved else None,
            "moved_3cm_grasped": round(float(np.mean(np.array(moved) > MOVED_CM)), 3) if moved else None,
            "moved_3cm": round(len(movers) / max(1, len(results)), 3),
            "aimed_moved": round(sum(r["aim_off_deg"] <= AIMED_DEG for r in movers) / max(1, len(results)), 3),
            "heading_alike": round(float(np.hypot(np.cos(headings).mean(), np.sin(headings).mean())), 3)
            if len(movers) > 1 else None}


def best_of_m(results: list[dict]) -> dict:
    """M samples played on one task: the best by privileged cost (the oracle ranking), and what the M did."""
    best = min(results, key=lambda r: r["mean_distance_cm"])
    return {"best_distance_cm": best["mean_distance_cm"], "best_success": best["success"],
            "sample_success": float(np.mean([r["success"] for r in results])),
            "grasp_rate": float(np.mean([r["tool_grasped"] for r in results])),
            "mean_distance_cm": float(np.mean([r["mean_distance_cm"] for r in results])), **sweep_summary(results)}


def descent_summary(results: list[dict]) -> dict:
    """Medians of the descent errors over the samples that descended, and how many did."""
    ds = [r["descent"] for r in results if r["descent"] is not None]
    out = {"descended": round(len(ds) / max(1, len(results)), 3)}
    for key in ("step", "across_cm", "past_end_cm", "yaw_off_deg"):
        out[key] = round(float(np.median([d[key] for d in ds])), 2) if ds else None
    return out


def demo_reference(task, env: TabletopEnv, demos: int, seed: int, config=None) -> dict:
    """The scripted demonstrator on the task: its grasps and descent errors (the tolerance that worked)."""
    from gvf.pipelines.demonstrator import ScriptedDemonstrator

    results = []
    for j in range(demos):  # the demonstrator reads the env only when it acts: play's reset comes first
        demo = ScriptedDemonstrator(task, env, np.random.default_rng(seed * 1000 + j), config)
        results.append(play(env, task, lambda obs, t: demo.act(obs)))
    return {"grasp_rate": float(np.mean([r["tool_grasped"] for r in results])), **descent_summary(results)}


def first_frame_samples(policy, task, samples: int, seed: int, env: TabletopEnv, temperature: float,
                        mode_temperature: float | None, near_grasp: int) -> np.ndarray:
    """(M, T, A) sequences of the task's budget drawn from the first frame (with `near_grasp` K > 1, the M of K * M whose
    descent lies nearest the model's own grasp head, `sample_near_grasp`)."""
    obs = env.reset(task.layout, task.allowed_region)
    batch = observation_batch(obs.image, obs.state, pixels=pixels_now(policy, task, env))
    kwargs = dict(horizon=task.steps, temperature=temperature, mode_temperature=mode_temperature,
                  generator=torch.Generator().manual_seed(seed))
    if near_grasp > 1:
        return policy.sample_near_grasp(batch, samples, near_grasp, env.config.reflex_close_height,
                                        env.config.max_delta, **kwargs)[0].numpy()
    return policy.sample(batch, samples, **kwargs)[0].numpy()


def pooled_samples(models: list, task, samples: int, seed: int, env: TabletopEnv, temperature: float,
                   mode_temperature: float | None, near_grasp: int) -> np.ndarray:
    """(M, T, A): the M split as evenly as they go between `models` (the first ones one more), model i drawing from
    stream seed + 7919 i; one model alone draws from the seed itself, as the script did before pools."""
    counts = [len(c) for c in np.array_split(np.arange(samples), len(models))]
    return np.concatenate([first_frame_samples(p, task, n, seed + 7919 * i, env, temperature, mode_temperature, near_grasp)
                           for i, (p, n) in enumerate(zip(models, counts))])


def oracle_best_of_m(policy, task, samples: int, seed: int, env: TabletopEnv, temperature: float = 1.0,
                     mode_temperature: float | None = None, replan_every: int | None = None, near_grasp: int = 1,
                     pool: tuple = ()) -> dict:
    """M samples played in the simulator, the best by privileged cost. Open loop: M sequences from the first frame
    (`first_frame_samples`); with `pool` (more proposals, e.g. other training seeds of the same recipe) the M are split
    between `policy` and those (`pooled_samples`). With `replan_every` K: M closed-loop rollouts, each drawing its next K actions from the
    frame it has reached every K steps (as the planner's replans and on-policy collection do), each with its own stream."""
    if replan_every:
        results = [play(env, task, closed_loop(policy, replan_every, temperature, mode_temperature, seed * 1000 + m, task, env))
                   for m in range(samples)]
    else:
        seqs = pooled_samples([policy, *pool], task, samples, seed, env, temperature, mode_temperature, near_grasp)
        results = [play(env, task, lambda obs, t: seq[t]) for seq in seqs]  # (T, A) each, played open loop
    return {**best_of_m(results), "descent": descent_summary(results),
            "descent_grasped": descent_summary([r for r in results if r["tool_grasped"]])}


def demo_prefix_continuations(policy, task, samples: int, seed: int, env: TabletopEnv, after: int, prefixes: int = 2,
                              temperature: float = 1.0, mode_temperature: float | None = None, config=None) -> dict:
    """How the model goes on from a demo's start: `prefixes` goal-blind demos of the task's scene (goal_blind), each cut
    `after` steps after its first close (0: the step the reflex closed on included), and M samples that continue each
    cut (the prefix fed to the model as in training: `sample(prefix=)`), played in the simulator from the same start.
    Beside it, what the demos themselves did: the demonstrator's own continuation of the same prefixes (a demo that
    never closed its hand is left out of both)."""
    from gvf.pipelines.demonstrator import ScriptedDemonstrator

    rng = np.random.default_rng(seed)
    results, demos = [], []
    for j in range(prefixes):
        demo, taken = ScriptedDemonstrator(goal_blind(task, rng), env, rng, config), []

        def act(obs, t):
            taken.append(demo.act(obs))
            return taken[-1]

        played = play(env, task, act)
        if played["descent"] is None:  # a demo that never closed has no grasp to continue from: left out of both
            continue
        demos.append(played)
        cut = min(task.steps - 1, played["descent"]["step"] + 1 + after)
        obs = env.reset(task.layout, task.allowed_region)
        prefix = np.array(taken[:cut])  # (P, A)
        seqs = policy.sample(observation_batch(obs.image, obs.state, pixels=pixels_now(policy, task, env)), samples,
                             horizon=task.steps - cut, temperature=temperature,
                             mode_temperature=mode_temperature, prefix=torch.as_tensor(prefix)[None],
                             generator=torch.Generator().manual_seed(seed * 100 + j))[0].numpy()
        for seq in seqs:
            actions = np.concatenate([prefix, seq])  # (T, A)
            results.append(play(env, task, lambda obs, t: actions[t]))
    if not results:
        raise RuntimeError(f"no demo of {task.family} task's scene closed its hand: nothing to continue")
    return {**best_of_m(results), "demo": sweep_summary(demos), "demo_sample_success": float(np.mean([d["success"] for d in demos])),
            "prefixes_continued": len(demos)}


def closed_loop(policy, every: int, temperature: float, mode_temperature: float | None, seed: int, task, env):
    """`act(obs, t)` of one closed-loop rollout of `task` in `env`: every `every` steps, one sequence of `every` actions
    from the frame reached."""
    generator, chunk = torch.Generator().manual_seed(seed), []

    def act(obs, t):
        if t % every == 0:
            chunk[:] = policy.sample(observation_batch(obs.image, obs.state, pixels=pixels_now(policy, task, env)), 1,
                                     horizon=every, temperature=temperature,
                                     mode_temperature=mode_temperature, generator=generator)[0, 0].numpy()
        return chunk[t % every]
    return act


def goal_blind(task, rng: np.random.Generator, tries: int = 500):
    """The task's scene with goals drawn as the demonstrations draw them (tasks._draw_pile / _draw_pull): what a demo of
    this very scene could have been asked to do. Pile: a direction all round and 8-14 cm (7-12 by hand), the pile moved
    as it is, kept on the table with room behind it for the tool and the swept corridor free of the tool; hook: the
    piece pulled to 3-7 cm inside the hand's region, within 2 cm across."""
    pos = np.array([task.layout.objects[i].xy for i in task.designated])  # (n, 2)
    if get_family(task.family).pulls:
        y_max = task.allowed_region[3]
        goal = np.array([pos[0, 0] + rng.uniform(-0.02, 0.02), y_max - rng.uniform(0.03, 0.07)])
        return replace(task, goals=(tuple(goal.round(4)),))
    tool = next((o for o in task.layout.objects if o.spec.kind == "tool"), None)
    centre = pos.mean(axis=0)
    for _ in range(tries):
        angle = rng.uniform(-np.pi, np.pi)
        d = np.array([np.cos(angle), np.sin(angle)])
        distance = rng.uniform(0.07, 0.12) if not task.use_tool else rng.uniform(0.08, 0.14)
        goals = pos + d * distance
        if not (inside(goals, 0.02) and inside(centre - d * 0.06, 0.0, ((-0.26, 0.26), (-0.2, 0.2)))):
            continue
        half_spread = float(np.abs((pos - centre) @ np.array([-d[1], d[0]])).max())
        corridor = strip(centre - d * 0.05, centre + d * (distance + 0.02), half_spread + 0.03)
        if tool is not None and rects_overlap(footprint(tool.spec, tool.xy, tool.yaw, margin=0.01), corridor):
            continue
        return replace(task, goals=tuple(map(tuple, goals.round(4))), direction=tuple(d.round(6)))
    raise RuntimeError(f"no goal of the demos' kind fits {task.family} task's scene")


def imitator_best_of_m(task, samples: int, seed: int, env: TabletopEnv, config=None) -> dict:
    """M demonstrations of the task's scene, each aimed at goals drawn as the demos draw them (goal_blind), scored
    against the task's own goals: the best of M by privileged cost, and how often one sample alone solves the task."""
    from gvf.pipelines.demonstrator import ScriptedDemonstrator

    rng = np.random.default_rng(seed)
    results = []
    for _ in range(samples):  # the demonstrator reads the env only when it acts: play's reset comes first
        demo = ScriptedDemonstrator(goal_blind(task, rng), env, rng, config)
        results.append(play(env, task, lambda obs, t: demo.act(obs)))  # scored against the task's own goals
    return best_of_m(results)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default=None, help="the proposal (or give --imitator)")
    parser.add_argument("--imitator", action="store_true", help="the goal-blind demonstrator instead of a proposal")
    parser.add_argument("--compare", default=None)
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--suite", default="seen")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--temperature", type=float, default=1.0, help="the proposal's sampling temperature")
    parser.add_argument("--mode-temperature", type=float, default=None,
                        help="the temperature of the mixture's weights alone (default: --temperature's)")
    parser.add_argument("--out", default=None, help="also write the report here")
    parser.add_argument("--demos", type=int, default=4, help="scripted demos per task for the descent reference (0: none)")
    parser.add_argument("--demo-source", default="demo",
                        help="the registered demo source whose demonstrator --imitator and the descent reference play")
    parser.add_argument("--after-grasp", type=int, default=None,
                        help="continue goal-blind demos cut this many steps after their first close, instead of sampling "
                             "from the first frame (demo_prefix_continuations)")
    parser.add_argument("--prefixes", type=int, default=2, help="demos per task to continue, with --after-grasp")
    parser.add_argument("--replan-every", type=int, default=None,
                        help="closed loop: each sample draws its next K actions from the frame it reached every K steps")
    parser.add_argument("--pool", action="append", default=[],
                        help="open loop: another proposal (repeatable) whose samples join --policy's, the M split evenly "
                             "between the models (an ensemble of training seeds)")
    parser.add_argument("--near-grasp", type=int, default=1,
                        help="open loop: keep the M of K * M samples whose descent lies nearest the model's grasp head "
                             "(ProposalPolicy.sample_near_grasp; 1 = plain sampling)")
    args = parser.parse_args()
    t0 = time.time()
    if (args.policy is None) == (not args.imitator):
        parser.error("give --policy PATH (a proposal) or --imitator (the goal-blind demonstrator), not both")
    if args.replan_every is not None and (args.imitator or args.after_grasp is not None or args.replan_every < 1):
        parser.error(f"--replan-every K plays a --policy's samples in closed loop from the first frame: it needs --policy, "
                     f"K >= 1 and no --after-grasp, got {args.replan_every}")
    if args.near_grasp != 1 and (args.imitator or args.after_grasp is not None or args.replan_every is not None
                                 or args.near_grasp < 1):
        parser.error(f"--near-grasp K filters a --policy's open-loop samples from the first frame: it needs --policy, K >= 1, "
                     f"and neither --after-grasp nor --replan-every, got {args.near_grasp}")
    if args.pool and (args.imitator or args.after_grasp is not None or args.replan_every is not None
                      or args.samples < len(args.pool) + 1):
        parser.error(f"--pool adds proposals to a --policy's open-loop samples from the first frame: it needs --policy, "
                     f"--samples of at least one per model ({len(args.pool) + 1}) and neither --after-grasp nor "
                     f"--replan-every, got --samples {args.samples}"
                     + "".join(f", {flag} {value}" for flag, value in (("--replan-every", args.replan_every),
                                                                     ("--after-grasp", args.after_grasp)) if value is not None)
                     + (", --imitator" if args.imitator else ""))
    if args.after_grasp is not None and (args.imitator or args.after_grasp < 0 or args.prefixes < 1):
        parser.error(f"--after-grasp continues a --policy's samples from demo prefixes: it needs --policy, --after-grasp >= 0 "
                     f"and --prefixes >= 1, got --after-grasp {args.after_grasp}, --prefixes {args.prefixes}")
    for name, value in (("--temperature", args.temperature), ("--mode-temperature", args.mode_temperature)):
        if value is not None and not value > 0:
            parser.error(f"{name} must be positive (1 = the model itself), got {value}")
    try:
        demo_config = get_source(args.demo_source).demo
    except KeyError as e:
        parser.error(str(e.args[0]))
    if demo_config is None:
        parser.error(f"--demo-source {args.demo_source} is not a scripted demonstrator; give one of: "
                     f"{', '.join(name for name, source in SOURCES.items() if source.demo is not None)}")
    report = {"command": " ".join(["experiments/proposal_quality.py", *sys.argv[1:]]),
              "policy": args.policy or "goal-blind demonstrator", "samples": args.samples, "suite": args.suite}
    if args.demo_source != "demo":
        report["demo_source"] = args.demo_source
    if args.after_grasp is not None:
        report.update(after_grasp=args.after_grasp, prefixes=args.prefixes)
    if args.replan_every is not None:
        report["replan_every"] = args.replan_every
    if args.near_grasp != 1:
        report["near_grasp"] = args.near_grasp
    if args.pool:
        report["pool"] = args.pool
    if args.policy:
        report["temperature"] = args.temperature
        if args.mode_temperature is not None:
            report["mode_temperature"] = args.mode_temperature
    for key, path in (("policy", args.policy), ("compare", args.compare)):
        info_path = os.path.join(path, "train_info.json") if path else None
        if info_path and os.path.exists(info_path):  # a checkpoint's pretrained_model/ has none: no held-out NLL yet
            info = json.loads(open(info_path).read())
            report[f"{key}_val_nll"] = info.get("val_nll")  # none in a record written before the run ended
            report[f"{key}_components"] = info.get("components", info.get("num_components"))  # the name before the CLI was derived
    policy = load_model(args.policy, PROPOSERS) if args.policy else None
    pool = tuple(load_model(path, PROPOSERS) for path in args.pool)
    env = TabletopEnv()
    rows = []
    for k, spec in enumerate(suite(args.suite)):
        task = spec.instance()
        if not task.use_tool:
            continue
        if policy is None:
            rows.append({"task": spec.name, **imitator_best_of_m(task, args.samples, args.seed + k, env, demo_config)})
            continue
        if args.after_grasp is not None:
            rows.append({"task": spec.name, **demo_prefix_continuations(
                policy, task, args.samples, args.seed + k, env, args.after_grasp, args.prefixes, args.temperature,
                args.mode_temperature, demo_config)})
            continue
        row = {"task": spec.name, **oracle_best_of_m(policy, task, args.samples, args.seed + k, env, args.temperature,
                                                           args.mode_temperature, args.replan_every, args.near_grasp, pool)}
        if args.demos:
            row["demo"] = demo_reference(task, env, args.demos, args.seed + k, demo_config)
        rows.append(row)
    env.close()
    report["tasks"] = rows
    report["grasp_rate"] = round(float(np.mean([r["grasp_rate"] for r in rows])), 3)
    report["oracle_best_of_m_distance_cm"] = round(float(np.mean([r["best_distance_cm"] for r in rows])), 2)
    report["oracle_best_of_m_success"] = round(float(np.mean([r["best_success"] for r in rows])), 3)
    report["mean_sample_distance_cm"] = round(float(np.mean([r["mean_distance_cm"] for r in rows])), 2)
    report["sample_success"] = round(float(np.mean([r["sample_success"] for r in rows])), 3)
    for key in ("moved_cm_grasped", "moved_3cm_grasped", "moved_3cm", "aimed_moved", "heading_alike"):  # where defined
        values = [r[key] for r in rows if r[key] is not None]
        report[key] = round(float(np.median(values)), 3) if values else None
    if args.after_grasp is not None:  # the demos' own continuations of the same prefixes
        for key in ("moved_3cm", "aimed_moved"):
            report[f"demo_{key}"] = round(float(np.median([r["demo"][key] for r in rows])), 3)
        report["demo_sample_success"] = round(float(np.mean([r["demo_sample_success"] for r in rows])), 3)
    for key in ("across_cm", "past_end_cm", "yaw_off_deg", "descended") if policy is not None and args.after_grasp is None else ():
        report[f"descent_{key}"] = round(float(np.median([r["descent"][key] for r in rows if r["descent"][key] is not None])), 2)
        if args.demos:
            report[f"demo_descent_{key}"] = round(float(np.median([r["demo"][key] for r in rows if r["demo"][key] is not None])), 2)
    report["seconds"] = round(time.time() - t0, 1)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)
    print(json.dumps(report))


if __name__ == "__main__":
    main()

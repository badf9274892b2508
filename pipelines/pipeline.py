"""`gvf pipeline run --preset small|paper`: everything from data collection to the results table.

Stages run in order, each as the real `gvf` command in a subprocess (so each dataset and checkpoint
records the command that made it, exactly as a user would type it):

    random, random_household, demo   gvf collect (random interaction with tools / household items; demos)
    proposal, imitation              gvf train proposal | imitation on the demos
    onpolicy                         gvf collect --source proposal (rollouts of the proposal model)
    predictor                        gvf train predictor --kind points on random + demo + on-policy data
    predictor_nodemo                 the same on random data only (the gvf-nodemo baseline)
    predictor_video                  gvf train predictor (the paper's video model) on the data of `predictor` (gvf-video)
    quality_<predictor>_<data>       gvf eval predictor: PSNR/SSIM/tracking on held-out random and demo episodes
                                     (the preset's pairs; the tiny one measures one)
    eval                             gvf eval over every method (per method and task results cached, so it resumes):
                                     the report, the Markdown table and the bar chart

Stages run inside RUN with paths relative to it, so everything the run records names its files relative to
the run rather than by this machine's absolute paths (the run can be moved, and its records committed).

Each stage records its command in RUN/stages/<name>.json when it finishes and is skipped when that
record exists with the same command and its output is complete; an interrupted stage is rerun, and the
commands themselves resume (collection continues its journal, training continues from its last
checkpoint, evaluation from its cached tasks). A changed preset over a finished stage is refused with
the stage named, rather than silently mixing runs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from gvf_data.dataset import write_atomic
from gvf.pipelines.evaluate import complete_marker


@dataclass(frozen=True)
class PipelinePreset:
    """Sizes of one pipeline run."""

    name: str
    """Registry name (the value of --preset)."""
    random_episodes: int
    """Random-interaction episodes with tools."""
    household_episodes: int
    """Random-interaction episodes with household items (and tools)."""
    demo_episodes: int
    """Scripted demonstrations."""
    onpolicy_episodes: int
    """Rollouts of the proposal model."""
    proposal_steps: int
    """Training steps of the proposal and imitation models."""
    predictor_preset: str
    """The video predictor's size preset (paper, lean, tiny), for the gvf-video row."""
    predictor_steps: int
    """Training steps of the video predictor."""
    points_steps: int
    """Training steps of each points predictor (the gvf, vmpc and gvf-nodemo rows')."""
    eval_seeds: int
    """Runs per task and method."""
    suite: str
    """Task suite evaluated."""
    methods: tuple[str, ...]
    """Methods evaluated (pipelines/evaluate.METHODS)."""
    planner: tuple[str, ...] = ()
    """Extra planner options passed to gvf eval (e.g. the oracle's smaller sample count, the paper's planner)."""
    steps_per_episode: int = 30
    """Frames per collected episode."""
    predictor_args: tuple[str, ...] = ()
    """Extra gvf train predictor options (the small preset's optional tracked-point supervision)."""
    proposal_args: tuple[str, ...] = ()
    """Extra gvf train proposal / imitation options (the paper preset's `--preset paper`)."""
    quality: tuple[tuple[str, str], ...] = (("predictor", "random"), ("predictor", "demo"), ("predictor_nodemo", "random"),
                                            ("predictor_nodemo", "demo"), ("predictor_video", "demo"))
    """(predictor, dataset) pairs measured by a quality_<predictor>_<dataset> stage (gvf eval predictor)."""

    def __post_init__(self):
        if min(self.random_episodes, self.household_episodes, self.demo_episodes, self.onpolicy_episodes) < 1:
            raise ValueError("every collection stage needs at least one episode")
        if min(self.proposal_steps, self.predictor_steps, self.points_steps, self.eval_seeds) < 1:
            raise ValueError("training steps and evaluation seeds must be positive")
        models, data = ("predictor", "predictor_nodemo", "predictor_video"), ("random", "random_household", "demo", "onpolicy")
        pairs_ok = all(isinstance(q, tuple) and len(q) == 2 and q[0] in models and q[1] in data for q in self.quality)
        if not self.quality or not pairs_ok or len(set(self.quality)) < len(self.quality):
            raise ValueError(f"quality must name at least one (predictor, dataset) pair, each once, out of {models} x {data}, "
                             f"got {self.quality}")


ALL_METHODS = ("gvf", "vmpc", "imitation", "gvf-nodemo", "gvf-video", "scripted", "oracle")  # the slow oracle last

PRESETS: dict[str, PipelinePreset] = {
    # about 2 hours on 2 CPU cores (measured: docs/experiments/small_preset_results.md)
    "small": PipelinePreset("small", random_episodes=300, household_episodes=100, demo_episodes=300, onpolicy_episodes=100,
                            proposal_steps=1500, predictor_preset="lean", predictor_steps=1500, points_steps=3000, eval_seeds=1, suite="all",
                            methods=ALL_METHODS, planner=("--replan-every", "6", "--oracle-samples", "20", "--oracle-iterations", "2"),
                            # pixels alone stayed in the copy trap at this budget
                            # (docs/experiments/predictions_that_move.md)
                            predictor_args=("--track-weight", "1.0")),
    # the paper's scale (days on a CPU; a GPU is detected and used)
    "paper": PipelinePreset("paper", random_episodes=5000, household_episodes=2000, demo_episodes=1000, onpolicy_episodes=1000,
                            proposal_steps=20000, predictor_preset="paper", predictor_steps=100000, points_steps=20000, eval_seeds=3, suite="all",
                            methods=ALL_METHODS, planner=("--preset", "paper"), proposal_args=("--preset", "paper")),
    # tests: the whole chain in a few minutes
    "tiny": PipelinePreset("tiny", random_episodes=6, household_episodes=2, demo_episodes=4, onpolicy_episodes=2,
                           proposal_steps=30, predictor_preset="tiny", predictor_steps=20, points_steps=20, eval_seeds=1, suite="choice",
                           methods=("gvf", "vmpc", "imitation", "gvf-nodemo", "gvf-video"),
                           planner=("--samples", "8", "--iterations", "2", "--replan-every", "15"), steps_per_episode=15,
                           quality=(("predictor", "demo"),)),  # one quality stage shows the stage works (~10 s each)
}


def get_preset(name: str) -> PipelinePreset:
    if name not in PRESETS:
        raise KeyError(f"unknown pipeline preset {name!r}; valid presets: {', '.join(PRESETS)}")
    return PRESETS[name]


@dataclass(frozen=True)
class Stage:
    """One step of the pipeline: a gvf command and how to tell that its output is complete."""

    name: str
    args: tuple[str, ...]
    done: Callable[[], bool]
    resume_args: tuple[str, ...] = ()
    """Extra arguments when a previous attempt left partial output (training: --resume)."""
    partial: Callable[[], bool] = lambda: False


def stages(preset: PipelinePreset, run: Path) -> list[Stage]:
    """The stages of `preset` writing under `run`.

    Their arguments are paths relative to `run` (the stages run in it), so what they record (stage commands,
    dataset and checkpoint commands, train_info roots, reports) is relative to the run, not this machine's paths;
    the `done` checks look under `run` itself."""
    p, d = preset, Path("data")
    m = Path("models")
    ev = Path("eval")

    def dataset_done(root: Path) -> Callable[[], bool]:
        return lambda: (run / root / ".gvf" / "complete.json").exists()

    def trained(out: Path) -> Callable[[], bool]:
        return lambda: (run / out / "train_info.json").exists() and (run / out / "pretrained_model" / "config.json").exists()

    def has_ckpt(out: Path) -> Callable[[], bool]:
        from gvf.pipelines.training import last_checkpoint

        return lambda: last_checkpoint(run / out) is not None

    def collect(name, source, episodes, seed, *extra):
        root = d / name
        steps = () if source == "demo" else ("--steps", str(p.steps_per_episode))  # demos keep their 24-30 frames
        return Stage(name, ("collect", "--source", source, "--episodes", str(episodes), "--root", str(root), "--seed", str(seed),
                            *steps, *extra), dataset_done(root))

    def train(name, model, datasets, steps, *extra):
        out = m / name
        args = ("train", model, *[a for ds in datasets for a in ("--dataset", ds)], "--out", str(out), "--steps", str(steps), *extra)
        return Stage(name, args, trained(out), ("--resume",), has_ckpt(out))

    models = ("--proposal", str(m / "proposal"), "--imitation", str(m / "imitation"), "--predictor", str(m / "predictor"),
              "--predictor-nodemo", str(m / "predictor_nodemo"), "--predictor-video", str(m / "predictor_video"))
    quality = [Stage(f"quality_{model}_{data}", ("eval", "predictor", "--checkpoint", str(m / model), "--dataset", str(d / data),
                                                   "--out", str(ev / f"predictor_quality_{model}_{data}.json")),
                     lambda model=model, data=data: (run / ev / f"predictor_quality_{model}_{data}.json").exists())
               for model, data in p.quality]
    # One command for every method (not one stage each, then the table): its cache resumes per method and task, and
    # each stage is a fresh interpreter that imports torch, datasets and LeRobot and loads every model again.
    evaluate = Stage("eval", ("eval", *[a for meth in p.methods for a in ("--method", meth)], "--suite", p.suite, "--seeds",
                              str(p.eval_seeds), *models, *p.planner, "--out", str(ev)),
                     lambda: (run / ev / "table.md").exists() and all(complete_marker(run / ev, meth).exists() for meth in p.methods))
    return [
        collect("random", "random", p.random_episodes, 0, "--objects", "tools"),
        collect("random_household", "random", p.household_episodes, 1, "--objects", "mixed"),
        collect("demo", "demo", p.demo_episodes, 2),
        train("proposal", "proposal", [str(d / "demo")], p.proposal_steps, *p.proposal_args),
        train("imitation", "imitation", [str(d / "demo")], p.proposal_steps, *p.proposal_args),
        collect("onpolicy", "proposal", p.onpolicy_episodes, 3, "--policy", str(m / "proposal")),
        train("predictor", "predictor", [f"{d / 'random'}:1", f"{d / 'random_household'}:0.5", f"{d / 'demo'}:1", f"{d / 'onpolicy'}:0.5"],
              p.points_steps, "--kind", "points"),
        train("predictor_nodemo", "predictor", [f"{d / 'random'}:1", f"{d / 'random_household'}:0.5"], p.points_steps,
              "--kind", "points"),
        train("predictor_video", "predictor", [f"{d / 'random'}:1", f"{d / 'random_household'}:0.5", f"{d / 'demo'}:1",
                                               f"{d / 'onpolicy'}:0.5"], p.predictor_steps, "--kind", "video", "--preset",
              p.predictor_preset, *p.predictor_args),
        *quality,
        evaluate,
    ]


def run_pipeline(preset: PipelinePreset, run: Path, gvf: str, log: Callable[[str], None], until: str | None = None) -> dict:
    """Run (or resume) every stage; returns {stage: "done" | "skipped"}."""
    run = Path(run)
    all_stages = stages(preset, run)
    names = [s.name for s in all_stages]
    if until is not None and until not in names:
        raise KeyError(f"unknown stage {until!r}; valid stages: {', '.join(names)}")
    (run / "stages").mkdir(parents=True, exist_ok=True)
    manifest = run / "pipeline.json"
    if manifest.exists() and json.loads(manifest.read_text())["preset"] != preset.name:
        raise ValueError(f"{run} holds a '{json.loads(manifest.read_text())['preset']}' pipeline run; "
                         f"use another directory for --preset {preset.name}")
    write_atomic(manifest, json.dumps({"preset": preset.name, "stages": names}, indent=2).encode())
    status = {}
    gvf = os.path.abspath(gvf) if os.sep in gvf else gvf  # the stages run in `run`: a relative path would break
    for stage in all_stages:
        record = run / "stages" / f"{stage.name}.json"
        command = ["gvf", *stage.args]
        if record.exists():
            recorded = [relative_to_run(a, run) for a in json.loads(record.read_text())["command"]]
            if recorded != command:
                raise ValueError(f"stage {stage.name} finished with another command ({' '.join(recorded)}); "
                                 f"remove {record} to redo it")
            if stage.done():
                status[stage.name] = "skipped"
                log(f"[{stage.name}] complete, skipped")
                if stage.name == until:
                    break
                continue
        # Partial output (or complete output whose record was never written: killed in between) resumes;
        # a finished training run resumed at its last step only writes its final model again.
        args = list(stage.args) + (list(stage.resume_args) if stage.partial() else [])
        log(f"[{stage.name}] gvf {' '.join(args)}")
        t0 = time.time()
        proc = subprocess.run([gvf, *args], cwd=run)
        if proc.returncode != 0 or not stage.done():
            raise RuntimeError(f"stage {stage.name} failed (exit {proc.returncode}); rerun the pipeline to resume it")
        write_atomic(record, json.dumps({"command": command, "seconds": round(time.time() - t0, 1),
                                         "finished": time.strftime("%Y-%m-%d %H:%M:%S")}, indent=2).encode())
        status[stage.name] = "done"
        if stage.name == until:
            break
    return status


def relative_to_run(arg: str, run: Path) -> str:
    """A recorded argument with the run's own path prefix removed: records written before the stages ran in the run
    named its paths through it (absolute, or as --run was given), and still match the run-relative commands."""
    for prefix in (f"{run.resolve()}{os.sep}", f"{run}{os.sep}"):
        if arg.startswith(prefix):
            return arg[len(prefix):]
    return arg


def gvf_executable() -> str:
    """The gvf console script next to this Python (the venv's)."""
    return str(Path(sys.executable).parent / "gvf")

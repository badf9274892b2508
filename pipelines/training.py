"""What the trainers share: the device, datasets decoded into memory, atomic checkpoints, resume, the loop.

Each trainer (`train_proposal.py`, `train_predictor.py`) builds its model and says how to draw a batch;
`fit` runs Adam with gradient clipping, checkpoints every `save_every` steps and at the end, resumes
from the last checkpoint, and writes the final model and train_info.json.

Several processes (`accelerate launch --num_processes N gvf train ...`, CPUs or GPUs): each draws its own batches,
the gradients are averaged over the processes every step (what DDP does, the model left unwrapped so the
trainers' loss functions stay as they are), every process starts from and keeps the same weights, and only the
first writes checkpoints and the final model, in the same format a single process writes.

Output directory of a run:
    checkpoints/NNNNNN/{pretrained_model/, training_state.pt}   every save_every steps (temp dir + rename)
    pretrained_model/                                          the final model (config.json, model.safetensors)
    train_info.json                                            command, seed, versions, CPU threads, dataset fingerprints, results
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from gvf_data.card import package_versions
from gvf_data.constants import ACTION_KEY, ENV_KEY, IMAGE_KEY, INTENDED_KEY, STATE_KEY
from gvf_data.dataset import DatasetError, dataset_world, open_dataset, write_atomic
from gvf_data.env import world_differences
from gvf_data.seeds import stream


def resolve_device(name: str) -> str:
    """The one place the device is decided: cuda if asked for or available (auto), else cpu. Under `accelerate
    launch` on GPUs, "cuda" is this process's own GPU (LOCAL_RANK)."""
    if name not in ("auto", "cpu", "cuda"):
        raise ValueError(f"--device must be auto, cpu or cuda, got {name!r}")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda asked for, but no CUDA device is available")
    device = "cuda" if name == "cuda" or (name == "auto" and torch.cuda.is_available()) else "cpu"
    if device == "cuda" and "LOCAL_RANK" in os.environ:
        torch.cuda.set_device(int(os.environ["LOCAL_RANK"]))
    return device


def processes(device: str):
    """accelerate's view of the training processes (one unless `accelerate launch` started several); the first
    call joins the process group."""
    from accelerate import PartialState

    return PartialState(cpu=str(device) == "cpu")


def is_main_process(device: str) -> bool:
    """Whether this process writes (the first of several, or the only one)."""
    return processes(device).is_main_process


def parse_dataset_arg(text: str) -> tuple[Path, float]:
    """DIR or DIR:WEIGHT (a positive number) -> (path, weight)."""
    path, sep, weight = str(text).rpartition(":")
    try:
        value = float(weight) if sep else None
    except ValueError:
        value = None
    if value is None:
        return Path(text), 1.0
    if not value > 0:
        raise ValueError(f"dataset weight must be a positive number in {text!r} (DIR[:WEIGHT])")
    return Path(path), value


# ---- data ------------------------------------------------------------------------------------------

@dataclass
class Episodes:
    """Episodes in memory: frames (N, H, W, 3) uint8, state (N, S), action (N, A), per-episode bounds."""

    images: np.ndarray
    state: np.ndarray
    action: np.ndarray
    env_state: np.ndarray
    """(N, E) privileged object poses (observation.environment_state): for evaluation only, never a model input."""
    starts: np.ndarray
    """(E,) first frame index of each episode."""
    ends: np.ndarray
    """(E,) one past its last frame."""
    source: np.ndarray
    """(E,) which dataset (index into the roots) each episode came from."""
    index: np.ndarray
    """(E,) the episode's index in that dataset."""
    stats: dict
    fingerprints: list[dict]
    world: dict | None = None
    """The world (EnvConfig record) the datasets were simulated in; None where none of them recorded it."""
    intended: np.ndarray | None = None
    """(N, A) the demonstrator's intended actions (INTENDED_KEY) where noise was injected into the executed `action`
    (DART demos), `action` itself elsewhere; None where no dataset has them."""

    def held_out(self) -> list[list]:
        """[[dataset root, episode index], ...]: recorded so evaluation can find the held-out episodes again."""
        return [[self.fingerprints[s]["root"], int(i)] for s, i in zip(self.source, self.index)]

    def subset(self, episodes: np.ndarray) -> "Episodes":
        return replace(self, starts=self.starts[episodes], ends=self.ends[episodes], source=self.source[episodes],
                       index=self.index[episodes])

    def draw(self, rng: np.random.Generator, n: int, weights: tuple[float, ...] | None = None) -> np.ndarray:
        """n episode indices: a dataset by `weights` (per root; None = by episode count), then an episode in it."""
        if weights is None:
            return rng.integers(len(self.starts), size=n)
        counts = np.bincount(self.source, minlength=len(weights))
        p = np.array([weights[s] / counts[s] for s in self.source], dtype=float)  # dataset share = its weight
        return rng.choice(len(self.starts), size=n, p=p / p.sum())


def fingerprint(root: Path) -> dict:
    """What identifies a dataset: its path, counts and a hash of its metadata and episode facts.

    The path is recorded as given (not resolved), so a record made inside a run names its datasets relative to
    it rather than by this machine's absolute paths; compare roots with `same_datasets` (resolved when read)."""
    h = hashlib.sha256()
    for name in ("meta/info.json", "meta/gvf_episodes.jsonl"):
        path = Path(root) / name
        if path.exists():
            h.update(path.read_bytes())
    info = json.loads((Path(root) / "meta/info.json").read_text())
    return {"root": str(root), "episodes": info["total_episodes"], "frames": info["total_frames"],
            "sha256": h.hexdigest()[:16]}


def same_datasets(a: list[dict], b: list[dict]) -> bool:
    """Whether two lists of fingerprints name the same datasets: roots compared resolved (here, at read time), so
    "data/demo" and /abs/run/data/demo (a record written before roots were kept as given) agree."""
    resolved = lambda fps: [{**f, "root": Path(f["root"]).resolve()} for f in fps]
    return resolved(a) == resolved(b)


def run_record(device: str) -> dict:
    """Where a run ran, for its train_info: package versions, device and torch's CPU threads. The threads matter:
    a CPU run's sums are split by thread count, so its weights differ after a few steps (measured: 30 proposal
    steps on 1 and on 2 threads left 30 of 37 tensors apart, up to 0.026); the same seed repeats a run only on
    as many threads."""
    return {"versions": package_versions(), "device": device, "threads": torch.get_num_threads()}


# What a resumed run may change: the record of how and where it runs (and what it measured there), what follows
# from its length (the predictor's sampling schedule and warm-up), and how its checkpoints make the final model
# (average_from), not what it trains.
RESUMABLE = ("command", "versions", "device", "threads", "steps", "saves", "resumed_from", "processes", "speed", "datasets",
             "schedule_k", "warmup_steps", "average_from")


def changed_settings(saved: dict, now: dict) -> list[str]:
    """'name: was -> now' for each training setting recorded in both `saved` and `now` (two train_info records) that
    differs, beyond RESUMABLE (the datasets are compared apart, by same_datasets)."""
    return [f"{k}: {saved[k]!r} -> {now[k]!r}" for k in now if k in saved and k not in RESUMABLE and saved[k] != now[k]]


def load_episodes(roots: tuple[Path, ...], min_length: int) -> Episodes:
    """Decode every frame of the datasets once; episodes shorter than `min_length` are skipped.

    Measured faster than LeRobot's per-sample delta_timestamps reader for these small images (benchmarks/loader.py:
    ~6 ms per 15-frame sample there, against a numpy slice here).
    """
    world = common_world(roots)  # before decoding: frames of two image sizes would not even stack
    images, state, action, env_state, starts, ends, source, index, offset = [], [], [], [], [], [], [], [], 0
    intended = []  # per dataset: its intended actions, or its executed ones where it has none
    for k, root in enumerate(roots):
        ds = open_dataset(root)
        if ds.meta.video_keys:  # videos decode through LeRobot's reader, frame by frame
            items = [ds[i] for i in range(len(ds))]
            cols = {IMAGE_KEY: np.stack([(it[IMAGE_KEY].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for it in items]),
                    STATE_KEY: np.stack([it[STATE_KEY].numpy() for it in items]),
                    ACTION_KEY: np.stack([it[ACTION_KEY].numpy() for it in items]),
                    ENV_KEY: np.stack([it[ENV_KEY].numpy() for it in items]),
                    **({INTENDED_KEY: np.stack([it[INTENDED_KEY].numpy() for it in items])} if INTENDED_KEY in ds.meta.features else {})}
        else:
            cols = ds.hf_dataset.with_format("numpy")[:]
        images.append(cols[IMAGE_KEY])
        state.append(cols[STATE_KEY])
        action.append(cols[ACTION_KEY])
        intended.append(cols[INTENDED_KEY] if INTENDED_KEY in ds.meta.features else None)
        env_state.append(cols[ENV_KEY])
        for e in range(ds.num_episodes):
            lo, hi = int(ds.meta.episodes["dataset_from_index"][e]), int(ds.meta.episodes["dataset_to_index"][e])
            if hi - lo >= min_length:
                starts.append(offset + lo)
                ends.append(offset + hi)
                source.append(k)
                index.append(e)
        offset += len(cols[ACTION_KEY])
    if not starts:
        raise DatasetError(f"no episode of {[str(r) for r in roots]} has the {min_length} frames a training sample needs")
    state_all, action_all = np.concatenate(state), np.concatenate(action)
    # Normalisation from the data itself (all datasets together), in LeRobot's stats layout.
    stats = {k: {"mean": v.mean(0).tolist(), "std": v.std(0).tolist()} for k, v in
             ((STATE_KEY, state_all), (ACTION_KEY, action_all))}
    labels = None if all(i is None for i in intended) else np.concatenate([a if i is None else i for a, i in zip(action, intended)])
    return Episodes(np.concatenate(images), state_all, action_all, np.concatenate(env_state), np.array(starts), np.array(ends), np.array(source),
                    np.array(index), stats, [fingerprint(r) for r in roots], world, labels)


def common_world(roots: tuple[Path, ...]) -> dict | None:
    """The world the datasets share; refuses datasets from different worlds (a model learns one camera, one action scale)."""
    worlds = {str(r): dataset_world(r) for r in roots}
    known = {r: w for r, w in worlds.items() if w is not None}
    first = next(iter(known.items()), None)
    for root, world in known.items():
        diffs = world_differences(first[1], world)
        if diffs:
            raise DatasetError(f"{first[0]} and {root} were simulated in different worlds ({'; '.join(diffs[:4])}); "
                               "train on datasets of one world")
    return first[1] if first else None


def split_episodes(episodes: Episodes, val_fraction: float, seed: int) -> tuple[Episodes, Episodes]:
    """(train, validation): a seeded share of the episodes is held out (at least one, if there are two)."""
    order = stream(seed, "split").permutation(len(episodes.starts))
    n_val = max(1, int(round(val_fraction * len(order)))) if len(order) > 1 else 0
    if not n_val:  # a single episode: validate on what was trained on, rather than on nothing
        return episodes, episodes
    return episodes.subset(order[n_val:]), episodes.subset(order[:n_val])


def images_tensor(frames: np.ndarray, device: str) -> torch.Tensor:
    """(..., H, W, 3) uint8 -> (..., 3, H, W) float in [0, 1]."""
    t = torch.as_tensor(frames, device=device)
    return t.movedim(-1, -3).float().div(255.0)


# ---- checkpoints -----------------------------------------------------------------------------------

def _replace_dir(tmp: Path, final: Path) -> None:
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)


def save_checkpoint(out: Path, step: int, policy, optimizer, rng: np.random.Generator, info: dict, last: dict,
                    rngs: list[dict] | None = None) -> Path:
    """checkpoints/NNNNNN written in a temp dir, then renamed: a kill never leaves half a checkpoint. `last`: the
    step's loss and its named terms (what `fit` returns); `rngs`: every process's random states (several
    processes), so a resume with as many continues each one's stream."""
    final = out / "checkpoints" / f"{step:06d}"
    tmp = out / "checkpoints" / f".tmp-{step:06d}"
    shutil.rmtree(tmp, ignore_errors=True)
    policy.save_pretrained(tmp / "pretrained_model")
    torch.save({"step": step, "optimizer": optimizer.state_dict(), "numpy_rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(), "info": info, "loss": last["loss"], "last": last, "process_rngs": rngs}, tmp / "training_state.pt")
    _replace_dir(tmp, final)
    return final


def checkpoints(out: Path) -> list[Path]:
    """The complete checkpoints of a run (each renamed into place whole), in step order."""
    return sorted(p for p in (Path(out) / "checkpoints").glob("[0-9]*") if (p / "training_state.pt").exists())


def last_checkpoint(out: Path) -> Path | None:
    ckpts = checkpoints(out)
    return ckpts[-1] if ckpts else None


def average_checkpoints(policy, out: Path, first: int) -> list[int]:
    """Load into `policy` the mean of the weights checkpointed in `out` at steps >= `first`, and return those steps.

    A checkpoint average (stochastic weight averaging, Izmailov et al. 2018, over the saved checkpoints): late
    checkpoints of one run lie in one basin and their mean generalises better than any one of them. Every floating
    tensor is averaged, BatchNorm's running statistics too (as torch.optim.swa_utils.AveragedModel(use_buffers=True)
    does; on a 6000-step proposal as good as recomputing them on training frames); counters come from the last.
    """
    from safetensors.torch import load_model

    ckpts = [p for p in checkpoints(out) if int(p.name) >= first]
    if len(ckpts) < 2:
        raise ValueError(f"--average-from {first}: {out} holds {len(ckpts)} checkpoint(s) from that step on, and an average "
                         "needs two; give an earlier step (checkpoints are saved every --save-every steps)")
    total = None
    for ckpt in ckpts:
        load_model(policy, str(ckpt / "pretrained_model" / "model.safetensors"), device=str(policy.config.device))
        state = policy.state_dict()
        if total is None:
            total = {k: v.double().clone() if v.is_floating_point() else v for k, v in state.items()}
        else:
            for k, v in state.items():
                if v.is_floating_point():
                    total[k] += v.double()
    policy.load_state_dict({k: (v / len(ckpts)).to(state[k].dtype) if v.is_floating_point() else state[k]
                            for k, v in total.items()})
    return [int(p.name) for p in ckpts]


def check_output(out: Path, resume: bool) -> None:
    """Refuse to overwrite a run without --resume, and to resume one that has no checkpoint."""
    if resume and last_checkpoint(out) is None:
        raise DatasetError(f"--resume: {out} has no checkpoint to resume from")
    if not resume and last_checkpoint(out) is not None:
        raise DatasetError(f"{out} already holds a training run; pass --resume to continue it or choose another --out")


def save_final(out: Path, policy, info: dict) -> None:
    """pretrained_model/ (with its train_info.json) and train_info.json, each replaced atomically."""
    final, tmp = Path(out) / "pretrained_model", Path(out) / ".tmp-pretrained_model"
    shutil.rmtree(tmp, ignore_errors=True)
    policy.save_pretrained(tmp)
    (tmp / "train_info.json").write_text(json.dumps(info, indent=2))
    _replace_dir(tmp, final)
    write_atomic(Path(out) / "train_info.json", json.dumps(info, indent=2).encode())


# ---- the loop --------------------------------------------------------------------------------------

def fit(policy, out: Path, steps: int, save_every: int, rng: np.random.Generator, info: dict,
        loss_fn: Callable[[int], tuple[torch.Tensor, dict]], resume: bool = False,
        progress: Callable[[int, int, float], None] | None = None) -> dict:
    """Optimise `loss_fn(step)` with the config's Adam preset; returns the last step's {"loss": the mean over
    processes, **the first process's named scalar terms} (a resume with no step left: the checkpoint's).

    `info` is saved with every checkpoint (its "saves" counts them); on resume the model, optimizer and
    both RNGs come back from the last checkpoint, and its info must name the same datasets and settings.
    """
    from safetensors.torch import load_model

    group = processes(policy.config.device)
    n, rank = group.num_processes, group.process_index
    info["processes"] = n
    preset = policy.config.get_optimizer_preset()
    optimizer = preset.build(policy.parameters())
    start = 0
    info.setdefault("saves", 0)
    info.setdefault("resumed_from", None)
    if resume:
        ckpt = last_checkpoint(out)
        state = torch.load(ckpt / "training_state.pt", map_location=policy.config.device, weights_only=False)
        if not same_datasets(state["info"]["datasets"], info["datasets"]):
            raise DatasetError(f"--resume: {out} was trained on other data ({state['info']['datasets']})")
        changed = changed_settings(state["info"], info)
        if changed:
            raise DatasetError(f"--resume: {out} was trained with other settings ({'; '.join(changed)}): give the options it was "
                               "started with (its train_info.json records them), or choose another --out")
        load_model(policy, str(ckpt / "pretrained_model" / "model.safetensors"), device=str(policy.config.device))
        optimizer.load_state_dict(state["optimizer"])
        rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"])
        saved = state.get("process_rngs")
        if n > 1 and saved is not None and len(saved) == n:  # each process goes on with its own stream
            rng.bit_generator.state = saved[rank]["numpy"]
            torch.set_rng_state(saved[rank]["torch"])
        elif n > 1:  # another process count: streams derived from the first's (the batches differ from an unbroken run)
            split_streams(rng, rank)
        start, info["saves"], info["resumed_from"] = state["step"], state["info"]["saves"], state["step"]
        # What to report if no step is left to run (checkpoints before the terms were kept: the loss alone).
        last = state.get("last", {"loss": state.get("loss", float("nan"))})
    else:
        last = {"loss": float("nan")}
        if n > 1:
            split_streams(rng, rank)
    if n > 1:  # one model: every process starts from the first's weights
        for p in policy.parameters():
            torch.distributed.broadcast(p.data, src=0)
    policy.train()
    for step in range(start + 1, steps + 1):
        loss, terms = loss_fn(step)
        mean_loss = average(loss.detach().clone(), n)  # every process decides alike (one stops: all stop)
        if not torch.isfinite(mean_loss):  # stop before a non-finite step reaches the weights or a checkpoint
            raise FloatingPointError(f"the loss became {mean_loss.item()} at step {step}; the last good checkpoint is "
                                     f"{last_checkpoint(out) or 'none'} (lower the learning rate or check the data)")
        optimizer.zero_grad()
        loss.backward()
        if n > 1:  # one all-reduce of every gradient flattened together, not one per parameter
            params = list(policy.parameters())
            grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
            flat = average(torch.cat([g.reshape(-1) for g in grads]), n)
            for p, g in zip(params, flat.split([g.numel() for g in grads])):
                p.grad = g.view_as(p)
        norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), preset.grad_clip_norm)
        if not torch.isfinite(norm):
            raise FloatingPointError(f"the gradient became {norm.item()} at step {step} (loss {mean_loss.item():.4g}); "
                                     f"the last good checkpoint is {last_checkpoint(out) or 'none'}")
        optimizer.step()
        last = {"loss": mean_loss.item(), **{k: float(v) for k, v in terms.items() if isinstance(v, (int, float))}}
        if progress and group.is_main_process:
            progress(step, steps, last["loss"])
        if step % save_every == 0 or step == steps:
            info["saves"] += 1
            rngs = None
            if n > 1:
                check_same_weights(policy, n, step)
                from accelerate.utils import gather_object

                rngs = gather_object([{"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}])
            if group.is_main_process:
                save_checkpoint(Path(out), step, policy, optimizer, rng, info, last, rngs)
            group.wait_for_everyone()
    return last


def split_streams(rng: np.random.Generator, rank: int) -> None:
    """Process `rank`'s own batches: its numpy stream jumped `rank` times ahead (PCG64 jumps never overlap), and a
    torch stream of its own."""
    rng.bit_generator.state = rng.bit_generator.jumped(rank).state
    torch.manual_seed(int(rng.integers(2**62)))


def average(x: torch.Tensor, n: int) -> torch.Tensor:
    """The mean of `x` over the n processes (x itself for one)."""
    if n > 1:
        torch.distributed.all_reduce(x)
        x /= n
    return x


def check_same_weights(policy, n: int, step: int) -> None:
    """The processes must hold one model; a drift (a parameter updated outside the averaged gradients) is a bug."""
    total = torch.stack([p.detach().double().sum() for p in policy.parameters()]).sum().reshape(1)
    spread = [total.clone(), total.clone()]
    torch.distributed.all_reduce(spread[0], op=torch.distributed.ReduceOp.MAX)
    torch.distributed.all_reduce(spread[1], op=torch.distributed.ReduceOp.MIN)
    if not torch.equal(spread[0], spread[1]):
        raise RuntimeError(f"the {n} training processes hold different weights at step {step}")

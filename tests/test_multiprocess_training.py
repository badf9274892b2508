"""`accelerate launch --num_processes 2 gvf train ...` on 2 CPU processes (gloo): the path a multi-GPU machine
takes. The run writes the checkpoints one process writes, records each process's random streams, and a resume
from a checkpoint is exact: its weights equal the unbroken run's, bit for bit."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

from conftest import GVF
from gvf.policies.factory import PROPOSERS, load_model

ACCELERATE = [str(Path(sys.executable).parent / "accelerate"), "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
              "--mixed_precision", "no", "--dynamo_backend", "no", "--num_cpu_threads_per_process", "1"]


def launch(*args, timeout=600) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([*ACCELERATE, GVF, *map(str, args)], capture_output=True, text=True, timeout=timeout, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def weights(folder: Path) -> dict[str, torch.Tensor]:
    return load_file(str(folder / "model.safetensors"))


def test_two_processes_train_average_their_gradients_and_resume_exactly(tiny_demo_dataset, tmp_path):
    out = tmp_path / "two"
    proc = launch("train", "proposal", "--dataset", tiny_demo_dataset, "--out", out, "--steps", 4, "--save-every", 2, "--json")
    info = json.loads(proc.stdout.strip().splitlines()[-1])  # the first process reports, once
    assert info["processes"] == 2 and info["steps"] == 4 and sorted(p.name for p in (out / "checkpoints").iterdir()) == ["000002", "000004"]
    state = torch.load(out / "checkpoints" / "000004" / "training_state.pt", weights_only=False)
    streams = state["process_rngs"]
    assert len(streams) == 2 and streams[0]["numpy"] != streams[1]["numpy"], "each process draws its own batches"
    policy = load_model(out, PROPOSERS)  # the same checkpoint format: the one factory loads it
    final = weights(out / "pretrained_model")
    assert all(torch.equal(policy.state_dict()[k].cpu(), v) for k, v in final.items())
    assert not all(torch.equal(weights(out / "checkpoints" / "000002" / "pretrained_model")[k], v) for k, v in final.items())

    # resume from step 2 (as a kill after that save would leave it): the same weights at step 4, bit for bit
    cut = tmp_path / "cut"
    shutil.copytree(out, cut)
    shutil.rmtree(cut / "checkpoints" / "000004")
    shutil.rmtree(cut / "pretrained_model")
    (cut / "train_info.json").unlink()
    resumed = json.loads(launch("train", "proposal", "--dataset", tiny_demo_dataset, "--out", cut, "--steps", 4, "--save-every", 2,
                                "--json", "--resume").stdout.strip().splitlines()[-1])
    assert resumed["resumed_from"] == 2 and resumed["processes"] == 2
    again = weights(cut / "pretrained_model")
    assert all(torch.equal(again[k], v) for k, v in final.items()), "a resumed 2-process run equals the unbroken one"

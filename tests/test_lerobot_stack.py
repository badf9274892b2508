"""LeRobot's own stack on gvf datasets: `lerobot-train` with a stock policy, `lerobot-eval` on gvf's suite through the
lerobot_env_gvf plugin, and its default video decoder."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from conftest import collect_json, refuse_here, run_gvf
from gvf.policies.lerobot_agent import INPUT_FEATURES

LEROBOT_TRAIN = str(Path(sys.executable).parent / "lerobot-train")
LEROBOT_EVAL = str(Path(sys.executable).parent / "lerobot-eval")


def test_lerobot_train_runs_a_stock_policy_on_gvf_demos_with_their_goal_camera_and_gvf_eval_runs_it(tiny_demo_dataset, tmp_path):
    out = tmp_path / "act"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([LEROBOT_TRAIN, "--policy.type=act", "--policy.pretrained_backbone_weights=null", "--policy.push_to_hub=false",
                           "--policy.device=cpu", "--policy.chunk_size=5", "--policy.n_action_steps=5", "--policy.dim_model=64",
                           "--policy.dim_feedforward=128", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
                           "--dataset.repo_id=gvf/demo", f"--dataset.root={tiny_demo_dataset}", "--wandb.enable=false",
                           "--steps=2", "--batch_size=2", "--save_freq=2", "--num_workers=0", f"--output_dir={out}",
                           "--policy.input_features=" + INPUT_FEATURES.replace("H, W", "48, 64")],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    saved = out / "checkpoints" / "000002" / "pretrained_model"
    assert (saved / "model.safetensors").exists() and (out / "checkpoints" / "000002" / "training_state").is_dir()

    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from gvf_data.dataset import open_dataset

    policy = get_policy_class("act").from_pretrained(saved)
    weights = load_file(saved / "model.safetensors")
    name, param = next(iter(policy.state_dict().items()))
    assert torch.equal(param, weights[name]), "the reloaded policy holds the saved weights"
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(saved))
    assert set(policy.config.input_features) == {"observation.images.front", "observation.images.goal", "observation.state"}
    frame = open_dataset(tiny_demo_dataset)[0]
    batch = {k: v.unsqueeze(0) if isinstance(v, torch.Tensor) else v for k, v in frame.items()}
    policy.eval()
    with torch.no_grad():
        action = post(policy.select_action(pre(batch)))
    assert action.shape == (1, 4) and torch.isfinite(action).all()
    # The unnormaliser maps back to the dataset's action units: gvf's actions are bounded by max_delta.
    assert action[0, :3].abs().max() < 0.5

    # gvf eval runs it on a task through LeRobot's factory (lerobot-train's --output_dir is enough).
    import json

    last_line = lambda proc: json.loads(proc.stdout.strip().splitlines()[-1])
    report = last_line(run_gvf("eval", "--method", "lerobot", "--policy", out, "--task", "choice_one_object", "--json"))
    run = report["tasks"][0]["runs"][0]
    assert run["steps"] == 30 and np.isfinite(run["mean_distance_cm"]) and report["method"] == "act"  # its rows carry the policy's type
    again = last_line(run_gvf("eval", "--method", "lerobot", "--policy", out, "--task", "choice_one_object", "--json"))
    assert again["tasks"][0]["runs"] == report["tasks"][0]["runs"], "the same seed, the same run"

    # lerobot-eval runs it on the same task through the plugin's env type (`gvf`): the same run, frame by frame
    proc = subprocess.run([LEROBOT_EVAL, f"--policy.path={saved}", "--env.type=gvf", "--env.task=choice_one_object",
                           "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={tmp_path / 'leval'}"],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    episode = json.loads((tmp_path / "leval" / "eval_info.json").read_text())["per_task"][0]["metrics"]
    row = report["tasks"][0]
    assert episode["successes"] == [row["success_rate"] == 1.0]
    assert abs(row["start_distance_cm"] - episode["sum_rewards"][0] - row["mean_distance_cm"]) < 0.02, "return = start - final"
    import av
    from gvf_data.env import TabletopEnv
    from gvf_data.tasks import get_task
    from gvf.pipelines.evaluate import EvalSetup, Models, get_method, play, run_seed

    spec, world = get_task("choice_one_object"), TabletopEnv()
    try:
        observed = play(spec.instance(), get_method("lerobot"), run_seed(spec, 0), world, Models(EvalSetup(lerobot_policy=out))).observations
        seen = [o.image.astype(float) for o in observed]
    finally:
        world.close()
    video = next((tmp_path / "leval" / "videos").rglob("*.mp4"))
    frames = [f.to_ndarray(format="rgb24").astype(float) for f in av.open(str(video)).decode(video=0)]
    nearest = [int(np.argmin([np.abs(f - o).mean() for o in seen])) for f in frames]
    # frame i of lerobot-eval's video is gvf's frame i, up to the video's compression (~3 of 255; where the hand pauses,
    # a frame's neighbour may be as near)
    assert len(frames) == 30 and all(abs(n - i) <= 1 for i, n in enumerate(nearest)), nearest
    assert max(np.abs(f - o).mean() for f, o in zip(frames, seen)) < 5
    assert np.linalg.norm(observed[-1].state[:3] - observed[0].state[:3]) > 0.02, "the hand moved: a trajectory to tell apart"
    bad = run_gvf("eval", "--method", "lerobot", "--task", "choice_one_object", check=False)
    assert bad.returncode == 2 and "needs --policy" in bad.stderr
    bad = refuse_here("eval", "--method", "lerobot", "--policy", tmp_path, "--task", "choice_one_object")
    assert bad.returncode == 2 and "holds no trained model" in bad.stderr
    privileged = tmp_path / "privileged"  # the same policy as if trained with LeRobot's default inputs
    shutil.copytree(saved, privileged)
    config = json.loads((privileged / "config.json").read_text())
    config["input_features"]["observation.environment_state"] = {"type": "ENV", "shape": [82]}
    (privileged / "config.json").write_text(json.dumps(config))
    bad = refuse_here("eval", "--method", "lerobot", "--policy", privileged, "--task", "choice_one_object")
    assert bad.returncode == 2 and "observation.environment_state is privileged" in " ".join(bad.stderr.split())
    bigger = tmp_path / "bigger"  # trained on a larger camera than the scene's
    shutil.copytree(saved, bigger)
    config = json.loads((bigger / "config.json").read_text())
    config["input_features"]["observation.images.front"]["shape"] = [3, 96, 128]
    (bigger / "config.json").write_text(json.dumps(config))
    bad = refuse_here("eval", "--method", "lerobot", "--policy", bigger, "--task", "choice_one_object")
    assert bad.returncode == 2 and "observation.images.front [3, 96, 128] (the scene gives [3, 48, 64])" in " ".join(bad.stderr.split())


def test_video_datasets_decode_with_lerobots_default_backend(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.video_utils import get_safe_default_video_backend

    assert get_safe_default_video_backend() == "torchcodec", "torchcodec loads (it needs FFmpeg's shared libraries: Makefile)"
    imported = subprocess.run([sys.executable, "-c", "import lerobot.datasets.lerobot_dataset"], capture_output=True, text=True, timeout=120)
    assert imported.returncode == 0 and "Traceback" not in imported.stderr, imported.stderr[-2000:]
    root = tmp_path / "vid"
    collect_json("--source", "random", "--episodes", 1, "--steps", 6, "--root", root, "--seed", 1, "--video")
    default = LeRobotDataset("gvf/vid", root=root)
    pyav = LeRobotDataset("gvf/vid", root=root, video_backend="pyav")
    a, b = default[3]["observation.images.front"], pyav[3]["observation.images.front"]
    assert a.shape == (3, 48, 64)
    assert float((a - b).abs().mean()) < 0.02, "both decoders give the same picture"
    assert float(a.std()) > 0.02, "a real picture, not a blank frame"
    assert np.isclose(float(default[3]["timestamp"]), 3 / default.fps)


def _lerobot_train(dataset: Path, out: Path, *options: str) -> subprocess.CompletedProcess:
    """lerobot-train on a gvf dataset, a few CPU steps, with the given --policy.* options."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([LEROBOT_TRAIN, *options, "--policy.push_to_hub=false", "--policy.device=cpu", "--dataset.repo_id=gvf/demo",
                           f"--dataset.root={dataset}", "--wandb.enable=false", "--steps=3", "--batch_size=4", "--save_freq=3",
                           "--num_workers=0", f"--output_dir={out}"], capture_output=True, text=True, timeout=600, env=env)


def test_lerobot_train_trains_gvfs_own_models_through_the_policy_plugin_and_gvf_eval_runs_them(tiny_demo_dataset, tmp_path):
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from gvf.pipelines.train_proposal import window_batch
    from gvf.pipelines.training import load_episodes
    from gvf.policies.factory import load_model
    from lerobot.utils.import_utils import register_third_party_plugins
    from gvf.policies.proposal import ImitationPolicy, ProposalPolicy

    register_third_party_plugins()  # as LeRobot's scripts start: the installed lerobot_policy_gvf registers gvf's types
    assert "lerobot_policy_gvf" in sys.modules, "make installs the plugin"
    # LeRobot's factory finds gvf's classes by the registered type
    assert get_policy_class("gvf_imitation") is ImitationPolicy and get_policy_class("gvf_proposal") is ProposalPolicy

    out = tmp_path / "imitation"
    proc = _lerobot_train(tiny_demo_dataset, out, "--policy.type=gvf_imitation")
    assert proc.returncode == 0, proc.stderr[-3000:]
    model = load_model(out, expect="gvf_imitation")  # lerobot-train's --output_dir loads as gvf's own model
    stats = LeRobotDataset("gvf/demo", root=tiny_demo_dataset).meta.stats
    # the model standardises with the dataset's stats (LeRobot's make_policy handed them over), kept in its weights
    assert torch.allclose(model.norm.state_mean, torch.as_tensor(stats["observation.state"]["mean"], dtype=torch.float32))
    assert torch.allclose(model.norm.action_std, torch.as_tensor(stats["action"]["std"], dtype=torch.float32).clamp_min(1e-4))
    report = json.loads(run_gvf("eval", "--method", "imitation", "--imitation", out, "--task", "choice_one_object",
                                "--json").stdout.strip().splitlines()[-1])
    run = report["tasks"][0]["runs"][0]
    assert report["method"] == "imitation" and run["steps"] == 30 and np.isfinite(run["mean_distance_cm"])

    # LeRobot's sampler and the plugin's processors give the proposal what gvf train gives it: the window from a frame,
    # padded past the episode's end the same way, so the loss of every window is gvf's to float precision
    out = tmp_path / "proposal"
    proc = _lerobot_train(tiny_demo_dataset, out, "--policy.type=gvf_proposal", "--policy.horizon=12")
    assert proc.returncode == 0, proc.stderr[-3000:]
    saved = out / "checkpoints" / "last" / "pretrained_model"
    policy = load_model(out, expect="gvf_proposal", device="cpu")
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(saved))
    meta = LeRobotDataset("gvf/demo", root=tiny_demo_dataset).meta
    dataset = LeRobotDataset("gvf/demo", root=tiny_demo_dataset, delta_timestamps=resolve_delta_timestamps(policy.config, meta))
    episodes = load_episodes((tiny_demo_dataset,), 1)
    last = episodes.ends - 1
    frames = [0, int(last[0]) - 3, int(episodes.starts[1]) + 5, int(last[-1])]  # whole windows, and padded ones
    assert any(t + 12 > last[np.searchsorted(episodes.ends, t, side="right")] for t in frames), "a window runs past its end"
    with torch.no_grad():
        for t in frames:
            item = dataset[t]
            lerobot_batch = pre({k: v.unsqueeze(0) if isinstance(v, torch.Tensor) else [v] for k, v in item.items()})
            e = int(np.searchsorted(episodes.ends, t, side="right"))
            gvf_batch = window_batch(episodes, np.array([t]), last[[e]], 12, False, "cpu")
            assert torch.equal(lerobot_batch["action_is_pad"], gvf_batch["action_is_pad"]), t
            assert torch.allclose(policy(lerobot_batch)[0], policy(gvf_batch)[0], atol=1e-5), t

    # a setting LeRobot's sampler cannot feed is refused, naming it, and nothing is trained
    proc = _lerobot_train(tiny_demo_dataset, tmp_path / "pixels", "--policy.type=gvf_proposal", "--policy.pixels_input=task")
    assert proc.returncode != 0 and "cannot give gvf_proposal with pixels_input='task'" in proc.stderr
    assert not (tmp_path / "pixels" / "checkpoints").exists()

"""The video predictor: the model's own compositing and propagation, scheduled sampling, overfitting, checkpoints, CLI."""

import json
import os

import numpy as np
import pytest
import torch

from conftest import collect_json, refuse_here, run_gvf
from gvf_data.camera import Camera
from gvf_data.constants import IMAGE_KEY
from gvf_data.env import EnvConfig
from gvf.experiments.predictor_flows import moving_square_batch  # the synthetic square: one definition
from gvf.pipelines.eval_predictor import elite_gain, psnr, spearman, ssim
from gvf.policies.factory import PREDICTOR, load_model
from gvf.pipelines.training import load_episodes, parse_dataset_arg
from gvf.policies.mpc import LearnedPredictor
from gvf.policies.prediction import PlanningContext
from gvf.policies.predictor import PredictorConfig, VideoPredictor, ground_truth_probability, schedule_k_for
from gvf.policies.warp import one_hot_maps


def make(preset="tiny", seed=0, **kw):
    torch.manual_seed(seed)
    return VideoPredictor(PredictorConfig.preset(preset, device="cpu", push_to_hub=False, **kw)).eval()


def force(model, flow=(0.0, 0.0), candidate=0):
    """Make every step output a constant flow (a model with transforms=("flow",)) and put all mask weight on one candidate."""
    with torch.no_grad():
        if model.config.transforms == ("flow",):
            head = model.transforms[0].head
            head.weight.zero_()
            head.bias.copy_(torch.tensor(flow).repeat(model.config.num_flows))
        model.mask_head.weight.zero_()
        model.mask_head.bias.fill_(-30.0)
        model.mask_head.bias[candidate] = 30.0
    return model


def inputs(b=2, t=5, seed=0, k=3):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, t, 3, 48, 64, generator=g), torch.randn(b, 5, generator=g), 0.02 * torch.randn(b, (t - 1) * k, 4, generator=g)


@torch.no_grad()
def test_masks_on_the_previous_frame_reproduce_it_exactly_and_masks_sum_to_one():
    model = make(transforms=("flow",))
    images, state, actions = inputs()
    out = model.rollout(images, state, actions)
    torch.testing.assert_close(out.masks.sum(2), torch.ones_like(out.masks[:, :, 0]))  # softmax over N + 2 candidates
    assert out.images.shape == (2, 4, 3, 48, 64) and out.motion.abs().max() == 0, "flows start at zero"
    previous = model.num_candidates  # candidates: N transformed, previous, first
    force(model, candidate=previous)
    step, _ = model.step(images[:, 0], images[:, 1], model.group_actions(actions)[:, 0], state, None)
    torch.testing.assert_close(step.image, images[:, 0], rtol=0, atol=1e-6)
    force(model, candidate=previous + 1)
    step, _ = model.step(images[:, 0], images[:, 1], model.group_actions(actions)[:, 0], state, None)
    torch.testing.assert_close(step.image, images[:, 1], rtol=0, atol=1e-6)  # the first frame comes back


@torch.no_grad()
@pytest.mark.parametrize("flow", [(2.0, -1.0), (-3.0, 0.0)])
def test_a_uniform_flow_moves_the_designated_pixel_map_and_keeps_its_mass(flow):
    model = force(make(transforms=("flow",)), flow=flow, candidate=0)
    images, state, actions = inputs(b=1)
    start = torch.tensor([[[30, 20]]])
    out = model.rollout(images, state, actions, pixel_maps=one_hot_maps(start, 48, 64))
    c = model.config.context_frames
    assert out.pixel_maps.shape == (1, 5 - c, 1, 48, 64)
    for t in range(out.pixel_maps.shape[1]):
        m = out.pixel_maps[0, t, 0]
        assert m.sum().item() == pytest.approx(1.0, abs=1e-5)
        # backward warping: out(x) = in(x + flow), so the mass moves by -flow at every step
        y, x = divmod(int(m.argmax()), 64)
        assert (x, y) == (30 - (t + 1) * flow[0], 20 - (t + 1) * flow[1]) and m.max().item() == pytest.approx(1.0, abs=1e-5)


def test_scheduled_sampling_scales_with_the_run_length():
    for steps in (300, 2000, 20000):
        k = schedule_k_for(steps)
        assert ground_truth_probability(steps / 2, k) == pytest.approx(0.5, abs=2e-3)
        assert ground_truth_probability(steps, k) < 0.1 and ground_truth_probability(0.1 * steps, k) > 0.9
    assert schedule_k_for(300) < schedule_k_for(2000) < schedule_k_for(20000) < 900 * 3


def test_scheduled_sampling_follows_the_inverse_sigmoid_and_feeds_true_frames():
    k = 900.0
    assert ground_truth_probability(0, k) == pytest.approx(900 / 901)
    assert ground_truth_probability(k * np.log(k), k) == pytest.approx(0.5, abs=1e-6)
    p = [ground_truth_probability(s, k) for s in range(0, 20000, 500)]
    assert all(a > b for a, b in zip(p, p[1:])) and p[-1] < 1e-6
    model = make()
    images, state, actions = inputs(t=5)
    changed = images.clone()
    changed[:, 3] = 1.0 - changed[:, 3]  # a frame past the 2 context frames
    with torch.no_grad():
        free = [model.rollout(x, state, actions).images for x in (images, changed)]
        forced = [model.rollout(x, state, actions, true_mask=torch.ones(2, 4, dtype=torch.bool)).images for x in (images, changed)]
    assert torch.equal(free[0], free[1]), "without ground truth, frames past the context are never read"
    assert torch.equal(forced[0][:, :3], forced[1][:, :3]) and not torch.allclose(forced[0][:, 3], forced[1][:, 3])


# The flow transformations, not cdna: with the warm-up cdna + hand gets near zero from 2 of 4 initialisations (seeds 1
# and 3; 0 and 2 end at 0.0101, its softmaxes saturate, as docs/experiments/predictions_that_move.md says:
# experiments/predictor_flows.py --square), and
# which ones flips with the CPU's summation order (seed 1 ended at 0.0065 with one square untracked under torch's AVX2
# kernels, near zero under its AVX-512 ones), so a test of it would test the machine.
@pytest.mark.parametrize("transforms,seed", [(("flow",), 0), (("flow_coarse",), 0)])  # the contact prior off: its own test below
def test_a_tiny_model_learns_a_moving_square_and_tracks_it(transforms, seed):
    # a synthetic world: the actions move the square, not a hand, and the hand waits outside the env's workspace; the
    # kinematic state and the workspace box would walk it into view
    model = make(ngf=8, transforms=transforms, push=False, seed=seed, kinematic_state=False, workspace=None)
    model.train()
    batch = moving_square_batch()
    copy_loss = (batch[IMAGE_KEY][:, 1:] - batch[IMAGE_KEY][:, 1:2].expand(-1, 4, -1, -1, -1)).abs().mean().item()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for step in range(300):
        # the training recipe: the copy candidates withheld for the first third (without it no seed of 0-3 gets below
        # 0.0075, and seed 2 ends at 0.0149, above copying's 0.0125: experiments/predictor_flows.py --square)
        loss, parts = model(batch, p_true=0.0, withhold_copies=step < 100)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first or parts["image_loss"]
    assert parts["image_loss"] < 0.006 and parts["image_loss"] < 0.3 * copy_loss < first, (parts, copy_loss, first)
    # the designated pixel at the square's centre in the last context frame follows the square
    model.eval()
    c = model.config.context_frames
    centre = torch.tensor([[[20 + 3 * (c - 1) + 4, 16 + 4]], [[20 - 2 * (c - 1) + 4, 16 + 2 * (c - 1) + 4]]])
    with torch.no_grad():
        out = model.rollout(batch[IMAGE_KEY], batch["observation.state"][:, 0], batch["action"], pixel_maps=one_hot_maps(centre, 48, 64))
    from gvf.policies.warp import expected_pixels

    where = expected_pixels(out.pixel_maps[:, -1, 0]) - 0.5  # pixel indices
    truth = centre[:, 0].float() + torch.tensor([[3.0, 0.0], [-2.0, 2.0]]) * (5 - c)
    error, stay = (where - truth).norm(dim=-1), (centre[:, 0].float() - truth).norm(dim=-1)
    assert (error < 0.5 * stay).all(), (where, truth)


def push_batch(t=5, k=3, speed=0.02):
    """A bar held at the fingertips sweeps along +x (the camera's true geometry); a square on the table ahead of it
    is pushed along (sequence 0), one beside its path stays (sequence 1). Returns the batch and the squares'
    pixel centres (n, t, 2)."""
    cam = Camera.for_scene(48, 64)

    def fill(img, corners, colour):
        uv = cam.project(np.array(corners))
        (u0, v0), (u1, v1) = np.floor(uv.min(0)).astype(int), np.ceil(uv.max(0)).astype(int)
        img[:, v0:v1, u0:u1] = torch.tensor(colour)[:, None, None]

    images, actions = torch.full((2, t, 3, 48, 64), 0.3), torch.zeros(2, (t - 1) * k, 4)
    actions[..., 0] = speed
    state, centres, tz, h = torch.zeros(2, t, 5), np.zeros((2, t, 2)), 0.03, 0.02
    for i, side in enumerate((0.0, 0.12)):
        square = np.array([-0.02, side])
        for s in range(t):
            tip = np.array([-0.12 + speed * k * s, 0.0])
            state[i, s, :3], state[i, s, 4] = torch.tensor([*tip, tz]), 0.02
            if abs(square[1] - tip[1]) < 0.07:  # in the bar's path: pushed ahead of it
                square[0] = max(square[0], tip[0] + 0.025)
            fill(images[i, s], [[square[0] - h, square[1] - h, 0.012], [square[0] + h, square[1] + h, 0.012]], (0.9, 0.6, 0.2))
            fill(images[i, s], [[tip[0] - 0.005, -0.05, tz], [tip[0] + 0.005, 0.05, tz]], (0.1, 0.2, 0.9))
            centres[i, s] = cam.project(np.array([[*square, 0.012]]))[0]
    return {IMAGE_KEY: images, "observation.state": state, "action": actions}, centres


def test_a_tiny_model_with_the_contact_prior_learns_that_the_held_bar_pushes_a_square():
    """From pixels alone: the square in the bar's path moves with it, the one beside it stays. Without the contact
    prior the same model and recipe leave both in place (docs/experiments/predictions_that_move.md)."""
    batch, centres = push_batch()
    assert np.linalg.norm(centres[0, -1] - centres[0, 1]) > 10 and np.allclose(centres[1, -1], centres[1, 1])
    model = make(ngf=8, transforms=("hand",), push=True, seed=0)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(200):
        loss, parts = model(batch, p_true=0.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    c = model.config.context_frames
    start = torch.tensor(np.floor(centres[:, c - 1])).long()[:, None]
    with torch.no_grad():
        out = model.rollout(batch[IMAGE_KEY], batch["observation.state"][:, 0], batch["action"], pixel_maps=one_hot_maps(start, 48, 64))
    from gvf.policies.warp import expected_pixels

    where = expected_pixels(out.pixel_maps[:, -1, 0]).numpy()
    error = np.linalg.norm(where - centres[:, -1], axis=1)
    stay = np.linalg.norm(centres[0, -1] - centres[0, c - 1])
    assert error[0] < 0.3 * stay and error[1] < 1.0, (where, centres[:, -1])


def test_the_predicted_state_starts_at_the_commanded_motion_and_the_env_agrees(random15):
    """kinematic_state: before any training the state moves by the commanded displacement and yaw, clipped and kept
    in the workspace as the env does, the opening stays; on recorded random episodes that puts the fingertips'
    projection within a pixel of the truth at every predicted step (gvf eval predictor's fingertips_px), where the
    untrained whole-change head is far off."""
    model = make()
    k = model.config.action_repeat
    state = torch.tensor([[0.0, 0.0, 0.05, 0.0, 0.02]])
    actions = torch.tensor([[0.01, -0.02, 0.10, 0.5]]).repeat(1, 2 * k, 1)  # dz and dyaw beyond max_delta (0.05, 0.4)
    with torch.no_grad():
        states = model.rollout(torch.rand(1, 2, 3, 48, 64), state, actions).states  # (1, 2, 5)
    # 3 steps of (0.01, -0.02, 0.05 (clipped), 0.4 (clipped)); z stops at the workspace's top, 0.20
    expected = torch.tensor([[0.03, -0.06, 0.20, 1.2, 0.02], [0.06, -0.12, 0.20, 2.4, 0.02]])
    torch.testing.assert_close(states[0], expected, atol=1e-5, rtol=0)

    from gvf.pipelines.eval_predictor import sequence_quality

    ep = load_episodes((random15,), 7)
    err = {}
    for name, mdl in (("kinematic", model), ("whole", make(kinematic_state=False))):
        mdl.set_normalization(ep.stats)
        err[name] = [p["fingertips_px"] for p in sequence_quality(mdl, ep, image_metrics=False)["per_step"]]
    assert max(err["kinematic"]) < 1.0 and min(err["whole"]) > 5 * max(err["kinematic"]), err  # px, gvf eval predictor's measure


@torch.no_grad()
def test_batched_prediction_equals_one_sequence_at_a_time():
    model = make("lean")
    frames = (np.random.default_rng(0).random((2, 48, 64, 3)) * 255).astype(np.uint8)
    pred = LearnedPredictor(model)
    points = np.array([[30.4, 20.7], [5.0, 40.0]])
    pred.set_context(PlanningContext(frames, np.zeros(5, np.float32), 0.01 * np.ones((3, 4), np.float32), points, points))
    assert pred.maps[0, 0, 20, 30] == 1 and pred.maps[0, 1, 40, 5] == 1
    actions = np.random.default_rng(1).normal(0, 0.02, (5, 21, 4)).astype(np.float32)
    many = pred.predict(actions)
    assert many.images.shape == (5, 7, 48, 64, 3) and many.pixel_maps.shape == (5, 7, 2, 48, 64)
    for i in range(5):
        one = pred.predict(actions[i:i + 1])
        np.testing.assert_allclose(one.pixel_maps[0], many.pixel_maps[i], atol=1e-5)
        assert np.abs(one.images[0].astype(int) - many.images[i]).max() <= 1


def test_metrics_and_dataset_weights():
    a = torch.rand(3, 3, 48, 64, generator=torch.Generator().manual_seed(0))
    assert torch.isinf(psnr(a, a)).logical_not().all() and psnr(a, a).min() > 90
    assert psnr(a, (a + 0.1).clamp(0, 1)).mean() < psnr(a, (a + 0.01).clamp(0, 1)).mean()
    torch.testing.assert_close(ssim(a, a), torch.ones(3))
    assert (ssim(a, torch.rand_like(a)) < 0.1).all()
    assert parse_dataset_arg("data/random:2.5") == (parse_dataset_arg("data/random")[0], 2.5)
    assert parse_dataset_arg("data/random")[1] == 1.0
    with pytest.raises(ValueError, match="positive"):
        parse_dataset_arg("data/random:0")


def test_elite_gain_is_one_for_the_truths_own_pick_zero_for_chance_and_negative_for_the_worst():
    truth = np.random.default_rng(0).random(100)
    assert elite_gain(truth, truth) == pytest.approx(1.0) and spearman(truth, truth) == pytest.approx(1.0)
    worst, best = np.sort(truth)[-10:].mean(), np.sort(truth)[:10].mean()
    gain = elite_gain(-truth, truth)
    assert gain == pytest.approx((truth.mean() - worst) / (truth.mean() - best)) and gain < -0.5, "it picks the ten worst"
    chance = [elite_gain(np.random.default_rng(k).random(100), truth) for k in range(200)]
    assert abs(np.mean(chance)) < 0.05, "a cost unrelated to the truth gains nothing on average"
    assert elite_gain(truth, np.ones(100)) == 0.0, "nothing to gain where every sample costs the same"
    assert elite_gain(np.zeros(100), truth) == pytest.approx(0.0, abs=1e-12), "a constant prediction picks at chance"
    two_levels = np.where(np.arange(100) < 5, 0.0, 1.0)  # 5 clear picks, then 5 of the other 95 tied
    expected = (truth[:5].sum() + 5 * truth[5:].mean()) / 10
    assert elite_gain(two_levels, truth) == pytest.approx((truth.mean() - expected) / (truth.mean() - best))


@pytest.fixture(scope="module")
def random15(tmp_path_factory):
    """Random episodes long enough (15 frames) for the tiny preset's sequences (5 frames, 3 actions apart)."""
    root = tmp_path_factory.mktemp("pred") / "random15"
    collect_json("--source", "random", "--episodes", 6, "--steps", 15, "--root", root, "--seed", 11)
    return root


def test_weighted_sampling_gives_each_dataset_its_weight(random15, tiny_demo_dataset):
    from gvf.pipelines.predictor_data import span

    ep = load_episodes((random15, tiny_demo_dataset), span(PredictorConfig.preset("tiny")))
    assert sorted(set(ep.source.tolist())) == [0, 1] and (ep.source == 0).sum() == 6
    draws = ep.source[ep.draw(np.random.default_rng(0), 4000, (1.0, 3.0))]
    assert np.mean(draws == 1) == pytest.approx(0.75, abs=0.03), "a share is the weight, not the episode count"


def test_cli_trains_resumes_round_trips_and_evaluates(random15, tmp_path):
    out = tmp_path / "pred"
    args = ["train", "predictor", "--kind", "video", "--dataset", random15, "--preset", "tiny", "--out", out, "--batch-size", 4, "--save-every", 3]
    proc = run_gvf(*args, "--steps", 6, "--json")
    info = json.loads(proc.stdout)
    assert "MFLOP per predicted frame" in proc.stderr and info["speed"]["mflop_per_frame"] > 0
    assert info["saves"] == 2 and info["command"].startswith("gvf train predictor --kind video") and np.isfinite(info["val_loss"])
    assert info["world"] == EnvConfig().record(), "the model carries the world its data was simulated in"
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["000003", "000006"]
    info = json.loads(run_gvf(*args, "--steps", 9, "--resume", "--json").stdout)
    assert info["resumed_from"] == 6 and info["saves"] == 3
    # the checkpoint round trip: the loaded model predicts exactly what the saved one did
    model = load_model(out, PREDICTOR)
    images, state, actions = inputs()
    again = load_model(out / "checkpoints" / "000009" / "pretrained_model", PREDICTOR)
    with torch.no_grad():
        torch.testing.assert_close(model.rollout(images, state, actions).images, again.rollout(images, state, actions).images)
    torch.testing.assert_close(model.norm.action_std, torch.as_tensor(np.std(load_episodes((random15,), 1).action, 0)).float().clamp_min(1e-4))
    assert info["threads"] == int(os.environ.get("OMP_NUM_THREADS") or torch.get_num_threads()), "the record names its threads"
    report = json.loads(run_gvf("eval", "predictor", "--checkpoint", out, "--dataset", random15, "--json").stdout)
    assert report["which"].startswith("held-out") and report["episodes"] == len(info["held_out"]) >= 1
    assert report["command"].startswith("gvf eval predictor --checkpoint"), "the report records what made it"
    assert len(report["per_step"]) == 3 and all(np.isfinite(r["psnr"]) and 0 < r["ssim_copy"] <= 1 for r in report["per_step"])
    # the copy-last baseline, recomputed by hand from the dataset for the first held-out sequence's first step
    ep = load_episodes((random15,), 13)
    e = [i for i, idx in enumerate(ep.index) if idx == info["held_out"][0][1]][0]
    s = ep.starts[e]
    truth, last = (torch.as_tensor(ep.images[[s + 6, s + 3]]).permute(0, 3, 1, 2).float() / 255).unbind(0)
    assert report["sequences"] == 1 and report["per_step"][0]["psnr_copy"] == pytest.approx(psnr(last, truth).item(), abs=1e-3)
    bad = run_gvf("train", "predictor", "--kind", "video", "--dataset", random15, "--preset", "huge", "--out", tmp_path / "x", check=False)
    assert bad.returncode == 2 and "valid presets: paper, lean, tiny" in bad.stderr and not (tmp_path / "x").exists()
    bad = refuse_here("train", "predictor", "--dataset", f"{random15}:-1", "--out", tmp_path / "x")
    assert bad.returncode == 2 and not (tmp_path / "x").exists()
    small = tmp_path / "small_images"  # another world: the camera renders 24 x 32
    run_gvf("collect", "--source", "random", "--episodes", 1, "--steps", 8, "--height", 24, "--width", 32, "--root", small)
    bad = refuse_here("train", "predictor", "--kind", "video", "--dataset", random15, "--dataset", small, "--out", tmp_path / "x")
    assert bad.returncode == 2 and "simulated in different worlds (scene.height: 48 vs 24; scene.width: 64 vs 32)" in bad.stderr
    assert not (tmp_path / "x").exists()


@torch.no_grad()
def test_the_first_frame_candidate_carries_the_first_frames_map():
    model = force(make(), candidate=make().num_candidates + 1)  # all weight on the first frame
    images, state, actions = inputs(b=1)
    now, first = one_hot_maps(torch.tensor([[[30, 20]]]), 48, 64), one_hot_maps(torch.tensor([[[10, 5]]]), 48, 64)
    out = model.rollout(images, state, actions, pixel_maps=now, first_maps=first)
    for t in range(out.pixel_maps.shape[1]):  # the point is where it was in the first frame, as the image is
        assert divmod(int(out.pixel_maps[0, t, 0].argmax()), 64) == (5, 10)
    torch.testing.assert_close(out.images[:, -1], images[:, 0], rtol=0, atol=1e-6)


def test_action_sensitivity_is_zero_for_a_copy_and_large_for_the_hand(random15):
    """gvf eval predictor's action sensitivity: a model that copies the last frame ignores its actions; one that
    moves everything with the commanded hand motion does not. Its changing-pixel report shows where each looks."""
    from gvf.pipelines.eval_predictor import sequence_quality

    ep = load_episodes((random15,), 7)
    model = make()
    model.set_normalization(ep.stats)
    copy = sequence_quality(force(model, candidate=model.num_candidates), ep, image_metrics=False)
    assert copy["action_sensitivity"]["image"] == 0 and copy["tracking_ratio_last"] == pytest.approx(1.0, abs=1e-3)
    hand = model.config.transforms.index("hand")
    index = sum(t.count for t in model.transforms[:hand])
    moving = sequence_quality(force(model, candidate=index), ep, image_metrics=False)
    assert moving["action_sensitivity"]["image"] > 0.01 and moving["action_sensitivity"]["point_px"] > 1.0
    # where the masks look on the pixels that change: all on the forced candidate, whichever is closest there
    for report, name in ((copy, "previous"), (moving, model.candidate_names[index])):
        changing = report["changing_pixels"]
        assert 0 < changing["share_of_image"] < 0.5 and changing["mask_weight"][name] == pytest.approx(1.0, abs=1e-3)
        assert sum(changing["closest"].values()) == pytest.approx(1.0, abs=1e-3) and changing["closest"] == moving["changing_pixels"]["closest"]
    assert copy["changing_pixels"]["closest"]["previous"] < 0.5  # the copy is rarely right where the image changes


def test_supervised_points_are_items_never_the_tool_unless_asked():
    """The tool moves with the hand; a task designates items. Tracking the tool taught 'what is near the hand moves'."""
    from gvf_data.camera import Camera
    from gvf_data.env import N_FLAGS, SLOT_FIELDS, EnvConfig
    from gvf.pipelines.predictor_data import supervision_points, track_targets
    from gvf.pipelines.training import Episodes

    cfg = PredictorConfig.preset("tiny")
    env, camera = EnvConfig(), Camera.for_scene(*cfg.image_shape[1:])
    n_slots, t = env.max_tools + env.max_objects, cfg.sequence_length
    state = np.zeros((2, t, N_FLAGS + n_slots * len(SLOT_FIELDS)), np.float32)  # two sequences, frames spaced 1 apart
    slots = state[..., N_FLAGS:].reshape(2, t, n_slots, len(SLOT_FIELDS))
    steps = np.arange(t) - cfg.context_frames + 1
    slots[0, :, 0, :4] = np.column_stack([np.ones(t), 0.01 * np.clip(steps, 0, None), np.zeros(t), np.full(t, 0.02)])  # the tool: fast
    slots[0, :, env.max_tools + 1, :4] = np.column_stack([np.ones(t), 0.1 + 0.004 * np.clip(steps, 0, None), np.zeros(t), np.full(t, 0.01)])
    slots[0, :, env.max_tools, :4] = [1.0, -0.1, 0.05, 0.01]  # an item that stays put
    slots[0, :, env.max_tools + 2, :4] = np.column_stack([np.ones(t), 0.2 + 0.3 * np.clip(steps, 0, None), np.zeros(t), np.full(t, 0.01)])  # leaves the view
    slots[1, :, 0, :4] = np.column_stack([np.ones(t), 0.01 * np.clip(steps, 0, None), np.zeros(t), np.full(t, 0.02)])  # a tool, no item
    images = np.zeros((2 * t, *cfg.image_shape[1:], 3), np.uint8)
    ep = Episodes(images, np.zeros((2 * t, 5), np.float32), np.zeros((2 * t, 4), np.float32), state.reshape(2 * t, -1),
                  np.array([0, t]), np.array([t, 2 * t]), np.zeros(2, int), np.arange(2), {}, [])
    frames = np.stack([np.arange(t), t + np.arange(t)])
    items = supervision_points(ep, frames, cfg, camera, np.random.default_rng(0), count=2)
    moving_item = camera.project(slots[0, -1, env.max_tools + 1, 1:4][None])[0]
    assert np.allclose(items["truth"][0, -1, 0], moving_item, atol=1e-4), "the most-moving item in view: not the tool, not the falling one"
    assert np.allclose(items["truth"][0, -1, 1], camera.project(slots[0, -1, env.max_tools, 1:4][None])[0], atol=1e-4)
    assert items["weight"][0].tolist() == [1.0, 1.0] and items["weight"][1].tolist() == [0.0, 0.0], "no item: nothing supervised"
    frozen = np.concatenate([frames, frames[:1, :1].repeat(t, 1)])  # a third sequence: the first frame held, nothing moves
    balanced = supervision_points(ep, frozen, cfg, camera, np.random.default_rng(0), count=2, balance=True)
    assert balanced["weight"].tolist() == [[3.0, 1.0], [0.0, 0.0], [1.0, 1.0]], "1 moving vs 3 still points: moving weighted 3x"
    tools = supervision_points(ep, frames, cfg, camera, np.random.default_rng(0), count=1, items_only=False)
    assert np.allclose(tools["truth"][0, -1, 0], camera.project(slots[0, -1, 0, 1:4][None])[0], atol=1e-4)
    evaluated = track_targets(ep, frames, cfg, camera)  # evaluation tracks items too: the planner's currency
    assert np.allclose(evaluated["truth"][0, -1], moving_item, atol=1e-4) and evaluated["moved"][1] <= 0
    assert evaluated["still"].tolist() == [True, False]


class _FixedSequences(torch.nn.Module):
    """Stands in for the proposal's sampler only: hands back the same action sequences for any observation."""

    def __init__(self, seqs: np.ndarray):
        super().__init__()
        self.seqs = torch.as_tensor(seqs, dtype=torch.float32)
        self.anchor = torch.nn.Parameter(torch.zeros(1))  # the device first_grasp reads

    def sample(self, batch, num_samples, horizon=None, generator=None):
        return self.seqs[None, :num_samples, :horizon]


def _lifted_after(env, task, actions) -> bool:
    env.reset(task.layout, task.allowed_region)
    for a in actions:
        env.step(a)
    return env.tool_lifted


def test_first_grasp_plays_samples_until_one_lifts_a_tool_and_leaves_the_env_as_it_was():
    from gvf_data.env import TabletopEnv
    from gvf_data.tasks import suite
    from gvf.pipelines.demonstrator import ScriptedDemonstrator
    from gvf.pipelines.eval_predictor import first_grasp, ranking_situation

    task = suite("seen")[0].instance()
    env = TabletopEnv()
    try:
        obs = env.reset(task.layout, task.allowed_region)
        start = env.object_positions().copy()
        demo, o, grasp = ScriptedDemonstrator(task, env, np.random.default_rng(0)), obs, []
        for _ in range(21):  # the demonstrator's own grasp, recorded, then undone
            grasp.append(np.asarray(demo.act(o), np.float32))
            o = env.step(grasp[-1])
        lifted_at = next(t for t in range(1, 22) if _lifted_after(env, task, grasp[:t]))
        obs = env.reset(task.layout, task.allowed_region)
        still = np.zeros_like(np.stack(grasp))
        seqs = np.stack([still, np.stack(grasp)])  # (2, 21, 4): the first never grasps, the second does
        plan = first_grasp(env, _FixedSequences(seqs), obs, seed=0, horizon=21, tries=2)
        np.testing.assert_allclose(plan, np.stack(grasp)[:lifted_at])  # up to the step the tool is lifted, no further
        np.testing.assert_allclose(env.object_positions(), start)  # restored: nothing moved, nothing lifted
        assert not env.tool_lifted
        assert first_grasp(env, _FixedSequences(still[None]), obs, seed=0, horizon=21, tries=1) is None
    finally:
        env.close()
    assert ranking_situation("grasp") == "grasp" and ranking_situation(" Grasp ") == "grasp" and ranking_situation("6") == 6
    for wrong in (-1, "-3", "soon", None):
        with pytest.raises(ValueError, match=r"a number of demonstrator steps >= 0 or 'grasp'.*got"):
            ranking_situation(wrong)


def test_the_changing_pixels_weigh_more_in_the_image_loss_when_asked():
    """A copy of the previous frame errs only where the frame changes (5 % of the pixels, by 0.5): the plain mean
    is 0.5 x 0.05; with change_weight w the changing pixels count 1 + w times: 0.5 x 0.05 (1 + w) / (1 + 0.05 w)."""
    from gvf.policies.predictor import frame_loss

    previous = torch.zeros(2, 3, 3, 10, 20)
    target = previous.clone()
    target[:, :, :, 0, :10] = 0.5  # 10 of the 200 pixels: 5 %
    assert torch.isclose(frame_loss(previous, target, previous), torch.tensor(0.5 * 0.05))
    assert torch.isclose(frame_loss(previous, target, previous, change_weight=4.0), torch.tensor(0.5 * 0.05 * 5 / 1.2))
    assert torch.isclose(frame_loss(previous, target, previous, "l2", 4.0), torch.tensor(0.25 * 0.05 * 5 / 1.2))
    with pytest.raises(ValueError, match="change_weight must be >= 0"):
        PredictorConfig.preset("tiny", change_weight=-1.0)

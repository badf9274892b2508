"""The action proposal model: mixture likelihood, batched sampling, overfitting, checkpoints, CLI, on-policy data."""

import dataclasses
import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest
import torch

from conftest import GVF, collect_json, refuse_here, run_gvf
from gvf_data.constants import IMAGE_KEY, INTENDED_KEY
from gvf_data.dataset import episode_infos, open_dataset
from gvf.pipelines.train_proposal import load_episodes, sample_windows, validation_nll, window_batch, window_counts
from gvf.pipelines.training import images_tensor
from gvf.policies.factory import PROPOSERS, load_model
from gvf.policies.proposal import PAD_KEY, ProposalConfig, ProposalPolicy


def make_policy(k=3, seed=0, **kw):
    torch.manual_seed(seed)
    return ProposalPolicy(ProposalConfig(device="cpu", num_components=k, push_to_hub=False, **kw)).eval()


def batch(b=2, t=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {IMAGE_KEY: torch.rand(b, 3, 48, 64, generator=g), "observation.state": torch.randn(b, 5, generator=g),
            "action": 0.02 * torch.randn(b, t, 4, generator=g)}


def test_mixture_log_likelihood_equals_a_direct_reference():
    policy = make_policy(k=4)
    out = torch.randn(6, 4 + 2 * 4 * 4, dtype=torch.float32)
    x = torch.randn(6, 4)
    got = policy.mixture(out).log_prob(x).numpy()
    logits, mean, log_std = (t.numpy() for t in out.split([4, 16, 16], dim=-1))
    mean, std = mean.reshape(6, 4, 4), np.log1p(np.exp(log_std.reshape(6, 4, 4))) + policy.config.min_std
    log_w = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    comp = (-0.5 * ((x.numpy()[:, None] - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)).sum(-1)  # (6, K)
    ref = np.log(np.exp(log_w + comp).sum(-1))
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)


def test_forward_nll_is_the_teacher_forced_sum():
    policy = make_policy()
    b = batch()
    loss, out = policy(b)
    dists = policy.distributions(b)
    a = (b["action"] - policy.norm.action_mean) / policy.norm.action_std
    manual = -torch.stack([d.log_prob(a[:, t]) for t, d in enumerate(dists)], 1).mean() + torch.log(policy.norm.action_std).sum()
    assert loss.item() == pytest.approx(manual.item(), rel=1e-6) and out["nll"] == pytest.approx(loss.item())


def test_a_prefix_is_fed_as_in_training_and_the_samples_continue_it():
    """sample(prefix=...) teacher-forces the given actions, then each sample draws from the mixtures that training's
    unroll gives after the prefix and the samples before it (same noise, same draws)."""
    policy = make_policy(pose_input=True, points_input=True)
    b = batch(b=1, t=6)
    prefix, m = b["action"][:, :4], 3
    g = torch.Generator().manual_seed(4)
    noise = (torch.rand(m, 2, generator=g), torch.randn(m, 2, 4, generator=g))
    seqs = policy.sample(b, m, horizon=2, noise=noise, prefix=prefix)[0]  # (M, 2, A)
    assert not torch.allclose(seqs[0], seqs[1])
    with pytest.raises(ValueError, match="without plan modes"):
        make_policy(plan_modes=2).sample(b, m, horizon=2, prefix=prefix)
    for i in range(m):
        dists = policy.distributions({**b, "action": torch.cat([prefix, seqs[i:i + 1]], 1)})  # teacher-forced, 6 steps
        for t in range(2):
            drawn = policy.norm.unaction(policy._draw(dists[4 + t], noise[0][i:i + 1, t], noise[1][i:i + 1, t]))
            torch.testing.assert_close(seqs[i, t], drawn[0], atol=1e-6, rtol=1e-5)


def test_dart_labels_are_the_intended_actions_after_the_executed_ones():
    """With INTENDED_KEY (DART demos) the NLL scores the demonstrator's intended actions, each given the executed actions
    (and so the commanded pose) before it: the inputs a sample's own actions are at sampling time."""
    policy = make_policy(pose_input=True)
    b = batch()
    intended = b["action"] + 0.01 * torch.randn(b["action"].shape, generator=torch.Generator().manual_seed(1))
    loss, _ = policy({**b, INTENDED_KEY: intended})
    dists = policy.distributions(b)  # teacher-forced on the executed actions
    a = (intended - policy.norm.action_mean) / policy.norm.action_std
    manual = -torch.stack([d.log_prob(a[:, t]) for t, d in enumerate(dists)], 1).mean() + torch.log(policy.norm.action_std).sum()
    assert loss.item() == pytest.approx(manual.item(), rel=1e-6)
    assert abs(loss.item() - policy(b)[0].item()) > 1e-4, "the labels changed the NLL"


def test_dart_demos_train_on_their_intended_actions(tmp_path):
    """A DART dataset's windows carry the intended actions as labels beside the executed ones; a plain demo dataset's
    episodes label themselves with what they executed when the two are trained together."""
    dart, plain = tmp_path / "dart", tmp_path / "plain"
    collect_json("--source", "demo_dart", "--episodes", 2, "--root", dart, "--seed", 1)
    collect_json("--source", "demo", "--episodes", 1, "--root", plain, "--seed", 1)
    ep = load_episodes((dart, plain), min_length=10)
    n_dart = int(ep.ends[ep.source == 0].max())
    assert (ep.intended[:n_dart] != ep.action[:n_dart]).any(axis=1).mean() > 0.2
    assert np.array_equal(ep.intended[n_dart:], ep.action[n_dart:])
    out = window_batch(ep, ep.starts[:1], ep.ends[:1] - 1, 10, False, "cpu")
    np.testing.assert_array_equal(out[INTENDED_KEY][0].numpy(), ep.intended[ep.starts[0]:ep.starts[0] + 10])
    np.testing.assert_array_equal(out["action"][0].numpy(), ep.action[ep.starts[0]:ep.starts[0] + 10])
    assert load_episodes((plain,), min_length=10).intended is None


def test_batched_sampling_matches_single_rollouts():
    policy = make_policy(k=5)
    b = batch(b=1)
    m, t = 7, 10
    g = torch.Generator().manual_seed(3)
    noise = (torch.rand(m, t, generator=g), torch.randn(m, t, 4, generator=g))
    many = policy.sample(b, m, noise=noise)[0]  # (M, T, A)
    for k in range(m):
        one = policy.sample(b, 1, noise=(noise[0][k:k + 1], noise[1][k:k + 1]))[0, 0]
        torch.testing.assert_close(many[k], one, rtol=1e-5, atol=1e-6)
    a = policy.sample(b, m, generator=torch.Generator().manual_seed(9))
    c = policy.sample(b, m, generator=torch.Generator().manual_seed(9))
    assert torch.equal(a, c) and not torch.allclose(a[0, 0], a[0, 1])
    cold = policy.sample(b, 200, temperature=0.01, generator=torch.Generator().manual_seed(1))
    hot = policy.sample(b, 200, temperature=1.0, generator=torch.Generator().manual_seed(1))
    assert cold[0, :, 0].std() < hot[0, :, 0].std(), "a low temperature concentrates the samples"


def test_a_mode_temperature_sets_the_weights_apart_from_the_widths():
    policy = make_policy(k=4)
    out = torch.randn(3, 4 + 2 * 4 * 4, generator=torch.Generator().manual_seed(0))
    both, split = policy.mixture(out, 0.5), policy.mixture(out, 0.5, mode_temperature=1.0)
    model = policy.mixture(out)
    torch.testing.assert_close(split.mixture_distribution.probs, model.mixture_distribution.probs)  # the model's weights
    torch.testing.assert_close(split.component_distribution.stddev, both.component_distribution.stddev)  # widths at 0.5
    assert not torch.allclose(both.mixture_distribution.probs, model.mixture_distribution.probs)
    torch.testing.assert_close(policy.mixture(out, 0.5, mode_temperature=0.5).log_prob(out[:, :4]), both.log_prob(out[:, :4]))
    b, g = batch(b=1), torch.Generator().manual_seed(2)
    noise = (torch.rand(5, 10, generator=g), torch.randn(5, 10, 4, generator=g))
    assert torch.equal(policy.sample(b, 5, temperature=0.5, noise=noise),
                       policy.sample(b, 5, temperature=0.5, mode_temperature=0.5, noise=noise))
    assert not torch.equal(policy.sample(b, 5, temperature=0.5, noise=noise),
                           policy.sample(b, 5, temperature=0.5, mode_temperature=2.0, noise=noise))


def test_plan_modes_train_the_exact_marginal_and_each_sample_keeps_one_mode():
    """With Z sequence-level modes the NLL is -log sum_z p(z | I_1, s_1) prod_t p(a_t | a_<t, z) per real step (checked
    against each mode's teacher-forced mixtures, padding left out); a sample draws its mode once, from the last column
    of its uniform noise, and keeps it for the whole sequence; the paper's model has no mode parameters."""
    z, t = 3, 6
    policy = make_policy(k=2, plan_modes=z)
    b = {**batch(b=4, t=t), PAD_KEY: torch.zeros(4, t, dtype=torch.bool)}
    b[PAD_KEY][1, 4:] = True  # window 1 ran past its episode's end after 4 steps
    real = (~b[PAD_KEY]).float()
    a = policy.norm.action(b["action"])
    prior = policy.mode_prior(policy.encode(b)[1]).log_softmax(-1)  # (B, Z)
    per_mode = []
    for m in range(z):
        dists = policy.distributions(b, mode=torch.full((4,), m))
        log_p = torch.stack([d.log_prob(a[:, s]) for s, d in enumerate(dists)], 1) - torch.log(policy.norm.action_std).sum()
        per_mode.append((log_p * real).sum(-1) + prior[:, m])  # (B,)
    manual = -torch.logsumexp(torch.stack(per_mode), 0).sum() / real.sum()
    loss, out = policy(b)
    assert loss.item() == pytest.approx(manual.item(), rel=1e-5) and out["nll"] == pytest.approx(loss.item())
    with pytest.raises(ValueError, match="give mode"):
        policy.distributions(b)
    # Sampling: the noise contract holds with the mode's column; a prior that is sure of mode 2 plays mode 2's
    # embedding, whatever the rest of the table holds.
    one, g = batch(b=1, t=t), torch.Generator().manual_seed(4)
    noise = (torch.rand(5, t + 1, generator=g), torch.randn(5, t, 4, generator=g))
    many = policy.sample(one, 5, horizon=t, noise=noise)[0]
    for k in range(5):
        torch.testing.assert_close(many[k], policy.sample(one, 1, horizon=t, noise=(noise[0][k:k + 1], noise[1][k:k + 1]))[0, 0])
    with torch.no_grad():
        policy.mode_head.bias.copy_(torch.tensor([0.0, 0.0, 100.0]))
        sure = policy.sample(one, 5, horizon=t, noise=noise)
        policy.mode_head.bias.copy_(torch.tensor([100.0, 0.0, 0.0]))
        other = policy.sample(one, 5, horizon=t, noise=noise)
        policy.mode_embed.weight[:] = policy.mode_embed.weight[2].clone()
        policy.mode_head.bias.zero_()
        torch.testing.assert_close(policy.sample(one, 5, horizon=t, noise=noise), sure)  # every row mode 2's: the same samples
    assert not torch.allclose(sure, other)
    with pytest.raises(ValueError, match="needs 7 columns"):
        policy.sample(one, 5, horizon=t, noise=(noise[0][:, :t], noise[1]))
    assert not any("mode" in name for name in make_policy(k=2).state_dict())
    with pytest.raises(ValueError, match="plan_modes must be >= 1"):
        ProposalConfig(plan_modes=0, push_to_hub=False)


@pytest.mark.parametrize("inputs", [dict(pose_input=True), dict(points_input=True), dict(pose_input=True, points_input=True)])
def test_step_inputs_are_the_same_in_sampling_and_in_training(inputs):
    """Each later step reads s_1 + the actions so far (pose_input) and the first frame's feature points (points_input):
    a noise-free one-component sample (every action the mean of its step) must be the teacher-forced means of itself."""
    policy = make_policy(k=1, **inputs)
    policy.norm.state_std.fill_(0.1)
    policy.norm.action_std.fill_(0.02)
    b = batch(b=2, t=6)
    t = 6
    zero = (torch.full((2, t), 0.5), torch.zeros(2, t, 4))
    sampled = policy.sample(b, 1, horizon=t, noise=zero)[:, 0]  # (B, T, A) data units
    means = torch.stack([d.component_distribution.base_dist.loc[:, 0] for d in policy.distributions({**b, "action": sampled})], 1)
    torch.testing.assert_close(policy.norm.unaction(means), sampled, rtol=1e-5, atol=1e-6)
    assert policy.g_a.in_features == 4 + 4 * inputs.get("pose_input", False) + 64 * inputs.get("points_input", False)


def test_the_pose_and_the_feature_points_each_change_a_step():
    """One step from the same LSTM state and previous action: with the pose 3 cm apart, or with the first frame's
    feature points moved, another proposal; the paper's model has neither input."""
    policy = make_policy(k=1, pose_input=True, points_input=True)
    policy.norm.state_std.fill_(0.1)
    b = batch(b=2, t=6)
    points, embed = policy.encode(b)
    hc = policy.start(embed)
    pose, prev = b["observation.state"][:, :4], torch.zeros(2, 4)
    mean = lambda **kw: policy.step(prev, hc, **{"pose": pose, "points": points, **kw})[0].component_distribution.base_dist.loc
    here = mean()
    assert (here - mean(pose=pose + torch.tensor([0.03, 0, 0, 0]))).abs().max() > 1e-3
    assert (here - mean(points=points + 0.2)).abs().max() > 1e-3
    assert make_policy(k=1).g_a.in_features == 4
    with pytest.raises(ValueError, match="action_dim .* must be <= state_dim"):
        ProposalConfig(pose_input=True, state_dim=3, action_dim=4, push_to_hub=False)


@pytest.mark.parametrize("kernel", [3, 5])
def test_the_encoder_sees_three_half_kernels_around_each_pixel(kernel):
    """Three k x k convs see a (3(k - 1) + 1)-pixel square: 7 px for the paper's 3, 13 px for 5."""
    policy = make_policy(k=1, conv_kernel=kernel)
    image = torch.rand(1, 3, 48, 64, generator=torch.Generator().manual_seed(0))
    poked = image.clone()
    poked[0, :, 24, 32] += 0.5
    change = (policy.encoder.convs(poked) - policy.encoder.convs(image)).abs().amax(dim=(0, 1))  # (H, W)
    reach = 3 * (kernel // 2)
    rows, cols = torch.nonzero(change > 0, as_tuple=True)
    assert rows.min() == 24 - reach and rows.max() == 24 + reach and cols.min() == 32 - reach and cols.max() == 32 + reach


def test_a_learned_temperature_starts_as_the_fixed_soft_argmax_and_sharpens_it_towards_the_peak():
    fixed, learned = make_policy(k=1), make_policy(k=1, point_temperature=True)
    assert fixed.encoder.points.log_temperature is None and "encoder.points.log_temperature" not in fixed.state_dict()
    image = torch.rand(2, 3, 48, 64, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(learned.encoder(image), fixed.encoder(image))  # same weights, temperature 1: the same points
    maps = torch.zeros(1, 1, 48, 64)
    maps[0, 0, 12, 48] = 3.0  # one peak, of the size batch norm + ReLU give, at x = 48 of 0..63, y = 12 of 0..47
    peak = torch.tensor([2 * 48 / 63 - 1, 2 * 12 / 47 - 1])
    soft = learned.encoder.points(maps)[0]
    assert (soft - peak).abs().min() > 0.3  # temperature 1: the flat rest of the map pulls the point to the centre
    with torch.no_grad():
        learned.encoder.points.log_temperature.fill_(np.log(0.2))
    torch.testing.assert_close(learned.encoder.points(maps)[0], peak, atol=1e-3, rtol=0)
    assert learned.encoder.points.log_temperature in set(learned.get_optim_params())  # trained with the rest


def test_overfits_a_tiny_demo_set(tiny_demo_dataset):
    ep = load_episodes((tiny_demo_dataset,), 10)
    policy = make_policy(k=5)
    policy.set_normalization(ep.stats)
    policy.train()
    before = validation_nll(policy, ep, 10, False, "cpu")
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    for _ in range(150):
        loss, _ = policy(sample_windows(ep, rng, 8, 10, False, "cpu"))
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = validation_nll(policy, ep, 10, False, "cpu")
    assert after < before - 4.0 and after < -8.0, (before, after)


def test_a_window_longer_than_its_episode_is_padded_and_masked(tiny_demo_dataset):
    """Every demo is learnt whole: a window past the episode's end repeats its last action there, marks those steps as
    padding, and the NLL is exactly that of the real steps (the padding, after them, cannot change them: causal)."""
    ep = load_episodes((tiny_demo_dataset,), 1)
    lengths = ep.ends - ep.starts
    horizon = int(lengths.max()) + 5  # longer than every episode
    policy = make_policy(k=3)
    policy.set_normalization(ep.stats)
    sampled = sample_windows(ep, np.random.default_rng(0), 6, horizon, False, "cpu")
    firsts = images_tensor(ep.images[ep.starts], "cpu")  # (E, 3, H, W)
    assert all((firsts == img).flatten(1).all(1).any() for img in sampled[IMAGE_KEY]), "such a window starts at the first frame"
    k = min(6, len(ep.starts))
    windows = window_batch(ep, ep.starts[:k], ep.ends[:k] - 1, horizon, False, "cpu")
    pad = windows[PAD_KEY].numpy()  # (B, T)
    for i in range(k):
        n, s = int(lengths[i]), int(ep.starts[i])
        assert not pad[i, :n].any() and pad[i, n:].all()
        np.testing.assert_array_equal(windows["action"][i, :n].numpy(), ep.action[s:s + n])
        np.testing.assert_array_equal(windows["action"][i, n:].numpy(), np.repeat(ep.action[s + n - 1][None], horizon - n, 0))
    loss, _ = policy(windows)
    dists = policy.distributions(windows)
    a = policy.norm.action(windows["action"])
    nll = -torch.stack([d.log_prob(a[:, t]) for t, d in enumerate(dists)], 1) + torch.log(policy.norm.action_std).sum()
    real = ~windows[PAD_KEY]
    assert loss.item() == pytest.approx(nll[real].mean().item(), rel=1e-6)
    one = {key: v[:1, : int(real[0].sum())] if key in ("action", PAD_KEY) else v[:1] for key, v in windows.items()}  # unpadded
    first = -torch.stack([d.log_prob(policy.norm.action(one["action"])[:, t]) for t, d in enumerate(policy.distributions(one))], 1)
    torch.testing.assert_close(first[0] + torch.log(policy.norm.action_std).sum(), nll[0, real[0]], rtol=1e-5, atol=1e-5)
    assert np.isfinite(validation_nll(policy, ep, horizon, False, "cpu"))


def test_every_start_draws_windows_from_every_frame_and_pads_the_late_ones(tiny_demo_dataset):
    """--every-start: a window may start at any frame of a demo (the late ones padded past its end), where by default a
    window as long as the demo starts only at its first frame; the held-out NLL is taken over the same windows."""
    ep = load_episodes((tiny_demo_dataset,), 1)
    lengths = ep.ends - ep.starts
    horizon = int(lengths.min()) - 2  # about a whole demo: 1-3 starts each by default
    np.testing.assert_array_equal(window_counts(ep, horizon), lengths - horizon + 1)
    np.testing.assert_array_equal(window_counts(ep, horizon, every_start=True), lengths)
    rng = np.random.default_rng(0)
    frame_of = lambda b: [int(np.flatnonzero((images_tensor(ep.images, "cpu") == img).flatten(1).all(1))[0]) for img in b[IMAGE_KEY]]
    default = frame_of(sample_windows(ep, rng, 64, horizon, False, "cpu"))
    every = frame_of(sample_windows(ep, rng, 64, horizon, False, "cpu", early_share=0.0))
    mixed = frame_of(sample_windows(ep, rng, 400, horizon, False, "cpu", early_share=0.5))
    offset = lambda frames: np.array([f - int(ep.starts[np.searchsorted(ep.ends, f, side="right")]) for f in frames])
    assert max(offset(default)) <= int(lengths.max() - horizon) and max(offset(every)) > int(lengths.max() - horizon)
    # --early-share 0.5: half drawn as by default, the rest uniform over every frame (a few of those early too)
    length_of = lambda frames: np.array([int(lengths[np.searchsorted(ep.ends, f, side="right")]) for f in frames])
    early = np.mean(offset(mixed) <= length_of(mixed) - horizon)
    want = 0.5 + 0.5 * np.mean((lengths - horizon + 1) / lengths)
    assert abs(early - want) < 4 * np.sqrt(want * (1 - want) / 400), (early, want)
    late = window_batch(ep, ep.ends[:1] - 2, ep.ends[:1] - 1, horizon, False, "cpu")  # starts 2 frames before the end
    assert late[PAD_KEY][0].tolist() == [False, False] + [True] * (horizon - 2)
    policy = make_policy(k=3)
    policy.set_normalization(ep.stats)
    assert validation_nll(policy, ep, horizon, False, "cpu") != validation_nll(policy, ep, horizon, False, "cpu", every_start=True)


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path):
    policy = make_policy(k=3, seed=4)
    policy.set_normalization({"observation.state": {"mean": [0.1] * 5, "std": [0.2] * 5},
                              "action": {"mean": [0.0, 0.01, -0.01, 0.0], "std": [0.02] * 4}})
    policy.save_pretrained(tmp_path / "pm")
    assert {p.name for p in (tmp_path / "pm").iterdir()} == {"config.json", "model.safetensors"}
    assert json.loads((tmp_path / "pm" / "config.json").read_text())["type"] == "gvf_proposal"
    loaded = load_model(tmp_path / "pm", PROPOSERS)
    b = batch()
    torch.testing.assert_close(loaded(b)[0], policy(b)[0])
    g1, g2 = torch.Generator().manual_seed(2), torch.Generator().manual_seed(2)
    assert torch.equal(loaded.sample(b, 4, generator=g1), policy.sample(b, 4, generator=g2))
    torch.testing.assert_close(loaded.norm.action_std, policy.norm.action_std)


def test_cli_trains_resumes_and_refuses(tiny_demo_dataset, tmp_path):
    out = tmp_path / "prop"
    info = json.loads(run_gvf("train", "proposal", "--dataset", tiny_demo_dataset, "--out", out, "--steps", 6,
                              "--save-every", 3, "--batch-size", 4, "--json").stdout)
    assert info["saves"] == 2 and info["resumed_from"] is None and np.isfinite(info["val_nll"])
    assert info["datasets"][0]["episodes"] == 3 and info["command"].startswith("gvf train proposal")
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["000003", "000006"]
    assert (out / "pretrained_model" / "model.safetensors").exists()
    # The record says on how many CPU threads the run summed (one under xdist: conftest), since on another count the
    # sums split differently and the weights drift apart; told as many, the same seed is the same run, to the byte.
    assert info["threads"] == int(os.environ.get("OMP_NUM_THREADS") or torch.get_num_threads()) >= 1, "the record names its threads"
    twin = json.loads(run_gvf("train", "proposal", "--dataset", tiny_demo_dataset, "--out", tmp_path / "twin", "--steps", 6,
                              "--save-every", 3, "--batch-size", 4, "--json",
                              env={**os.environ, "OMP_NUM_THREADS": str(info["threads"])}).stdout)
    assert twin["threads"] == info["threads"] and twin["val_nll"] == info["val_nll"]
    assert ((tmp_path / "twin" / "pretrained_model" / "model.safetensors").read_bytes()
            == (out / "pretrained_model" / "model.safetensors").read_bytes())
    again = refuse_here("train", "proposal", "--dataset", tiny_demo_dataset, "--out", out, "--steps", 6)
    assert again.returncode == 2 and "--resume" in again.stderr
    changed = refuse_here("train", "proposal", "--dataset", tiny_demo_dataset, "--out", out, "--steps", 9, "--save-every", 3,
                          "--batch-size", 4, "--window", 12, "--resume")
    assert changed.returncode == 2 and "other settings (window: 24 -> 12)" in changed.stderr, changed.stderr
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["000003", "000006"], "nothing written by the refusal"
    info = json.loads(run_gvf("train", "proposal", "--dataset", tiny_demo_dataset, "--out", out, "--steps", 9,
                              "--save-every", 3, "--batch-size", 4, "--resume", "--json").stdout)
    assert info["resumed_from"] == 6 and info["saves"] == 3
    # A finished run averaged after the fact: no step left, the final model is the mean of the checkpoints 6 and 9.
    from safetensors.torch import load_file
    from gvf.pipelines.train_proposal import TrainConfig, train

    info = train(TrainConfig(datasets=(tiny_demo_dataset,), out=out, steps=9, save_every=3, batch_size=4, resume=True, average_from=6))
    assert info["averaged_steps"] == [6, 9] and info["average_from"] == 6 and info["resumed_from"] == 9
    six, nine, final = (load_file(p / "model.safetensors") for p in (out / "checkpoints" / "000006" / "pretrained_model",
                                                                    out / "checkpoints" / "000009" / "pretrained_model",
                                                                    out / "pretrained_model"))
    conv = next(k for k in final if k.endswith("weight") and final[k].dim() == 4)
    assert not torch.equal(six[conv], nine[conv]) and torch.allclose(final[conv], (six[conv] + nine[conv]) / 2, atol=1e-6)
    assert all(torch.allclose(final[k], (six[k] + nine[k]) / 2, atol=1e-6) for k in final if final[k].is_floating_point())
    assert json.loads((out / "pretrained_model" / "train_info.json").read_text())["averaged_steps"] == [6, 9]
    bad = refuse_here("train", "proposal", "--dataset", tiny_demo_dataset, "--out", out, "--steps", 9, "--save-every", 3,
                      "--resume", "--average-from", 7)
    assert bad.returncode == 2 and "--average-from must leave at least two checkpoints" in bad.stderr and "got 7" in bad.stderr
    assert load_file(out / "pretrained_model" / "model.safetensors")[conv].equal(final[conv]), "the refusal wrote nothing"
    bad = run_gvf("train", "proposal", "--dataset", tmp_path / "nope", "--out", tmp_path / "x", check=False)
    assert bad.returncode == 2 and "holds no LeRobot dataset" in bad.stderr and not (tmp_path / "x").exists()
    bad = refuse_here("train", "world_model", "--dataset", tiny_demo_dataset, "--out", tmp_path / "x")
    assert bad.returncode == 2 and "No such command 'world_model'" in bad.stderr and not (tmp_path / "x").exists()
    refused = {  # option values -> what the error says (TrainConfig.__post_init__'s checks, reached through the derived options)
        ("--window", 0): "--window must be a positive number of actions",
        ("--grasp-weight", -1): "--grasp-weight must be >= 0",
        ("--preset", "tiny"): "unknown proposal preset 'tiny'; valid presets: recipe, paper",
        ("--conv-kernel", 4): "--conv-kernel must be an odd number of pixels",
        ("--pixels-input", "goal"): "--pixels-input must be one of none, designated, task",
        ("--early-share", 1.5): "--early-share must be in [0, 1] (1 = only whole windows, the paper's)",
        ("--pixels-input", "none", "--table-offsets"): "add --pixels-input designated|task and --pose-input",
        ("--shift", 4): "No such option: --shift",  # a lever that did not help: gone from the product
        ("--loss", "l1"): "No such option: --loss",  # the predictor's
    }
    for given, says in refused.items():
        bad = refuse_here("train", "proposal", "--dataset", tiny_demo_dataset, "--out", tmp_path / "x", *given)
        assert bad.returncode == 2 and says in " ".join(bad.stderr.split()), (given, bad.stderr)
        assert not (tmp_path / "x").exists()
    bad = refuse_here("train", "predictor", "--dataset", tiny_demo_dataset, "--out", tmp_path / "x", "--pose-input")
    assert bad.returncode == 2 and "No such option: --pose-input" in bad.stderr
    info = json.loads(run_gvf("train", "proposal", "--dataset", tiny_demo_dataset, "--out", tmp_path / "given", "--steps", 3,
                              "--batch-size", 4, "--grasp-weight", 1, "--no-pose-input", "--points-input", "--conv-kernel", 3,
                              "--pixels-input", "designated", "--no-table-offsets", "--early-share", 0.25, "--json").stdout)
    assert info["grasp_weight"] == 1 and info["early_share"] == 0.25 and np.isfinite(info["val_nll"])
    assert info["pose_input"] is False and info["points_input"] is True and info["conv_kernel"] == 3
    reloaded = load_model(tmp_path / "given", PROPOSERS)
    assert not reloaded.config.pose_input and reloaded.config.points_input and reloaded.encoder.convs[0].kernel_size == (3, 3)
    assert 1 <= info["point_spread_positions"] <= info["point_spread_of"] == 48 * 64
    assert info["grasp_point_cm"] > 0 and info["grasp_point_cm_constant"] > 0, "the held-out demo's grasp point, read and guessed"
    assert info["pixels_input"] == reloaded.config.pixels_input == "designated"
    assert info["table_offsets"] is reloaded.config.table_offsets is False
    info = json.loads(run_gvf("train", "proposal", "--dataset", tiny_demo_dataset, "--out", tmp_path / "offsets", "--steps", 2,
                              "--batch-size", 4, "--json").stdout)
    reloaded = load_model(tmp_path / "offsets", PROPOSERS)
    assert info["table_offsets"] is reloaded.config.table_offsets is True
    assert torch.allclose(reloaded.table_ray.pos, torch.tensor([0.0, -0.48, 0.56])), "the scene's camera, saved with the weights"


def test_a_resume_with_no_step_left_reports_the_nll_of_the_last_step_not_its_total_loss(tiny_demo_dataset, tmp_path):
    from gvf.pipelines.train_proposal import TrainConfig, train

    cfg = TrainConfig(datasets=(tiny_demo_dataset,), out=tmp_path / "prop", steps=3, batch_size=4, grasp_weight=1.0)
    info = train(cfg)
    last = torch.load(cfg.out / "checkpoints" / "000003" / "training_state.pt", weights_only=False)["last"]
    assert last["nll"] == pytest.approx(info["train_nll"], abs=1e-4), "the checkpoint keeps the step's terms"
    assert last["loss"] == pytest.approx(last["nll"] + last["grasp"], rel=1e-4) and last["grasp"] > 0.01
    again = train(dataclasses.replace(cfg, resume=True))  # nothing left to run: the figures come from the checkpoint
    assert again["resumed_from"] == 3 and again["train_nll"] == info["train_nll"], (again["train_nll"], last)


def test_killed_training_resumes_from_its_last_checkpoint(tiny_demo_dataset, tmp_path):
    out = tmp_path / "killed"
    args = ["train", "proposal", "--dataset", str(tiny_demo_dataset), "--out", str(out), "--steps", "400",
            "--save-every", "10", "--batch-size", "4"]
    proc = subprocess.Popen([GVF, *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while not (out / "checkpoints" / "000020").exists():
        assert proc.poll() is None and time.time() - t0 < 300
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir() if not p.name.startswith("."))
    info = json.loads(run_gvf(*args[:-4], "--steps", "40", "--save-every", "10", "--batch-size", "4", "--resume", "--json").stdout)
    assert info["resumed_from"] == int(ckpts[-1]) >= 20 and info["steps"] == 40
    assert (out / "checkpoints" / "000040" / "pretrained_model" / "model.safetensors").exists()


def test_imitation_and_on_policy_collection(tiny_demo_dataset, tmp_path):
    imit = json.loads(run_gvf("train", "imitation", "--dataset", tiny_demo_dataset, "--out", tmp_path / "imit",
                              "--steps", 3, "--batch-size", 4, "--json").stdout)
    assert imit["kind"] == "imitation"
    assert json.loads((tmp_path / "imit" / "pretrained_model" / "config.json").read_text())["type"] == "gvf_imitation"
    prop = tmp_path / "prop"
    run_gvf("train", "proposal", "--dataset", tiny_demo_dataset, "--out", prop, "--steps", 3, "--batch-size", 4)
    s = collect_json("--source", "proposal", "--policy", prop, "--episodes", 2, "--steps", 12, "--root", tmp_path / "onp")
    ds = open_dataset(tmp_path / "onp")
    assert ds.num_episodes == 2 and len(ds) == 24 and s["success_rate"] is not None
    assert all(i["source"] == "proposal" and i["tools"] for i in episode_infos(tmp_path / "onp"))
    collect_json("--source", "proposal", "--policy", prop, "--episodes", 2, "--steps", 12, "--root", tmp_path / "onp2")
    a, b = open_dataset(tmp_path / "onp"), open_dataset(tmp_path / "onp2")
    assert torch.equal(a[5]["action"], b[5]["action"]), "on-policy data are reproducible from the seed"
    told = tmp_path / "told"  # a model that reads the task's pixels acts on-policy too: the scene's task gives them
    from gvf.pipelines.train_proposal import TrainConfig, train  # (trained here: the command trained twice above)

    train(TrainConfig(datasets=(tiny_demo_dataset,), out=told, steps=3, batch_size=4, pixels_input="task"))
    collect_json("--source", "proposal", "--policy", told, "--episodes", 1, "--steps", 12, "--root", tmp_path / "onp3")
    assert np.isfinite(open_dataset(tmp_path / "onp3").hf_dataset.with_format("numpy")[:]["action"]).all()
    missing = refuse_here("collect", "--source", "proposal", "--episodes", 1, "--root", tmp_path / "z")
    assert missing.returncode == 2 and "--policy CKPT is required" in missing.stderr and not (tmp_path / "z").exists()


def test_chunk_agent_plays_a_sampled_chunk_then_samples_again_from_the_new_frame():
    from types import SimpleNamespace

    from gvf.policies.proposal import ChunkAgent, observation_batch

    model = make_policy(horizon=4)
    frames = [np.random.default_rng(k).integers(0, 255, (48, 64, 3), dtype=np.uint8) for k in range(2)]
    state = np.zeros(5, np.float32)
    agent = ChunkAgent(model, np.random.default_rng(7))
    played, draws = [], []
    for t in range(8):
        draws.append(model.draws_next)
        played.append(agent.act(SimpleNamespace(image=frames[0 if t < 4 else 1], state=state)))
    assert draws == [True, False, False, False] * 2, "a new chunk every 4 steps, and draws_next says when"
    gen = torch.Generator().manual_seed(int(np.random.default_rng(7).integers(2**62)))
    first = model.sample(observation_batch(frames[0], state), 1, generator=gen)[0, 0].numpy()
    second = model.sample(observation_batch(frames[1], state), 1, generator=gen)[0, 0].numpy()
    assert np.array_equal(np.stack(played[:4]), first), "the chunk is played out as sampled"
    assert np.array_equal(np.stack(played[4:]), second), "then a new chunk from the frame of that step"
    again = ChunkAgent(model, np.random.default_rng(7))  # a new episode: no chunk left over, same seed same actions
    assert np.array_equal(again.act(SimpleNamespace(image=frames[0], state=state)), played[0])


def test_a_non_finite_loss_stops_training_before_it_reaches_the_weights_or_a_checkpoint(tmp_path):
    from gvf.pipelines.training import fit, last_checkpoint

    policy, b = make_policy(), batch()

    def loss_fn(step):
        loss, parts = policy(b)
        return (loss * float("nan") if step == 3 else loss), parts

    with pytest.raises(FloatingPointError, match="at step 3"):
        fit(policy, tmp_path, steps=6, save_every=2, rng=np.random.default_rng(0), info={"datasets": []}, loss_fn=loss_fn)
    assert last_checkpoint(tmp_path).name.endswith("2"), "the step-2 checkpoint is the last"
    assert all(torch.isfinite(p).all() for p in policy.parameters()), "the NaN step never reached the weights"


def test_grasp_labels_are_the_state_at_the_first_close_up_to_it_and_none_after():
    from gvf.pipelines.train_proposal import grasp_labels
    from gvf.pipelines.training import Episodes

    state = np.zeros((9, 5), np.float32)
    state[:, 4] = 0.09  # open
    state[:, 0] = np.arange(9)  # x tells the frames apart
    state[:, 3] = -np.arange(9)
    state[3:5, 4] = 0.022  # episode 0 (frames 0-4) closes at frame 3; episode 1 (frames 5-8) never closes
    ep = Episodes(np.zeros((9, 2, 2, 3), np.uint8), state, np.zeros((9, 4), np.float32), np.zeros((9, 1)), np.array([0, 5]),
                  np.array([5, 9]), np.zeros(2, int), np.arange(2), {}, [])
    labels = grasp_labels(ep)
    np.testing.assert_array_equal(labels[:4], np.tile([3, 0, -3], (4, 1)))
    assert np.isnan(labels[4:]).all(), "after the grasp the tool has moved, and an episode that never closes has no label"


@pytest.mark.parametrize("head", ["grasp", "pile"])
def test_an_auxiliary_head_learns_where_a_square_lies_and_nan_labels_never_reach_the_weights(tmp_path, head):
    """Each auxiliary head reads its own object's place from the feature points (the grasp head a red square, the pile
    head a green one, both in the image); the grasp yaw comes back modulo 180 degrees."""
    policy = make_policy(grasp_weight=10.0, pile_weight=10.0, image_shape=(3, 24, 32), conv_channels=16, horizon=2).train()
    rng = np.random.default_rng(0)
    key = f"{head}_target"

    def squares(n):
        images, grasp, pile = torch.zeros(n, 3, 24, 32), torch.zeros(n, 3), torch.zeros(n, 2)
        for i in range(n):
            for channel, target in ((0, grasp), (1, pile)):
                y, x = rng.integers(2, 20), rng.integers(2, 28)
                images[i, channel, y:y + 3, x:x + 3] = 1.0
                target[i, :2] = torch.tensor([0.1 * (x - 15) / 13, 0.1 * (y - 11) / 9])  # x, y in metres
        grasp[:, 2] = 2.0  # yaw 2.0 rad
        return {**batch(n, t=2), IMAGE_KEY: images, "grasp_target": grasp, "pile_target": pile}

    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for step in range(300):
        b = squares(16)
        if step % 2:
            b[key][::2] = float("nan")  # unlabelled rows
        loss, parts = policy(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)
    test = squares(64)
    policy.eval()
    predict = policy.predict_grasp if head == "grasp" else policy.predict_pile
    pred = predict(test)
    err = (pred[:, :2] - test[key][:, :2]).norm(dim=-1).median()
    spread = (test[key][:, :2] - test[key][:, :2].mean(0)).norm(dim=-1).median()
    assert err < 0.25 * spread, (err, spread)
    if head == "grasp":
        assert torch.allclose(pred[:, 2], torch.full((64,), 2.0 - np.pi), atol=0.1), "2.0 rad is -1.14 modulo pi"
    assert {"grasp", "pile"} <= set(parts) and parts["nll"] != loss.item()
    policy.save_pretrained(tmp_path / "pm")
    loaded = load_model(tmp_path / "pm", PROPOSERS)
    assert torch.equal(predict.__func__(loaded, test), pred), "the head is saved with the model"
    assert not hasattr(make_policy(), f"{head}_head"), "without the loss the model is the paper's, parameter for parameter"
    with pytest.raises(ValueError, match=f"{head}_weight must be >= 0"):
        make_policy(**{f"{head}_weight": -1.0})


def test_pixel_coordinates_are_the_soft_argmax_frame_and_a_task_pixels_model_needs_them():
    from gvf.policies.proposal import PIXELS_KEY, pixel_coordinates

    corners = pixel_coordinates([[0, 0], [63, 47]], (48, 64))
    assert torch.allclose(corners, torch.zeros(2)), "the centroid of the two corner pixels is the image centre"
    assert torch.allclose(pixel_coordinates([[63, 0]], (48, 64)), torch.tensor([1.0, -1.0]))
    assert make_policy().task_pixels(np.zeros((3, 2))) is None, "the paper's model reads no pixels"
    policy = make_policy(pixels_input="task")
    with pytest.raises(ValueError, match="goals too"):
        policy.task_pixels(np.zeros((3, 2)))
    pixels = policy.task_pixels(np.array([[10.0, 5.0], [20.0, 15.0]]), np.array([[40.0, 30.0], [50.0, 40.0]]))
    np.testing.assert_allclose(pixels.numpy(), [[2 * 15 / 63 - 1, 2 * 10 / 47 - 1, 2 * 45 / 63 - 1, 2 * 35 / 47 - 1]], rtol=1e-6)
    b = batch(1)
    with pytest.raises(KeyError, match="reads the task's pixels"):
        policy.sample(b, 2)
    noise = (torch.rand(4, 10), torch.randn(4, 10, 4))
    one = policy.sample({**b, PIXELS_KEY: pixels}, 4, noise=noise)
    other = policy.sample({**b, PIXELS_KEY: -pixels}, 4, noise=noise)
    assert not torch.allclose(one, other), "the same noise, other pixels: other samples"
    with pytest.raises(ValueError, match="pixels_input must be one of none, designated, task"):
        make_policy(pixels_input="goal")


def fit_then_sample(policy, windows, steps: int, samples: int):
    """Adam on `windows(16)` batches for `steps`, then 16 test windows and `samples` near-greedy samples of each:
    (the test batch, (16, samples, T, A) sequences)."""
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(steps):
        loss, _ = policy(windows(16))
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    test = windows(16)
    return test, torch.cat([policy.sample({k: v[i:i + 1] for k, v in test.items()}, samples, temperature=0.01) for i in range(16)])


def test_a_pixels_model_learns_to_go_where_the_designated_pixels_say():
    """Blank images, so only the pixel input can tell: the first action is the designated centroid's coordinates."""
    from gvf.policies.proposal import PIXELS_KEY

    policy = make_policy(k=1, pixels_input="designated", horizon=2, points_input=True).train()
    policy.set_normalization({"observation.state": {"mean": [0.0] * 5, "std": [1.0] * 5},
                              "action": {"mean": [0.0] * 4, "std": [0.03] * 4}})
    gen = torch.Generator().manual_seed(0)

    def windows(n):
        pixels = 2 * torch.rand(n, 2, generator=gen) - 1  # (B, 2) in [-1, 1]
        action = torch.zeros(n, 2, 4)
        action[:, :, :2] = 0.03 * pixels[:, None]  # both steps go towards the pixel
        # (small blank images: nothing to see, and half the pixels of the 48 x 64 frames)
        return {IMAGE_KEY: torch.zeros(n, 3, 32, 48), "observation.state": torch.zeros(n, 5), "action": action, PIXELS_KEY: pixels}

    test, seqs = fit_then_sample(policy, windows, 300, 8)
    first = seqs[:, :, 0, :2].mean(1)  # (16, 2) the mean first step per window
    err = (first - test["action"][:, 0, :2]).norm(dim=-1).median()
    assert err < 0.2 * test["action"][:, 0, :2].norm(dim=-1).median(), err


def test_pixel_inputs_follow_the_designated_pieces_through_each_demo(tiny_demo_dataset):
    """The task's pixels as the planner gives them at each frame: the designated pieces' centroid where they lie then
    (at the first frame, the pixels the demo's task recorded), moving towards the goals' centroid, which stays put."""
    from gvf.pipelines.train_proposal import pixel_inputs
    from gvf.policies.proposal import pixel_coordinates

    ep = load_episodes((tiny_demo_dataset,), 1)
    pixels = pixel_inputs(ep, "task", (48, 64))
    for s, e, i in zip(ep.starts, ep.ends, ep.index):
        task = episode_infos(tiny_demo_dataset)[i]["task"]
        assert task["success"], "the fixture's demos solve their tasks"
        start, goal = (pixel_coordinates(task[k], (48, 64)).numpy() for k in ("designated_pixels", "goal_pixels"))
        np.testing.assert_allclose(pixels[s, :2], start, atol=1e-3)  # the recorded pixels are rounded to 0.01 px
        np.testing.assert_allclose(pixels[s:e, 2:], np.tile(goal, (e - s, 1)), rtol=1e-6)
        gap = np.linalg.norm(pixels[s:e, :2] - goal, axis=-1)  # (T,) designated centroid to goal centroid
        assert gap[-1] < 0.6 * gap[0], f"episode {i}: the pieces were pushed towards their goals ({gap[0]:.3f} -> {gap[-1]:.3f})"
    assert np.abs(pixels).max() <= 1 and np.ptp(pixels[ep.starts], axis=0).min() > 0, "in the image, and not all alike"
    np.testing.assert_array_equal(pixel_inputs(ep, "designated", (48, 64)), pixels[:, :2])




def test_sampling_near_the_grasp_keeps_the_samples_whose_first_descent_is_nearest_the_grasp_head():
    policy = make_policy(k=3, grasp_weight=1.0)
    with torch.no_grad():  # the head reads (x, y) = (0.03, -0.02), yaw 0, whatever the image
        policy.grasp_head.weight.zero_()
        policy.grasp_head.bias.copy_(torch.tensor([0.03, -0.02, 1.0, 0.0]))
    b = batch(b=1)
    b["observation.state"] = torch.tensor([[0.0, 0.0, 0.05, 0.3, 0.08]])
    limit, close, m, k = (0.05, 0.05, 0.05, 0.4), 0.0, 6, 5
    kept = policy.sample_near_grasp(b, m, k, close, limit, horizon=12, generator=torch.Generator().manual_seed(2))
    pool = policy.sample(b, m * k, horizon=12, generator=torch.Generator().manual_seed(2))[0].numpy()  # the same draws
    scores = []
    for seq in pool:  # the rule written out: the commanded pose, each action clipped, at its first step below `close`
        pose = np.array([0.0, 0.0, 0.05, 0.3]) + np.clip(seq, -np.array(limit), limit).cumsum(0)
        low = np.nonzero(pose[:, 2] < close)[0]
        if not len(low):
            scores.append(np.inf)
            continue
        gap = np.mod(pose[low[0], 3], np.pi)
        scores.append(100 * np.hypot(pose[low[0], 0] - 0.03, pose[low[0], 1] + 0.02) + np.degrees(min(gap, np.pi - gap)) / 10)
    scores = np.array(scores)
    assert np.isfinite(scores).sum() >= m and np.isinf(scores).any(), "the draw has descents and non-descents to tell apart"
    torch.testing.assert_close(kept[0], torch.as_tensor(pool[np.argsort(scores, kind="stable")[:m]]))
    assert np.sort(scores)[:m].mean() < np.median(scores[np.isfinite(scores)])
    torch.testing.assert_close(policy.sample_near_grasp(b, m, 1, close, limit, horizon=12, generator=torch.Generator().manual_seed(2)),
                               policy.sample(b, m, horizon=12, generator=torch.Generator().manual_seed(2)))
    with pytest.raises(ValueError, match="grasp head"):
        make_policy(k=3).sample_near_grasp(b, m, k, close, limit)
    with pytest.raises(ValueError, match="oversample must be >= 1"):
        policy.sample_near_grasp(b, m, 0, close, limit)


def test_the_planner_samples_near_the_grasp_when_asked():
    """VisualMPC with near_grasp = K hands CEM's iteration 0 exactly the proposal's near-grasp samples (real task, real
    MuJoCo, the sim oracle ranking), and MPCConfig refuses K < 1."""
    from gvf_data.env import TabletopEnv
    from gvf_data.tasks import get_task
    from gvf.policies.cem import CEMConfig
    from gvf.policies.mpc import MPCConfig, VisualMPC
    from gvf.policies.oracle_predictor import SimOraclePredictor
    from gvf.policies.proposal import observation_batch

    policy = make_policy(k=3, grasp_weight=1.0)
    with torch.no_grad():
        policy.grasp_head.weight.zero_()
        policy.grasp_head.bias.copy_(torch.tensor([0.03, -0.02, 1.0, 0.0]))
    task, env = get_task("seen_sweep_t_rake").instance(), TabletopEnv()
    obs = env.reset(task.layout, task.allowed_region)
    cfg = MPCConfig(CEMConfig(samples=8, horizon=6, iterations=1, elites=2, action_repeat=1), replan_every=6,
                    temperature=0.5, near_grasp=3)
    predictor = SimOraclePredictor(env)
    mpc = VisualMPC(task, env, np.random.default_rng(5), predictor, cfg, policy, record=True)
    mpc.act(obs)
    seed = int(np.random.default_rng(5).integers(2**62))  # VisualMPC's generator: the first draw of its rng
    expected = policy.sample_near_grasp(observation_batch(obs.image, obs.state), 8, 3, env.config.reflex_close_height,
                                        env.config.max_delta, horizon=6, temperature=0.5,
                                        generator=torch.Generator().manual_seed(seed))[0].numpy()
    limit = np.asarray(cfg.cem.action_limit)
    np.testing.assert_allclose(mpc.plans[0][2].samples[0][:8], np.clip(expected, -limit, limit), rtol=1e-6, atol=1e-7)
    plain = policy.sample(observation_batch(obs.image, obs.state), 8, horizon=6, temperature=0.5,
                          generator=torch.Generator().manual_seed(seed))[0].numpy()
    assert not np.allclose(expected, plain), "the kept samples are not the first M drawn"
    predictor.close()
    env.close()
    with pytest.raises(ValueError, match="near_grasp must be >= 1"):
        MPCConfig(near_grasp=0)


def test_table_ray_meets_the_table_where_the_camera_projects_from_and_needs_pixels_and_pose():
    from gvf_data.camera import Camera
    from gvf.policies.proposal import TABLE_Z, TableRay, pixel_coordinates

    cam = Camera.for_scene(48, 64)
    world = np.c_[np.random.default_rng(0).uniform(-0.2, 0.2, (6, 2)), np.full(6, TABLE_Z)]  # (6, 3) on the plane
    coords = torch.cat([pixel_coordinates(uv, (48, 64)) for uv in cam.project(world)])[None]  # (1, 12) in [-1, 1]
    np.testing.assert_allclose(TableRay((48, 64))(coords)[0].numpy(), world[:, :2], atol=1e-5)
    for kw in ({"pose_input": True}, {"pixels_input": "task"}):
        with pytest.raises(ValueError, match="table_offsets places the task's pixels relative to the commanded pose"):
            make_policy(table_offsets=True, **kw)


def test_a_table_offsets_model_steps_onto_the_designated_point_from_any_start():
    """Blank images, random start poses: the two actions carry the hand to the table point under the designated pixel,
    half the way each. With the offsets the step reads that move itself (it is the input, scaled), so the model must
    learn only the identity, where from the pixel and the pose alone it would have to learn the camera's perspective."""
    from gvf.policies.proposal import PIXELS_KEY, TableRay

    policy = make_policy(k=1, pixels_input="designated", horizon=2, pose_input=True, table_offsets=True).train()
    policy.set_normalization({"observation.state": {"mean": [0.0] * 5, "std": [0.1] * 5},
                              "action": {"mean": [0.0] * 4, "std": [0.05] * 4}})
    ray, gen = TableRay((48, 64)), torch.Generator().manual_seed(0)

    def windows(n):
        pixels = 1.6 * torch.rand(n, 2, generator=gen) - 0.8  # (B, 2) in [-0.8, 0.8]: on the table, in view
        state = torch.zeros(n, 5)
        state[:, :2] = 0.3 * torch.rand(n, 2, generator=gen) - 0.15  # (B, 2) the start's x, y
        move = ray(pixels)[:, 0] - state[:, :2]  # (B, 2) start -> the designated point, metres
        action = torch.zeros(n, 2, 4)
        action[:, :, :2] = move[:, None] / 2
        return {IMAGE_KEY: torch.zeros(n, 3, 48, 64), "observation.state": state, "action": action, PIXELS_KEY: pixels}

    test, seqs = fit_then_sample(policy, windows, 200, 4)
    seqs = seqs.flatten(0, 1)  # (64, 2, 4)
    reached = test["observation.state"].repeat_interleave(4, 0)[:, :2] + seqs[:, :, :2].sum(1)  # (64, 2) where the hand ends
    goal = (test["observation.state"][:, :2] + 2 * test["action"][:, 0, :2]).repeat_interleave(4, 0)
    err = (reached - goal).norm(dim=-1).median()
    assert err < 0.1 * (2 * test["action"][:, 0, :2]).norm(dim=-1).median(), err  # within a tenth of the carry (without the
    # offsets, the same 200 steps leave it about as far off as the carry itself)

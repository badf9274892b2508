"""Every registered transformation moves an image and a designated-pixel map identically; bad settings are refused."""

import numpy as np
import pytest
import torch

from gvf_data.camera import Camera
from gvf.policies.predictor import PredictorConfig, VideoPredictor
from gvf.policies.transforms import TRANSFORMS, StepFeatures, build_transform
from gvf.policies.warp import one_hot_maps, pixel_grid

H, W = 48, 64


def camera_dict():
    cam = Camera.for_scene(H, W)
    return {"pos": cam.pos.tolist(), "rot": cam.rot.flatten().tolist(), "fovy": cam.fovy}


def transform_with_shift(name: str, shift: tuple[int, int]):
    """The transformation and parameters that move content by `shift` = (dx, dy) pixels everywhere."""
    dx, dy = shift
    kw = dict(channels=4, count=1, summary=8, kernel_size=11, image_hw=(H, W), camera=camera_dict(), max_delta=(0.05, 0.05, 0.05, 0.4))
    t = build_transform(name, **kw)
    if name in ("flow", "flow_coarse"):
        params = torch.zeros(1, 1, 2, H, W)
        params[:, :, 0], params[:, :, 1] = -dx, -dy  # backward flow: the output at x reads the input at x - shift
    elif name == "cdna":
        params = torch.zeros(1, 1, 11, 11)
        params[0, 0, 5 - dy, 5 - dx] = 1.0  # out(x) = sum_u k(u) in(x + u - 5)
    else:
        return t, None
    return t, params


@pytest.mark.parametrize("name", ["flow", "flow_coarse", "cdna"])
@pytest.mark.parametrize("shift", [(3, 0), (0, -2), (4, 3)])
def test_a_known_shift_moves_the_image_and_the_map_alike(name, shift):
    t, params = transform_with_shift(name, shift)
    g = torch.Generator().manual_seed(0)
    image = torch.zeros(1, 3, H, W)
    image[:, :, 20:26, 30:36] = torch.rand(3, 6, 6, generator=g)[None]
    start = torch.tensor([[[32, 22]]])
    stacked = torch.cat([image, one_hot_maps(start, H, W)], 1)  # the predictor moves both in one call
    out = t.apply(params, stacked)[:, 0]  # (1, 4, H, W)
    dx, dy = shift
    torch.testing.assert_close(out[:, :3], torch.roll(image, (dy, dx), dims=(2, 3)), rtol=0, atol=1e-5)
    y, x = divmod(int(out[0, 3].argmax()), W)
    assert (x, y) == (32 + dx, 22 + dy) and out[0, 3].sum().item() == pytest.approx(1.0, abs=1e-5)
    motion = t.motion(params)[0, 0, :, 22, 32]
    assert motion.tolist() == pytest.approx([-dx, -dy], abs=1e-5), "motion is source minus target"


def test_the_hand_transformation_carries_points_with_the_commanded_motion():
    """Candidate 0 moves a point at the fingertips' height with the full motion (dz too), candidate 1 a table point."""
    cam = Camera.for_scene(H, W)
    t = build_transform("hand", channels=4, count=1, summary=8, kernel_size=11, image_hw=(H, W), camera=camera_dict(),
                        max_delta=(0.05, 0.05, 0.05, 0.4))
    tip = np.array([0.05, -0.02, 0.06])
    grid = pixel_grid(H, W)[0] + 0.5
    for action in ((0.03, 0.02, 0.0, 0.0), (0.0, 0.0, 0.0, 0.35), (-0.02, 0.01, -0.03, -0.2), (0.0, 0.0, 0.04, 0.0)):
        acts = torch.tensor([[action]], dtype=torch.float32)
        params = t(StepFeatures(None, None, None, torch.tensor([[*tip, 0.0, 0.04]], dtype=torch.float32), acts))
        c, s = np.cos(action[3]), np.sin(action[3])
        rot = np.array([[c, -s], [s, c]])
        for k, point in ((0, np.array([0.10, -0.02, tip[2]])), (1, np.array([0.12, -0.02, 0.012]))):
            # a blob at the point's pixel (bilinear sampling spreads a one-hot; a blob keeps its centre)
            centre = cam.project(point[None])[0]
            blob = torch.exp(-((grid - torch.tensor(centre, dtype=torch.float32)) ** 2).sum(-1) / 2.0)[None, None]
            out = t.apply(params, blob)[0, k, 0]
            moved = ((out[..., None] * grid).sum((0, 1)) / out.sum()).numpy()
            target = np.array([*(rot @ (point[:2] - tip[:2]) + tip[:2] + action[:2]), point[2] + (action[2] if k == 0 else 0.0)])
            want = cam.project(target[None])[0]
            assert np.linalg.norm(moved - want) < 0.35, (k, action, moved, want)
            if k == 0 or action[2] == 0:
                assert np.linalg.norm(want - centre) > 1.0, "the motion must be visible for the test to mean anything"
    prox = t.proximity(torch.tensor(np.asarray(tip)[None], dtype=torch.float32), torch.zeros(1, 3))[0]  # (2, H, W)
    u, v = cam.project(tip[None])[0]
    assert prox.shape == (2, H, W) and prox[0, int(v), int(u)] > 0.9 and prox[0].amax() <= 1.0


def test_the_push_region_is_what_the_held_footprint_swept_moved_like_a_pushed_piece():
    """A held bar at columns 20-23 after a step of 6 px to the right was at 14-17 before it: it swept 14-23, and a
    piece there ends 6 px further on (20-29); nothing behind it or beside it is pushed."""
    t = build_transform("hand", channels=4, count=1, summary=8, kernel_size=11, image_hw=(H, W), camera=camera_dict(),
                        max_delta=(0.05, 0.05, 0.05, 0.4))
    held = torch.zeros(1, H, W)
    held[:, 10:30, 20:24] = 1.0
    params = torch.zeros(1, 2, 2, H, W)
    params[:, :, 0] = -6.0  # backward flows of both candidates: the output at x reads the input at x - 6
    pushed = t.pushed(held, params)[0]
    row = pushed[20]
    assert row[20:30].min() > 0.99, row[14:32]
    assert row[:19].max() < 1e-6 and row[31:].max() < 1e-6, row
    assert pushed[:9].max() < 1e-6 and pushed[31:].max() < 1e-6, "nothing beside the swept band"
    # a bar that does not move sweeps only its own footprint
    still = t.pushed(held, torch.zeros(1, 2, 2, H, W))[0]
    torch.testing.assert_close(still, held[0])


def test_push_needs_the_hand_and_only_moves_the_table_candidate_where_swept():
    with pytest.raises(ValueError, match="push needs the hand transformation"):
        PredictorConfig.preset("tiny", transforms=("cdna",), push=True)
    torch.manual_seed(0)
    images, actions = torch.rand(1, 5, 3, H, W), torch.zeros(1, 12, 4)
    actions[..., 0] = 0.03  # the hand moves along x
    state = torch.tensor([[0.0, 0.0, 0.03, 0.0, 0.02]])  # low, in view
    masks = {}
    for push in (False, True):
        torch.manual_seed(0)
        model = VideoPredictor(PredictorConfig.preset("tiny", transforms=("hand",), push=push, device="cpu", push_to_hub=False)).eval()
        with torch.no_grad():
            model.mask_head.bias[0] += 4.0  # a trained model's held candidate: near 1 on the hand, small away from it
        with torch.no_grad():
            masks[push] = model.rollout(images, state, actions).masks[0, 0, 1]  # (H, W) the table candidate's weight, step 1
    ratio = masks[True] / masks[False]
    assert (ratio < 0.1).float().mean() > 0.8, "the prior pulls it down where nothing was swept ..."
    assert ratio.max() > 0.5, "... and leaves it where the hand swept"


def test_the_model_moves_images_and_maps_with_the_same_operators():
    """The predicted frame and the propagated map of a model with every transformation agree with a
    re-composition of the candidates by hand."""
    torch.manual_seed(0)
    model = VideoPredictor(PredictorConfig.preset("tiny", transforms=tuple(TRANSFORMS), device="cpu", push_to_hub=False)).eval()
    images, state, actions = torch.rand(2, 5, 3, H, W), torch.rand(2, 5), 0.02 * torch.randn(2, 12, 4)
    maps = one_hot_maps(torch.tensor([[[30, 20]], [[10, 40]]]), H, W)
    with torch.no_grad():
        out = model.rollout(images, state, actions, pixel_maps=maps)
        step, _ = model.step(images[:, 0], images[:, 0], model.group_actions(actions)[:, 0], model.norm.state(state), None,
                             maps, maps)
    assert out.pixel_maps.shape == (2, 3, 1, H, W) and out.masks.shape[2] == model.num_candidates + 2
    torch.testing.assert_close(out.pixel_maps.sum((-2, -1)), torch.ones(2, 3, 1))
    cands = []
    for tr, p in zip(model.transforms, step.params):
        cands.append(tr.apply(p, torch.cat([images[:, 0], maps], 1)))
    cands = torch.cat(cands + [torch.cat([images[:, 0], maps], 1)[:, None]] * 2, 1)
    blend = (step.masks[:, :, None] * cands).sum(1)
    torch.testing.assert_close(step.image, blend[:, :3], rtol=0, atol=1e-5)
    torch.testing.assert_close(step.maps, blend[:, 3:] / blend[:, 3:].sum((-2, -1), keepdim=True), rtol=0, atol=1e-5)


def test_withheld_copies_get_no_weight():
    torch.manual_seed(0)
    model = VideoPredictor(PredictorConfig.preset("tiny", device="cpu", push_to_hub=False)).eval()
    images, state, actions = torch.rand(1, 5, 3, H, W), torch.rand(1, 5), torch.zeros(1, 12, 4)
    with torch.no_grad():
        free = model.rollout(images, state, actions).masks
        held = model.rollout(images, state, actions, withhold_copies=True).masks
    assert free[:, :, -2:].min() > 0 and held[:, :, -2:].max() < 1e-6
    torch.testing.assert_close(held.sum(2), torch.ones_like(held[:, :, 0]))


def test_bad_transformation_settings_are_refused_with_the_valid_choices():
    with pytest.raises(ValueError, match="valid transformations: flow, flow_coarse, cdna, hand"):
        PredictorConfig.preset("tiny", transforms=("warp",))
    with pytest.raises(KeyError, match="valid transformations"):
        build_transform("dna")
    with pytest.raises(ValueError, match="kernel_size must be odd and at most the image's smaller side \\(48\\)"):
        PredictorConfig.preset("tiny", transforms=("cdna",), kernel_size=49)
    with pytest.raises(ValueError, match="each transformation once"):
        PredictorConfig.preset("tiny", transforms=("cdna", "cdna"))


def test_cdna_by_fft_equals_a_direct_zero_padded_correlation():
    """The FFT (a circular convolution on a padded grid) must equal conv2d's zero-padded correlation everywhere,
    borders included."""
    g = torch.Generator().manual_seed(3)
    for k in (9, 27):
        t = build_transform("cdna", channels=4, count=2, summary=8, kernel_size=k, image_hw=(H, W))
        x = torch.rand(3, 4, H, W, generator=g)
        kernels = torch.softmax(torch.randn(3, 2, k * k, generator=g), -1).reshape(3, 2, k, k)
        fast = t.apply(kernels, x)  # (3, 2, 4, H, W)
        for b in range(3):
            for n in range(2):
                direct = torch.nn.functional.conv2d(x[b][:, None], kernels[b, n][None, None], padding=k // 2)[:, 0]  # correlation
                torch.testing.assert_close(fast[b, n], direct, rtol=0, atol=2e-5)


@pytest.mark.parametrize("field, absent", [("push", False), ("kinematic_state", False)])
def test_a_predictor_saved_before_a_field_existed_loads_as_it_was_trained(tmp_path, field, absent):
    """push (the contact prior) and kinematic_state came after models that were trained without them."""
    import json

    from gvf.policies.factory import load_model

    torch.manual_seed(0)
    old = VideoPredictor(PredictorConfig.preset("tiny", transforms=("cdna", "hand"), device="cpu", push_to_hub=False,
                                                **{field: absent}))
    old.save_pretrained(tmp_path)
    cfg = json.loads((tmp_path / "config.json").read_text())
    del cfg[field]  # what a checkpoint from before the field holds
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    loaded = load_model(tmp_path, "gvf_predictor", device="cpu")
    assert getattr(loaded.config, field) is absent
    assert (loaded.push_gate is None) == (not loaded.config.push)
    torch.testing.assert_close(loaded.mask_head.weight, old.mask_head.weight)
    x, s, a = torch.rand(2, 3, 3, 48, 64), torch.randn(2, 5), 0.02 * torch.randn(2, 6, 4)
    with torch.no_grad():
        torch.testing.assert_close(loaded.rollout(x, s, a).states, old.eval().rollout(x, s, a).states)

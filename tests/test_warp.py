"""Warping, compositing and designated-pixel propagation (the predictor's parts the planner cost relies on)."""

import numpy as np
import pytest
import torch

from policies.warp import composite, expected_distance, flow_warp, one_hot_maps, propagate


def test_zero_flow_with_masks_on_the_previous_frame_reproduces_it():
    g = torch.Generator().manual_seed(0)
    frame = torch.rand(2, 3, 48, 64, generator=g)
    flows = torch.zeros(2, 4, 2, 48, 64)
    warped = [flow_warp(frame, flows[:, k]) for k in range(4)]
    assert all(torch.allclose(w, frame, atol=1e-5) for w in warped)  # float32 rounding of the sampling grid
    first = torch.rand(2, 3, 48, 64, generator=g)
    logits = torch.full((2, 6, 48, 64), -30.0)
    logits[:, 4] = 30.0  # all weight on the previous frame
    out, masks = composite(torch.stack(warped + [frame, first], 1), logits)
    torch.testing.assert_close(out, frame, rtol=0, atol=1e-6)
    torch.testing.assert_close(masks.sum(1), torch.ones(2, 48, 64))


def test_masks_sum_to_one_for_any_logits():
    logits = 10 * torch.randn(3, 10, 12, 16, generator=torch.Generator().manual_seed(1))
    _, masks = composite(torch.zeros(3, 10, 3, 12, 16), logits)
    torch.testing.assert_close(masks.sum(1), torch.ones(3, 12, 16))
    assert (masks >= 0).all()


@pytest.mark.parametrize("shift", [(3, 0), (0, -2), (5, 4)])
def test_uniform_shift_moves_a_one_hot_map_and_keeps_its_mass(shift):
    dx, dy = shift
    start = torch.tensor([[[20, 15]]])  # (B=1, D=1, (x, y))
    p = one_hot_maps(start, 48, 64)
    flow = torch.zeros(1, 1, 2, 48, 64)
    flow[:, :, 0], flow[:, :, 1] = -dx, -dy  # backward flow: the output at x reads the input at x - shift
    masks = torch.zeros(1, 2, 48, 64)
    masks[:, 0] = 1.0  # all weight on the warped map
    q = propagate(p, flow, masks)
    assert q.sum().item() == pytest.approx(1.0, abs=1e-6)
    y, x = np.unravel_index(q[0, 0].argmax().item(), (48, 64))
    assert (x, y) == (20 + dx, 15 + dy) and q.max().item() == pytest.approx(1.0, abs=1e-5)


def test_half_pixel_shift_splits_the_mass_and_renormalises():
    p = one_hot_maps(torch.tensor([[[10, 10]]]), 20, 20)
    flow = torch.zeros(1, 1, 2, 20, 20)
    flow[:, :, 0] = -0.5
    masks = torch.zeros(1, 2, 20, 20)
    masks[:, 0] = 0.5  # half the weight on a warped map, half on the previous one: mass 1 after renormalising
    masks[:, 1] = 0.5
    q = propagate(p, flow, masks)[0, 0]
    assert q.sum().item() == pytest.approx(1.0, abs=1e-6)
    # warped: 0.5 at x=10 and 0.5 at x=11; blended half and half with the unwarped one-hot at x=10
    assert q[10, 10].item() == pytest.approx(0.75, abs=1e-6) and q[10, 11].item() == pytest.approx(0.25, abs=1e-6)


def test_expected_distance_closed_form():
    p = torch.zeros(1, 2, 10, 10)
    p[0, 0, 2, 3] = 1.0  # at (x=3, y=2)
    p[0, 1, 0, 0], p[0, 1, 0, 4] = 0.5, 0.5  # half at (0, 0), half at (4, 0)
    goal = torch.tensor([[[6.0, 6.0], [2.0, 0.0]]])
    d = expected_distance(p, goal)[0]
    assert d[0].item() == pytest.approx(5.0) and d[1].item() == pytest.approx(2.0)  # a 3-4-5 triangle; 2 and 2

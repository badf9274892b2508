"""Warping, compositing and the expected-distance cost (propagation by every transformation: test_transforms.py)."""

import pytest
import torch

from gvf.policies.warp import composite, expected_distance, flow_warp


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


def test_expected_distance_closed_form():
    p = torch.zeros(1, 2, 10, 10)
    p[0, 0, 2, 3] = 1.0  # at (x=3, y=2)
    p[0, 1, 0, 0], p[0, 1, 0, 4] = 0.5, 0.5  # half at (0, 0), half at (4, 0)
    goal = torch.tensor([[[6.0, 6.0], [2.0, 0.0]]])
    d = expected_distance(p, goal)[0]
    assert d[0].item() == pytest.approx(5.0) and d[1].item() == pytest.approx(2.0)  # a 3-4-5 triangle; 2 and 2

"""Reference-view losses and metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.losses.image import mask_iou, mask_l2, psnr, rgb_l2


def test_rgb_and_mask_l2():
    a = torch.zeros(4, 5, 3)
    b = torch.full((4, 5, 3), 0.5)
    assert float(rgb_l2(a, b)) == pytest.approx(0.25)
    alpha = torch.ones(4, 5, 1)
    mask = torch.zeros(4, 5)
    mask[:2] = 1
    assert float(mask_l2(alpha, mask)) == pytest.approx(0.5)  # half the pixels are off by 1
    with pytest.raises(ValueError, match="differ"):
        rgb_l2(a, b[:3])
    with pytest.raises(ValueError, match="pred must be"):
        rgb_l2(a[..., :2], b[..., :2])


def test_psnr_and_iou():
    x = np.zeros((8, 8, 3))
    y = x + 0.1
    assert psnr(x, y) == pytest.approx(20.0)
    assert psnr(x, x) == math.inf
    m1 = np.zeros((4, 4))
    m1[:2] = 1
    m2 = np.zeros((4, 4))
    m2[1:3] = 1
    assert mask_iou(m1, m2) == pytest.approx(1 / 3)
    assert mask_iou(torch.tensor(m1)[..., None], m1) == 1.0


def test_mask_blur_l2_equals_scipy_gaussian_filters_and_is_zero_on_a_match():
    from scipy.ndimage import gaussian_filter

    from pipeline.losses.image import mask_blur_l2

    g = torch.Generator().manual_seed(0)
    p, t = torch.rand(24, 40, generator=g), (torch.rand(24, 40, generator=g) > 0.5).float()
    d = (p - t).double().numpy()
    want = [
        float((gaussian_filter(d, s, mode="constant", truncate=3.0) ** 2).mean())
        for s in (1.5, 3.0)
    ]
    assert float(mask_blur_l2(p, t, 2, px=0.75)) == pytest.approx(np.mean(want), rel=1e-5)
    assert float(mask_blur_l2(t, t, 3)) == 0.0
    with pytest.raises(ValueError):
        mask_blur_l2(p, t, 0)


def test_mask_blur_l2_pulls_a_blob_that_misses_its_target():
    """A Gaussian blob (σ 1.5 px) 10 px left of its target: the full-resolution mask L2 barely
    feels the target (its gradient in the blob's position is < 2 % of the pooled term's), while
    the pooled term's gradient moves the blob towards it."""
    from pipeline.losses.image import mask_blur_l2, mask_l2

    yy, xx = torch.meshgrid(torch.arange(64.0), torch.arange(64.0), indexing="ij")

    def blob(cx):
        return torch.exp(-((xx - cx) ** 2 + (yy - 32.0) ** 2) / (2 * 1.5**2))

    target = (blob(torch.tensor(42.0)) > 0.5).float()
    cx = torch.tensor(32.0, requires_grad=True)
    (g_fine,) = torch.autograd.grad(mask_l2(blob(cx), target), cx)
    cx = torch.tensor(32.0, requires_grad=True)
    (g_coarse,) = torch.autograd.grad(mask_blur_l2(blob(cx), target, 3), cx)
    assert float(g_coarse) < 0  # descending moves cx right, towards the target
    assert abs(float(g_fine)) < 0.02 * abs(float(g_coarse))

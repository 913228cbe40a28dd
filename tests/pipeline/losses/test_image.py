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

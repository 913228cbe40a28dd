"""Optimising random Gaussians through the CPU renderer reproduces a target image."""

from __future__ import annotations

import math

import torch
from dm4d_render_scenes import sphere_gaussians

from pipeline.conventions import orbit_camera
from pipeline.render import render
from pipeline.structures import Gaussians


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return -10.0 * math.log10(float(((a - b) ** 2).mean()))


def fit(steps: int, seed: int = 0, res: int = 40, n: int = 200) -> tuple[float, float]:
    """Returns (PSNR at step 0, PSNR after ``steps``) against a render of another scene."""
    cam = orbit_camera(20.0, 10.0, resolution=res)
    target = render(
        sphere_gaussians(150, seed + 100, size=0.7, opacity_range=(0.5, 1.0)), cam, backend="cpu"
    ).rgb
    init = sphere_gaussians(n, seed, size=1.0, opacity_range=(0.3, 0.3))
    means = init.means.clone().requires_grad_(True)
    quats = init.quats_wxyz.clone().requires_grad_(True)
    log_scales = init.scales.log().requires_grad_(True)
    opacity_logit = torch.logit(init.opacities).requires_grad_(True)
    color_logit = torch.zeros(n, 3, requires_grad=True)
    params = [means, quats, log_scales, opacity_logit, color_logit]
    opt = torch.optim.Adam(
        [
            {"params": [means], "lr": 0.01},
            {"params": [quats], "lr": 0.02},
            {"params": [log_scales], "lr": 0.03},
            {"params": [opacity_logit, color_logit], "lr": 0.05},
        ]
    )
    psnr0 = None
    for _ in range(steps + 1):
        g = Gaussians(
            means,
            quats,
            log_scales.exp(),
            torch.sigmoid(opacity_logit),
            torch.sigmoid(color_logit),
        )
        img = render(g, cam, backend="cpu").rgb
        if psnr0 is None:
            psnr0 = _psnr(img.detach(), target)
        loss = (img - target).abs().mean() + ((img - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert all(p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in params)
    return psnr0, _psnr(img.detach(), target)


def test_fitting_raises_psnr_by_15_db():
    before, after = fit(300)
    assert after - before >= 15.0, (before, after)

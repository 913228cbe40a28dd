"""The CPU backward replays buffers the forward recorded; those buffers are pooled and
reused. Overlapping graphs must never share them, and renders without gradients record
nothing."""

from __future__ import annotations

import torch
from dm4d_render_scenes import mixed_gaussians

from pipeline.conventions import orbit_camera
from pipeline.render import render
from pipeline.render.cpu import _STREAMS
from pipeline.structures import Gaussians

FIELDS = ("means", "quats_wxyz", "scales", "opacities", "colors")


def _leaves(g: Gaussians) -> list[torch.Tensor]:
    return [getattr(g, f).detach().clone().requires_grad_(True) for f in FIELDS]


def _loss(out, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return sum(
        (t * torch.randn(t.shape, generator=gen, dtype=t.dtype)).sum()
        for t in (out.rgb, out.alpha, out.depth)
    )


def test_overlapping_graphs_keep_their_own_buffers():
    cams = [orbit_camera(az, 10.0, resolution=(48, 40)) for az in (0.0, 70.0, 140.0)]
    scenes = [mixed_gaussians(2000, s, camera=c) for s, c in zip((1, 2, 3), cams)]
    # one at a time: each graph is gone before the next render
    alone = []
    for g, cam in zip(scenes, cams):
        leaves = _leaves(g)
        _loss(render(Gaussians(*leaves), cam, backend="cpu"), 5).backward()
        alone.append([leaf.grad for leaf in leaves])
    # all three graphs alive at once (more than the pool keeps), backward in reverse order
    held = []
    for g, cam in zip(scenes, cams):
        leaves = _leaves(g)
        held.append((leaves, _loss(render(Gaussians(*leaves), cam, backend="cpu"), 5)))
    assert len(_STREAMS.sets) <= _STREAMS.keep
    for (leaves, loss), want in zip(reversed(held), reversed(alone)):
        loss.backward()
        for a, b in zip((leaf.grad for leaf in leaves), want):
            assert torch.equal(a, b)


def test_render_without_gradients_matches_and_records_nothing():
    cam = orbit_camera(30.0, 15.0, resolution=(40, 32))
    g = mixed_gaussians(1000, 4, camera=cam)
    with_grad = render(Gaussians(*_leaves(g)), cam, backend="cpu")
    before = [s[0].shape[0] for s in _STREAMS.sets]
    with torch.no_grad():
        plain = render(g, cam, backend="cpu")
    assert [s[0].shape[0] for s in _STREAMS.sets] == before
    assert torch.equal(plain.rgb, with_grad.rgb.detach())
    assert float(plain.alpha.max()) > 0.05

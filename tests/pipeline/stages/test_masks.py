"""Masks from alpha, from a uniform background (IoU >= 0.98 vs ground truth), and from a
local matting model loaded through the same hook a real one would use."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.stages.errors import MattingUnavailable
from pipeline.stages.masks import (
    MattingModel,
    alpha_mask,
    background_alpha,
    background_mask,
    estimate_background,
    fill_small_holes,
)


def test_alpha_mask_is_the_alpha_channel(si):
    rgba, masks = si.rgba_frames(1, 40, 50)
    a = alpha_mask(rgba[0])
    assert a.dtype == np.float32 and a.shape == (40, 50)
    np.testing.assert_array_equal(a > 0.5, masks[0])
    with pytest.raises(ValueError, match="alpha channel"):
        alpha_mask(rgba[0][..., :3])


@pytest.mark.parametrize("bg", [(40, 120, 200), (255, 255, 255), (20, 20, 20), (0, 200, 0)])
def test_background_mask_matches_ground_truth(si, bg):
    imgs, masks = si.frames(3, 120, 160, bg=bg)
    for img, gt in zip(imgs, masks):
        est, noise = estimate_background(img)
        assert np.abs(est * 255 - np.array(bg)).max() < 3
        assert noise < 0.02
        assert si.iou(background_mask(img), gt) >= 0.98


def test_background_mask_keeps_a_ring_hole_and_fills_specks(si):
    imgs, masks = si.frames(1, 120, 160, ring=True)
    m = background_mask(imgs[0])
    assert si.iou(m, masks[0]) >= 0.98
    assert not m[60, 67]  # the ring's middle is background
    speck = masks[0].copy()
    ys, xs = np.nonzero(speck)
    y, x = ys[len(ys) // 3], xs[len(xs) // 3]
    speck[y - 1 : y + 2, x - 1 : x + 2] = False
    assert fill_small_holes(speck)[y, x]


def test_grabcut_refinement_keeps_the_object(si):
    imgs, masks = si.frames(1, 120, 160)
    m = background_mask(imgs[0], grabcut=True)
    assert si.iou(m, masks[0]) >= 0.97


class _ColourKey(torch.nn.Module):
    """A stand-in matting model: alpha = distance from a key colour, clipped."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        key = torch.tensor([40.0, 120.0, 200.0]).view(1, 3, 1, 1) / 255.0
        d = (x - key).pow(2).sum(1, keepdim=True).sqrt()
        return (d * 8.0).clamp(0.0, 1.0)


def test_matting_hook_runs_a_local_exported_model(tmp_path, si):
    path = tmp_path / "matte.pt2"
    example = (torch.rand(1, 3, 120, 160),)
    dims = {"x": {2: torch.export.Dim("h", min=8), 3: torch.export.Dim("w", min=8)}}
    torch.export.save(torch.export.export(_ColourKey(), example, dynamic_shapes=dims), path)
    imgs, masks = si.frames(1, 120, 160)
    alpha = MattingModel(path)(imgs[0])
    assert alpha.shape == (120, 160) and alpha.dtype == np.float32
    assert si.iou(alpha > 0.5, masks[0]) >= 0.98


def test_matting_hook_errors(tmp_path):
    with pytest.raises(MattingUnavailable, match="not a file") as e:
        MattingModel(tmp_path / "nope.pt")
    assert e.value.code == "matting_unavailable"
    for name, kind in (("bad.pt", "TorchScript"), ("bad.pt2", "torch.export")):
        bad = tmp_path / name
        bad.write_bytes(b"not a model")
        with pytest.raises(MattingUnavailable, match=kind):
            MattingModel(bad)


def test_soft_alpha_of_a_synthetic_h264_video(tmp_path):
    """The synthetic scene's mp4 (white background, yuv420p) against its RGBA ground truth:
    the hard colour-distance mask takes the chroma fringe; difference keying removes it."""
    import cv2

    from pipeline.stages.video_io import read_frames
    from pipeline.synthetic import get_scene, write_dataset

    write_dataset(get_scene("touching"), tmp_path / "d", n_frames=2, resolution=128)
    frame = read_frames(tmp_path / "d" / "ref.mp4", 1).frames[0]
    gt = cv2.imread(str(tmp_path / "d" / "ref_rgba" / "frame_0000.png"), cv2.IMREAD_UNCHANGED)
    gt_mask = gt[..., 3] > 127
    bg, _ = estimate_background(frame)
    np.testing.assert_allclose(bg, 1.0, atol=0.01)
    hard = background_mask(frame)
    assert hard.sum() >= gt_mask.sum()  # fringe included
    soft = background_alpha(frame, hard, bg)
    iou = (((soft > 0.5) & gt_mask).sum()) / ((soft > 0.5) | gt_mask).sum()
    assert iou >= 0.98
    # Soft values track the ground-truth alpha on the boundary band.
    band = (gt[..., 3] > 0) & (gt[..., 3] < 255)
    assert np.abs(soft[band] - gt[..., 3][band] / 255.0).mean() < 0.2


def test_soft_alpha_recovers_a_blended_edge():
    bg = np.array([0.1, 0.2, 0.9], np.float32)
    fg = np.array([0.9, 0.6, 0.1], np.float32)
    a_true = np.zeros((30, 40), np.float32)
    a_true[:, 14], a_true[:, 15], a_true[:, 16:] = 1 / 3, 2 / 3, 1.0  # anti-aliased edge
    img = (a_true[..., None] * fg + (1 - a_true[..., None]) * bg).astype(np.float32)
    hard = a_true > 0.2
    soft = background_alpha(img, hard, bg)
    np.testing.assert_allclose(soft[5:-5], a_true[5:-5], atol=1e-5)


def test_background_mask_keeps_a_narrow_gap_between_parts_open():
    """A split ring whose tips are 4 px apart (the `touching` scene at 256 px): the
    closing that cleans the mask used to bridge the gap, which welded the tips together in
    the static mesh (a torus) and kept the arms from opening. Pixels of the background's
    own colour are never added by the closing; a crack of blended (anti-aliased) pixels
    still is."""
    h = w = 256
    yy, xx = np.mgrid[:h, :w] + 0.5
    r = np.hypot(xx - 128, yy - 128)
    ring = (r > 50) & (r < 78)
    gap = ring & (np.abs(xx - 128) < 2) & (yy < 128)  # a 4 px cut at the top
    obj = ring & ~gap
    img = np.full((h, w, 3), 255, np.uint8)
    img[obj] = (200, 40, 40)
    m = background_mask(img)
    assert not m[gap].any()  # the gap stays open
    assert (m == obj).mean() > 0.995
    # the same cut filled with a faint blend (colour distance 0.08, below the 0.1
    # threshold but not the background's colour): closed by the clean-up as before
    faint = img.copy()
    faint[gap] = (255, 240, 240)
    assert background_mask(faint)[gap].mean() > 0.8  # all but the ends of the cut

"""Preprocess: crop/scale fits the reference camera, the record maps back, errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pipeline.config import preset
from pipeline.conventions import reference_camera
from pipeline.stages import preprocess
from pipeline.stages.artifacts import load_preprocess
from pipeline.stages.context import CollectingSink, StageContext
from pipeline.stages.errors import MattingUnavailable, NoForeground
from pipeline.stages.video_io import read_frames


def test_crop_ratio_matches_the_projected_sphere():
    # A radius-0.5 sphere at distance 3.8 covers f*0.5/sqrt(3.8^2 - 0.25) px of the
    # half-image; the crop ratio is half-image / that radius.
    cam = reference_camera(256)
    r_px = cam.focal * 0.5 / math.sqrt(3.8**2 - 0.25)
    assert preprocess.crop_ratio(0.5) == pytest.approx(128.0 / r_px, rel=1e-12)
    assert preprocess.crop_ratio(0.5) == pytest.approx(1.3284, abs=1e-4)
    with pytest.raises(ValueError, match="object_radius"):
        preprocess.crop_ratio(5.0)


def test_square_crop_is_centred():
    x0, y0, side = preprocess.square_crop((10, 20, 50, 100), 1.5)  # 40 x 80 box
    assert side == 120
    assert (x0 + side / 2, y0 + side / 2) == (30, 60)


def _ctx(tmp_path, sink=None):
    return StageContext("preprocess", tmp_path / "preprocess", sink or CollectingSink())


def test_preprocess_folder_end_to_end(tmp_path, si):
    imgs, masks = si.frames(10, 120, 160)
    src = si.write_pngs(tmp_path / "clip", imgs)
    cfg = preset().with_overrides(["preprocess.n_frames=4", "preprocess.resolution=96"])
    sink = CollectingSink()
    res = preprocess.run(cfg, _ctx(tmp_path, sink), preprocess.Inputs(src))
    f, rec = res.frames, res.record
    assert f.rgb.shape == (4, 96, 96, 3) and f.masks.shape == (4, 96, 96)
    assert rec.frame_indices == [0, 3, 6, 9] and rec.mask_method == "background"
    # Object half-extent maps to the projected radius of a 0.5 sphere.
    union = np.zeros((120, 160), bool)
    for i in rec.frame_indices:
        union |= masks[i]
    ys, xs = np.nonzero(union)
    half_src = 0.5 * max(xs.max() + 1 - xs.min(), ys.max() + 1 - ys.min())
    cam = reference_camera(96)
    r_px = cam.focal * 0.5 / math.sqrt(3.8**2 - 0.25)
    assert half_src * rec.scale == pytest.approx(r_px, rel=0.02)
    # Masks match the ground truth mapped through the record.
    yy, xx = np.mgrid[0:96, 0:96] + 0.5
    src_xy = rec.to_source(np.stack([xx, yy], -1))
    for k, i in enumerate(rec.frame_indices):
        sx = np.clip(src_xy[..., 0].astype(int), 0, 159)
        sy = np.clip(src_xy[..., 1].astype(int), 0, 119)
        inside = (src_xy[..., 0] >= 0) & (src_xy[..., 0] < 160)
        inside &= (src_xy[..., 1] >= 0) & (src_xy[..., 1] < 120)
        gt = masks[i][sy, sx] & inside
        assert si.iou(f.masks[k] > 0.5, gt) >= 0.95
    # Composited on white: background pixels are white.
    assert np.allclose(f.rgb[0][f.masks[0] < 0.01], 1.0, atol=0.01)  # within alpha of white
    # The object's centre sits at the image centre.
    cy, cx = (
        np.argwhere(np.any(f.masks > 0.5, axis=0)).min(0)
        + np.argwhere(np.any(f.masks > 0.5, axis=0)).max(0)
        + 1
    ) / 2
    assert abs(cx - 48) <= 1.0 and abs(cy - 48) <= 1.0
    # Files and round trip.
    stage = tmp_path / "preprocess"
    assert (stage / "frames" / "frame_0003.png").exists()
    rec_json = json.loads((stage / "record.json").read_text())
    assert rec_json["crop_side"] == rec.crop_side and rec_json["fps"] == pytest.approx(24 / 3)
    back = load_preprocess(stage)
    assert np.abs(back.frames.rgb - f.rgb).max() <= 0.5 / 255 + 1e-6
    assert back.record == rec
    assert not any("warning" in m for _, m in sink.messages)


def test_alpha_input_masks_match_ground_truth(tmp_path, si):
    rgba, masks = si.rgba_frames(3, 120, 160)
    src = si.write_pngs(tmp_path / "rgba", rgba)
    cfg = preset().with_overrides(["preprocess.n_frames=3", "preprocess.resolution=64"])
    decoded = read_frames(src, 3)
    choice = preprocess.compute_masks(decoded, cfg.preprocess)
    alphas, method = choice.alphas, choice.method
    assert method == "alpha"
    for a, m in zip(alphas, masks):
        assert si.iou(a > 0.5, m) == 1.0


def test_touching_the_border_warns(tmp_path, si):
    imgs, _ = si.frames(2, 120, 160)
    cut = [np.ascontiguousarray(i[:, 55:]) for i in imgs]  # the ellipse now leaves the frame
    src = si.write_pngs(tmp_path / "cut", cut)
    sink = CollectingSink()
    cfg = preset().with_overrides(["preprocess.resolution=64"])
    res = preprocess.run(cfg, _ctx(tmp_path, sink), preprocess.Inputs(src))
    assert res.record.touches_border
    assert any("touches the frame border" in m for _, m in sink.messages)


def test_no_foreground(tmp_path, si):
    import cv2

    d = tmp_path / "blank"
    d.mkdir()
    for i in range(3):
        cv2.imwrite(str(d / f"{i}.png"), np.full((40, 50, 3), 128, np.uint8))
    cfg = preset().with_overrides(["preprocess.resolution=64"])
    with pytest.raises(NoForeground) as e:
        preprocess.run(cfg, _ctx(tmp_path), preprocess.Inputs(d))
    assert e.value.code == "no_foreground"


def test_matting_requested_without_a_model(tmp_path, si):
    imgs, _ = si.frames(2, 40, 50)
    src = si.write_pngs(tmp_path / "c", imgs)
    cfg = preset().with_overrides(["preprocess.mask=matting"])
    with pytest.raises(MattingUnavailable, match="matting_model_path"):
        preprocess.run(cfg, _ctx(tmp_path), preprocess.Inputs(src))
    cfg = preset().with_overrides({"preprocess.matting_model_path": str(tmp_path / "none.onnx")})
    with pytest.raises(MattingUnavailable):
        preprocess.run(cfg, _ctx(tmp_path), preprocess.Inputs(src))


def test_premultiply_unmixes_a_known_background():
    bg = np.array([0.1, 0.2, 0.9], np.float32)
    fg = np.array([0.8, 0.5, 0.2], np.float32)
    a = np.array([[0.0, 0.3, 0.7, 1.0]], np.float32)
    p = a[..., None] * fg + (1 - a[..., None]) * bg
    np.testing.assert_allclose(
        preprocess.premultiply(p, a, bg.tolist()), a[..., None] * fg, atol=1e-6
    )
    np.testing.assert_allclose(preprocess.premultiply(p, a, None), p * a[..., None], atol=1e-7)
    # Cropping a white-background frame and compositing on white leaves its colours alone.
    rgb = np.random.default_rng(0).random((20, 20, 3)).astype(np.float32)
    alpha = np.ones((20, 20), np.float32)
    out, a2 = preprocess.crop_resize(rgb * alpha[..., None], alpha, (0, 0, 20), 20)
    np.testing.assert_allclose(out, rgb, atol=1e-6)
    np.testing.assert_allclose(a2, 1.0)
    out, a3 = preprocess.crop_resize(rgb, alpha, (-10, 0, 20), 20)  # half outside the frame
    np.testing.assert_allclose(a3[:, :10], 0.0)
    np.testing.assert_allclose(out[:, :10], 1.0)

"""The tracker against analytic 2D motion: a textured patch translated by known sub-pixel
shifts, an occluder sliding over it, and the parameter/input checks."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.tracking import (
    TrackingError,
    TrackParams,
    dense_flow,
    sample_bilinear,
    seed_points,
    track_points,
)
from pipeline.tracking.flow import choose_image, to_chroma

H = W = 96


def _texture(seed: int = 0, size: int = 256) -> np.ndarray:
    """A smooth colour texture (sum of random sinusoids per channel) in [0.1, 0.9]."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    out = np.zeros((size, size, 3))
    for c in range(3):
        for _ in range(6):
            k = rng.uniform(0.08, 0.35, 2)
            ph = rng.uniform(0, 2 * np.pi)
            out[..., c] += np.sin(k[0] * xx + k[1] * yy + ph)
    out = (out - out.min()) / (out.max() - out.min())
    return 0.1 + 0.8 * out


def _shifted(tex: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """``tex`` seen through a window moved so that content moves by (+dx, +dy)."""
    import cv2

    M = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    warped = cv2.warpAffine(
        tex.astype(np.float32), M, (tex.shape[1], tex.shape[0]), flags=cv2.INTER_CUBIC
    )
    return warped[80 : 80 + H, 80 : 80 + W]


def _translation_clip(n: int, step: tuple[float, float]):
    tex = _texture()
    rgb = np.stack([_shifted(tex, step[0] * t, step[1] * t) for t in range(n)])
    masks = np.zeros((n, H, W), np.float32)
    for t in range(n):  # the object: a disc that moves with the texture
        yy, xx = np.mgrid[0:H, 0:W] + 0.5
        cx, cy = W / 2 + step[0] * t, H / 2 + step[1] * t
        masks[t] = ((xx - cx) ** 2 + (yy - cy) ** 2 < 34.0**2).astype(np.float32)
    return np.clip(rgb, 0, 1).astype(np.float32), masks


@pytest.mark.parametrize("method", ["dis", "dis_medium", "farneback"])
def test_tracks_of_a_known_translation_are_exact(method):
    step = (1.3, -0.7)
    rgb, masks = _translation_clip(8, step)
    tr = track_points(rgb, masks, TrackParams(method=method, stride=6, reseed=False))
    ref = tr.start == 0
    assert ref.sum() > 60
    for t in range(1, 8):
        vis = tr.visible[t] & ref
        assert vis.mean() > 0.8 * ref.mean()
        truth = tr.xy[0, vis] + np.array(step) * t
        err = np.linalg.norm(tr.xy[t, vis] - truth, axis=-1)
        assert np.median(err) <= 0.25, (method, t, float(np.median(err)))
        assert np.percentile(err, 90) <= 0.5


@pytest.mark.parametrize("fill,predict", [(True, False), (False, True), (True, True)])
def test_tracks_of_a_known_translation_stay_exact_with_fill_and_prediction(fill, predict):
    step = (1.3, -0.7)
    rgb, masks = _translation_clip(8, step)
    params = TrackParams(stride=6, reseed=False, fill_background=fill, predict=predict)
    tr = track_points(rgb, masks, params)
    ref = tr.start == 0
    for t in range(1, 8):
        vis = tr.visible[t] & ref
        assert vis.mean() > 0.8 * ref.mean()
        err = np.linalg.norm(tr.xy[t, vis] - (tr.xy[0, vis] + np.array(step) * t), axis=-1)
        assert np.median(err) <= 0.25, (t, float(np.median(err)))


def test_fill_background_gives_each_backdrop_pixel_its_nearest_object_colour():
    from scipy.spatial import cKDTree

    from pipeline.tracking.flow import fill_background

    rng = np.random.default_rng(1)
    h, w = 40, 52
    mask = np.zeros((h, w), np.float32)
    mask[rng.integers(0, h, 25), rng.integers(0, w, 25)] = 1.0
    mask[10:18, 30:41] = 1.0
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([yy / h, xx / w, np.zeros_like(xx, float)], -1).astype(
        np.float32
    )  # colour = position
    out = fill_background(rgb, mask)
    fg = mask > 0.5
    np.testing.assert_array_equal(out[fg], rgb[fg])
    src = np.stack([out[..., 0] * h, out[..., 1] * w], -1)[~fg]  # the pixel each colour came from
    assert np.allclose(src, np.round(src), atol=1e-3)
    src = np.round(src).astype(int)
    assert fg[src[:, 0], src[:, 1]].all()  # a foreground pixel ...
    dist = np.linalg.norm(src - np.stack([yy[~fg], xx[~fg]], -1), axis=-1)
    best, _ = cKDTree(np.argwhere(fg)).query(np.argwhere(~fg))
    np.testing.assert_allclose(dist, best, atol=1e-6)  # ... at the least distance
    assert fill_background(rgb, np.zeros((h, w))) is rgb  # nothing to fill from


def test_anchor_does_not_break_an_exact_translation():
    rgb, masks = _translation_clip(10, (2.1, 0.9))
    for anchor in (False, True):
        tr = track_points(rgb, masks, TrackParams(anchor=anchor, reseed=False, stride=6))
        vis = tr.visible[9] & (tr.start == 0)
        err = np.linalg.norm(tr.xy[9, vis] - tr.xy[0, vis] - np.array([2.1, 0.9]) * 9, axis=-1)
        assert np.median(err) <= 0.25


def test_occluded_points_are_flagged_and_reseeding_fills_the_gap():
    """A grey bar slides over the textured object; points it covers must lose visibility."""
    n = 10
    tex = _texture(1)
    bar_tex = _texture(5)
    rgb = np.stack([tex[80 : 80 + H, 80 : 80 + W]] * n).astype(np.float32)
    masks = np.ones((n, H, W), np.float32)
    cover = np.zeros((n, H, W), bool)
    for t in range(n):
        x0 = 4 + 6 * t  # the bar moves right by 6 px per frame, its texture with it
        cover[t, :, x0 : x0 + 14] = True
        rgb[t, :, x0 : x0 + 14] = bar_tex[:H, 100:114]
    tr = track_points(rgb, masks, TrackParams(stride=4, reseed=True))
    ref = np.nonzero(tr.start == 0)[0]
    xy0 = tr.xy[0, ref]
    j, i = np.floor(xy0[:, 0]).astype(int), np.floor(xy0[:, 1]).astype(int)
    on_bar = cover[0, i, j]  # these seeds belong to the bar and move with it
    hidden = flagged = 0
    for t in range(1, n):
        truth = np.where(on_bar[:, None], xy0 + np.array([6.0 * t, 0.0]), xy0)
        under = cover[t, i, j] & ~on_bar
        hidden += under.sum()
        flagged += (~tr.visible[t, ref[under]]).sum()
        vis = tr.visible[t, ref] & ~under
        err = np.linalg.norm(tr.xy[t, ref[vis]] - truth[vis], axis=-1)
        assert np.median(err) <= 0.25 and np.percentile(err, 90) <= 1.0, t
    assert hidden > 100
    assert flagged / hidden >= 0.9
    assert (tr.start > 0).any()  # re-seeded where the bar uncovered texture


def test_confidence_is_zero_where_not_visible_and_in_unit_range():
    rgb, masks = _translation_clip(6, (1.0, 0.5))
    tr = track_points(rgb, masks, TrackParams(stride=8))
    assert np.all(tr.confidence[~tr.visible] == 0)
    assert np.all((tr.confidence >= 0) & (tr.confidence <= 1))
    assert np.all(np.isnan(tr.xy[~tr.visible][:, 0]) | ~tr.visible[~tr.visible])
    starts = tr.start
    for m in range(tr.n_tracks):
        assert np.isnan(tr.xy[: starts[m], m]).all()


def test_chroma_ignores_shading_and_auto_picks_it_for_colour_texture():
    tex = _texture(2)[:64, :64].astype(np.float32)
    assert np.abs(to_chroma(tex).astype(int) - to_chroma(0.6 * tex).astype(int)).max() <= 2
    m = np.ones((64, 64))
    assert choose_image(tex, m) == "chroma"
    grey = np.repeat(tex[..., :1], 3, -1)
    assert choose_image(grey, m) == "gray"


def test_dense_flow_and_sampling_conventions():
    f = np.zeros((4, 5, 2), np.float32)
    f[..., 0] = np.arange(5)[None, :]  # value = column index
    xy = np.array([[0.5, 0.5], [2.0, 1.5], [4.5, 3.5]])
    np.testing.assert_allclose(sample_bilinear(f, xy)[:, 0], [0.0, 1.5, 4.0])
    seeds = seed_points(np.ones((8, 8)), 4)
    np.testing.assert_array_equal(seeds, [[2.5, 2.5], [6.5, 2.5], [2.5, 6.5], [6.5, 6.5]])
    with pytest.raises(TrackingError, match="one shape"):
        dense_flow(np.zeros((4, 4, 3)), np.zeros((5, 4, 3)))
    with pytest.raises(TrackingError, match="unknown flow method"):
        dense_flow(np.zeros((4, 4, 3)), np.zeros((4, 4, 3)), method="nope")  # type: ignore[arg-type]


def test_bad_inputs_name_the_argument():
    with pytest.raises(TrackingError, match="rgb must have shape"):
        track_points(np.zeros((3, 8, 8)), np.zeros((3, 8, 8)))
    with pytest.raises(TrackingError, match="masks must have shape"):
        track_points(np.zeros((3, 8, 8, 3)), np.zeros((2, 8, 8)))
    with pytest.raises(TrackingError, match="stride"):
        TrackParams(stride=0)
    with pytest.raises(TrackingError, match="method"):
        TrackParams(method="x")  # type: ignore[arg-type]


def test_chroma_map_follows_the_video_colour_axis_and_does_not_clip():
    from pipeline.tracking.flow import _opponent, fit_chroma_map, to_chroma

    rng = np.random.default_rng(3)
    # saturated reds to greens (r - g varies, b fixed): the old channel clips most of them
    t = rng.uniform(0, 1, (2, 32, 32, 1)).astype(np.float32)
    rgb = np.concatenate([0.9 * t, 0.9 * (1 - t), np.full_like(t, 0.05)], -1)
    masks = np.ones((2, 32, 32), np.float32)
    masks[:, :4] = 0  # outside: not fitted
    rgb[:, :4] = [0.0, 0.0, 1.0]
    cmap = fit_chroma_map(rgb, masks)
    a, b = _opponent(rgb[masks > 0.5])
    x = np.stack([a, b], 1)
    xc = x - x.mean(0)
    ref_axis = np.linalg.eigh(xc.T @ xc)[1][:, -1]
    assert abs(float(np.dot(cmap.axis, ref_axis))) == pytest.approx(1.0, abs=1e-6)
    out = cmap.apply(rgb)[masks > 0.5]
    old = to_chroma(rgb)[masks > 0.5]
    assert ((old == 0) | (old == 255)).mean() > 0.2  # the fixed scale saturates
    assert ((out == 0) | (out == 255)).mean() == 0.0
    assert out.min() <= 12 and out.max() >= 243  # the video's range fills the 8 bits
    # the level is a monotone function of the projection (same colour, same level)
    proj = x @ np.asarray(cmap.axis)
    order = np.argsort(proj)
    assert np.all(np.diff(out[order].astype(int)) >= 0)
    with pytest.raises(TrackingError, match="16 object pixels"):
        fit_chroma_map(rgb, np.zeros_like(masks))


def test_tracks_of_a_known_translation_are_exact_on_the_chroma_map():
    step = (1.3, -0.7)
    rgb, masks = _translation_clip(8, step)
    tr = track_points(rgb, masks, TrackParams(image="chroma_pca", stride=6, reseed=False))
    ref = tr.start == 0
    assert ref.sum() > 60
    for t in range(1, 8):
        vis = tr.visible[t] & ref
        assert vis.mean() > 0.8 * ref.mean()
        err = np.linalg.norm(tr.xy[t, vis] - (tr.xy[0, vis] + np.array(step) * t), axis=-1)
        assert np.median(err) <= 0.25, (t, float(np.median(err)))
        assert np.percentile(err, 90) <= 0.5

"""Input validation, camera duck typing and backend choice of ``pipeline.render``."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from dm4d_render_scenes import sphere_gaussians

from pipeline.conventions import orbit_camera
from pipeline.render import RenderError, render, render_features
from pipeline.structures import Gaussians

CAM = orbit_camera(0.0, resolution=(12, 10))


def _g(n: int = 20, dtype=torch.float32) -> Gaussians:
    return sphere_gaussians(n, 0, dtype=dtype)


def _with(g: Gaussians, **kw) -> Gaussians:
    fields = {f: getattr(g, f) for f in ("means", "quats_wxyz", "scales", "opacities", "colors")}
    fields.update(kw)
    return Gaussians(**fields)


def test_rejects_non_gaussians():
    with pytest.raises(RenderError, match="gaussians must be a pipeline.structures.Gaussians"):
        render({"means": torch.zeros(1, 3)}, CAM)


def test_rejects_half_precision():
    with pytest.raises(RenderError, match="float32 or float64, got torch.float16"):
        render(_g(dtype=torch.float16), CAM)


@pytest.mark.parametrize("field", ["means", "quats_wxyz", "scales", "opacities", "colors"])
def test_rejects_nan_in_any_field(field):
    g = _g()
    getattr(g, field).view(-1)[3] = float("nan")  # after construction, in place
    with pytest.raises(RenderError, match=f"gaussians.{field} contains NaN"):
        render(g, CAM)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"scales": -torch.ones(20, 3)}, "scales must be >= 0"),
        ({"opacities": torch.full((20,), 1.5)}, r"opacities must lie in \[0, 1\]"),
        ({"opacities": torch.full((20,), -0.1)}, r"opacities must lie in \[0, 1\]"),
        ({"quats_wxyz": torch.zeros(20, 4)}, "quats_wxyz must be non-zero"),
    ],
)
def test_rejects_bad_values(kw, match):
    with pytest.raises(RenderError, match=match):
        render(_with(_g(), **kw), CAM)


@pytest.mark.parametrize(
    "background, match",
    [
        ((1.0, 1.0), r"background must hold 3 values.*got shape \(2,\)"),
        (torch.ones(2, 3), r"background must hold 3 values"),
        ((1.0, float("nan"), 0.0), "background contains NaN"),
        ("white", "background must be None, a tensor or a sequence of 3 floats"),
    ],
)
def test_rejects_bad_backgrounds(background, match):
    with pytest.raises(RenderError, match=match):
        render(_g(), CAM, background=background)


def test_rejects_unknown_backend_and_wrong_device():
    with pytest.raises(RenderError, match="backend must be one of"):
        render(_g(), CAM, backend="opengl")
    with pytest.raises(RenderError, match="backend='cuda' needs CUDA tensors, got device cpu"):
        render(_g(), CAM, backend="cuda")


@pytest.mark.parametrize(
    "camera, match",
    [
        (SimpleNamespace(viewmat=np.eye(4), K=np.eye(3), width=8), "has no 'height'"),
        (SimpleNamespace(viewmat=np.eye(3), K=np.eye(3), width=8, height=8), "viewmat must"),
        (
            SimpleNamespace(
                viewmat=np.eye(4), K=[[10, 1, 4], [0, 10, 4], [0, 0, 1]], width=8, height=8
            ),
            "without skew",
        ),
        (SimpleNamespace(viewmat=np.eye(4), K=np.eye(3), width=0, height=8), "width must be"),
        (
            SimpleNamespace(viewmat=np.full((4, 4), np.nan), K=np.eye(3), width=8, height=8),
            "viewmat contains NaN",
        ),
    ],
)
def test_rejects_bad_cameras(camera, match):
    with pytest.raises(RenderError, match=match):
        render(_g(), camera)


def test_plain_camera_object_renders_like_orbit_camera():
    g = _g(200)
    plain = SimpleNamespace(
        viewmat=torch.as_tensor(CAM.viewmat), K=CAM.K.tolist(), width=12, height=10
    )
    a = render(g, CAM)
    b = render(g, plain)
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.depth, b.depth)


def test_rejects_bad_features():
    g = _g()
    with pytest.raises(RenderError, match=r"features must have shape \(20, D\)"):
        render_features(g, CAM, torch.zeros(19, 3))
    with pytest.raises(RenderError, match="features must match"):
        render_features(g, CAM, torch.zeros(20, 3, dtype=torch.float64))
    with pytest.raises(RenderError, match="features contains NaN"):
        render_features(g, CAM, torch.full((20, 2), float("nan")))


def test_auto_uses_the_cpu_kernels_for_cpu_tensors(monkeypatch):
    import pipeline.render.cpu as cpu_mod

    calls = []
    real = cpu_mod.render_cpu

    def spy(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(cpu_mod, "render_cpu", spy)
    auto = render(_g(), CAM, backend="auto")
    assert calls == [1]
    ref = render(_g(), CAM, backend="reference")
    assert calls == [1]
    # float32 callers: exp is evaluated in float32 by the kernels (1 ulp of the result)
    torch.testing.assert_close(auto.rgb, ref.rgb, rtol=1e-6, atol=1e-7)


def test_outputs_have_documented_shapes_and_dtype():
    for dtype in (torch.float32, torch.float64):
        out = render(_g(dtype=dtype), CAM, backend="cpu")
        assert out.rgb.shape == (10, 12, 3) and out.rgb.dtype == dtype
        assert out.alpha.shape == (10, 12, 1) and out.depth.shape == (10, 12, 1)
        assert float(out.alpha.min()) >= 0 and float(out.alpha.max()) <= 1

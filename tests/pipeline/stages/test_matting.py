"""Local matting models through the real loader: tiny random-weight nets saved as TorchScript,
ONNX (dynamic, fixed batch, fixed size, NHWC with a sidecar) and torch.export, checked against
torch / numpy references; sidecar validation; errors that never show server paths; the
registry by name."""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.stages.errors import MattingUnavailable
from pipeline.stages.matting import (
    MattingModel,
    MattingSpec,
    available,
    load_spec,
    parse_registry,
    resolve_model,
    sidecar_path,
)

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")
# torch.jit.script/save are deprecated in torch 2.9+, and still the TorchScript files we load
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning:torch.*")


class TinyNet(torch.nn.Module):
    """Two 3x3 convs and a sigmoid: [N, 3, H, W] -> [N, 1, H, W]."""

    def __init__(self) -> None:
        super().__init__()
        self.a = torch.nn.Conv2d(3, 4, 3, padding=1)
        self.b = torch.nn.Conv2d(4, 1, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.b(torch.relu(self.a(x))))


class NhwcTwoHeads(torch.nn.Module):
    """NHWC input; outputs (a mean map [N, H, W], logits [N, H, W, 2] = x @ W + b): a 1x1
    conv whose output is analytic."""

    def __init__(self, w: np.ndarray, b: np.ndarray) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.from_numpy(w))
        self.b = torch.nn.Parameter(torch.from_numpy(b))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return x.mean(-1), x @ self.w + self.b


def _export_onnx(model: torch.nn.Module, example: torch.Tensor, path: Path, axes: dict) -> Path:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (example,),
            str(path),
            dynamo=False,  # the dynamo exporter needs onnxscript, absent here
            input_names=["x"],
            dynamic_axes={"x": axes} if axes else None,
        )
    return path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """TinyNet's weights as TorchScript, ONNX with dynamic N/H/W, and ONNX with batch 1."""
    torch.manual_seed(0)
    net = TinyNet().eval()
    d = tmp_path_factory.mktemp("tiny")
    ts = d / "tiny.pt"
    torch.jit.save(torch.jit.script(net), str(ts))
    ex = torch.rand(1, 3, 16, 16)
    onnx_dyn = _export_onnx(net, ex, d / "tiny.onnx", {0: "n", 2: "h", 3: "w"})
    onnx_b1 = _export_onnx(net, ex, d / "tiny_b1.onnx", {2: "h", 3: "w"})
    return net, ts, onnx_dyn, onnx_b1


def _frames(seed: int = 1) -> list[np.ndarray]:
    """Mixed sizes and dtypes: three 24x32 uint8 RGB, one 24x32 float RGBA, two 20x18."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = [rng.integers(0, 256, (24, 32, 3), dtype=np.uint8) for _ in range(3)]
    out.append(rng.random((24, 32, 4), dtype=np.float32))
    out += [rng.integers(0, 256, (20, 18, 3), dtype=np.uint8) for _ in range(2)]
    return out


def _torch_ref(net: torch.nn.Module, frame: np.ndarray) -> np.ndarray:
    rgb = frame[..., :3]
    x = rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else rgb.astype(np.float32)
    with torch.no_grad():
        y = net(torch.from_numpy(x.transpose(2, 0, 1)[None].copy()))
    return y[0, 0].numpy()


def test_torchscript_and_onnx_match_the_torch_reference(tiny):
    net, ts, onnx_dyn, _ = tiny
    frames = _frames()
    m_ts, m_onnx = MattingModel(ts), MattingModel(onnx_dyn)
    assert m_ts.spec == m_onnx.spec == MattingSpec()  # no sidecar: the defaults
    a_ts, a_onnx = m_ts.predict(frames), m_onnx.predict(frames)
    for f, x, y in zip(frames, a_ts, a_onnx):
        assert x.shape == y.shape == f.shape[:2]
        assert x.dtype == y.dtype == np.float32
        np.testing.assert_allclose(x, _torch_ref(net, f), atol=1e-5)
        np.testing.assert_allclose(y, x, atol=1e-4)
    # uint8 and the same frame as float in [0, 1] give the same alpha
    np.testing.assert_allclose(m_onnx(frames[0] / np.float32(255)), a_onnx[0], atol=1e-6)
    assert m_onnx.predict([]) == []


def test_batched_predict_equals_per_frame_calls(tiny, tmp_path):
    _, ts, onnx_dyn, _ = tiny
    frames = _frames(2)
    for src in (ts, onnx_dyn):
        path = tmp_path / src.name
        path.write_bytes(src.read_bytes())
        sidecar_path(path).write_text(json.dumps({"batch": 2}))
        model = MattingModel(path)
        assert model.batch == 2
        calls: list[tuple[int, ...]] = []
        forward = model._forward
        model._forward = lambda x, f=forward, c=calls: c.append(x.shape) or f(x)  # type: ignore[method-assign]
        batched = model.predict(frames)
        # four 24x32 frames in calls of 2, 2; two 20x18 frames in one call
        assert calls == [(2, 3, 24, 32), (2, 3, 24, 32), (2, 3, 20, 18)]
        single = [model(f) for f in frames]
        for a, b, f in zip(batched, single, frames):
            assert a.shape == f.shape[:2]
            np.testing.assert_allclose(a, b, atol=1e-5)


def test_long_side_is_capped_and_alpha_comes_back_at_frame_size(tiny):
    net, ts, _, _ = tiny
    model = MattingModel(ts, max_side=16)
    calls: list[tuple[int, ...]] = []
    forward = model._forward
    model._forward = lambda x: calls.append(x.shape) or forward(x)  # type: ignore[method-assign]
    flat = np.full((40, 64, 3), (30, 140, 220), np.uint8)  # constant: resizing is exact
    alpha = model(flat)
    assert calls == [(1, 3, 10, 16)] and alpha.shape == (40, 64)
    ref = _torch_ref(net, flat[:10, :16])
    np.testing.assert_allclose(alpha[20, 32], ref[5, 8], atol=1e-5)  # interior pixel


@pytest.mark.parametrize("fixed_batch", [1, 2])
def test_onnx_with_a_fixed_batch_dimension(tiny, tmp_path, fixed_batch):
    net, _, _, onnx_b1 = tiny
    if fixed_batch == 1:
        path = onnx_b1
    else:
        path = _export_onnx(net, torch.rand(2, 3, 16, 16), tmp_path / "b2.onnx", {2: "h", 3: "w"})
    model = MattingModel(path)  # sidecar-less default batch is 4
    assert model.batch == fixed_batch
    frames = _frames(3)
    for f, a in zip(frames, model.predict(frames)):  # 4 + 2 frames: padded where short
        np.testing.assert_allclose(a, _torch_ref(net, f), atol=1e-4)


def test_fixed_size_models(tiny, tmp_path):
    """An ONNX input fixed at 16x16 sets input_size; the sidecar's input_size resizes too."""
    net, ts, _, _ = tiny
    fixed = _export_onnx(net, torch.rand(1, 3, 16, 16), tmp_path / "fixed.onnx", {})
    model = MattingModel(fixed)
    assert model.spec.input_size == (16, 16) and model.batch == 1
    flat = np.full((30, 50, 3), (200, 60, 10), np.uint8)
    ref = _torch_ref(net, flat[:16, :16])
    alpha = model(flat)
    assert alpha.shape == (30, 50)
    np.testing.assert_allclose(alpha[15, 25], ref[8, 8], atol=1e-5)
    # the same size through a TorchScript sidecar, as an int and as [H, W]
    for i, size in enumerate((16, [16, 16])):
        path = tmp_path / f"ts{i}.pt"
        path.write_bytes(ts.read_bytes())
        sidecar_path(path).write_text(json.dumps({"input_size": size}))
        np.testing.assert_allclose(MattingModel(path)(flat), alpha, atol=1e-4)
    sidecar_path(fixed).write_text(json.dumps({"input_size": [32, 32]}))
    with pytest.raises(MattingUnavailable, match=r"input_size \[32, 32\].*fixed at \[16, 16\]"):
        MattingModel(fixed)


def test_sidecar_layout_is_applied_nhwc_0_255_bgr_logits_second_output(tmp_path):
    rng = np.random.default_rng(4)
    w = (rng.standard_normal((3, 2)) * 0.5).astype(np.float32)
    b = np.array([0.1, -0.3], np.float32)
    path = _export_onnx(
        NhwcTwoHeads(w, b),
        torch.rand(1, 16, 16, 3),
        tmp_path / "nhwc.onnx",
        {0: "n", 1: "h", 2: "w"},
    )
    spec = {
        "layout": "nhwc",
        "input_range": "0-255",
        "channels": "bgr",
        "mean": [100.0, 120.0, 130.0],
        "std": [50.0, 60.0, 70.0],
        "output": "logits",
        "output_index": 1,
        "output_channel": 1,
        "batch": 3,
    }
    sidecar_path(path).write_text(json.dumps(spec))
    model = MattingModel(path)
    assert model.spec.layout == "nhwc" and model.spec.mean == (100.0, 120.0, 130.0)
    frames = [rng.integers(0, 256, (12, 20, 3), dtype=np.uint8) for _ in range(4)]
    frames.append(rng.random((9, 7, 3)))  # float64 in [0, 1]
    for f, a in zip(frames, model.predict(frames)):
        x = f.astype(np.float64) * (255.0 if f.dtype != np.uint8 else 1.0)
        x = (x[..., ::-1] - spec["mean"]) / spec["std"]  # BGR order, per-channel
        ref = 1.0 / (1.0 + np.exp(-(x @ w[:, 1] + b[1])))
        assert a.shape == f.shape[:2]
        np.testing.assert_allclose(a, ref, atol=1e-5)
        assert 0.02 < ref.min() and ref.max() < 0.98  # the sigmoid is not saturated
    # the first output (the mean map, not a logit) through the same sidecar
    sidecar_path(path).write_text(json.dumps({**spec, "output_index": 0, "output": "alpha"}))
    f = frames[0]
    x = (f[..., ::-1].astype(np.float64) - spec["mean"]) / spec["std"]
    np.testing.assert_allclose(MattingModel(path)(f), np.clip(x.mean(-1), 0, 1), atol=1e-5)


def test_load_spec_values(tmp_path):
    path = tmp_path / "m.onnx"
    assert load_spec(path) == MattingSpec()
    sidecar_path(path).write_text(
        json.dumps({"input_size": 320, "channels": "BGR", "max_side": 512, "size_multiple": 32})
    )
    s = load_spec(path)
    assert (s.input_size, s.channels, s.max_side) == ((320, 320), "bgr", 512)
    sidecar_path(path).write_text(json.dumps({"input_size": [240, 320]}))
    assert load_spec(path).input_size == (240, 320)
    sidecar_path(path).write_text(json.dumps({"input_size": None}))
    assert load_spec(path).input_size is None
    s = MattingSpec(max_side=100, size_multiple=32)
    assert s.target_size(300, 200) == (96, 64) and s.target_size(50, 40) == (64, 32)
    assert MattingSpec().target_size(300, 200) == (300, 200)  # never upscaled
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.batch = 2  # type: ignore[misc]


@pytest.mark.parametrize(
    ("content", "key"),
    [
        ({"colour": "rgb"}, "colour"),
        ({"layout": "nhcw"}, "layout"),
        ({"channels": 3}, "channels"),
        ({"input_range": "0-65535"}, "input_range"),
        ({"output": "mask"}, "output"),
        ({"batch": 0}, "batch"),
        ({"batch": True}, "batch"),
        ({"max_side": 1.5}, "max_side"),
        ({"output_index": -1}, "output_index"),
        ({"mean": [0, 0]}, "mean"),
        ({"mean": [0, "a", 0]}, "mean"),
        ({"std": [1, 0, 1]}, "std"),
        ({"input_size": [1, 2, 3]}, "input_size"),
        ({"input_size": 0}, "input_size"),
        ("[1, 2]", "JSON object"),
        ("{not json", "cannot read"),
    ],
)
def test_bad_sidecar_is_matting_unavailable(tiny, tmp_path, content, key):
    _, ts, _, _ = tiny
    path = tmp_path / "secret" / "m.pt"
    path.parent.mkdir()
    path.write_bytes(ts.read_bytes())
    text = content if isinstance(content, str) else json.dumps(content)
    sidecar_path(path).write_text(text)
    with pytest.raises(MattingUnavailable) as e:
        MattingModel(path)
    assert e.value.code == "matting_unavailable"
    assert key in e.value.message and "m.pt.json" in e.value.message
    assert str(tmp_path) not in str(e.value) and "secret" not in str(e.value)


def test_missing_and_broken_files_never_show_the_directory(tmp_path):
    secret = tmp_path / "srv-private-models"
    secret.mkdir()
    with pytest.raises(MattingUnavailable, match="not a file") as e:
        MattingModel(secret / "nope.onnx")
    assert "nope.onnx" in e.value.message and "never downloaded" in e.value.message
    assert str(secret) not in str(e.value) and "srv-private" not in str(e.value)
    for name, kind in (("bad.onnx", "ONNX"), ("bad.pt", "TorchScript"), ("bad.pt2", "export")):
        (secret / name).write_bytes(b"not a model")
        with pytest.raises(MattingUnavailable, match=kind) as e:
            MattingModel(secret / name)
        assert name in e.value.message
        assert "srv-private" not in str(e.value) and str(tmp_path) not in str(e.value)


class _Flat(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.flatten(1)


class _Batch1Only(torch.nn.Module):
    """Works only for one frame per call (a hard-coded batch of 1)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.mean(1).view(1, 1, x.shape[2], x.shape[3])


def test_wrong_outputs_are_matting_unavailable(tiny, tmp_path):
    flat = tmp_path / "flat.pt"
    torch.jit.save(torch.jit.script(_Flat()), str(flat))
    frame = np.zeros((8, 10, 3), np.uint8)
    for frames in ([frame], [frame, frame]):
        with pytest.raises(MattingUnavailable, match=r"must return alpha.*got shape"):
            MattingModel(flat).predict(frames)
    _, ts, _, _ = tiny
    for extra, match in (({"output_index": 1}, "1 output"), ({"output_channel": 2}, "channel")):
        path = tmp_path / f"x{len(match)}.pt"
        path.write_bytes(ts.read_bytes())
        sidecar_path(path).write_text(json.dumps(extra))
        with pytest.raises(MattingUnavailable, match=match):
            MattingModel(path)(frame)


def test_torchscript_that_only_takes_batch_1_falls_back_to_single_frames(tmp_path):
    path = tmp_path / "b1.pt"
    torch.jit.save(torch.jit.script(_Batch1Only()), str(path))
    model = MattingModel(path)
    frames = _frames(5)
    alphas = model.predict(frames)
    assert model.batch == 1
    for f, a in zip(frames, alphas):
        rgb = f[..., :3] / (255.0 if f.dtype == np.uint8 else 1.0)
        np.testing.assert_allclose(a, rgb.mean(-1), atol=1e-5)


def test_torch_export_program_with_a_static_batch_of_one(tiny, tmp_path):
    net, _, _, _ = tiny
    path = tmp_path / "tiny.pt2"
    dims = {"x": {2: torch.export.Dim("h", min=4), 3: torch.export.Dim("w", min=4)}}
    torch.export.save(
        torch.export.export(net, (torch.rand(1, 3, 16, 16),), dynamic_shapes=dims), path
    )
    model = MattingModel(path)
    assert model.batch == 1
    frames = _frames(6)[:4]
    for f, a in zip(frames, model.predict(frames)):
        np.testing.assert_allclose(a, _torch_ref(net, f), atol=1e-5)


def test_masks_reexports_the_model():
    from pipeline.stages import masks

    assert masks.MattingModel is MattingModel


def test_registry_parsing():
    reg = parse_registry(" rvm=/models/rvm.onnx, modnet.v2 = ~/m/modnet.pt ,")
    assert reg == {"rvm": Path("/models/rvm.onnx"), "modnet.v2": Path("~/m/modnet.pt").expanduser()}
    assert available(reg) == ["modnet.v2", "rvm"]
    assert parse_registry("") == {} and available({}) == []
    assert parse_registry("a=/x=y.onnx") == {"a": Path("/x=y.onnx")}  # split at the first '='
    for text, match in (
        ("a=/x.onnx,a=/y.onnx", "duplicate model name 'a'"),
        ("bad name=/x.onnx", "bad model name 'bad name'"),
        ("a/b=/x.onnx", "bad model name"),
        ("=/x.onnx", "bad model name ''"),
        ("x" * 65 + "=/x.onnx", "bad model name"),
        ("rvm", "must be name=path"),
        ("rvm=", "must be name=path"),
    ):
        with pytest.raises(ValueError, match=match):
            parse_registry(text)
    assert parse_registry("x" * 64 + "=/x.onnx")


def test_resolve_model():
    reg = parse_registry("b=/srv/models/b.pt,a=/srv/models/a.onnx")
    assert resolve_model("a", reg) == Path("/srv/models/a.onnx")
    with pytest.raises(MattingUnavailable) as e:
        resolve_model("x", reg)
    assert e.value.message == "unknown matting model 'x'; registered: a, b"
    assert e.value.code == "matting_unavailable" and "/srv" not in str(e.value)
    with pytest.raises(MattingUnavailable, match="registered: none"):
        resolve_model("a", {})


class RedIsAlpha(torch.nn.Module):
    """alpha = the red channel: a "matting model" whose answer is known exactly."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, :1]


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_preprocess_masks_through_a_local_model(tmp_path, fmt):
    """mask=auto with matting_model_path: the stage loads the file through the real code
    and the working masks are the model's alpha (a red disc on a dark, textured frame)."""
    from pipeline.config import preset
    from pipeline.stages import preprocess
    from pipeline.stages.context import CollectingSink, StageContext
    from pipeline.stages.video_io import read_frames

    net = RedIsAlpha().eval()
    ex = torch.rand(1, 3, 40, 56)
    if fmt == "onnx":
        path = _export_onnx(net, ex, tmp_path / "red.onnx", {0: "n", 2: "h", 3: "w"})
    else:
        path = tmp_path / "red.pt"
        torch.jit.trace(net, ex).save(str(path))
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:60, 0:80]
    folder = tmp_path / "frames"
    folder.mkdir()
    import cv2

    for i in range(3):
        img = (rng.random((60, 80, 3)) * 90).astype(np.uint8)
        img[..., 0] = 0  # no red in the background
        disc = (xx - 30 - 5 * i) ** 2 + (yy - 30) ** 2 < 12**2
        img[disc] = (255, 40, 40)
        cv2.imwrite(str(folder / f"f{i}.png"), img[..., ::-1])
    cfg = preset().with_overrides(
        {"preprocess.matting_model_path": str(path), "preprocess.n_frames": 3,
         "preprocess.resolution": 64}
    )  # fmt: skip
    res = preprocess.run(
        cfg, StageContext("preprocess", tmp_path / "pp", CollectingSink()),
        preprocess.Inputs(folder),
    )  # fmt: skip
    assert res.record.mask_method == "matting" and res.record.mask_reason
    assert res.record.mask_details["matting_model"] == path.name
    decoded = read_frames(folder, 3)
    choice = preprocess.compute_masks(decoded, cfg.preprocess)
    for frame, alpha in zip(decoded.frames, choice.alphas, strict=True):
        assert alpha.shape == frame.shape[:2]
        np.testing.assert_allclose(alpha, frame[..., 0] / 255.0, atol=1e-5)
    assert res.frames.masks.shape == (3, 64, 64) and 0.02 < res.frames.masks.mean() < 0.5

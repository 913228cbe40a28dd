"""The learned metrics on tiny random-weight models written in each documented layout:
identical inputs score the identity value, different ones do not; missing or malformed
weights are LearnedMetricUnavailable (the evaluate stage reports them as absent)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from torch import nn

from pipeline.losses import learned
from pipeline.losses.learned import (
    ClipImageSimilarity,
    LearnedMetricUnavailable,
    Lpips,
    VideoFeatures,
)
from pipeline.losses.metrics import frechet_distance, gaussian_stats


def _images(n: int, side: int = 64, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).random((n, side, side, 3)).astype(np.float32)


# -- LPIPS --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def lpips_folder(tmp_path_factory):
    torch.manual_seed(0)
    net = Lpips()
    for k in range(5):  # LPIPS heads are non-negative (the original clamps them)
        head = getattr(net, f"lin{k}").model[1]
        head.weight.data.abs_()
    folder = tmp_path_factory.mktemp("lpips")
    torch.save(net.state_dict(), folder / learned.LPIPS_FILE)
    return folder, net


def test_lpips_state_dict_layout_is_the_documented_one(lpips_folder):
    _, net = lpips_folder
    keys = set(net.state_dict())
    trunk = {f"features.{i}.{p}" for i in (0, 3, 6, 8, 10) for p in ("weight", "bias")}
    heads = {f"lin{k}.model.1.weight" for k in range(5)}
    assert keys == trunk | heads
    assert net.state_dict()["lin2.model.1.weight"].shape == (1, 384, 1, 1)


def test_lpips_of_identical_images_is_zero_and_positive_otherwise(lpips_folder):
    folder, _ = lpips_folder
    net = Lpips.load(folder)
    a, b = _images(2), _images(2, seed=1)
    assert net.distance(a, a) == pytest.approx([0.0, 0.0], abs=1e-7)
    d = net.distance(a, b)
    assert all(x > 1e-3 for x in d)
    assert net.distance(a[0], b[0])[0] == pytest.approx(d[0], rel=1e-5)  # single image
    noisy = np.clip(a + 0.02 * _images(2, seed=2), 0, 1)
    assert max(net.distance(a, noisy)) < min(d)  # a small change is closer than another image


def test_lpips_loads_the_two_original_files(lpips_folder, tmp_path):
    _, net = lpips_folder
    state = net.state_dict()
    trunk = {k: v for k, v in state.items() if k.startswith("features.")}
    trunk["classifier.1.weight"] = torch.zeros(2, 2)  # a whole torchvision AlexNet: ignored
    torch.save(trunk, tmp_path / learned.ALEXNET_FILE)
    torch.save({k: v for k, v in state.items() if k.startswith("lin")},
               tmp_path / learned.LPIPS_HEADS_FILE)  # fmt: skip
    a, b = _images(1), _images(1, seed=3)
    assert Lpips.load(tmp_path).distance(a, b) == pytest.approx(net.distance(a, b), rel=1e-6)


def test_lpips_refuses_missing_or_wrong_weights(tmp_path):
    with pytest.raises(LearnedMetricUnavailable, match="do not exist"):
        Lpips.load(tmp_path / "nope")
    with pytest.raises(LearnedMetricUnavailable, match="holds neither"):
        Lpips.load(tmp_path)
    torch.save({"features.0.weight": torch.zeros(1)}, tmp_path / learned.LPIPS_FILE)
    with pytest.raises(LearnedMetricUnavailable, match="LPIPS weights"):
        Lpips.load(tmp_path)


# -- CLIP ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def clip_folder(tmp_path_factory):
    from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel

    torch.manual_seed(0)
    small = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                 num_attention_heads=2)  # fmt: skip
    config = CLIPConfig(
        text_config={**small, "vocab_size": 99, "max_position_embeddings": 16},
        vision_config={**small, "image_size": 32, "patch_size": 8},
        projection_dim=16,
    )
    folder = tmp_path_factory.mktemp("clip")
    CLIPModel(config).save_pretrained(folder)
    CLIPImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32}
                       ).save_pretrained(folder)  # fmt: skip
    return folder


def test_clip_similarity_of_identical_images_is_one(clip_folder):
    clip = ClipImageSimilarity.load(clip_folder)
    a, b = list(_images(2, 48)), list(_images(2, 48, seed=5))
    assert clip.similarity(a, a) == pytest.approx([1.0, 1.0], abs=1e-5)
    other = clip.similarity(a, b)
    assert all(-1.0 <= x < 0.9999 for x in other)


def test_clip_refuses_a_folder_without_a_model(tmp_path):
    with pytest.raises(LearnedMetricUnavailable, match="CLIP"):
        ClipImageSimilarity.load(tmp_path)


# -- FVD ----------------------------------------------------------------------------------
class _TinyVideoNet(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.input_size = 32
        self.conv = nn.Conv3d(3, 8, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [N, 3, T, S, S] -> [N, 16]
        h = torch.relu(self.conv(x))
        return torch.cat([h.mean(dim=(2, 3, 4)), x.mean(dim=(2, 3, 4)).repeat(1, 8)[:, :8]], 1)


@pytest.fixture(scope="module")
def fvd_file(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("fvd") / "i3d_tiny.pt"
    with warnings.catch_warnings():  # torch.jit is deprecated, and the format FVD ships in
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(_TinyVideoNet()).save(str(path))
    return path


def test_fvd_of_identical_sets_is_zero_and_a_shifted_set_is_farther(fvd_file):
    feats = VideoFeatures.load(fvd_file.parent)  # the folder holding one file
    assert feats.size == 32
    rng = np.random.default_rng(0)
    clips = [rng.random((4, 40, 40, 3)).astype(np.float32) * 0.6 for _ in range(6)]
    real = gaussian_stats(feats.features(clips))
    assert feats.features(clips).shape == (6, 16)
    assert frechet_distance(*real, *real) == pytest.approx(0.0, abs=1e-9)
    near = gaussian_stats(feats.features([c + 0.05 for c in clips]))
    far = gaussian_stats(feats.features([c + 0.3 for c in clips]))
    d_near, d_far = frechet_distance(*real, *near), frechet_distance(*real, *far)
    assert 0 < d_near < d_far


def test_fvd_refuses_what_is_not_torchscript(tmp_path):
    with pytest.raises(LearnedMetricUnavailable, match="exactly one"):
        VideoFeatures.load(tmp_path)
    (tmp_path / "model.pt").write_bytes(b"not a model")
    with pytest.raises(LearnedMetricUnavailable, match="FVD model"):
        VideoFeatures.load(tmp_path / "model.pt")

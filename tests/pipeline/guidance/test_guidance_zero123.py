"""Zero123-family guidance through the real loading code, on tiny random-weight models
written in both diffusers layouts: loading, the clear error for a broken folder, the SDS
gradient against a hand computation, and that importing the pipeline needs no diffusers."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
import torch

pytest.importorskip("diffusers")
pytest.importorskip("transformers")

from pipeline.conventions.cameras import orbit_camera, reference_camera  # noqa: E402
from pipeline.guidance import GuidanceModelError, load_guidance, view_angles  # noqa: E402
from pipeline.guidance.tiny import write_tiny_model  # noqa: E402

LAYOUTS = {"cc_projection": "zero123-xl-tiny", "clip_camera_projection": "stable-zero123-tiny"}


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    return {lay: write_tiny_model(root / name, lay) for lay, name in LAYOUTS.items()}


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_both_layouts_load_with_their_embedding(folders, layout):
    g = load_guidance("zero123", str(folders[layout]))
    assert g.layout.projection == layout
    assert g.embedding == ("zero123" if layout == "cc_projection" else "stable_zero123")
    assert g.dtype == torch.float32  # CPU: fp32
    assert g.image_side == 64 and g.num_train == 1000
    assert not any(p.requires_grad for p in g.unet.parameters())
    cond = g.condition(torch.rand(3, 48, 48, 3), reference_camera(48))
    assert cond.clip.shape == (3, 1, 12) and cond.latents.shape == (3, 4, 8, 8)
    # the projection is the folder's own layer, read from its weights file
    assert g.projection.in_features == 16 and g.projection.out_features == 16
    forced = load_guidance("zero123", str(folders[layout]), embedding="zero123")
    assert forced.embedding == "zero123"


def test_sds_gradient_equals_w_times_guided_residual(folders):
    """dL/dz = w(t)(ε̂ − ε) / B, with ε̂ recomputed here from the UNet by hand."""
    g = load_guidance("zero123", str(folders["clip_camera_projection"]))
    ref = reference_camera(64)
    cond = g.condition(torch.rand(1, 64, 64, 3, generator=torch.Generator().manual_seed(1)), ref)
    views = [orbit_camera(90.0, 20.0, resolution=64), orbit_camera(-150.0, 0.0, resolution=64)]
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(2, 4, 8, 8, generator=gen).requires_grad_(True)
    cam = g.camera_rows(cond, views)
    out = g.sds_latents(
        z,
        cond,
        cam,
        guidance_scale=5.0,
        t_range=(0.3, 0.6),
        generator=torch.Generator().manual_seed(7),
    )
    out.loss.backward()
    # the draws: t first, then ε, from the given generator
    again = torch.Generator().manual_seed(7)
    t = torch.randint(300, 601, (2,), generator=again)
    noise = torch.randn(2, 4, 8, 8, generator=again)
    assert torch.equal(out.t, t) and torch.equal(out.noise, noise)
    # ε̂ by hand: Zero123's conditional and unconditional (zeroed) inputs, CFG with s = 5
    a = g.alphas_cumprod[t].reshape(2, 1, 1, 1)
    z_t = a.sqrt() * z.detach() + (1 - a).sqrt() * noise
    with torch.no_grad():
        cam_by_hand = torch.tensor(
            [
                [-20 * torch.pi / 180, 1.0, 0.0, torch.pi / 2],  # stable: polar of the input
                [0.0, -0.5, -(3**0.5) / 2, torch.pi / 2],
            ]
        )[:, None, :]
        torch.testing.assert_close(cam, cam_by_hand, atol=1e-6, rtol=0)
        emb = g.projection(torch.cat([cond.clip.repeat(2, 1, 1), cam_by_hand], -1))
        lat = cond.latents.repeat(2, 1, 1, 1)
        e_c = g.unet(torch.cat([z_t, lat], 1), t, encoder_hidden_states=emb).sample
        e_u = g.unet(
            torch.cat([z_t, torch.zeros_like(lat)], 1), t, encoder_hidden_states=emb * 0
        ).sample
    eps_hat = e_u + 5.0 * (e_c - e_u)
    w = 1 - a
    torch.testing.assert_close(z.grad, w * (eps_hat - noise) / 2, atol=1e-5, rtol=1e-4)
    assert (z.grad.abs() > 0).all()


def test_sds_of_renders_reaches_the_pixels_and_is_seeded(folders):
    g = load_guidance("zero123", str(folders["cc_projection"]), gradient_checkpointing=True)
    cond = g.condition(torch.rand(1, 64, 64, 3), reference_camera(64))
    views = [orbit_camera(45.0, 10.0, resolution=96)]
    grads, losses = [], []
    for _ in range(2):
        rgb = torch.rand(1, 96, 96, 3, generator=torch.Generator().manual_seed(2))
        rgb.requires_grad_(True)
        out = g.sds(rgb, cond, views, guidance_scale=3.0, t_range=(0.02, 0.98),
                    generator=torch.Generator().manual_seed(5))  # fmt: skip
        out.loss.backward()
        grads.append(rgb.grad)
        losses.append(float(out.loss.detach()))
    assert losses[0] == losses[1] and torch.isfinite(torch.tensor(losses)).all()
    assert torch.equal(grads[0], grads[1])
    assert torch.isfinite(grads[0]).all() and grads[0].abs().sum() > 0


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_a_folder_missing_a_file_is_one_clear_error(folders, tmp_path):
    broken = _copy(folders["cc_projection"], tmp_path / "xl")
    (broken / "unet" / "diffusion_pytorch_model.safetensors").unlink()
    (broken / "scheduler" / "scheduler_config.json").unlink()
    with pytest.raises(GuidanceModelError) as e:
        load_guidance("zero123", str(broken))
    msg = str(e.value)
    assert "missing unet/ weights" in msg and "missing scheduler/scheduler_config.json" in msg
    assert str(broken) in msg

    no_proj = _copy(folders["clip_camera_projection"], tmp_path / "stable")
    shutil.rmtree(no_proj / "clip_camera_projection")
    index = json.loads((no_proj / "model_index.json").read_text())
    del index["clip_camera_projection"]
    (no_proj / "model_index.json").write_text(json.dumps(index))
    with pytest.raises(GuidanceModelError, match="camera projection"):
        load_guidance("zero123", str(no_proj))

    bad_json = _copy(folders["cc_projection"], tmp_path / "badjson")
    (bad_json / "vae" / "config.json").write_text("{not json")
    with pytest.raises(GuidanceModelError, match="unreadable vae/config.json"):
        load_guidance("zero123", str(bad_json))

    with pytest.raises(GuidanceModelError, match="does not exist"):
        load_guidance("zero123", str(tmp_path / "nowhere"))
    with pytest.raises(GuidanceModelError, match="model_path is not set"):
        load_guidance("zero123", None)


def test_fp16_variant_weights_alone_load(folders, tmp_path):
    """Some conversions ship only ``*.fp16.*`` files: they load as diffusers' fp16 variant."""
    v = _copy(folders["clip_camera_projection"], tmp_path / "stable-variant")
    for comp in ("unet", "vae"):
        f = v / comp / "diffusion_pytorch_model.safetensors"
        f.rename(f.with_name("diffusion_pytorch_model.fp16.safetensors"))
    g = load_guidance("zero123", str(v))
    ref = load_guidance("zero123", str(folders["clip_camera_projection"]))
    for a, b in zip(g.unet.parameters(), ref.unet.parameters()):
        assert torch.equal(a, b)


def test_a_mismatched_model_is_named(folders, tmp_path):
    odd = _copy(folders["cc_projection"], tmp_path / "odd")
    bad = {"projection.weight": torch.zeros(16, 20), "projection.bias": torch.zeros(16)}
    torch.save(bad, odd / "cc_projection" / "diffusion_pytorch_model.bin")
    with pytest.raises(GuidanceModelError, match="takes 20 inputs"):
        load_guidance("zero123", str(odd))


def test_importing_the_pipeline_needs_no_diffusers():
    code = (
        "import sys; sys.modules['diffusers'] = None; sys.modules['transformers'] = None\n"
        "import pipeline.guidance, pipeline.stages.refine, pipeline.stages.dynamic\n"
        "from pipeline.guidance import load_guidance, GuidanceModelError\n"
        "try:\n"
        "    load_guidance('zero123', '.')\n"
        "except GuidanceModelError as e:\n"
        "    print('ERR', e)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "ERR" in r.stdout and "pip install 'dm4d[guidance]'" in r.stdout


def test_the_reference_view_maps_to_zero_change(folders):
    g = load_guidance("zero123", str(folders["cc_projection"]))
    cond = g.condition(torch.rand(1, 64, 64, 3), reference_camera(64))
    assert view_angles(reference_camera(64)) == cond.angles
    rows = g.camera_rows(cond, [reference_camera(64)])
    torch.testing.assert_close(rows, torch.tensor([[[0.0, 0.0, 1.0, 0.0]]]))

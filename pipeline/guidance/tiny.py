"""Tiny random-weight Zero123-family folders in both diffusers layouts, for tests and the
GPU benchmark: real diffusers / transformers classes with tiny channel counts, written with
``save_pretrained``, so they load through exactly the code a real model does.

``latent_side`` sets the UNet's sample size; the VAE downsamples 8× like Stable
Diffusion's (four levels), so the model's input side is ``8 × latent_side`` (32 -> 256 px,
the real Zero123 size).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import torch

from pipeline.guidance.layout import PROJECTIONS
from pipeline.guidance.zero123 import require_libraries

Layout = Literal["cc_projection", "clip_camera_projection"]
CLIP_SIDE = 32  # the tiny image encoder's input (the real one: 224)


def write_tiny_model(
    folder: str | Path,
    layout: Layout = "cc_projection",
    *,
    latent_side: int = 8,
    seed: int = 0,
    width: int = 8,
) -> Path:
    """Write a random tiny model to ``folder`` (created) and return it. ``layout``:
    ``cc_projection`` (Zero123-XL community conversion, ``projection.*`` weights in a .bin
    file) or ``clip_camera_projection`` (Zero123Pipeline conversions, ``proj.*`` weights in
    safetensors)."""
    if layout not in PROJECTIONS:
        raise ValueError(f"layout must be one of {PROJECTIONS}, got {layout!r}")
    diffusers, transformers = require_libraries()
    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    clip_dim, cross = 12, 16
    vae = diffusers.AutoencoderKL(
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        block_out_channels=(width,) * 4,
        latent_channels=4,
        norm_num_groups=width // 2,
        layers_per_block=1,
        sample_size=8 * latent_side,
    )
    unet = diffusers.UNet2DConditionModel(
        sample_size=latent_side,
        in_channels=8,
        out_channels=4,
        layers_per_block=1,
        block_out_channels=(width, 2 * width),
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
        cross_attention_dim=cross,
        attention_head_dim=4,
        norm_num_groups=width // 2,
    )
    clip_cfg = transformers.CLIPVisionConfig(
        hidden_size=16,
        intermediate_size=32,
        projection_dim=clip_dim,
        num_hidden_layers=1,
        num_attention_heads=2,
        image_size=CLIP_SIDE,
        patch_size=8,
    )
    encoder = transformers.CLIPVisionModelWithProjection(clip_cfg)
    vae.save_pretrained(root / "vae")
    unet.save_pretrained(root / "unet")
    encoder.save_pretrained(root / "image_encoder")
    diffusers.DDIMScheduler(
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule="scaled_linear",
        clip_sample=False,
        set_alpha_to_one=False,
        steps_offset=1,
    ).save_pretrained(root / "scheduler")
    (root / "feature_extractor").mkdir(exist_ok=True)
    (root / "feature_extractor" / "preprocessor_config.json").write_text(json.dumps({
        "image_processor_type": "CLIPImageProcessor",
        "size": {"shortest_edge": CLIP_SIDE},
        "crop_size": {"height": CLIP_SIDE, "width": CLIP_SIDE},
        "do_resize": True, "do_center_crop": True, "do_normalize": True,
        "image_mean": [0.48145466, 0.4578275, 0.40821073],
        "image_std": [0.26862954, 0.26130258, 0.27577711],
    }, indent=1))  # fmt: skip
    linear = torch.nn.Linear(clip_dim + 4, cross)
    proj = root / layout
    proj.mkdir(exist_ok=True)
    if layout == "cc_projection":
        cfg = {"_class_name": "CCProjection", "in_channel": clip_dim + 4, "out_channel": cross}
        state = {f"projection.{k}": v for k, v in linear.state_dict().items()}
        torch.save(state, proj / "diffusion_pytorch_model.bin")
        pipeline_class = "Zero1to3StableDiffusionPipeline"
    else:
        from safetensors.torch import save_file

        cfg = {"_class_name": "CLIPCameraProjection", "embedding_dim": clip_dim,
               "additional_embeddings": 4}  # fmt: skip
        state = {f"proj.{k}": v.contiguous() for k, v in linear.state_dict().items()}
        save_file(state, str(proj / "diffusion_pytorch_model.safetensors"))
        pipeline_class = "Zero123Pipeline"
    (proj / "config.json").write_text(json.dumps(cfg, indent=1))
    index = {
        "_class_name": pipeline_class,
        "_diffusers_version": diffusers.__version__,
        "vae": ["diffusers", "AutoencoderKL"],
        "unet": ["diffusers", "UNet2DConditionModel"],
        "image_encoder": ["transformers", "CLIPVisionModelWithProjection"],
        "scheduler": ["diffusers", "DDIMScheduler"],
        "feature_extractor": ["transformers", "CLIPImageProcessor"],
        layout: [None, cfg["_class_name"]],
        "safety_checker": [None, None],
    }
    (root / "model_index.json").write_text(json.dumps(index, indent=1))
    return root

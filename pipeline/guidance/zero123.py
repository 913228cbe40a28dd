"""Zero123-family SDS through diffusers, loaded only from a local folder (docs/guidance.md).

diffusers and transformers are optional (``pip install 'dm4d[guidance]'``) and imported
here only when a model is loaded; Hugging Face's offline switches are set first and every
load passes ``local_files_only``, so no code path downloads anything.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pipeline.guidance.base import Condition, SdsOutput
from pipeline.guidance.cameras import EMBEDDINGS, Embedding, camera_embedding, view_angles
from pipeline.guidance.errors import GuidanceError, GuidanceModelError
from pipeline.guidance.layout import ModelLayout, inspect_model_folder
from pipeline.guidance.schedule import sample_timesteps
from pipeline.guidance.sds import guided_noise, sds_loss, sds_weight

Precision = Literal["auto", "fp16", "fp32"]
_OFFLINE = ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "DIFFUSERS_OFFLINE", "HF_DATASETS_OFFLINE")


def require_libraries() -> tuple[Any, Any]:
    for name in _OFFLINE:
        os.environ.setdefault(name, "1")
    try:
        import diffusers
        import transformers
    except ImportError as e:
        raise GuidanceModelError(
            f"guidance=zero123 needs the optional packages diffusers and transformers "
            f"({e}); install them with pip install 'dm4d[guidance]'"
        ) from e
    return diffusers, transformers


def resolve_dtype(precision: Precision, device: torch.device) -> torch.dtype:
    """fp16 on CUDA and fp32 on CPU for ``auto``; fp16 on CPU is refused (too slow, and
    several CPU kernels lack half support)."""
    if precision == "fp32" or (precision == "auto" and device.type != "cuda"):
        return torch.float32
    if device.type != "cuda":
        raise GuidanceError("guidance precision fp16 needs a CUDA device; use auto or fp32")
    return torch.float16


def resolve_embedding(kind: str, layout: ModelLayout) -> Embedding:
    """``auto``: ``stable_zero123`` when the folder's name contains "stable" (the
    conversions share one layout, so the name is all that tells them apart), else
    ``zero123``."""
    if kind == "auto":
        return "stable_zero123" if "stable" in layout.root.name.lower() else "zero123"
    if kind not in EMBEDDINGS:
        raise GuidanceError(f"guidance embedding must be auto or one of {EMBEDDINGS}")
    return kind  # type: ignore[return-value]


def _load_projection(layout: ModelLayout) -> nn.Linear:
    path = layout.weights(layout.projection)
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise GuidanceModelError(f"cannot read {path}: {e}") from e
    weights = {
        k.rsplit(".", 1)[-1]: v for k, v in state.items() if k.endswith((".weight", ".bias"))
    }
    w, b = weights.get("weight"), weights.get("bias")
    if w is None or b is None or w.ndim != 2 or b.shape != (w.shape[0],) or len(state) != 2:
        raise GuidanceModelError(
            f"{path} must hold one linear layer (weight [out, in], bias [out]), got "
            f"{ {k: tuple(v.shape) for k, v in state.items()} }"
        )
    layer = nn.Linear(w.shape[1], w.shape[0])
    layer.load_state_dict({"weight": w, "bias": b})
    return layer


def _clip_preprocess(layout: ModelLayout) -> tuple[Tensor, Tensor, int]:
    cfg = json.loads((layout.root / "feature_extractor" / "preprocessor_config.json").read_text())
    size = cfg.get("crop_size", cfg.get("size", 224))
    if isinstance(size, dict):
        size = size.get("height", size.get("shortest_edge"))
    try:
        mean = torch.tensor(cfg["image_mean"], dtype=torch.float32).reshape(1, 3, 1, 1)
        std = torch.tensor(cfg["image_std"], dtype=torch.float32).reshape(1, 3, 1, 1)
        side = int(size)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise GuidanceModelError(
            f"feature_extractor/preprocessor_config.json needs image_mean, image_std and "
            f"crop_size: {e}"
        ) from e
    return mean, std, side


class Zero123Guidance:
    """A loaded Zero123 / Zero123-XL / Stable-Zero123 model (frozen) and its SDS."""

    name = "zero123"

    def __init__(
        self,
        layout: ModelLayout,
        *,
        device: torch.device,
        embedding: str = "auto",
        precision: Precision = "auto",
        gradient_checkpointing: bool = False,
    ) -> None:
        diffusers, transformers = require_libraries()
        self.layout = layout
        self.device = torch.device(device)
        self.dtype = resolve_dtype(precision, self.device)
        self.embedding = resolve_embedding(embedding, layout)
        root = layout.root
        parts: dict[str, Any] = {}
        loaders = {
            "image_encoder": transformers.CLIPVisionModelWithProjection,
            "vae": diffusers.AutoencoderKL,
            "unet": diffusers.UNet2DConditionModel,
        }
        for comp, cls in loaders.items():
            # diffusers casts at load time (it keeps its float32-only modules so);
            # transformers renamed that argument, so its model is cast below
            kw: dict[str, Any] = {} if comp == "image_encoder" else {"torch_dtype": self.dtype}
            if layout.variant(comp):
                kw["variant"] = layout.variant(comp)
            try:
                parts[comp] = cls.from_pretrained(str(root / comp), local_files_only=True, **kw)
            except Exception as e:  # noqa: BLE001 - a malformed folder, whatever the library says
                raise GuidanceModelError(f"cannot load {comp}/ of {str(root)!r}: {e}") from e
        try:
            sched = diffusers.DDIMScheduler.from_pretrained(
                str(root / "scheduler"), local_files_only=True
            )
        except Exception as e:  # noqa: BLE001
            raise GuidanceModelError(f"cannot load scheduler/ of {str(root)!r}: {e}") from e
        self.image_encoder = parts["image_encoder"]
        self.vae = parts["vae"]
        self.unet = parts["unet"]
        self.projection = _load_projection(layout)
        self._check(sched)
        self.num_train = int(sched.config.num_train_timesteps)
        self.alphas_cumprod = sched.alphas_cumprod.to(self.device, torch.float32)
        mean, std, self.clip_side = _clip_preprocess(layout)
        self.clip_mean, self.clip_std = mean.to(self.device), std.to(self.device)
        self.latent_scale = float(self.vae.config.scaling_factor)
        self.image_side = int(self.unet.config.sample_size) * 2 ** (
            len(self.vae.config.block_out_channels) - 1
        )
        self.image_encoder.to(self.device, self.dtype)
        self.projection.to(self.device, self.dtype)
        for m in (self.image_encoder, self.vae, self.unet, self.projection):
            m.to(self.device).eval().requires_grad_(False)
        if gradient_checkpointing:  # only the VAE encoder runs with gradients
            self.vae.enable_gradient_checkpointing()

    def _check(self, sched: Any) -> None:
        latent = int(self.vae.config.latent_channels)
        problems = []
        if int(self.unet.config.in_channels) != 2 * latent:
            problems.append(
                f"unet in_channels {self.unet.config.in_channels} != 2 x vae latent_channels "
                f"{latent} (Zero123 concatenates the conditioning latents)"
            )
        clip_dim = int(self.image_encoder.config.projection_dim)
        if self.projection.in_features != clip_dim + 4:
            problems.append(
                f"{self.layout.projection} takes {self.projection.in_features} inputs, not "
                f"image_encoder projection_dim + 4 = {clip_dim + 4}"
            )
        if self.projection.out_features != int(self.unet.config.cross_attention_dim):
            problems.append(
                f"{self.layout.projection} gives {self.projection.out_features} outputs, not "
                f"unet cross_attention_dim {self.unet.config.cross_attention_dim}"
            )
        if sched.config.get("prediction_type", "epsilon") != "epsilon":
            problems.append(f"scheduler prediction_type {sched.config.prediction_type!r}")
        if problems:
            raise GuidanceModelError(
                f"guidance model folder {str(self.layout.root)!r} is inconsistent: "
                + "; ".join(problems)
            )

    # -- encoding ----------------------------------------------------------------------
    def _model_images(self, rgb: Tensor) -> Tensor:
        """[B, H, W, 3] in [0, 1] -> [B, 3, S, S] at the model's side, in its dtype."""
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise GuidanceError(f"images must be [B, H, W, 3], got {tuple(rgb.shape)}")
        x = rgb.to(self.device).permute(0, 3, 1, 2).float()
        if x.shape[-1] != self.image_side or x.shape[-2] != self.image_side:
            x = F.interpolate(
                x, (self.image_side, self.image_side), mode="bilinear", antialias=True
            )
        return x.to(self.dtype)

    def encode_latents(self, rgb: Tensor) -> Tensor:
        """Differentiable VAE latents (posterior mode × scaling factor) of renders."""
        x = self._model_images(rgb)
        return self.vae.encode(2.0 * x - 1.0).latent_dist.mode() * self.latent_scale

    @torch.no_grad()
    def condition(self, images: Tensor, camera: Any) -> Condition:
        x = self._model_images(images)
        c = F.interpolate(x.float(), (self.clip_side, self.clip_side), mode="bicubic",
                          antialias=True).clamp(0, 1)  # fmt: skip
        c = ((c - self.clip_mean) / self.clip_std).to(self.dtype)
        clip = self.image_encoder(pixel_values=c).image_embeds[:, None, :]
        latents = self.vae.encode(2.0 * x - 1.0).latent_dist.mode()
        return Condition(clip, latents, view_angles(camera))

    def camera_rows(self, cond: Condition, cameras: Sequence[Any]) -> Tensor:
        """[B, 1, 4] camera embeddings of ``cameras`` relative to the condition's view."""
        rows = camera_embedding(cond.angles, [view_angles(c) for c in cameras], self.embedding)
        return rows[:, None, :].to(self.device, self.dtype)

    # -- SDS -----------------------------------------------------------------------------
    @torch.no_grad()
    def predict_noise(
        self, noisy: Tensor, t: Tensor, cond: Condition, cam: Tensor, guidance_scale: float
    ) -> Tensor:
        """ε̂ = ε_u + s (ε_c − ε_u): ε_c with the projected [CLIP, camera] embedding and the
        conditioning latents, ε_u with both zeroed (Zero123's unconditional input)."""
        emb = self.projection(torch.cat([cond.clip, cam], dim=-1))
        x = torch.cat([noisy, noisy]).to(self.dtype)
        concat = torch.cat([cond.latents, torch.zeros_like(cond.latents)])
        hidden = torch.cat([emb, torch.zeros_like(emb)])
        eps = self.unet(
            torch.cat([x, concat], dim=1), torch.cat([t, t]), encoder_hidden_states=hidden
        ).sample
        eps_c, eps_u = eps.float().chunk(2)
        return guided_noise(eps_u, eps_c, guidance_scale)

    def sds_latents(
        self,
        latents: Tensor,
        cond: Condition,
        cam: Tensor,
        *,
        guidance_scale: float,
        t_range: tuple[float, float],
        generator: torch.Generator,
    ) -> SdsOutput:
        """SDS at latents z [B, C, h, w]: t then ε are drawn from ``generator`` (CPU),
        z_t = √ᾱ_t z + √(1 − ᾱ_t) ε, gradient w(t)(ε̂ − ε)."""
        b = latents.shape[0]
        if cond.n not in (1, b) or cam.shape[0] != b:
            raise GuidanceError(
                f"{b} views need 1 or {b} condition rows and {b} cameras, got {cond.n} "
                f"and {cam.shape[0]}"
            )
        if cond.n != b:
            cond = cond.rows([0] * b)
        t = sample_timesteps(b, t_range, self.num_train, generator).to(self.device)
        noise = torch.randn(latents.shape, generator=generator).to(self.device)
        a = self.alphas_cumprod[t].reshape(-1, 1, 1, 1)
        noisy = a.sqrt() * latents.detach().float() + (1 - a).sqrt() * noise
        eps_hat = self.predict_noise(noisy, t, cond, cam, guidance_scale)
        loss, grad = sds_loss(latents, eps_hat, noise, sds_weight(self.alphas_cumprod, t))
        return SdsOutput(loss, t, noise, eps_hat, latents, grad)

    def sds(
        self,
        rgb: Tensor,
        cond: Condition,
        cameras: Sequence[Any],
        *,
        guidance_scale: float,
        t_range: tuple[float, float],
        generator: torch.Generator,
    ) -> SdsOutput:
        if rgb.shape[0] != len(cameras):
            raise GuidanceError(f"{rgb.shape[0]} renders but {len(cameras)} cameras")
        return self.sds_latents(
            self.encode_latents(rgb),
            cond,
            self.camera_rows(cond, cameras),
            guidance_scale=guidance_scale,
            t_range=t_range,
            generator=generator,
        )


def load_zero123(
    path: str | os.PathLike | None,
    *,
    device: torch.device | str = "cpu",
    embedding: str = "auto",
    precision: Precision = "auto",
    gradient_checkpointing: bool = False,
) -> Zero123Guidance:
    """The model in local folder ``path`` (the packages, then the folder, are checked
    first: one clear error names what is missing)."""
    require_libraries()
    return Zero123Guidance(
        inspect_model_folder(path),
        device=torch.device(device),
        embedding=embedding,
        precision=precision,
        gradient_checkpointing=gradient_checkpointing,
    )

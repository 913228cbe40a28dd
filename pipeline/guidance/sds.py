"""Score distillation sampling, the arithmetic (DreamFusion; docs/guidance.md §3).

For latents z of a rendered view, a timestep t and noise ε, the denoiser's classifier-free
guided prediction ε̂ = ε_u + s (ε_c − ε_u) gives the SDS gradient

    ∂L/∂z = w(t) (ε̂ − ε),   w(t) = 1 − ᾱ_t,

applied through the surrogate L = ½ Σ (z − sg[z − g])² / B (B views; ``sg`` = stop
gradient), so a batch's loss is the mean over its views of each view's sum.
"""

from __future__ import annotations

import torch
from torch import Tensor

from pipeline.guidance.errors import GuidanceError


def guided_noise(eps_uncond: Tensor, eps_cond: Tensor, scale: float) -> Tensor:
    """Classifier-free guidance: ε_u + scale (ε_c − ε_u)."""
    return eps_uncond + scale * (eps_cond - eps_uncond)


def sds_weight(alphas_cumprod: Tensor, t: Tensor) -> Tensor:
    """w(t) = 1 − ᾱ_t, shaped [B, 1, 1, 1]."""
    return (1.0 - alphas_cumprod[t]).reshape(-1, 1, 1, 1)


def sds_loss(latents: Tensor, eps_hat: Tensor, noise: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """(loss, g): the surrogate loss whose gradient w.r.t. ``latents`` is g / B, with
    g = w (ε̂ − ε) (NaN/inf in g set to 0). Computed in float32."""
    if latents.shape != eps_hat.shape or latents.shape != noise.shape:
        raise GuidanceError(
            f"latents, eps_hat and noise must share a shape, got {tuple(latents.shape)}, "
            f"{tuple(eps_hat.shape)}, {tuple(noise.shape)}"
        )
    z = latents.float()
    g = torch.nan_to_num(w.float() * (eps_hat.detach().float() - noise.float()))
    target = (z - g).detach()
    return 0.5 * ((z - target) ** 2).sum() / z.shape[0], g

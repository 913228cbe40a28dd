"""The guidance interface every stage calls: :class:`Guidance` (``none`` or ``zero123``),
the conditioning it precomputes and what one SDS evaluation returns."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import Tensor

from pipeline.guidance.cameras import ViewAngles


@dataclass(frozen=True)
class Condition:
    """What the model sees of the conditioning images (computed once, no gradient):
    ``clip`` [N, 1, D] image embeddings, ``latents`` [N, C, h, w] VAE latents (unscaled
    posterior mode, as Zero123 was trained) and the conditioning camera's ``angles``."""

    clip: Tensor
    latents: Tensor
    angles: ViewAngles

    @property
    def n(self) -> int:
        return int(self.clip.shape[0])

    def rows(self, index: Sequence[int]) -> Condition:
        """The conditions of images ``index`` (one row per entry, repeats allowed)."""
        sel = torch.as_tensor(list(index), dtype=torch.long, device=self.clip.device)
        return Condition(self.clip[sel], self.latents[sel], self.angles)


@dataclass(frozen=True)
class SdsOutput:
    """One SDS evaluation: ``loss`` (a scalar whose gradient w.r.t. the latents is
    ``grad`` / B), the per-view timesteps ``t`` [B], the ``noise`` ε, the guided
    prediction ``eps_hat`` ε̂, the ``latents`` z it was taken at (all [B, C, h, w]) and
    ``grad`` = w(t)(ε̂ − ε)."""

    loss: Tensor
    t: Tensor
    noise: Tensor
    eps_hat: Tensor
    latents: Tensor
    grad: Tensor

    @property
    def grad_norm(self) -> float:
        return float(self.grad.norm())


class Guidance(Protocol):
    """A novel-view prior. ``condition`` encodes the images seen from ``camera`` (the
    reference view); ``sds`` scores renders ``rgb`` [B, H, W, 3] in [0, 1] (white
    background) from ``cameras`` (B cameras with a ``position``) against ``cond`` (1 row,
    shared, or B rows). Randomness (timesteps, noise) comes from ``generator`` only."""

    name: str

    def condition(self, images: Tensor, camera: Any) -> Condition: ...

    def sds(
        self,
        rgb: Tensor,
        cond: Condition,
        cameras: Sequence[Any],
        *,
        guidance_scale: float,
        t_range: tuple[float, float],
        generator: torch.Generator,
    ) -> SdsOutput: ...

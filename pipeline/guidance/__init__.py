"""Diffusion guidance (SDS) for the views the video never shows: pluggable, off by default.

``none`` (default) needs no weights. ``zero123`` is Zero123-family score distillation
through diffusers, loaded only from a local folder in the diffusers layout of the public
Zero123-XL and Stable-Zero123 conversions (:mod:`pipeline.guidance.layout`); no code path
downloads weights. diffusers and transformers are optional and imported only when a model
is loaded, so importing this package needs neither. See docs/guidance.md.

This package sits beside ``losses`` and ``export`` and imports only lower layers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Literal

import torch
from torch import Tensor

from pipeline.guidance.base import Condition, Guidance, SdsOutput
from pipeline.guidance.cameras import (
    EMBEDDINGS,
    Embedding,
    ViewAngles,
    camera_embedding,
    view_angles,
)
from pipeline.guidance.errors import GuidanceError, GuidanceModelError
from pipeline.guidance.layout import ModelLayout, inspect_model_folder
from pipeline.guidance.schedule import sample_timesteps, timestep_range
from pipeline.guidance.sds import guided_noise, sds_loss, sds_weight

if TYPE_CHECKING:
    from pipeline.guidance.zero123 import Zero123Guidance

GuidanceName = Literal["none", "zero123"]

__all__ = [
    "EMBEDDINGS",
    "Condition",
    "Embedding",
    "Guidance",
    "GuidanceError",
    "GuidanceModelError",
    "GuidanceName",
    "ModelLayout",
    "NoGuidance",
    "SdsOutput",
    "ViewAngles",
    "camera_embedding",
    "guided_noise",
    "inspect_model_folder",
    "load_guidance",
    "sample_timesteps",
    "sds_loss",
    "sds_weight",
    "timestep_range",
    "view_angles",
]


class NoGuidance:
    """``guidance = none``: no prior; :meth:`sds` is an exact zero that keeps the graph."""

    name = "none"

    def condition(self, images: Tensor, camera: Any) -> Condition:
        empty = images.new_zeros((images.shape[0], 1, 0))
        return Condition(empty, images.new_zeros((images.shape[0], 0, 0, 0)), view_angles(camera))

    def sds(self, rgb: Tensor, cond: Condition, cameras: Sequence[Any], **_: Any) -> SdsOutput:
        z = rgb.new_zeros((rgb.shape[0], 0, 0, 0))
        t = torch.zeros(rgb.shape[0], dtype=torch.long)
        return SdsOutput(rgb.sum() * 0.0, t, z, z, z, z)


def load_guidance(
    name: GuidanceName,
    model_path: str | None = None,
    *,
    device: torch.device | str = "cpu",
    embedding: str = "auto",
    precision: Literal["auto", "fp16", "fp32"] = "auto",
    gradient_checkpointing: bool = False,
) -> Guidance | Zero123Guidance:
    """The named guidance: :class:`NoGuidance`, or the Zero123-family model in the local
    folder ``model_path`` (:class:`GuidanceModelError` names what is missing)."""
    match name:
        case "none":
            return NoGuidance()
        case "zero123":
            from pipeline.guidance.zero123 import load_zero123

            return load_zero123(
                model_path,
                device=device,
                embedding=embedding,
                precision=precision,
                gradient_checkpointing=gradient_checkpointing,
            )
        case _:
            raise GuidanceError(f"guidance must be 'none' or 'zero123', got {name!r}")

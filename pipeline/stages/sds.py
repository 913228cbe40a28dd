"""The SDS term of the coarse, refine and dynamic stages (paper §3.2–3.3; docs/guidance.md §4).

:func:`load_sds` gives ``None`` for ``guidance = none`` (the stage then runs exactly as
without this module: no model, no extra random draws) or an :class:`SdsTerm` holding the
loaded model. Each call renders ``sds_views`` random orbit views (distance and field of
view of the reference camera, azimuth/elevation uniform in ``guidance.azimuth_range`` /
``elevation_range``, white background) of every scene it is given, scene k conditioned on
condition row k, and returns the SDS loss; the stage adds ``w_sds ×`` it. Cameras come from
the stage's numpy generator, timesteps and noise from its torch generator, so checkpoints
resume the same draws.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from pipeline.config import CoarseConfig, DynamicConfig, PipelineConfig, RefineConfig
from pipeline.conventions.cameras import OrbitCamera, sample_orbit_cameras
from pipeline.guidance import Condition, GuidanceError, SdsOutput, load_guidance, timestep_range
from pipeline.render import render
from pipeline.stages.errors import GuidanceUnavailable
from pipeline.structures import Gaussians

WHITE = (1.0, 1.0, 1.0)
CONDITION_CHUNK = 8  # conditioning images encoded at once


class SdsTerm:
    """A loaded guidance model and one stage's SDS settings."""

    def __init__(
        self,
        guidance: Any,
        section: CoarseConfig | RefineConfig | DynamicConfig,
        config: PipelineConfig,
    ) -> None:
        self.guidance = guidance
        self.section = section
        self.gcfg = config.guidance
        self.reference: OrbitCamera | None = None
        self.last: SdsOutput | None = None

    def describe(self) -> str:
        """One line for the stage log: the model, its conventions and the term's settings."""
        g, s = self.guidance, self.section
        dtype = str(getattr(g, "dtype", "")).removeprefix("torch.")
        return (
            f"SDS guidance from {getattr(g, 'layout', None) and g.layout.root} "
            f"({getattr(g, 'embedding', g.name)} camera embedding, {dtype}): weight {s.w_sds}, "
            f"{s.sds_views} views, guidance scale {s.guidance_scale}, t {list(s.sds_t_range)}"
        )

    def condition(self, images: np.ndarray | Tensor, reference: OrbitCamera) -> Condition:
        """The conditions of images [N, H, W, 3] in [0, 1] seen from ``reference``; the
        novel views are rendered like it (distance, field of view, resolution)."""
        self.reference = reference
        x = torch.as_tensor(np.asarray(images, np.float32) if isinstance(images, np.ndarray)
                            else images).float()  # fmt: skip
        parts = [
            self.guidance.condition(x[a : a + CONDITION_CHUNK], self.reference)
            for a in range(0, x.shape[0], CONDITION_CHUNK)
        ]
        return Condition(
            torch.cat([p.clip for p in parts]),
            torch.cat([p.latents for p in parts]),
            parts[0].angles,
        )

    def cameras(self, rng: np.random.Generator) -> list[OrbitCamera]:
        """``sds_views`` random orbit views like the reference camera."""
        ref = self.reference
        if ref is None:
            raise RuntimeError("SdsTerm.condition must be called before the term is used")
        return sample_orbit_cameras(
            self.section.sds_views,
            rng,
            resolution=(ref.width, ref.height),
            azimuth_range=tuple(self.gcfg.azimuth_range),
            elevation_range=tuple(self.gcfg.elevation_range),
            distance=ref.distance,
            fov_y_deg=ref.fov_y_deg,
        )

    def __call__(
        self,
        scenes: Sequence[Gaussians],
        cond: Condition,
        *,
        step: int,
        total: int,
        rng: np.random.Generator,
        generator: torch.Generator,
        backend: str = "auto",
    ) -> Tensor:
        """The SDS loss of random views of each of ``scenes`` (scene k against ``cond``
        row k; one row is shared by all)."""
        cams: list[OrbitCamera] = []
        renders: list[Tensor] = []
        rows: list[int] = []
        for k, g in enumerate(scenes):
            for cam in self.cameras(rng):
                renders.append(render(g, cam, WHITE, backend=backend).rgb)  # type: ignore[arg-type]
                cams.append(cam)
                rows.append(k if cond.n > 1 else 0)
        return self.loss_of_views(torch.stack(renders), cond.rows(rows), cams, step=step,
                                  total=total, generator=generator)  # fmt: skip

    def loss_of_views(
        self,
        rgb: Tensor,
        cond: Condition,
        cams: Sequence[OrbitCamera],
        *,
        step: int,
        total: int,
        generator: torch.Generator,
    ) -> Tensor:
        """The SDS loss of rendered views ``rgb`` [N, H, W, 3] seen from ``cams``, view k
        conditioned on row k of ``cond``; the timestep range of ``step`` of ``total``."""
        s = self.section
        t_range = timestep_range(step, total, s.sds_t_range, s.sds_t_range_end, s.sds_anneal)
        self.last = self.guidance.sds(
            rgb, cond, cams, guidance_scale=s.guidance_scale, t_range=t_range, generator=generator
        )
        return self.last.loss


class ViewsSds:
    """An :class:`SdsTerm` as the coarse stage's novel-view hook
    (``coarse_gaussians.NovelViewLoss``): the stage renders the views this picks, and gets
    back ``w_sds`` x their SDS loss against the reference frame's condition."""

    def __init__(self, term: SdsTerm, cond: Condition) -> None:
        self.term = term
        self.cond = cond

    def cameras(self, rng: np.random.Generator) -> list[OrbitCamera]:
        return self.term.cameras(rng)

    def __call__(
        self,
        views: Sequence[Any],
        cameras: Sequence[OrbitCamera],
        step: int,
        total: int,
        *,
        generator: torch.Generator,
    ) -> Tensor:
        rgb = torch.stack([v.rgb for v in views])
        rows = self.cond.rows([0] * len(views))
        loss = self.term.loss_of_views(rgb, rows, cameras, step=step, total=total,
                                       generator=generator)  # fmt: skip
        return self.term.section.w_sds * loss


def load_sds(config: PipelineConfig, stage: str, device: torch.device) -> SdsTerm | None:
    """The stage's SDS term, or ``None`` when its guidance is ``none``; a model that cannot
    be loaded is one :class:`GuidanceUnavailable` naming what is missing."""
    section = getattr(config, stage)
    if section.guidance == "none":
        return None
    g = config.guidance
    try:
        model = load_guidance(
            section.guidance,
            g.model_path,
            device=device,
            embedding=g.embedding,
            precision=g.precision,
            gradient_checkpointing=g.gradient_checkpointing,
        )
    except GuidanceError as e:
        raise GuidanceUnavailable(f"{stage}.guidance {section.guidance!r}: {e}") from e
    return SdsTerm(model, section, config)

"""Pipeline configuration: one pydantic model per stage, two presets, JSON round-trip.

Configs are frozen and forbid unknown keys, so a typo in ``--set`` is an error. Jobs store
them as JSON; ``stage_hash`` feeds the stage manifests so a changed setting re-runs only the
stages it affects (and the ones after them). This module imports nothing of ours but the
conventions layer.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

PresetName = Literal["preview", "paper"]
StageName = Literal["preprocess", "coarse", "refine", "dynamic", "export"]
STAGES: tuple[StageName, ...] = ("preprocess", "coarse", "refine", "dynamic", "export")


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class PreprocessConfig(_Section):
    """Decoding, masking, cropping and resizing of the input video."""

    n_frames: int = Field(16, ge=1, le=512, description="frames sampled from the video")
    resolution: int = Field(256, ge=32, le=2048, description="working resolution (square)")


class CoarseConfig(_Section):
    """Coarse mesh from the reference frame."""

    method: Literal["inflate", "provided"] = "inflate"


class RefineConfig(_Section):
    """Static SuGaR refinement of the coarse mesh with surface-bound Gaussians."""

    steps: int = Field(300, ge=0, le=100_000)


class DynamicConfig(_Section):
    """Dynamic stage: deformation graph, network, skinning, losses."""

    steps: int = Field(300, ge=0, le=100_000)


class ExportConfig(_Section):
    """Result files."""

    usdz: bool = True


class PipelineConfig(_Section):
    """Everything a job needs to run. ``preset`` records where the defaults came from."""

    preset: PresetName = "preview"
    seed: int = Field(0, ge=0)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    checkpoint_every: int = Field(50, ge=1, description="steps between in-stage checkpoints")
    preprocess: PreprocessConfig = PreprocessConfig()
    coarse: CoarseConfig = CoarseConfig()
    refine: RefineConfig = RefineConfig()
    dynamic: DynamicConfig = DynamicConfig()
    export: ExportConfig = ExportConfig()

    def stage_hash(self, stage: StageName) -> str:
        """Hash of the settings that affect ``stage`` (its section plus the globals)."""
        payload = {
            "seed": self.seed,
            "stage": stage,
            "section": getattr(self, stage).model_dump(mode="json"),
        }
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]

    def with_overrides(self, assignments: list[str] | dict[str, Any]) -> PipelineConfig:
        """Apply ``section.key=value`` overrides (values parsed as JSON when they parse)."""
        items = assignments.items() if isinstance(assignments, dict) else _parse(assignments)
        data = self.model_dump(mode="json")
        for key, value in items:
            node = data
            parts = key.split(".")
            for p in parts[:-1]:
                if not isinstance(node.get(p), dict):
                    raise ValueError(f"unknown config section {p!r} in {key!r}")
                node = node[p]
            if parts[-1] not in node:
                raise ValueError(f"unknown config key {key!r}")
            node[parts[-1]] = value
        return PipelineConfig.model_validate(data)


def _parse(assignments: list[str]) -> list[tuple[str, Any]]:
    out = []
    for a in assignments:
        if "=" not in a:
            raise ValueError(f"override must look like key=value, got {a!r}")
        k, v = a.split("=", 1)
        try:
            val: Any = json.loads(v)
        except json.JSONDecodeError:
            val = v
        out.append((k.strip(), val))
    return out


# Preset values that differ from the field defaults above (which are the preview values).
_PAPER: dict[str, Any] = {
    "preset": "paper",
    "preprocess.resolution": 512,
    "preprocess.n_frames": 32,
    "refine.steps": 2000,
    "dynamic.steps": 2000,
}


def preset(name: PresetName = "preview") -> PipelineConfig:
    """The named preset: ``preview`` (CPU-sized) or ``paper`` (the paper's numbers; GPU)."""
    match name:
        case "preview":
            return PipelineConfig()
        case "paper":
            return PipelineConfig().with_overrides(_PAPER)
        case _:
            raise ValueError(f"unknown preset {name!r}; choose 'preview' or 'paper'")

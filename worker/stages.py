"""Job options -> pipeline config, and the job's ``config.json``.

The pipeline is imported by name, lazily: only the work-horse needs it (the forking worker
parent must never import torch). Which runner executes a stage is ``worker.runner``.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from api_schema import JobOptions
from api_schema.jobs import model_registry
from api_schema.settings import pipeline_settings
from pipeline import fileio
from worker.settings import METRIC_MODELS

if TYPE_CHECKING:
    from pipeline.config import PipelineConfig


def _pipeline(module: str) -> Any:
    return importlib.import_module(module)


def build_config(
    options: JobOptions,
    matting_models: str = "",
    models: str = "",
    stage: str | None = None,
    *,
    metric_models: str = "",
) -> PipelineConfig:
    """The pipeline config of a job (for ``stage``; None: every stage): the preset, then the
    client's overrides (its options, then its ``settings``, checked at the API against the
    settings schema). A matting model is chosen by name from the ``matting_models``
    registry, the guidance model (``guidance.model_path``) from ``models`` (DM4D_MODELS),
    the learned metrics' weights (``evaluate.lpips_path``, ...) from ``metric_models``
    (DM4D_METRIC_MODELS), never a client path. A guided stage whose model this worker does
    not hold is GuidanceUnavailable; the job's other stages run without the path."""
    preset = _pipeline("pipeline.config").preset
    overrides: dict[str, Any] = {}
    for field, key in JobOptions.config_keys().items():
        value = getattr(options, field)
        if value is not None:
            overrides[key] = value
    overrides.update(options.settings or {})
    known = pipeline_settings()
    for name, path in model_registry(metric_models).items():
        metric_key = METRIC_MODELS.get(name)
        if metric_key is not None and metric_key in known:  # the evaluate stage's settings
            overrides[metric_key] = path
    if options.matting_model is not None:
        matting = _pipeline("pipeline.stages.matting")
        registry = matting.parse_registry(matting_models)
        overrides["preprocess.matting_model_path"] = str(
            matting.resolve_model(options.matting_model, registry)
        )
    if options.guidance_model is not None:
        name = options.guidance_model
        held = model_registry(models)
        if name in held:
            overrides["guidance.model_path"] = held[name]
        elif stage is None or stage in options.stage_models():
            errors = _pipeline("pipeline.stages.errors")
            raise errors.GuidanceUnavailable(
                f"guidance model {name!r} is not registered on this worker (DM4D_MODELS); "
                f"registered: {', '.join(held) or 'none'}"
            )
    config: PipelineConfig = preset(options.preset)
    return config.with_overrides(overrides) if overrides else config


def write_config(job_dir: Path, config: PipelineConfig) -> None:
    """``<job_dir>/config.json`` (atomic; written once per job generation)."""
    job_dir.mkdir(parents=True, exist_ok=True)
    path = job_dir / "config.json"
    text = json.dumps(config.model_dump(mode="json"), indent=2, sort_keys=True)
    if path.exists() and path.read_text() == text:
        return
    fileio.atomic_write_text(path, text)

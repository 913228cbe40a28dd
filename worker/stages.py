"""Which stage runner a worker uses, and job options -> pipeline config.

``pipeline`` (the default) is ``pipeline.runner.run_stage``; ``stub`` is
``worker.stub_stages.run_stage``, a stand-in with the same signature and the same
checkpoint/manifest behaviour for tests. Both are imported lazily, in the work-horse.
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from api_schema import JobOptions
from pipeline import fileio

# The pipeline is imported by name, lazily: only the work-horse needs it (the forking
# worker parent must never import torch), and its types stay out of this package's API.
PipelineConfig = Any


def _pipeline(module: str) -> Any:
    return importlib.import_module(module)


class StageRunner(Protocol):
    def __call__(
        self,
        job_dir: Path,
        stage: str,
        config: Any,
        *,
        sink: Any = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> Path: ...


class StageUnavailable(LookupError):
    """The runner has no function for this stage (not written yet, or not installed)."""


def get_runner(kind: str) -> StageRunner:
    match kind:
        case "stub":
            from worker import stub_stages

            return stub_stages.run_stage
        case "pipeline":
            fn: StageRunner = _pipeline("pipeline.runner").run_stage
            return fn
        case _:
            raise ValueError(f"stage_runner must be 'pipeline' or 'stub', got {kind!r}")


def interrupted_types(kind: str) -> tuple[type[BaseException], ...]:
    """Exception types meaning "stopped at a checkpoint because should_stop() was true"."""
    from worker.stub_stages import StubInterrupted

    types: list[type[BaseException]] = [StubInterrupted]
    if kind == "pipeline":
        si = getattr(_pipeline("pipeline.runner"), "StageInterrupted", None)
        if isinstance(si, type) and issubclass(si, BaseException):
            types.append(si)
    return tuple(types)


def stage_available(kind: str, stage: str) -> bool:
    if kind == "stub":
        return True
    funcs = getattr(_pipeline("pipeline.runner"), "STAGE_FUNCS", None)
    return funcs is None or stage in funcs


def deterministic_errors(kind: str) -> tuple[type[BaseException], ...]:
    """Errors that would recur on a retry (bad input, missing stage): fail the job at once.
    Instances carry a machine-readable ``code`` (``pipeline.stages.errors``)."""
    if kind != "pipeline":
        return ()
    err = getattr(_pipeline("pipeline.runner"), "PipelineError", None)
    return (err,) if isinstance(err, type) and issubclass(err, BaseException) else ()


def build_config(options: JobOptions, matting_models: str = "") -> PipelineConfig:
    """The pipeline config of a job: the preset, then the client's overrides. A matting
    model is chosen by name from the ``matting_models`` registry (never a client path)."""
    preset = _pipeline("pipeline.config").preset
    overrides: dict[str, Any] = {}
    mapping = {
        "n_frames": "preprocess.n_frames",
        "resolution": "preprocess.resolution",
        "mask": "preprocess.mask",
        "box": "preprocess.box",
        "fg_points": "preprocess.fg_points",
        "bg_points": "preprocess.bg_points",
        "prompt_frame": "preprocess.prompt_frame",
        "refine_steps": "refine.steps",
        "dynamic_steps": "dynamic.steps",
        "seed": "seed",
        "checkpoint_every": "checkpoint_every",
    }
    for field, key in mapping.items():
        value = getattr(options, field)
        if value is not None:
            overrides[key] = value
    if options.matting_model is not None:
        matting = _pipeline("pipeline.stages.matting")
        registry = matting.parse_registry(matting_models)
        overrides["preprocess.matting_model_path"] = str(
            matting.resolve_model(options.matting_model, registry)
        )
    return preset(options.preset).with_overrides(overrides) if overrides else preset(options.preset)


def write_config(job_dir: Path, config: PipelineConfig) -> None:
    """``<job_dir>/config.json`` (atomic; written once per job generation)."""
    job_dir.mkdir(parents=True, exist_ok=True)
    path = job_dir / "config.json"
    text = json.dumps(config.model_dump(mode="json"), indent=2, sort_keys=True)
    if path.exists() and path.read_text() == text:
        return
    fileio.atomic_write_text(path, text)

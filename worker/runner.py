"""The seam between the worker and whatever runs a stage.

A runner is an object with

- ``run_stage(job_dir, stage, config, *, sink, should_stop) -> Path`` (the signature of
  ``pipeline.runner.run_stage``),
- ``interrupted``: the exception types meaning "stopped at a checkpoint because
  ``should_stop()`` turned true",
- ``deterministic``: the exception types that would recur on a retry (bad input, a missing
  stage); instances carry a machine-readable ``code`` and a ``message``,
- ``has_stage(stage) -> bool``.

``DM4D_STAGE_RUNNER`` (``WorkerSettings.stage_runner``) chooses it: ``pipeline`` (the
default) is :class:`PipelineRunner`, the adapter below; anything else is the dotted path
``package.module:attribute`` of a runner object (tests load their stand-in this way; no
other runner ships in the package). The pipeline is imported lazily, in the work-horse:
the forking worker parent never imports torch.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class StageRunner(Protocol):
    @property
    def interrupted(self) -> tuple[type[BaseException], ...]: ...

    @property
    def deterministic(self) -> tuple[type[BaseException], ...]: ...

    def run_stage(
        self,
        job_dir: Path,
        stage: str,
        config: Any,
        *,
        sink: Any = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> Path: ...

    def has_stage(self, stage: str) -> bool: ...


class PipelineRunner:
    """``pipeline.runner`` behind the seam (imported on first use)."""

    @property
    def _runner(self) -> Any:
        return importlib.import_module("pipeline.runner")

    @property
    def interrupted(self) -> tuple[type[BaseException], ...]:
        return (self._runner.StageInterrupted,)

    @property
    def deterministic(self) -> tuple[type[BaseException], ...]:
        return (self._runner.PipelineError,)

    def run_stage(self, job_dir: Path, stage: str, config: Any, **kw: Any) -> Path:
        out: Path = self._runner.run_stage(job_dir, stage, config, **kw)
        return out

    def has_stage(self, stage: str) -> bool:
        return stage in self._runner.STAGE_FUNCS


class RunnerNotFound(ValueError):
    """``stage_runner`` names no importable runner object."""


@cache
def load_runner(spec: str) -> StageRunner:
    """The runner ``spec`` names: ``pipeline`` or ``package.module:attribute``."""
    if spec == "pipeline":
        return PipelineRunner()
    module, sep, attr = spec.partition(":")
    if not sep or not module or not attr:
        raise RunnerNotFound(
            f"stage_runner must be 'pipeline' or 'package.module:attribute', got {spec!r}"
        )
    try:
        obj = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise RunnerNotFound(f"stage_runner {spec!r} cannot be loaded: {exc}") from exc
    if not isinstance(obj, StageRunner):
        raise RunnerNotFound(f"stage_runner {spec!r} is not a stage runner")
    return obj

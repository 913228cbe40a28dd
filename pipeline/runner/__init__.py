"""The staged runner: runs pipeline stages in a job folder with manifests and checkpoints.

Imports ``pipeline.stages`` and ``pipeline.config`` (never the CLI above it). The public
names below are the contract the dynamic/export stages, the worker and the CLI code against:
``run_stage`` / ``run_pipeline``, the ``STAGE_FUNCS`` registry (one entry per module
``pipeline.stages.<stage>`` that exists, each defining ``Inputs``, ``run`` and ``load``),
``StageContext`` (what a stage receives), ``ProgressSink`` and ``Progress`` (events), and
``StageInterrupted`` (raised after a checkpoint when ``should_stop()`` turns true).
See docs/pipeline.md for the job folder layout.
"""

from pipeline.config import STAGES
from pipeline.runner.core import (
    MANIFEST_NAME,
    STAGE_FUNCS,
    StageSpec,
    code_version,
    import_input,
    job_input_path,
    load_config,
    read_manifest,
    run_pipeline,
    run_stage,
    save_config,
)
from pipeline.runner.sinks import TerminalSink
from pipeline.stages.context import (
    CollectingSink,
    NullSink,
    Progress,
    ProgressSink,
    StageContext,
    StageInterrupted,
)
from pipeline.stages.errors import PipelineError

__all__ = [
    "MANIFEST_NAME",
    "STAGES",
    "STAGE_FUNCS",
    "CollectingSink",
    "NullSink",
    "PipelineError",
    "Progress",
    "ProgressSink",
    "StageContext",
    "StageInterrupted",
    "StageSpec",
    "TerminalSink",
    "code_version",
    "import_input",
    "job_input_path",
    "load_config",
    "read_manifest",
    "run_pipeline",
    "run_stage",
    "save_config",
]

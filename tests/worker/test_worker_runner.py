"""The runner seam (worker.runner): loading by name or dotted path, the pipeline adapter,
and the stand-in runner staying out of the package and its CLI."""

from __future__ import annotations

import importlib.util
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from dm4d_stub_runner import RUNNER, SPEC

from worker import signals
from worker.runner import PipelineRunner, RunnerNotFound, StageRunner, load_runner
from worker.settings import WorkerSettings
from worker.store import WorkerStore
from worker.tasks import StageTask

ROOT = Path(__file__).resolve().parents[2]


def test_load_runner_by_name_and_by_dotted_path() -> None:
    from pipeline.runner import STAGE_FUNCS, PipelineError, StageInterrupted

    pipe = load_runner("pipeline")
    assert isinstance(pipe, PipelineRunner) and isinstance(pipe, StageRunner)
    assert pipe.interrupted == (StageInterrupted,) and pipe.deterministic == (PipelineError,)
    assert all(pipe.has_stage(s) for s in STAGE_FUNCS) and not pipe.has_stage("paint")
    assert load_runner(SPEC) is RUNNER


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("stub", "must be 'pipeline' or"),
        ("no_such_module_xyz:RUNNER", "cannot be loaded"),
        ("dm4d_stub_runner:NOPE", "cannot be loaded"),
        ("dm4d_stub_runner:SPEC", "is not a stage runner"),  # a str has no run_stage
    ],
)
def test_bad_runner_specs_are_clear_errors(spec: str, match: str) -> None:
    with pytest.raises(RunnerNotFound, match=match):
        load_runner(spec)


def test_an_unloadable_runner_fails_the_job_not_the_worker(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any
) -> None:
    rec = job_factory()
    bad = settings.model_copy(update={"stage_runner": "dm4d_stub_runner:NOPE"})
    assert StageTask(bad, store).run(rec.id, "preprocess", None) == {"failed": "stage_unavailable"}
    final = store.get(rec.id)
    assert final is not None and final.error is not None
    assert final.error.code == "stage_unavailable" and "cannot be loaded" in final.error.message


def test_the_settings_accept_only_a_name_or_a_dotted_path() -> None:
    from pydantic import ValidationError

    assert WorkerSettings(stage_runner="pkg.mod:obj").stage_runner == "pkg.mod:obj"
    for bad in ("stub; rm -rf /", "pkg.mod", ":obj", "pkg mod:obj"):
        with pytest.raises(ValidationError):
            WorkerSettings(stage_runner=bad)


def test_the_stand_in_ships_nowhere_in_the_package_or_the_cli() -> None:
    assert importlib.util.find_spec("worker.stub_stages") is None
    for pkg in ("worker", "service", "pipeline", "api_schema"):
        for path in (ROOT / pkg).rglob("*.py"):
            text = path.read_text()
            assert "stub_runner" not in text and "stub_stages" not in text, path
    for cmd in (["serve", "--help"], ["worker", "--help"]):
        out = subprocess.run(
            [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())"]
            + cmd,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        assert "stub" not in out.lower() and "--stage-runner" not in out


def test_the_horse_sigterm_handler_sets_the_shared_shutdown_flag() -> None:
    signals.SHUTDOWN.clear()
    old = signal.signal(signal.SIGTERM, signals.request_shutdown)
    try:
        signal.raise_signal(signal.SIGTERM)
        assert signals.SHUTDOWN.is_set()
    finally:
        signal.signal(signal.SIGTERM, old)
        signals.SHUTDOWN.clear()


def test_job_options_match_the_pipeline_fields_they_set() -> None:
    """Each JobOptions field with a config_key names a real pipeline setting, and its
    bounds lie within that setting's (the service may be stricter, never looser)."""
    import annotated_types as at

    from api_schema import JobOptions
    from pipeline.config import PipelineConfig

    def bounds(info: Any) -> tuple[float, float]:
        lo, hi = -float("inf"), float("inf")
        for m in info.metadata:
            if isinstance(m, at.Ge):
                lo = max(lo, float(m.ge))  # type: ignore[arg-type]
            if isinstance(m, at.Gt):
                lo = max(lo, float(m.gt))  # type: ignore[arg-type]
            if isinstance(m, at.Le):
                hi = min(hi, float(m.le))  # type: ignore[arg-type]
            if isinstance(m, at.Lt):
                hi = min(hi, float(m.lt))  # type: ignore[arg-type]
        return lo, hi

    keys = JobOptions.config_keys()
    assert {"n_frames", "resolution", "dynamic_steps", "box", "seed"} <= set(keys)
    for field, key in keys.items():
        model: Any = PipelineConfig
        *sections, name = key.split(".")
        for sec in sections:
            model = model.model_fields[sec].annotation
        assert name in model.model_fields, key
        lo, hi = bounds(JobOptions.model_fields[field])
        plo, phi = bounds(model.model_fields[name])
        assert lo >= plo and hi <= phi, (field, (lo, hi), key, (plo, phi))
    # and every mapped option reaches the config
    from worker.stages import build_config

    cfg = build_config(JobOptions(n_frames=7, dynamic_steps=11, seed=3, prompt_frame=1))
    assert (cfg.preprocess.n_frames, cfg.dynamic.steps, cfg.seed) == (7, 11, 3)
    assert cfg.preprocess.prompt_frame == 1

"""StageTask, the progress sink, the failure callback and the serializer, on fakeredis with
the stub stage runner of tests/support (no worker process)."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import dm4d_stub_runner as stub_stages
import pytest
from dm4d_stub_runner import FuncRunner
from rq import Retry
from rq.exceptions import AbandonedJobError
from rq.serializers import JSONSerializer
from rq.timeouts import JobTimeoutException

from api_schema import EventAdapter, JobState
from api_schema.store import JobRecord, decode_event
from worker import signals
from worker.rq_glue import JSONRetrySerializer
from worker.settings import WorkerSettings
from worker.stages import build_config
from worker.store import WorkerStore
from worker.tasks import StageTask, handle_failure

STAGES = ["preprocess", "coarse", "refine", "tracks", "dynamic", "export"]


def events(store: WorkerStore, jid: str) -> list[Any]:
    return [decode_event(i, f) for i, f in store.r.xrange(store.keys.events(jid))]  # type: ignore[union-attr]


def record(store: WorkerStore, jid: str) -> JobRecord:
    rec = store.get(jid)
    assert rec is not None
    return rec


def test_all_stages_succeed_with_events_and_artifacts(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any
) -> None:
    rec = job_factory(refine_steps=4, dynamic_steps=5)
    task = StageTask(settings, store)
    for stage in STAGES:
        assert task.run(rec.id, stage, None) == {"stage": stage, "attempt": 1}
    final = record(store, rec.id)
    assert final.state == JobState.succeeded and final.progress == 1.0 and final.finished_at
    evs = events(store, rec.id)
    assert [e.type for e in evs][:3] == ["status", "status", "stage_started"]
    assert [e.state for e in evs if e.type == "status"] == ["queued", "running", "succeeded"]
    progress = [(e.stage, e.step, e.total) for e in evs if e.type == "progress"]
    assert [p for p in progress if p[0] == "refine"] == [("refine", s, 4) for s in (1, 2, 3, 4)]
    overall = [e.progress for e in evs if e.type == "progress"]
    assert overall == sorted(overall) and overall[-1] == 1.0
    # progress of stage i of 6 at step s of n is (i + s/n) / 6
    first_dynamic = next(e for e in evs if e.type == "progress" and e.stage == "dynamic")
    assert first_dynamic.progress == pytest.approx((4 + 1 / 5) / 6)
    arts = sorted(e.artifact.name for e in evs if e.type == "artifact")
    assert arts == sorted([f"{s}/{s}.json" for s in STAGES] + ["export/result.usdc"])
    stored = store.r.hgetall(store.keys.artifacts(rec.id))
    assert sorted(stored) == arts
    assert json.loads(stored["export/result.usdc"])["media_type"] == "application/octet-stream"
    # the config the stages ran with is in the job folder
    cfg = json.loads((settings.jobs_dir / rec.id / "config.json").read_text())
    assert cfg["refine"]["steps"] == 4 and cfg["dynamic"]["steps"] == 5
    assert store.r.sismember(store.keys.active(), rec.id) == 0
    assert store.r.hget(store.keys.stats(), "succeeded") == "1"
    assert store.r.hget(store.keys.stats(), "queued") == "0"
    assert not store.r.exists(store.keys.lease(rec.id))
    # running a stage of a finished job again does nothing
    assert task.run(rec.id, "export", None) == {"skipped": "succeeded"}


def test_progress_is_rate_limited_at_the_publisher(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any
) -> None:
    rec = job_factory(refine_steps=50)
    slow = settings.model_copy(update={"progress_interval_s": 3600.0})
    StageTask(slow, store).run(rec.id, "refine", None)
    steps = [e.step for e in events(store, rec.id) if e.type == "progress"]
    assert steps == [1, 50]  # the first report, then only the final step
    assert record(store, rec.id).step == 50


def test_retry_reports_attempt_and_checkpoint_step(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any
) -> None:
    rec = job_factory(refine_steps=20, checkpoint_every=5)
    job_dir = settings.jobs_dir / rec.id
    cfg = build_config(rec.options)
    calls = iter(range(100))
    # a first attempt that was interrupted at step 12 (checkpoint written at the stop)
    with pytest.raises(stub_stages.StubInterrupted):
        stub_stages.run_stage(job_dir, "refine", cfg, should_stop=lambda: next(calls) >= 12)
    store.incr_attempt(rec.id, "refine")
    store.r.hset(store.keys.job(rec.id), "last_failure", "worker_lost")
    StageTask(settings, store).run(rec.id, "refine", None)
    evs = events(store, rec.id)
    retry = [e for e in evs if e.type == "retrying"]
    assert len(retry) == 1
    assert (retry[0].stage, retry[0].attempt, retry[0].resumed_from_step) == ("refine", 2, 12)
    assert retry[0].reason == "worker_lost"
    started = [e for e in evs if e.type == "stage_started"]
    assert [(s.attempt, s.resumed_from_step) for s in started] == [(2, 12)]
    assert [e.step for e in evs if e.type == "progress"][0] == 13
    assert record(store, rec.id).attempt == 2
    # the stub's trace shows steps 0..11 then 12..19: nothing repeated, nothing skipped
    steps = [
        int(line.split()[2])
        for line in (job_dir / "stub-trace" / "refine.log").read_text().splitlines()
    ]
    assert steps == list(range(20))


def test_retry_of_a_finished_stage_is_reported_as_complete(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any
) -> None:
    rec = job_factory()
    StageTask(settings, store).run(rec.id, "preprocess", None)
    store.r.hset(store.keys.job(rec.id), "last_failure", "worker_lost")
    StageTask(settings, store).run(rec.id, "preprocess", None)  # RQ ran it again
    evs = events(store, rec.id)
    retry = [e for e in evs if e.type == "retrying"]
    assert len(retry) == 1 and retry[0].resumed_from_step is None and retry[0].attempt == 2
    assert [e.skipped for e in evs if e.type == "stage_finished"] == [False, True]


def test_cancel_flag_stops_a_running_stage(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any
) -> None:
    rec = job_factory(refine_steps=1000)
    real = stub_stages.run_stage
    polls = {"n": 0}

    def runner(job_dir: Path, stage: str, config: Any, *, sink: Any, should_stop: Any) -> Path:
        def stop() -> bool:
            polls["n"] += 1
            if polls["n"] == 7:  # the API sets the flag while the stage runs
                store.r.hset(store.keys.job(rec.id), "cancel_requested", "1")
            return bool(should_stop())

        return real(job_dir, stage, config, sink=sink, should_stop=stop)

    task = StageTask(settings, store, FuncRunner(runner))
    assert task.run(rec.id, "refine", None) == {"canceled": True}
    final = record(store, rec.id)
    assert final.state == JobState.canceled and final.stage == "refine"
    last = events(store, rec.id)[-1]
    assert last.type == "status" and last.state == JobState.canceled
    ckpt = json.loads((settings.jobs_dir / rec.id / "refine" / "checkpoint.json").read_text())
    assert ckpt == {"step": 6}
    # later stages of a canceled job are no-ops
    assert StageTask(settings, store).run(rec.id, "dynamic", None) == {"skipped": "canceled"}


def test_cancel_before_start_and_shutdown_requeue(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any
) -> None:
    rec = job_factory()
    store.r.hset(store.keys.job(rec.id), "cancel_requested", "1")
    assert StageTask(settings, store).run(rec.id, "preprocess", None) == {"canceled": True}
    assert not (settings.jobs_dir / rec.id / "preprocess").exists()
    rec2 = job_factory(refine_steps=10)
    signals.SHUTDOWN.set()
    try:
        out = StageTask(settings, store).run(rec2.id, "refine", None)
    finally:
        signals.SHUTDOWN.clear()
    assert isinstance(out, Retry)
    r2 = record(store, rec2.id)
    assert r2.state == JobState.running and r2.last_failure == "shutdown"
    assert json.loads((settings.jobs_dir / rec2.id / "refine" / "checkpoint.json").read_text()) == {
        "step": 0
    }


class CodedError(ValueError):
    code = "no_foreground"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


def test_deterministic_errors_fail_the_job_at_once(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any
) -> None:
    rec = job_factory()

    def runner(*a: Any, **k: Any) -> Path:
        raise CodedError("nothing moves in this video")

    task = StageTask(settings, store, FuncRunner(runner, deterministic=(CodedError,)))
    assert task.run(rec.id, "preprocess", None) == {"failed": "no_foreground"}
    final = record(store, rec.id)
    assert final.state == JobState.failed and final.error is not None
    assert (final.error.code, final.error.message) == (
        "no_foreground",
        "nothing moves in this video",
    )
    assert final.error.detail == {"stage": "preprocess"}


def test_unexpected_errors_propagate_for_rq_retry(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any
) -> None:
    rec = job_factory()

    def runner(*a: Any, **k: Any) -> Path:
        raise RuntimeError("disk hiccup")

    with pytest.raises(RuntimeError):
        StageTask(settings, store, FuncRunner(runner)).run(rec.id, "preprocess", None)
    assert record(store, rec.id).state == JobState.running
    assert not store.r.exists(store.keys.lease(rec.id))  # released on the way out


@pytest.mark.parametrize(
    ("exc", "retries_left", "state", "code"),
    [
        (AbandonedJobError, 2, JobState.running, None),
        (AbandonedJobError, 0, JobState.failed, "worker_lost"),
        (JobTimeoutException, 0, JobState.failed, "stage_timeout"),
        (RuntimeError, None, JobState.failed, "stage_failed"),
    ],
)
def test_failure_callback(
    store: WorkerStore,
    settings: WorkerSettings,
    job_factory: Any,
    exc: type[BaseException],
    retries_left: int | None,
    state: JobState,
    code: str | None,
) -> None:
    rec = job_factory()
    store.transition(rec, JobState.running, "*", None)
    fake_job = SimpleNamespace(args=[rec.id, "coarse"], retries_left=retries_left, connection=None)
    handle_failure(store, settings, fake_job, exc, exc("boom"), None)  # type: ignore[arg-type]
    final = record(store, rec.id)
    assert final.state == state
    if code is None:
        last = events(store, rec.id)[-1]
        assert last.type == "log" and "will be retried" in last.message
        assert final.last_failure == "worker_lost"
    else:
        assert final.error is not None and final.error.code == code
        assert final.error.detail["stage"] == "coarse"


def test_serializer_round_trips_retry_and_reads_plain_json() -> None:
    data = ("worker.tasks.run_stage", None, ["abc", "refine"], {})
    assert JSONRetrySerializer.loads(JSONSerializer.dumps(data)) == [
        "worker.tasks.run_stage",
        None,
        ["abc", "refine"],
        {},
    ]
    assert JSONRetrySerializer.dumps(data) == JSONSerializer.dumps(data)
    blob = JSONRetrySerializer.dumps(Retry(max=7, interval=[1, 2]))
    assert json.loads(blob) == {"__rq_retry__": {"max": 7, "intervals": [1, 2]}}
    with pytest.raises(TypeError):
        JSONRetrySerializer.dumps(object())


def test_build_config_maps_options_onto_the_preset() -> None:
    from api_schema import JobOptions

    cfg = build_config(
        JobOptions(n_frames=8, resolution=64, refine_steps=5, dynamic_steps=6, seed=3)
    )
    assert (cfg.preprocess.n_frames, cfg.preprocess.resolution) == (8, 64)
    assert (cfg.refine.steps, cfg.dynamic.steps, cfg.seed) == (5, 6, 3)
    paper = build_config(JobOptions(preset="paper"))
    assert paper.preset == "paper" and paper.refine.steps > cfg.refine.steps


def test_event_adapter_accepts_what_the_worker_writes(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any
) -> None:
    rec = job_factory()
    StageTask(settings, store).run(rec.id, "preprocess", None)
    for eid, fields in store.r.xrange(store.keys.events(rec.id)):  # type: ignore[union-attr]
        ev = EventAdapter.validate_python({**json.loads(fields["data"]), "id": eid})
        assert ev.job_id == rec.id and ev.type == fields["type"]


def test_cancel_arriving_as_a_stage_finishes_still_cancels(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any
) -> None:
    rec = job_factory()
    real = stub_stages.run_stage

    def runner(job_dir: Path, stage: str, config: Any, *, sink: Any, should_stop: Any) -> Path:
        out = real(job_dir, stage, config, sink=sink, should_stop=should_stop)
        store.r.hset(store.keys.job(rec.id), "cancel_requested", "1")  # too late to interrupt
        return out

    task = StageTask(settings, store, FuncRunner(runner))
    assert task.run(rec.id, "coarse", None) == {"canceled": True}
    assert record(store, rec.id).state == JobState.canceled


def test_stage_jobs_of_an_older_generation_do_nothing(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any
) -> None:
    rec = job_factory()
    store.r.hset(store.keys.job(rec.id), "generation", "2")
    old = SimpleNamespace(id=f"dm4d-{rec.id}-g1-preprocess", connection=None)
    out = StageTask(settings, store).run(rec.id, "preprocess", old)  # type: ignore[arg-type]
    assert out == {"skipped": "superseded by a retry of the job"}
    assert record(store, rec.id).state == JobState.queued


def test_a_stage_the_pipeline_lacks_fails_the_job(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any
) -> None:
    rec = job_factory()
    task = StageTask(settings, store, FuncRunner(missing=("dynamic",)))
    assert task.run(rec.id, "dynamic", None) == {"failed": "stage_unavailable"}
    final = record(store, rec.id)
    assert final.state == JobState.failed and final.error is not None
    assert final.error.code == "stage_unavailable" and "dynamic" in final.error.message


def test_build_config_maps_the_prompt_and_resolves_matting_models_by_name(tmp_path: Path) -> None:
    from api_schema import JobOptions
    from pipeline.stages.errors import MattingUnavailable

    opts = JobOptions(
        box=(8, 4, 56, 44), fg_points=[(32, 24)], bg_points=[(1, 1)], prompt_frame=2, mask="prompt"
    )
    pre = build_config(opts).preprocess
    assert pre.box == (8, 4, 56, 44) and pre.fg_points == ((32, 24),)
    assert pre.bg_points == ((1, 1),) and pre.prompt_frame == 2 and pre.mask == "prompt"
    model = tmp_path / "rvm.onnx"
    model.write_bytes(b"x")
    cfg = build_config(JobOptions(matting_model="rvm"), f"other=/x.onnx,rvm={model}")
    assert cfg.preprocess.matting_model_path == str(model)
    with pytest.raises(MattingUnavailable, match="unknown matting model 'nope'"):
        build_config(JobOptions(matting_model="nope"), f"rvm={model}")


def test_build_config_maps_the_guidance_model_by_name_for_its_stages() -> None:
    from api_schema import JobOptions
    from pipeline.stages.errors import GuidanceUnavailable

    opts = JobOptions(refine_guidance="zero123", guidance_model="xl")
    held = "stable=/m/sz123, xl=/m/zero123-xl"
    cfg = build_config(opts, models=held, stage="refine")
    assert (cfg.refine.guidance, cfg.guidance.model_path) == ("zero123", "/m/zero123-xl")
    assert cfg.dynamic.guidance == "none"
    # a worker without the model runs the job's other stages; the guided one fails clearly
    assert build_config(opts, models="", stage="preprocess").guidance.model_path is None
    with pytest.raises(GuidanceUnavailable, match="'xl' is not registered on this worker"):
        build_config(opts, models="stable=/m/sz123", stage="refine")


def test_workers_serving_gpu_take_the_queues_of_the_models_they_hold() -> None:
    models = "xl=/m/zero123-xl,stable=/m/sz123"
    s = WorkerSettings(models=models)
    assert s.queues == ["dm4d-gpu-xl", "dm4d-gpu-stable", "dm4d-gpu", "dm4d"]
    assert WorkerSettings(models=models, serves="cpu").queues == ["dm4d"]
    assert WorkerSettings(models=models, serves="cpu,gpu").queues[1:] == s.queues[:3]
    assert s.all_queues == ["dm4d", "dm4d-gpu", "dm4d-gpu-xl", "dm4d-gpu-stable"]
    with pytest.raises(ValueError, match="bad model name"):
        WorkerSettings(models="x y=/m")

"""The RQ tasks: ``run_stage(job_id, stage)`` and the failure callback.

RQ calls ``worker.tasks.run_stage`` (by dotted name, JSON arguments) once per stage, in
the order the service chained them. The task checks the job record first (deleted,
terminal or cancel requested -> nothing to do), takes the job's lease, pulls what the
stage needs from the artifact store (``worker.sync``; nothing with the local folder store),
runs the stage through the runner with a ``RedisProgressSink`` and a ``should_stop`` that
reads the cancel flag, the worker's shutdown request and the lease (checkpoints are
uploaded as they appear), and records the outcome:

- done: the stage's files are uploaded, then become artifacts; after the last stage the
  job ``succeeded``;
- interrupted by cancel: the job ends ``canceled`` and the remaining RQ jobs are canceled;
- interrupted by shutdown: returns ``rq.Retry`` so RQ requeues the stage (it resumes from
  the checkpoint the stage just wrote);
- a deterministic error (missing stage, invalid input or options): ``failed`` at once;
- anything else is raised, so RQ's ``Retry`` runs the stage again; the failure callback
  marks the job ``failed`` when no retries are left (also for stages of dead workers,
  which the reaper hands to the same callback).
"""

from __future__ import annotations

import json
import logging
import time
import traceback
from pathlib import Path
from typing import Any

from rq import Retry
from rq.exceptions import AbandonedJobError
from rq.job import Job, get_current_job
from rq.timeouts import JobTimeoutException

from api_schema import ErrorBody, JobState, LogEvent, StatusEvent
from api_schema.chain import generation_of
from api_schema.errors import ErrorCode
from api_schema.jobs import MaskInfo
from api_schema.store import JobRecord, encode_fields, utcnow
from worker import artifacts, batches, rq_glue
from worker.lease import Lease, LeaseBusy
from worker.runner import RunnerNotFound, StageRunner, load_runner
from worker.settings import WorkerSettings
from worker.signals import SHUTDOWN
from worker.sink import RedisProgressSink
from worker.stages import build_config, write_config
from worker.store import WorkerStore, store_for
from worker.sync import CheckpointUploader, JobSync

log = logging.getLogger(__name__)

# shutdown requeues are not failures (RQ counts them apart); front of the queue, as retries
REQUEUE = Retry(max=1000, enqueue_at_front=True)


class StopCheck:
    """``should_stop`` for the runner: cancel flag (read at most every ``poll_s``),
    graceful shutdown, or a lost lease."""

    def __init__(self, store: WorkerStore, job_id: str, lease: Lease | None, poll_s: float) -> None:
        self.store = store
        self.job_id = job_id
        self.lease = lease
        self.poll_s = poll_s
        self._next = 0.0
        self.canceled = False

    @property
    def shutdown(self) -> bool:
        return SHUTDOWN.is_set()

    @property
    def lease_lost(self) -> bool:
        return self.lease is not None and self.lease.lost.is_set()

    def __call__(self) -> bool:
        now = time.monotonic()
        if not self.canceled and now >= self._next:
            self._next = now + self.poll_s
            self.canceled = self.store.cancel_requested(self.job_id)
        return self.canceled or self.shutdown or self.lease_lost


def run_stage(job_id: str, stage: str) -> Any:
    """RQ entry point."""
    settings = WorkerSettings()
    return StageTask(settings, store_for(settings)).run(job_id, stage, get_current_job())


class StageTask:
    """One stage of one job; ``runner`` defaults to the one ``settings.stage_runner`` names."""

    def __init__(
        self, settings: WorkerSettings, store: WorkerStore, runner: StageRunner | None = None
    ) -> None:
        self.settings = settings
        self.store = store
        self._runner = runner

    @property
    def runner(self) -> StageRunner:
        if self._runner is None:
            self._runner = load_runner(self.settings.stage_runner)
        return self._runner

    def run(self, job_id: str, stage: str, rq_job: Job | None) -> Any:
        rec = self.store.get(job_id)
        if rec is None:
            return {"skipped": "deleted"}
        if rec.state.terminal:
            return {"skipped": rec.state.value}
        if rq_job is not None and generation_of(rq_job.id) != rec.generation:
            return {"skipped": "superseded by a retry of the job"}
        if rec.cancel_requested:
            self._canceled(rec, stage, rq_job)
            return {"canceled": True}
        lease = Lease(self.store, job_id, self.settings.lease_ttl_s)
        lease.acquire(wait_s=2 * self.settings.lease_ttl_s)
        try:
            return self._run_leased(rec, stage, rq_job, lease)
        finally:
            lease.release()

    def _run_leased(self, rec: JobRecord, stage: str, rq_job: Job | None, lease: Lease) -> Any:
        s = self.settings
        attempt = self.store.incr_attempt(rec.id, stage)
        now = utcnow()
        fields: dict[str, object] = {
            "stage": stage,
            "attempt": attempt,
            "step": None,
            "total": None,
            "updated_at": now,
        }
        if rec.started_at is None:
            fields["started_at"] = now
        event = None
        if rec.state != JobState.running:
            event = StatusEvent(
                job_id=rec.id, time=now, state=JobState.running, stage=stage, progress=rec.progress
            )
        if self.store.transition(rec, JobState.running, "queued,running", event, fields) is None:
            return {"skipped": "state changed"}
        job_dir = s.jobs_dir / rec.id
        try:
            runner = self.runner
        except RunnerNotFound as exc:  # a deployment error: every stage would fail alike
            return self._failed(rec, stage, ErrorCode.stage_unavailable, str(exc), rq_job)
        try:
            if not runner.has_stage(stage):
                return self._failed(
                    rec,
                    stage,
                    ErrorCode.stage_unavailable,
                    f"the pipeline has no {stage!r} stage",
                    rq_job,
                )
            config = build_config(
                rec.options, s.matting_models, s.models, stage, metric_models=s.metric_models
            )
            write_config(job_dir, config)
        except runner.deterministic as exc:  # e.g. an unknown matting model
            code = str(getattr(exc, "code", ErrorCode.stage_failed.value))
            return self._failed(rec, stage, code, getattr(exc, "message", str(exc)), rq_job)
        except ValueError as exc:
            return self._failed(rec, stage, ErrorCode.invalid_input, str(exc), rq_job)
        sync = JobSync(s.open_store(s.jobs_dir), rec.id, job_dir)
        # what the stage reads (earlier stages) and resumes from (its own folder)
        # (evaluate also reads the ground truth a batch placed beside the input)
        folders = rec.stages[: rec.stages.index(stage) + 1]
        pulled = sync.pull([*folders, "truth"] if stage == "evaluate" else folders)
        if pulled:
            log.info("job %s %s: %d files from the artifact store", rec.id, stage, pulled)
        sink = RedisProgressSink(
            self.store,
            rec,
            stage,
            attempt,
            rec.last_failure,
            job_dir,
            s.progress_interval_s,
            publish=sync.push_file,
        )
        stop = StopCheck(self.store, rec.id, lease, s.stop_poll_s)
        uploader = CheckpointUploader(sync, stage, s.checkpoint_sync_s, lambda: not stop.lease_lost)
        try:
            with uploader:
                runner.run_stage(job_dir, stage, config, sink=sink, should_stop=stop)
        except runner.interrupted:
            if stop.canceled or self.store.cancel_requested(rec.id):
                self._canceled(rec, stage, rq_job, step=sink.last_step)
                return {"canceled": True}
            if stop.lease_lost:
                raise
            uploader.flush()  # the checkpoint the stage just wrote, for whoever resumes
            self.store.emit(
                rec,
                LogEvent(
                    job_id=rec.id,
                    time=utcnow(),
                    stage=stage,
                    level="warning",
                    message=f"worker shutting down; {stage} checkpointed at step "
                    f"{sink.last_step} and requeued",
                ),
                {"last_failure": "shutdown"},
            )
            return REQUEUE
        except runner.deterministic as exc:
            code = str(getattr(exc, "code", ErrorCode.stage_failed.value))
            return self._failed(rec, stage, code, getattr(exc, "message", str(exc)), rq_job)
        sync.push_stage(stage)
        artifacts.register_stage(self.store, rec, stage, job_dir)
        if stage == "preprocess":
            self._record_mask(rec, job_dir)
        fresh = self.store.get(rec.id) or rec
        if stage == rec.stages[-1]:
            self.store.finish(fresh, JobState.succeeded, stage, progress=1.0)
            self._ended(fresh, rq_job)
        elif fresh.cancel_requested:  # the cancel came as the stage was finishing
            self._canceled(fresh, stage, rq_job)
            return {"canceled": True}
        return {"stage": stage, "attempt": attempt}

    def _record_mask(self, rec: JobRecord, job_dir: Path) -> None:
        """Copy how preprocess found the object into the job record (``mask``)."""
        try:
            crop = json.loads((job_dir / "preprocess" / "record.json").read_text())
            info = MaskInfo(
                method=str(crop["mask_method"]), reason=str(crop.get("mask_reason", ""))
            )
        except (OSError, ValueError, KeyError, TypeError):
            return  # a stub runner, or an older record: nothing to copy
        fields: dict[Any, Any] = encode_fields({"mask": info.model_dump(mode="json")})
        self.store.r.hset(self.store.keys.job(rec.id), mapping=fields)

    def _canceled(
        self, rec: JobRecord, stage: str, rq_job: Job | None, step: int | None = None
    ) -> None:
        self.store.finish(rec, JobState.canceled, stage)
        rq_glue.cancel_pending(rq_job.connection if rq_job else None, rec.rq_ids, self.settings)
        self._ended(rec, rq_job)
        log.info("job %s canceled in %s at step %s", rec.id, stage, step)

    def _ended(self, rec: JobRecord, rq_job: Job | None) -> None:
        """The job is terminal: the last item of a batch starts its aggregate."""
        conn = rq_job.connection if rq_job else None
        batches.after_item_terminal(self.store, self.settings, rec, conn)

    def _failed(
        self, rec: JobRecord, stage: str, code: ErrorCode | str, message: str, rq_job: Job | None
    ) -> dict[str, Any]:
        code_s = code.value if isinstance(code, ErrorCode) else code
        err = ErrorBody(code=code_s, message=message, detail={"stage": stage})
        self.store.finish(rec, JobState.failed, stage, error=err)
        rq_glue.cancel_pending(rq_job.connection if rq_job else None, rec.rq_ids, self.settings)
        self._ended(rec, rq_job)
        log.info("job %s failed in %s: %s %s", rec.id, stage, code_s, message)
        return {"failed": code_s}


def _failure_code(exc_type: type[BaseException] | None) -> tuple[ErrorCode, str]:
    if exc_type is not None and issubclass(exc_type, AbandonedJobError):
        return ErrorCode.worker_lost, "worker_lost"
    if exc_type is not None and issubclass(exc_type, rq_glue.WorkHorseKilled):
        return ErrorCode.worker_lost, "worker_crashed"
    if exc_type is not None and issubclass(exc_type, JobTimeoutException):
        return ErrorCode.stage_timeout, "stage_timeout"
    if exc_type is not None and issubclass(exc_type, LeaseBusy):
        return ErrorCode.worker_lost, "lease_busy"
    return ErrorCode.stage_failed, "error"


def on_stage_failure(job: Job, connection: Any, exc_type: Any, exc_value: Any, tb: Any) -> None:
    """RQ ``on_failure`` callback (work-horse for raised errors, reaper for dead workers)."""
    settings = WorkerSettings()
    handle_failure(store_for(settings), settings, job, exc_type, exc_value, tb)


def record_killed_horse(job: Job, ret_val: Any) -> None:
    """``Dm4dWorker.on_horse_killed``: the work-horse died while its worker lived."""
    settings = WorkerSettings()
    exc = rq_glue.WorkHorseKilled(str(ret_val))
    handle_failure(store_for(settings), settings, job, rq_glue.WorkHorseKilled, exc, None)


def front_of_queue(job: Job) -> None:
    """Make RQ put the retry of ``job`` at the front of its queue.

    RQ runs this failure callback just before it retries the job, on the same object,
    and saves the job as it requeues or schedules it. ``Retry(enqueue_at_front=True)``
    (``service.queueing.stage_retry``) covers an immediate requeue and a scheduled retry
    of a stage that raised or whose horse died; a scheduled retry of an *abandoned* stage
    (its worker died; the reaper's registry cleanup) has no ``ended_at``, which RQ's
    scheduler reads as "never ran" and would enqueue at the back, so ``enqueue_at_front``
    is set too. Setting both also covers chains enqueued before the service asked for it.
    """
    job.enqueue_at_front_on_retry = True
    job.enqueue_at_front = True


def handle_failure(
    store: WorkerStore,
    settings: WorkerSettings,
    job: Job,
    exc_type: Any,
    exc_value: Any,
    tb: Any,
) -> None:
    will_retry = bool(job.retries_left and job.retries_left > 0)
    if will_retry:
        front_of_queue(job)
    job_id, stage = str(job.args[0]), str(job.args[1])
    rec = store.get(job_id)
    if rec is None or rec.state.terminal:
        return
    code, reason = _failure_code(exc_type)
    text = "".join(traceback.format_exception_only(exc_value)).strip() if exc_value else reason
    if will_retry:
        store.emit(
            rec,
            LogEvent(
                job_id=job_id,
                time=utcnow(),
                stage=stage,
                level="warning",
                message=f"{stage} attempt ended ({reason}): {text[:500]}; it will be retried",
            ),
            {"last_failure": reason},
        )
        return
    err = ErrorBody(
        code=code.value,
        message=f"stage {stage} failed: {text[:2000]}",
        detail={"stage": stage, "reason": reason},
    )
    store.finish(rec, JobState.failed, stage, error=err)
    rq_glue.cancel_pending(job.connection, rec.rq_ids, settings)
    batches.after_item_terminal(store, settings, rec, job.connection)

"""``RedisProgressSink``: the runner's ProgressSink, publishing job events.

Progress is rate-limited here, at the publisher (at most one event per
``min_interval_s``, but always the first and the last step of a stage), so a fast stage
cannot flood the stream. On a stage's second or later attempt the sink first emits a
``retrying`` event with the attempt and the checkpoint step it resumes from.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from api_schema import (
    LogEvent,
    ProgressEvent,
    RetryingEvent,
    StageFinishedEvent,
    StageStartedEvent,
)
from api_schema.store import JobRecord, stage_seconds_field, utcnow
from pipeline import fileio
from worker.store import WorkerStore

log = logging.getLogger(__name__)
PREVIEW_INTERVAL_S = 5.0


class ProgressLike(Protocol):
    """The fields of ``pipeline.runner.Progress`` the sink reads."""

    stage: str
    step: int
    total: int
    losses: dict[str, float]
    eta_s: float | None
    preview_png: bytes | None


class RedisProgressSink:
    def __init__(
        self,
        store: WorkerStore,
        rec: JobRecord,
        stage: str,
        attempt: int,
        retry_reason: str | None,
        job_dir: Path,
        min_interval_s: float = 0.5,
        publish: Callable[[str], None] | None = None,
    ) -> None:
        self.store = store
        self.publish = publish  # uploads a file of the job folder (a remote store)
        self.rec = rec
        self.stage = stage
        self.attempt = attempt
        self.retry_reason = retry_reason or "retry"
        self.job_dir = job_dir
        self.min_interval_s = min_interval_s
        stages = rec.stages or [stage]
        self.stage_index = stages.index(stage) if stage in stages else 0
        self.n_stages = len(stages)
        self._last_emit = -1e18
        self._last_preview = -1e18
        self._started = False
        self._retry_sent = False
        self.progress_events = 0
        self.resumed_from_step: int | None = None
        self.last_step = 0

    def overall(self, step: int, total: int) -> float:
        frac = step / total if total > 0 else 1.0
        return min(1.0, (self.stage_index + frac) / max(self.n_stages, 1))

    def _now(self) -> Any:
        return utcnow()

    def _retrying(self, resumed_from_step: int | None) -> None:
        if self.attempt > 1 and not self._retry_sent:
            self._retry_sent = True
            self.store.emit(
                self.rec,
                RetryingEvent(
                    job_id=self.rec.id,
                    time=self._now(),
                    stage=self.stage,
                    attempt=self.attempt,
                    resumed_from_step=resumed_from_step,
                    reason=self.retry_reason,
                ),
            )

    # ProgressSink protocol ------------------------------------------------------------
    def stage_started(self, stage: str, resumed_from_step: int) -> None:
        self._retrying(resumed_from_step)
        self._started = True
        self.resumed_from_step = resumed_from_step
        self.last_step = resumed_from_step
        self.store.emit(
            self.rec,
            StageStartedEvent(
                job_id=self.rec.id,
                time=self._now(),
                stage=stage,
                attempt=self.attempt,
                resumed_from_step=resumed_from_step,
            ),
            {"stage": stage, "step": resumed_from_step, "updated_at": self._now()},
        )

    def progress(self, p: ProgressLike) -> None:
        now = time.monotonic()
        self.last_step = p.step
        last = p.step >= p.total
        if p.preview_png and now - self._last_preview >= PREVIEW_INTERVAL_S:
            self._last_preview = now
            self._write_preview(p.stage, p.preview_png)
        if not last and now - self._last_emit < self.min_interval_s:
            return
        self._last_emit = now
        overall = self.overall(p.step, p.total)
        self.progress_events += 1
        self.store.emit(
            self.rec,
            ProgressEvent(
                job_id=self.rec.id,
                time=self._now(),
                stage=p.stage,
                step=p.step,
                total=p.total,
                progress=overall,
                losses={k: float(v) for k, v in (p.losses or {}).items()},
                eta_s=p.eta_s,
            ),
            {"step": p.step, "total": p.total, "progress": overall, "updated_at": self._now()},
        )

    def stage_finished(self, stage: str, skipped: bool, seconds: float) -> None:
        if not self._started:
            self._retrying(None)
        done = self.overall(1, 1)
        fields: dict[str, object] = {"progress": done, "updated_at": self._now()}
        if not skipped:  # a skipped stage keeps the time it took when it ran (job metrics)
            fields[stage_seconds_field(stage)] = round(seconds, 6)
        self.store.emit(
            self.rec,
            StageFinishedEvent(
                job_id=self.rec.id, time=self._now(), stage=stage, skipped=skipped, seconds=seconds
            ),
            fields,
        )

    def log(self, stage: str, message: str) -> None:
        self.store.emit(
            self.rec, LogEvent(job_id=self.rec.id, time=self._now(), stage=stage, message=message)
        )

    # --------------------------------------------------------------------------------
    def _write_preview(self, stage: str, png: bytes) -> None:
        """Latest preview image of a stage, as artifact ``previews/<stage>.png``."""
        from worker.artifacts import register

        folder = self.job_dir / "previews"
        folder.mkdir(parents=True, exist_ok=True)
        fileio.atomic_write_bytes(folder / f"{stage}.png", png)
        if self.publish is not None:
            self.publish(f"previews/{stage}.png")
        register(self.store, self.rec, f"previews/{stage}.png", stage, self.job_dir, announce=False)

"""Job events: one discriminated union on ``type``.

Events live in a Redis Stream per job; ``id`` is the stream entry id (``<ms>-<seq>``), so
ids grow strictly and a client resumes with ``after=<id>`` (websocket) or
``Last-Event-ID`` (SSE) and gets every later event exactly once. A ``status`` event with a
terminal state is the last event of a run; servers close the stream after sending it.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

from api_schema.errors import ErrorBody
from api_schema.jobs import ArtifactPublic, JobState


class _EventBase(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str = Field(default="", description="Redis stream id; resume after it")
    job_id: str
    time: datetime


class StatusEvent(_EventBase):
    """The job changed state (``queued``, ``running``, or a terminal state)."""

    type: Literal["status"] = "status"
    state: JobState
    stage: str | None = None
    progress: float = 0.0
    error: ErrorBody | None = None


class StageStartedEvent(_EventBase):
    type: Literal["stage_started"] = "stage_started"
    stage: str
    attempt: int = Field(default=1, description="1 on the first try of this stage")
    resumed_from_step: int = Field(default=0, description="checkpoint step the stage resumed from")


class StageFinishedEvent(_EventBase):
    type: Literal["stage_finished"] = "stage_finished"
    stage: str
    skipped: bool = Field(description="outputs were already up to date (manifest matched)")
    seconds: float


class ProgressEvent(_EventBase):
    """Rate-limited at the publisher; the last step of a stage is always sent."""

    type: Literal["progress"] = "progress"
    stage: str
    step: int
    total: int
    progress: float = Field(description="overall fraction of the job done")
    losses: dict[str, float] = Field(default_factory=dict)
    eta_s: float | None = None


class ArtifactEvent(_EventBase):
    type: Literal["artifact"] = "artifact"
    artifact: ArtifactPublic


class RetryingEvent(_EventBase):
    """A stage runs again after a lost worker, an error or a shutdown."""

    type: Literal["retrying"] = "retrying"
    stage: str
    attempt: int = Field(description="the attempt starting now (2 = first retry)")
    resumed_from_step: int | None = Field(
        default=None, description="checkpoint step it resumes from (None: outputs already complete)"
    )
    reason: str = Field(description="why the previous attempt ended, e.g. 'worker_lost'")


class LogEvent(_EventBase):
    type: Literal["log"] = "log"
    stage: str | None = None
    level: Literal["debug", "info", "warning", "error"] = "info"
    message: str


Event = Annotated[
    StatusEvent
    | StageStartedEvent
    | StageFinishedEvent
    | ProgressEvent
    | ArtifactEvent
    | RetryingEvent
    | LogEvent,
    Field(discriminator="type"),
]
EventAdapter: TypeAdapter[Event] = TypeAdapter(Event)


class EventList(BaseModel):
    """A page of a job's event history (``GET /v1/jobs/{id}/events/history``)."""

    items: list[Event]
    last_id: str | None = Field(default=None, description="id of the last item; pass as ?after=")
    terminal: bool = Field(description="the job is in a terminal state and no more events follow")

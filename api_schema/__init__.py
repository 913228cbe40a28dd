"""dm4d api_schema: the HTTP/websocket contract and the Redis job-record layout.

Owns the pydantic models that the service serves and the worker writes (job options,
public job records, events as one discriminated union, artifacts, error bodies) and the
Redis key names, record codec and Lua scripts both sides use (``store``), and the
artifact store interface with its folder and S3 backends (``blobstore``; boto3 is imported
only when an S3 store is opened). Import direction: this package imports nothing of ours
(no pipeline, service or worker) and no Redis client; ``service`` and ``worker`` both
import it.
"""

from api_schema.errors import ErrorBody, ErrorCode, ErrorInfo
from api_schema.events import (
    ArtifactEvent,
    Event,
    EventAdapter,
    EventList,
    LogEvent,
    ProgressEvent,
    RetryingEvent,
    StageFinishedEvent,
    StageStartedEvent,
    StatusEvent,
)
from api_schema.jobs import (
    STAGE_NAMES,
    TERMINAL_STATES,
    ArtifactList,
    ArtifactPublic,
    InputInfo,
    JobCreate,
    JobList,
    JobOptions,
    JobPublic,
    JobState,
    StageName,
    WorkerList,
    WorkerPublic,
)

__all__ = [
    "STAGE_NAMES",
    "TERMINAL_STATES",
    "ArtifactEvent",
    "ArtifactList",
    "ArtifactPublic",
    "ErrorBody",
    "ErrorCode",
    "ErrorInfo",
    "Event",
    "EventAdapter",
    "EventList",
    "InputInfo",
    "JobCreate",
    "JobList",
    "JobOptions",
    "JobPublic",
    "JobState",
    "LogEvent",
    "ProgressEvent",
    "RetryingEvent",
    "StageFinishedEvent",
    "StageName",
    "StageStartedEvent",
    "StatusEvent",
    "WorkerList",
    "WorkerPublic",
]

"""Job models: options a client sends, the public job record, artifacts, workers.

``JobOptions`` is the Create schema (validated with bounds at the HTTP edge; the worker
maps it onto the pipeline config); ``JobPublic`` is what clients read back. The owner of
a job is never part of a public model.
"""

from __future__ import annotations

import mimetypes
import re
from datetime import datetime
from enum import Enum
from pathlib import PurePath
from typing import Annotated, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, StrictInt, field_validator

from api_schema.errors import ErrorBody
from api_schema.settings import config_option

MaskMethod = Literal["auto", "alpha", "prompt", "matting", "background", "temporal"]
# Job options take JSON numbers for integers (no "64", true or 8.0): strict, field by field,
# so a stored record's lists still load as the box's tuple.
Coord = Annotated[StrictInt, Field(ge=0, le=65_536)]
StageName = Literal["preprocess", "coarse", "refine", "tracks", "dynamic", "export"]
# the service's copy of pipeline.config.StageName (the service never imports the pipeline;
# tests/api_schema checks the two agree)
STAGE_NAMES: tuple[StageName, ...] = get_args(StageName)


class JobState(str, Enum):  # noqa: UP042 - str mixin, as RQ and FastAPI do
    """Life cycle: ``queued -> running -> succeeded | failed | canceled``."""

    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    canceled = "canceled"

    @property
    def terminal(self) -> bool:
        return self in TERMINAL_STATES


TERMINAL_STATES: frozenset[JobState] = frozenset(
    {JobState.succeeded, JobState.failed, JobState.canceled}
)


class JobOptions(BaseModel):
    """What a client may choose for a job. Unset fields keep the preset's values.

    A field that sets a pipeline setting is made by ``config_option(key)``: its bounds and
    description come from the pipeline's settings schema (``api_schema/settings.py``; the
    service may narrow them, never widen), and it names the key in
    ``json_schema_extra["config_key"]`` (the worker applies the options by that key;
    ``config_keys()`` lists them). tests/api_schema checks each annotation against the
    setting's type."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: Literal["preview", "paper"] = Field(
        default="preview",
        description="'preview' (CPU-sized) or 'paper' (the paper's settings; GPU)",
    )
    n_frames: StrictInt | None = config_option("preprocess.n_frames")
    resolution: StrictInt | None = config_option("preprocess.resolution")
    refine_steps: StrictInt | None = config_option(
        "refine.steps", description="static refine steps"
    )
    dynamic_steps: StrictInt | None = config_option(
        "dynamic.steps", description="dynamic stage steps"
    )
    seed: StrictInt | None = config_option("seed", le=2**31 - 1)
    checkpoint_every: StrictInt | None = config_option("checkpoint_every", le=100_000)
    until: StageName | None = Field(default=None, description="stop after this stage (inclusive)")
    mask: MaskMethod | None = config_option(
        "preprocess.mask",
        description="how the object is found: auto (default) tries alpha, the prompt, the "
        "matting model, a uniform border, then a still-camera background model",
    )
    box: tuple[Coord, Coord, Coord, Coord] | None = config_option(
        "preprocess.box",
        description="prompt box [x0, y0, x1, y1] around the object on frame prompt_frame, in "
        "source pixels (ends exclusive); needed when the camera moves",
    )
    fg_points: list[tuple[Coord, Coord]] | None = config_option(
        "preprocess.fg_points", max_length=64, description="prompt points [x, y] on the object"
    )
    bg_points: list[tuple[Coord, Coord]] | None = config_option(
        "preprocess.bg_points", max_length=64, description="prompt points [x, y] on the background"
    )
    prompt_frame: StrictInt | None = config_option(
        "preprocess.prompt_frame", le=511, description="sampled frame the prompt is drawn on (0)"
    )
    matting_model: str | None = Field(
        default=None,
        pattern=r"^[A-Za-z0-9._-]{1,64}$",
        description="a local matting model the operator registered by name "
        "(DM4D_MATTING_MODELS on the server)",
    )
    batch: str | None = Field(
        default=None,
        pattern=r"^[A-Za-z0-9._-]{1,64}$",
        description="batch label for grouping/filtering",
    )
    name: str | None = Field(default=None, max_length=200, description="free-form label")

    @classmethod
    def config_keys(cls) -> dict[str, str]:
        """Field name -> the pipeline config key it sets (``section.field`` or ``field``)."""
        out = {}
        for name, info in cls.model_fields.items():
            extra = info.json_schema_extra
            if isinstance(extra, dict) and isinstance(extra.get("config_key"), str):
                out[name] = str(extra["config_key"])
        return out

    @field_validator("box", mode="before")
    @classmethod
    def _box_from_text(cls, v: object) -> object:
        # "x0,y0,x1,y1" as well as a JSON array (what `dm4d submit --set box=...` sends)
        if isinstance(v, str):
            return [_int_text(p) for p in v.split(",")]
        return v

    @field_validator("fg_points", "bg_points", mode="before")
    @classmethod
    def _points_from_text(cls, v: object) -> object:
        if isinstance(v, str):  # "x,y;x,y"
            return [[_int_text(c) for c in p.split(",")] for p in v.split(";") if p.strip()]
        return v

    @field_validator("box")
    @classmethod
    def _box_not_empty(
        cls, v: tuple[int, int, int, int] | None
    ) -> tuple[int, int, int, int] | None:
        if v is not None and not (v[2] > v[0] and v[3] > v[1]):
            raise ValueError("the box is empty: need x1 > x0 and y1 > y0")
        return v


def _int_text(text: str) -> int | str:
    """A number of the documented text forms as an int; anything else stays text (and
    fails the strict integer check with pydantic's own message)."""
    text = text.strip()
    return int(text) if re.fullmatch(r"-?[0-9]{1,12}", text) else text


def model_registry_names(text: str) -> list[str]:
    """The names in a ``name=path[,name=path]`` registry (``DM4D_MATTING_MODELS``); the worker
    resolves the paths (pipeline.stages.matting.parse_registry validates them fully)."""
    names = []
    for item in (p.strip() for p in text.split(",")):
        if item:
            name, sep, _ = item.partition("=")
            if sep:
                names.append(name.strip())
    return names


# The Create schema of the Create/Public pair (the upload itself is the multipart file part).
JobCreate = JobOptions


class InputInfo(BaseModel):
    """What the upload probe found."""

    filename: str
    size_bytes: int
    kind: Literal["video", "frames"]
    frames: int = Field(description="frames in the video (or images in the archive)")
    width: int
    height: int
    fps: float | None = None
    codec: str | None = None


_MEDIA_TYPES = {
    ".usdc": "application/octet-stream",
    ".usda": "text/plain",
    ".usdz": "model/vnd.usdz+zip",
    ".glb": "model/gltf-binary",
    ".mp4": "video/mp4",
    ".json": "application/json",
    ".png": "image/png",
}


def artifact_media_type(name: str | PurePath) -> str:
    """The media type an artifact is listed (worker) and served (service) with."""
    ext = PurePath(str(name)).suffix.lower()
    return _MEDIA_TYPES.get(ext) or mimetypes.guess_type(str(name))[0] or "application/octet-stream"


class ArtifactPublic(BaseModel):
    """A file a stage produced, downloadable at ``url``."""

    name: str = Field(description="path inside the job folder, e.g. 'export/result.usdc'")
    stage: str
    size_bytes: int
    media_type: str
    url: str


class ArtifactList(BaseModel):
    items: list[ArtifactPublic]


class StageProgress(BaseModel):
    step: int
    total: int


class MaskInfo(BaseModel):
    """How preprocess found the object (``preprocess/record.json`` has the measurements)."""

    method: str = Field(description="alpha | prompt | matting | background | temporal")
    reason: str = Field(description="why this method was used")


class JobPublic(BaseModel):
    """A job as its owner sees it."""

    id: str
    state: JobState
    stage: str | None = Field(
        default=None, description="stage running now, or the last one that ran"
    )
    stages: list[str] = Field(description="stages this job runs, in order")
    progress: float = Field(ge=0.0, le=1.0, description="overall fraction done")
    stage_progress: StageProgress | None = None
    attempt: int = Field(description="attempt number of the current stage (1 = first try)")
    error: ErrorBody | None = None
    options: JobOptions
    input: InputInfo
    batch: str | None = None
    name: str | None = None
    created_at: datetime
    updated_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    cancel_requested: bool = False
    artifacts: list[ArtifactPublic] = Field(default_factory=list)
    mask: MaskInfo | None = Field(default=None, description="set once preprocess has run")
    events_url: str
    last_event_id: str | None = Field(
        default=None, description="id of the newest event of this job"
    )


class JobList(BaseModel):
    items: list[JobPublic]
    next_cursor: str | None = Field(default=None, description="pass as ?cursor= for the next page")


class WorkerPublic(BaseModel):
    """An RQ worker and its heartbeat."""

    name: str
    state: str
    hostname: str | None = None
    pid: int | None = None
    queues: list[str]
    current_job: str | None = Field(
        default=None,
        description="dm4d job id it is running, shown only to the job's owner: null when the "
        "worker is idle or runs another key's job",
    )
    last_heartbeat: datetime | None = None
    birth: datetime | None = None
    successful_jobs: int = 0
    failed_jobs: int = 0


class WorkerList(BaseModel):
    items: list[WorkerPublic]


class Health(BaseModel):
    status: Literal["ok"]


class SupervisedProcess(BaseModel):
    """One process ``dm4d serve`` watches and restarts (``Readiness.processes``)."""

    role: Literal["redis", "api", "worker", "reaper"]
    state: Literal["running", "restarting", "stopped"] = Field(
        description="running; restarting (dead, its restart is due after the backoff); "
        "stopped (serve is shutting down)"
    )
    restarts: int = Field(ge=0, description="times serve restarted it")
    last_exit: int | None = Field(
        default=None,
        description="exit status of its last death (negative: killed by that signal)",
    )
    up_since: datetime | None = Field(default=None, description="start of the running process")


class Readiness(BaseModel):
    status: Literal["ready"]
    redis_ms: float
    restarts: dict[str, int] | None = Field(
        default=None,
        description="under `dm4d serve` only: restarts per supervised process (`redis`, "
        "`api`, `worker-0`, ..., `reaper`); null for a standalone `dm4d api`",
    )
    processes: dict[str, SupervisedProcess] | None = Field(
        default=None, description="under `dm4d serve` only: each supervised process"
    )

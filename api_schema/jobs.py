"""Job models: options a client sends, the public job record, artifacts, workers.

``JobOptions`` is the Create schema (validated with bounds at the HTTP edge; the worker
maps it onto the pipeline config); ``JobPublic`` is what clients read back. The owner of
a job is never part of a public model.
"""

from __future__ import annotations

import difflib
import mimetypes
import re
from datetime import datetime
from enum import Enum
from pathlib import PurePath
from typing import Annotated, Literal, get_args

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    field_validator,
    model_validator,
)

from api_schema.errors import ErrorBody
from api_schema.settings import SettingError, check_setting, config_option, pipeline_settings

WebhookEvent = Literal["start", "stage", "completed"]
WEBHOOK_EVENTS: tuple[WebhookEvent, ...] = get_args(WebhookEvent)
MaskMethod = Literal["auto", "alpha", "prompt", "matting", "background", "temporal"]
GuidanceMethod = Literal["none", "zero123"]
# Job options take JSON numbers for integers (no "64", true or 8.0): strict, field by field,
# so a stored record's lists still load as the box's tuple.
Coord = Annotated[StrictInt, Field(ge=0, le=65_536)]
StageName = Literal["preprocess", "coarse", "refine", "tracks", "dynamic", "export", "evaluate"]
# one value of ``JobOptions.settings``
SettingValue = StrictBool | StrictInt | StrictFloat | StrictStr | None
MAX_SETTINGS = 64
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
    coarse_guidance: GuidanceMethod | None = config_option(
        "coarse.guidance",
        description="zero123: SDS guidance in the coarse stage on the paper's route "
        "(settings coarse.method=gaussians; the mesh route ignores it); needs a model the "
        "operator registered (DM4D_MODELS; see guidance_model)",
    )
    refine_guidance: GuidanceMethod | None = config_option(
        "refine.guidance",
        description="zero123: SDS guidance from a novel-view diffusion model in the refine "
        "stage (needs a model the operator registered, DM4D_MODELS; see guidance_model)",
    )
    dynamic_guidance: GuidanceMethod | None = config_option(
        "dynamic.guidance",
        description="zero123: SDS guidance from a novel-view diffusion model in the dynamic "
        "stage (needs a model the operator registered, DM4D_MODELS; see guidance_model)",
    )
    guidance_model: str | None = Field(
        default=None,
        pattern=r"^[A-Za-z0-9._-]{1,64}$",
        description="the guidance model of the guided stages: a name the operator "
        "registered (DM4D_MODELS on the server), never a path; default the first registered",
    )
    batch: str | None = Field(
        default=None,
        pattern=r"^[A-Za-z0-9._-]{1,64}$",
        description="batch label for grouping/filtering",
    )
    name: str | None = Field(default=None, max_length=200, description="free-form label")
    webhook: str | None = Field(
        default=None,
        max_length=2048,
        pattern=r"^https?://[^\s]+$",
        description="URL that gets a signed POST for each of webhook_events (Standard "
        "Webhooks headers; private and loopback destinations only where the operator allows)",
    )
    webhook_events: list[WebhookEvent] | None = Field(
        default=None,
        min_length=1,
        description="which events are sent: 'start' (the job runs), 'stage' (a stage "
        "finished), 'completed' (a terminal state); default all three",
    )

    settings: dict[str, SettingValue] | None = Field(
        default=None,
        max_length=MAX_SETTINGS,
        description="any other pipeline setting by its dotted key (api_schema/"
        'pipeline_settings.json), e.g. {"dynamic.skinning": "lbs"}: a scalar of the '
        "setting's type within its bounds; local paths (*_path), device and *.backend are "
        "refused, and a setting with its own option must be given by that option",
    )

    @model_validator(mode="before")
    @classmethod
    def _dotted_keys(cls, data: object) -> object:
        """The pipeline's dotted keys (``refine.steps``, what ``dm4d run --set`` takes) are
        accepted beside the field names (``refine_steps``); a pipeline setting without an
        option of its own (``dynamic.skinning``) goes to ``settings``."""
        if not isinstance(data, dict):
            return data
        by_key = {key: name for name, key in cls.config_keys().items()}
        out: dict[str, object] = {}
        extra: dict[str, object] = {}
        for k, v in data.items():
            if isinstance(k, str) and k not in by_key and k not in cls.model_fields:
                if k in pipeline_settings():
                    extra[k] = v
                    continue
            name = by_key.get(k, k) if isinstance(k, str) else k
            if name in out:
                raise ValueError(f"option {name!r} is given twice (as {k!r} too)")
            out[name] = v
        if extra:
            given = out.get("settings")
            if given is not None and not isinstance(given, dict):
                return out  # the field's own type error
            merged = dict(given or {})
            for k, v in extra.items():
                if k in merged:
                    raise ValueError(f"setting {k!r} is given twice (in settings too)")
                merged[k] = v
            out["settings"] = merged
        return out

    @field_validator("settings")
    @classmethod
    def _check_settings(cls, v: dict[str, SettingValue] | None) -> dict[str, SettingValue] | None:
        if not v:
            return v or None
        own = {key: name for name, key in cls.config_keys().items()}
        for key, value in v.items():
            field = own.get(key) or (key if key in cls.model_fields else None)
            if field is not None:
                raise ValueError(f"setting {key!r} has its own option: use {field!r}")
            try:
                check_setting(key, value)
            except SettingError as exc:
                raise ValueError(str(exc)) from None
        return dict(sorted(v.items()))

    @classmethod
    def config_keys(cls) -> dict[str, str]:
        """Field name -> the pipeline config key it sets (``section.field`` or ``field``)."""
        out = {}
        for name, info in cls.model_fields.items():
            extra = info.json_schema_extra
            if isinstance(extra, dict) and isinstance(extra.get("config_key"), str):
                out[name] = str(extra["config_key"])
        return out

    def guided_stages(self) -> list[StageName]:
        """The stages this job asks diffusion guidance for (``GUIDED_STAGES``), in order."""
        return [st for st, f in GUIDED_STAGES.items() if getattr(self, f) not in (None, "none")]

    def stage_models(self) -> dict[str, str]:
        """Guided stage -> the registered guidance model it needs (empty without one)."""
        if self.guidance_model is None:
            return {}
        return {stage: self.guidance_model for stage in self.guided_stages()}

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


# stage -> the JobOptions field that turns its guidance on
GUIDED_STAGES: dict[StageName, str] = {
    "coarse": "coarse_guidance",
    "refine": "refine_guidance",
    "dynamic": "dynamic_guidance",
}


def option_names() -> list[str]:
    """Every name a job option may be given by: field names and the pipeline's dotted keys."""
    names = set(JobOptions.model_fields) | set(JobOptions.config_keys().values())
    return sorted(names)


def suggest_option(name: str) -> str | None:
    """The known option name closest to an unknown ``name`` ("did you mean"), or None."""
    close = difflib.get_close_matches(name, option_names(), n=1, cutoff=0.6)
    if not close and "." in name:  # refine.step -> refine_steps via the field names
        close = difflib.get_close_matches(name.replace(".", "_"), option_names(), n=1)
    return close[0] if close else None


def _int_text(text: str) -> int | str:
    """A number of the documented text forms as an int; anything else stays text (and
    fails the strict integer check with pydantic's own message)."""
    text = text.strip()
    return int(text) if re.fullmatch(r"-?[0-9]{1,12}", text) else text


_MODEL_NAME = re.compile(r"[A-Za-z0-9._-]{1,64}")


def model_registry(text: str, *, strict: bool = False) -> dict[str, str]:
    """A ``name=path[,name=path]`` registry (``DM4D_MATTING_MODELS``, ``DM4D_MODELS``) ->
    {name: path}, in the order given; empty items and whitespace around items are ignored.
    ``strict`` (settings validation): an item without ``=path``, a bad name (1-64 of A-Z a-z
    0-9 . _ -) or a duplicate is ValueError; otherwise items without ``=`` are skipped.
    (pipeline.stages.matting.parse_registry validates the matting registry's files fully.)"""
    out: dict[str, str] = {}
    for pos, item in enumerate((p.strip() for p in (text or "").split(",")), 1):
        if not item:
            continue
        name, sep, path = item.partition("=")
        name, path = name.strip(), path.strip()
        if strict:
            if not sep or not path:
                raise ValueError(f"model registry item {pos} ({name or item!r}) must be name=path")
            if not _MODEL_NAME.fullmatch(name):
                raise ValueError(
                    f"model registry item {pos}: bad model name {name!r} "
                    "(1-64 of A-Z a-z 0-9 . _ -)"
                )
            if name in out:
                raise ValueError(f"model registry: duplicate model name {name!r}")
        if sep:
            out[name] = path
    return out


def model_registry_names(text: str) -> list[str]:
    """The names in a ``name=path[,name=path]`` registry (``model_registry``), in order; the
    service checks job options against them and never sees more than the names."""
    return list(model_registry(text))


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
    sha256: str | None = Field(default=None, description="hex sha256 of the file")


# Stable names of a job's final results (``JobPublic.outputs``) -> the artifact they are.
OUTPUT_ARTIFACTS: dict[str, str] = {
    "usdc": "export/result.usdc",
    "usdz": "export/result.usdz",
    "usdz_arkit": "export/result_arkit.usdz",
    "glb": "export/result.glb",
    "splats_ply": "export/result_splats.ply",
    "splats_spz": "export/result_splats.spz",
    "preview_mp4": "export/preview.mp4",
    "poster": "export/poster.png",
    "metrics_json": "export/metrics.json",
}
OUTPUT_NAME_PATTERN = r"^[a-z0-9_]{1,32}$"


class OutputPublic(BaseModel):
    """A final result: where to get it (with the key, or shareable until it expires)."""

    url: str = Field(description="absolute URL; needs 'Authorization: Bearer <key>'")
    signed_url: str = Field(
        description="absolute URL that works without a header until it expires "
        "(DM4D_SIGNED_URL_TTL_S); revoked by rotating the server's signing key"
    )
    signed_url_expires_at: datetime
    size: int
    sha256: str | None = Field(default=None, description="hex sha256 of the file")
    media_type: str
    artifact: str = Field(description="the artifact it is (name under artifacts)")


class JobMetrics(BaseModel):
    """Timings of a job, in seconds."""

    predict_time: float | None = Field(
        default=None, description="seconds the stages ran (sum over stages; no queueing)"
    )
    total_time: float | None = Field(
        default=None, description="from creation to the terminal state (queueing included)"
    )
    stages: dict[str, float] = Field(
        default_factory=dict, description="seconds each stage ran (a skipped stage: when it ran)"
    )


class WebhookDelivery(BaseModel):
    """One webhook message of a job and how its delivery went."""

    id: str = Field(description="the webhook-id header: the same on every attempt")
    event: WebhookEvent
    type: str = Field(description="payload type, e.g. 'job.completed'")
    event_id: str = Field(description="id of the job event it reports")
    state: Literal["pending", "delivered", "failed"]
    attempts: int = 0
    last_status: int | None = Field(default=None, description="HTTP status of the last try")
    last_error: str | None = None
    next_attempt_at: datetime | None = None
    delivered_at: datetime | None = None


RetentionClass = Literal["inputs", "intermediates", "outputs"]


class RetentionInfo(BaseModel):
    """What the server keeps of a finished job, and until when (operator settings)."""

    expires_at: dict[RetentionClass, datetime] = Field(
        default_factory=dict, description="when each class of file is deleted (absent: kept)"
    )
    deleted: dict[RetentionClass, datetime] = Field(
        default_factory=dict, description="classes already deleted, and when"
    )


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
    batch_id: str | None = Field(
        default=None, description="the batch (POST /v1/batches) this job is an item of"
    )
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
    outputs: dict[str, OutputPublic] = Field(
        default_factory=dict,
        description="final results by stable name (usdc, usdz, usdz_arkit, glb, splats_ply, "
        "splats_spz, preview_mp4, poster, metrics_json); intermediates stay under artifacts",
    )
    metrics: JobMetrics = Field(default_factory=JobMetrics)
    webhook_deliveries: list[WebhookDelivery] = Field(
        default_factory=list, description="the job's webhook messages, oldest first"
    )
    retention: RetentionInfo = Field(default_factory=RetentionInfo)


class JobList(BaseModel):
    items: list[JobPublic]
    next_cursor: str | None = Field(default=None, description="pass as ?cursor= for the next page")
    next: str | None = Field(default=None, description="absolute URL of the next page")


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


class WebhookSecret(BaseModel):
    """The key's webhook signing secret (Standard Webhooks ``whsec_<base64>``)."""

    secret: str = Field(description="verify webhook-signature with it; rotate to replace it")

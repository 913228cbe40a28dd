"""Batch models: what a client sends (``BatchSpec``), what it reads back (``BatchPublic``),
the batch's events, and the batch record as stored in Redis (``BatchRecord``; the key
names are ``api_schema.store.Keys``).

A batch is a dataset (``api_schema.datasets``) times the cartesian product of ``vary``:
each (dataset item, variant) is an ordinary job whose record names the batch
(``JobRecord.batch_id``) and runs the service's stages plus ``evaluate``. When the last
item is terminal one aggregate run (``worker.batches.aggregate``) writes the report.
"""

from __future__ import annotations

import itertools
import json
import time
from datetime import datetime
from enum import Enum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, field_validator

from api_schema.chain import aggregate_rq_id
from api_schema.errors import ErrorBody
from api_schema.jobs import JobOptions, JobState, SettingValue
from api_schema.settings import SettingError, resolve_setting_key
from api_schema.store import Keys, decode_hash, encode_hash

MAX_VARY_KEYS = 8
MAX_VARY_VALUES = 64
REPORT_FORMATS = ("json", "html", "csv")
ReportFormat = Literal["json", "html", "csv"]


class BatchState(str, Enum):  # noqa: UP042 - str mixin, as JobState
    """``queued`` (no item started) -> ``running`` -> ``completed`` (every item ended and
    the report is written) | ``canceled`` (the batch was canceled; finished items and
    the report of what finished are kept)."""

    queued = "queued"
    running = "running"
    completed = "completed"
    canceled = "canceled"


class BatchSpec(BaseModel):
    """The ``spec`` form field of ``POST /v1/batches``."""

    model_config = ConfigDict(extra="forbid")

    options: dict[str, Any] = Field(
        default_factory=dict,
        description="job options of every item: JobOptions fields or pipeline dotted keys "
        "(``dynamic.skinning``); ``until`` is not allowed (items run every stage)",
    )
    vary: dict[str, list[SettingValue]] = Field(
        default_factory=dict,
        max_length=MAX_VARY_KEYS,
        description="option or setting -> the values to try: items = dataset items x the "
        "cartesian product, in the order given. Keys: a JobOptions field, a dotted pipeline "
        "key, or a bare setting name one section has (``skinning`` -> ``dynamic.skinning``)",
    )
    name: str | None = Field(default=None, max_length=200, description="free-form label")

    @field_validator("vary")
    @classmethod
    def _values(cls, v: dict[str, list[SettingValue]]) -> dict[str, list[SettingValue]]:
        for key, values in v.items():
            if not values:
                raise ValueError(f"vary {key!r} has no values")
            if len(values) > MAX_VARY_VALUES:
                raise ValueError(f"vary {key!r} has more than {MAX_VARY_VALUES} values")
            if len({json.dumps(x) for x in values}) != len(values):
                raise ValueError(f"vary {key!r} repeats a value")
        return v


def vary_key(name: str) -> str:
    """The canonical name of a vary key: the dotted pipeline key of a job option that sets
    one (``dynamic_steps`` -> ``dynamic.steps``), a JobOptions field without one as is
    (``preset``), else the pipeline setting it names (``skinning`` -> ``dynamic.skinning``).
    SettingError when it is none of these."""
    options = JobOptions.config_keys()
    if name in options:
        return options[name]
    if name in options.values() or name in JobOptions.model_fields:
        if name in ("settings", "until", "webhook", "webhook_events"):
            raise SettingError(f"{name!r} cannot be varied")
        return name
    return resolve_setting_key(name)


def variants(vary: dict[str, list[SettingValue]]) -> list[dict[str, SettingValue]]:
    """The cartesian product of ``vary`` in the order given (first key slowest); one empty
    variant without ``vary``."""
    keys = list(vary)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*vary.values())]


def apply_variant(options: dict[str, Any], variant: dict[str, SettingValue]) -> dict[str, Any]:
    """The options of one item: ``options`` with each (canonical) vary key set — a job
    option by its name or dotted key, any other pipeline setting under ``settings``."""
    out = dict(options)
    by_key = {key: name for name, key in JobOptions.config_keys().items()}
    for key, value in variant.items():
        field = by_key.get(key) or (key if key in JobOptions.model_fields else None)
        if field is not None:
            out.pop(key, None)
            out[field] = value
        else:
            settings = dict(out.get("settings") or {})
            out.pop(key, None)
            settings[key] = value
            out["settings"] = settings
    return out


class BatchItemPublic(BaseModel):
    """One item: a dataset item under one variant, and the job that runs it."""

    item: str = Field(description="the dataset item's name")
    variant: dict[str, SettingValue] = Field(description="the vary values of this item")
    job_id: str
    state: JobState
    stage: str | None = None
    progress: float = Field(ge=0.0, le=1.0)
    error: ErrorBody | None = None


class BatchPublic(BaseModel):
    """A batch as its owner sees it."""

    id: str
    name: str | None = None
    state: BatchState
    layout: str = Field(description="the dataset layout: consistent4d | synth | videos")
    vary: dict[str, list[SettingValue]] = Field(description="canonical keys -> values")
    options: dict[str, Any] = Field(description="the options every item shares")
    items: list[BatchItemPublic]
    counts: dict[str, int] = Field(description="items per job state")
    aggregate: dict[str, Any] | None = Field(
        default=None,
        description="once the report is written: mean of each metric over all items "
        "(``metrics``) and per variant (``variants``); null before",
    )
    report: dict[str, str] | None = Field(
        default=None, description="absolute URLs of report.json, report.html, report.csv"
    )
    error: ErrorBody | None = Field(default=None, description="why no report could be made")
    cancel_requested: bool = False
    created_at: datetime
    finished_at: datetime | None = None
    events_url: str


class BatchList(BaseModel):
    items: list[BatchPublic]
    next_cursor: str | None = Field(default=None, description="pass as ?cursor= for the next page")
    next: str | None = Field(default=None, description="absolute URL of the next page")


# -- events (stream ``Keys.batch_events``) ---------------------------------------------
class _BatchEventBase(BaseModel):
    id: str = Field(default="", description="Redis stream id; assigned on write")
    batch_id: str
    time: datetime


class BatchItemEvent(_BatchEventBase):
    """An item's job changed state (written by the job-state transition itself)."""

    type: Literal["item"] = "item"
    job_id: str
    item: str
    state: JobState
    stage: str | None = None
    progress: float = 0.0
    error: ErrorBody | None = None


class BatchStatusEvent(_BatchEventBase):
    """The batch changed state; ``final`` (the last event of the stream): the aggregate
    ran (``report`` set) or could not (``error``)."""

    type: Literal["batch_status"] = "batch_status"
    state: BatchState
    final: bool = False
    aggregate: dict[str, Any] | None = None
    report: dict[str, str] | None = Field(
        default=None, description="report file -> path under the batch (report.json, ...)"
    )
    error: ErrorBody | None = None


BatchEvent = Annotated[BatchItemEvent | BatchStatusEvent, Field(discriminator="type")]
BatchEventAdapter: TypeAdapter[BatchItemEvent | BatchStatusEvent] = TypeAdapter(BatchEvent)


def decode_batch_event(entry_id: str, fields: dict[str, str]) -> BatchItemEvent | BatchStatusEvent:
    data = json.loads(fields["data"])
    data["id"] = entry_id
    return BatchEventAdapter.validate_python(data)


# -- the record ------------------------------------------------------------------------
class BatchItemRecord(BaseModel):
    item: str
    variant: dict[str, SettingValue]
    job_id: str


class BatchRecord(BaseModel):
    """The batch record as stored (hash ``Keys.batch``; JSON fields as JSON strings)."""

    id: str
    owner: str
    name: str | None = None
    state: BatchState = BatchState.queued
    layout: str
    vary: dict[str, list[SettingValue]] = Field(default_factory=dict)
    options: dict[str, Any] = Field(default_factory=dict)
    items: list[BatchItemRecord] = Field(default_factory=list)
    created_at: datetime
    finished_at: datetime | None = None
    cancel_requested: bool = False
    aggregate: dict[str, Any] | None = None
    report: dict[str, str] | None = None
    error: ErrorBody | None = None
    aggregate_runs: int = Field(default=0, description="aggregate runs that wrote the report")
    aggregate_tries: int = Field(default=0, description="aggregate runs enqueued")
    aggregate_claimed_at: float | None = None
    terminal_event_id: str | None = None
    public_base: str | None = None

    def to_hash(self) -> dict[str, str]:
        return encode_batch_fields(self.model_dump(mode="json"))

    @classmethod
    def from_hash(cls, raw: dict[str, str]) -> BatchRecord:
        data = decode_hash(cls, raw, _BATCH_JSON)
        for name in ("vary", "options", "items"):
            if data.get(name) is None:
                data.pop(name, None)
        return cls.model_validate(data)


_BATCH_JSON = frozenset({"vary", "options", "items", "aggregate", "report", "error"})


def encode_batch_fields(values: dict[str, Any]) -> dict[str, str]:
    """Hash field strings for (a subset of) ``BatchRecord`` fields as JSON-mode values."""
    return encode_hash(values, _BATCH_JSON)


def encode_batch_event(event: BaseModel) -> tuple[str, str]:
    data = event.model_dump(mode="json", exclude={"id"})
    return str(data["type"]), json.dumps(data, separators=(",", ":"))


METRIC_NAMES = (
    "ref_psnr",
    "ref_ssim",
    "ref_mask_iou",
    "test_psnr",
    "test_ssim",
    "test_mask_iou",
    "chamfer",
    "normal_consistency",
    "motion_fidelity",
    "temporal_smoothness",
    "lpips",
    "clip",
    "fvd",
)


def summarize(items: list[dict[str, Any]]) -> dict[str, Any]:
    """The batch's ``aggregate``: the mean of each metric over the items that have it, and
    per variant (in item order), from items shaped as ``worker.report.write_report`` takes
    them (``variant``, ``metrics`` = an evaluate/metrics.json or None)."""

    def means(group: list[dict[str, Any]]) -> dict[str, float | None]:
        out: dict[str, float | None] = {}
        for name in METRIC_NAMES:
            vals = [
                float(v)
                for it in group
                if isinstance(it.get("metrics"), dict)
                and isinstance(v := (it["metrics"].get("metrics") or {}).get(name), int | float)
                and not isinstance(v, bool)
            ]
            out[name] = sum(vals) / len(vals) if vals else None
        return out

    groups: dict[str, list[dict[str, Any]]] = {}
    for it in items:
        groups.setdefault(json.dumps(it.get("variant") or {}, sort_keys=True), []).append(it)
    return {
        "items": len(items),
        "items_with_metrics": sum(1 for it in items if isinstance(it.get("metrics"), dict)),
        "metrics": means(items),
        "variants": [
            {
                "variant": json.loads(key),
                "items": len(group),
                "succeeded": sum(1 for it in group if it.get("state") == "succeeded"),
                "metrics": means(group),
            }
            for key, group in groups.items()
        ],
    }


# Claim the next aggregate run of a batch, atomically: only while the batch exists, every
# item is terminal, no report is written, and the guard holds ``ARGV[1]`` ('' = nothing:
# the first run; else the RQ id of a run that was lost). Sets the guard to the new run's
# RQ id (``ARGV[2]`` .. n) and the claim time; returns that id, or false when refused.
# KEYS: guard (Keys.batch_aggregate), batch hash, batch active set. ARGV: expected guard,
# RQ id prefix (``aggregate_rq_id(batch_id, n)`` without n), now (unix seconds).
AGGREGATE_CLAIM_LUA = """
if redis.call('EXISTS', KEYS[2]) == 0 then return false end
if redis.call('SCARD', KEYS[3]) > 0 then return false end
local rep = redis.call('HGET', KEYS[2], 'report')
if rep and rep ~= '' then return false end
local cur = redis.call('GET', KEYS[1])
if ARGV[1] == '' then
  if cur then return false end
elseif cur ~= ARGV[1] then
  return false
end
local n = redis.call('HINCRBY', KEYS[2], 'aggregate_tries', 1)
local id = ARGV[2] .. n
redis.call('SET', KEYS[1], id)
redis.call('HSET', KEYS[2], 'aggregate_claimed_at', ARGV[3])
return id
"""
MAX_AGGREGATE_TRIES = 5


def aggregate_claim_args(keys: Keys, batch_id: str, expected: str = "") -> tuple[Any, ...]:
    """``EVAL`` arguments of ``AGGREGATE_CLAIM_LUA`` for ``batch_id`` now (for the sync
    and the async client alike: ``r.eval(*aggregate_claim_args(...))``)."""
    return (
        AGGREGATE_CLAIM_LUA,
        3,
        keys.batch_aggregate(batch_id),
        keys.batch(batch_id),
        keys.batch_active(batch_id),
        expected,
        aggregate_rq_id(batch_id, 0)[:-1],
        f"{time.time():.3f}",
    )


# Commit an aggregate run's report, once: refused (false) when the batch is gone or has a
# report. Sets the report fields, counts the run, ends the batch (``completed``, or
# ``canceled`` when it was canceled), adds the final ``batch_status`` event (ARGV[4]: its
# JSON; the state is filled in here) and takes the batch off the open set.
# KEYS: batch hash, batch events, open set. ARGV: report JSON, aggregate JSON, finished_at,
# event JSON, stream maxlen, batch id. Returns the event id.
AGGREGATE_COMMIT_LUA = """
if redis.call('EXISTS', KEYS[1]) == 0 then return false end
local rep = redis.call('HGET', KEYS[1], 'report')
if rep and rep ~= '' then return false end
local state = redis.call('HGET', KEYS[1], 'state')
if state ~= 'canceled' then state = 'completed' end
redis.call('HSET', KEYS[1], 'report', ARGV[1], 'aggregate', ARGV[2], 'finished_at', ARGV[3],
           'state', state, 'error', '')
redis.call('HINCRBY', KEYS[1], 'aggregate_runs', 1)
local ev = cjson.decode(ARGV[4])
ev.state = state
local eid = redis.call('XADD', KEYS[2], 'MAXLEN', '~', ARGV[5], '*', 'type', ev.type,
                       'data', cjson.encode(ev))
redis.call('HSET', KEYS[1], 'terminal_event_id', eid)
redis.call('SREM', KEYS[3], ARGV[6])
return eid
"""

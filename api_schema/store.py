"""The Redis layout of a job: key names, the record codec and the Lua scripts.

The service and the worker both read and write these keys, so the layout is part of the
contract and lives here, as plain data (this module imports no Redis client). Our record
(a hash) is the truth about a job; RQ only executes stages.

Keys (``p`` = prefix, default ``dm4d``)::

    p:job:<id>              hash    the job record (fields of ``JobRecord``)
    p:events:<id>           stream  the job's events (``type``, ``data`` JSON)
    p:artifacts:<id>        hash    artifact name -> ArtifactPublic JSON (without url)
    p:owner:<owner>:jobs    zset    all job ids of an owner (score 0, lexical = time order)
    p:owner:<owner>:batch:<b> zset  job ids of one batch
    p:owner:<owner>:active  set     queued/running jobs of an owner (concurrency limit)
    p:active                set     queued/running jobs of everybody (reaper scans it)
    p:stats:states          hash    state -> number of jobs in that state
    p:idem:<owner>:<sha>    string  Idempotency-Key -> job id (the record keeps the sha, so
                                    deleting the job releases the key)
    p:lease:<id>            string  token of the process executing a stage (SET NX PX)
    p:finished              zset    terminal jobs by the time they ended (retention sweep)
    p:wh:jobs               set     jobs whose events the webhook dispatcher still reads
    p:wh:cursor:<id>        string  last event id the dispatcher turned into deliveries
    p:wh:queue:<id>         list    pending delivery ids of a job, oldest first
    p:wh:msg:<delivery id>  hash    one pending message (url, body, attempts)
    p:wh:due                zset    job id -> when the head of its queue is due
    p:wh:log:<id>           hash    delivery id -> WebhookDelivery JSON
    p:wh:secret:<owner>     string  the owner's webhook signing secret (whsec_...)
    p:maint:lock            string  token of the API process running deliveries and sweeps
    p:urlkey                string  the random output-URL signing key (when none is set)
    p:authfail:<address>    string  failed authentications of one client address in the
                                    current window (INCR, EXPIRE on the first)

Batches (``api_schema.batches``; a batch's items are ordinary jobs whose record names it
in ``batch_id`` and ``batch_item``)::

    p:batch:<id>            hash    the batch record (fields of ``BatchRecord``)
    p:batch:<id>:jobs       zset    its item job ids (score 0, lexical = time order)
    p:batch:<id>:active     set     its items not yet terminal (kept by TRANSITION_LUA)
    p:batch:<id>:events     stream  batch events (``item`` state changes, written by
                                    TRANSITION_LUA; ``batch_status``)
    p:batch:<id>:aggregate  string  the RQ id of its aggregate run (SET NX: enqueued once)
    p:owner:<owner>:batches zset    all batch ids of an owner (score 0, lexical = time order)
    p:batches:open          set     batches without a report yet (the maintenance loop
                                    re-enqueues a lost aggregate)

A terminal transition records its event id in ``terminal_event_id``; event readers close
after delivering that event (a retried job clears it and carries on in the same stream).
"""

from __future__ import annotations

import json
import re
import secrets
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import Enum
from typing import Any

from pydantic import BaseModel, Field

from api_schema.errors import ErrorBody
from api_schema.events import Event, EventAdapter
from api_schema.jobs import TERMINAL_STATES, InputInfo, JobOptions, JobState, MaskInfo

EVENTS_MAXLEN = 10_000
TERMINAL_NAMES = tuple(s.value for s in TERMINAL_STATES)
_JOB_ID_CHARS = frozenset("0123456789abcdef")
JOB_ID_LEN = 23


def new_job_id(now_s: float | None = None) -> str:
    """Time-ordered id: 11 hex digits of milliseconds + 12 random hex digits."""
    ms = int((time.time() if now_s is None else now_s) * 1000)
    return f"{ms:011x}{secrets.token_hex(6)}"


def is_job_id(value: str) -> bool:
    return len(value) == JOB_ID_LEN and set(value) <= _JOB_ID_CHARS


def utcnow() -> datetime:
    return datetime.now(UTC)


@dataclass(frozen=True)
class Keys:
    """Key names under one prefix."""

    prefix: str = "dm4d"

    def job(self, job_id: str) -> str:
        return f"{self.prefix}:job:{job_id}"

    def events(self, job_id: str) -> str:
        return f"{self.prefix}:events:{job_id}"

    def artifacts(self, job_id: str) -> str:
        return f"{self.prefix}:artifacts:{job_id}"

    def owner_jobs(self, owner: str) -> str:
        return f"{self.prefix}:owner:{owner}:jobs"

    def owner_batch(self, owner: str, batch: str) -> str:
        return f"{self.prefix}:owner:{owner}:batch:{batch}"

    def owner_active(self, owner: str) -> str:
        return f"{self.prefix}:owner:{owner}:active"

    def active(self) -> str:
        return f"{self.prefix}:active"

    def stats(self) -> str:
        return f"{self.prefix}:stats:states"

    def idempotency(self, owner: str, key_sha: str) -> str:
        return f"{self.prefix}:idem:{owner}:{key_sha}"

    def lease(self, job_id: str) -> str:
        return f"{self.prefix}:lease:{job_id}"

    def auth_failures(self, address: str) -> str:
        return f"{self.prefix}:authfail:{address}"

    def finished(self) -> str:
        return f"{self.prefix}:finished"

    def webhook_jobs(self) -> str:
        return f"{self.prefix}:wh:jobs"

    def webhook_cursor(self, job_id: str) -> str:
        return f"{self.prefix}:wh:cursor:{job_id}"

    def webhook_queue(self, job_id: str) -> str:
        return f"{self.prefix}:wh:queue:{job_id}"

    def webhook_message(self, delivery_id: str) -> str:
        return f"{self.prefix}:wh:msg:{delivery_id}"

    def webhook_due(self) -> str:
        return f"{self.prefix}:wh:due"

    def webhook_log(self, job_id: str) -> str:
        return f"{self.prefix}:wh:log:{job_id}"

    def webhook_secret(self, owner: str) -> str:
        return f"{self.prefix}:wh:secret:{owner}"

    def maintenance_lock(self) -> str:
        return f"{self.prefix}:maint:lock"

    def url_key(self) -> str:
        return f"{self.prefix}:urlkey"

    def batch(self, batch_id: str) -> str:
        return f"{self.prefix}:batch:{batch_id}"

    def batch_jobs(self, batch_id: str) -> str:
        return f"{self.prefix}:batch:{batch_id}:jobs"

    def batch_active(self, batch_id: str) -> str:
        return f"{self.prefix}:batch:{batch_id}:active"

    def batch_events(self, batch_id: str) -> str:
        return f"{self.prefix}:batch:{batch_id}:events"

    def batch_aggregate(self, batch_id: str) -> str:
        return f"{self.prefix}:batch:{batch_id}:aggregate"

    def owner_batches(self, owner: str) -> str:
        return f"{self.prefix}:owner:{owner}:batches"

    def open_batches(self) -> str:
        return f"{self.prefix}:batches:open"

    def transition_keys(self, job_id: str, owner: str, batch_id: str | None = None) -> list[str]:
        """KEYS of ``TRANSITION_LUA`` in order (a batch item's also its batch's active set
        and event stream)."""
        keys = [
            self.job(job_id),
            self.events(job_id),
            self.stats(),
            self.owner_active(owner),
            self.active(),
            self.finished(),
        ]
        if batch_id:
            keys += [self.batch_active(batch_id), self.batch_events(batch_id)]
        return keys


class JobRecord(BaseModel):
    """The job record as stored (includes the owner and bookkeeping the public model hides)."""

    id: str
    owner: str
    state: JobState = JobState.queued
    stage: str | None = None
    stages: list[str]
    progress: float = 0.0
    step: int | None = None
    total: int | None = None
    attempt: int = 0
    error: ErrorBody | None = None
    options: JobOptions
    input: InputInfo
    created_at: datetime
    updated_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    cancel_requested: bool = False
    cancel_requested_at: float | None = None
    generation: int = 1
    rq_ids: list[str] = Field(default_factory=list)
    last_failure: str | None = None
    terminal_event_id: str | None = None
    mask: MaskInfo | None = None
    idempotency_sha: str | None = Field(
        default=None, description="sha256 of the Idempotency-Key that created the job"
    )
    request_sha: str | None = Field(
        default=None,
        description="sha256 of the create request (options + upload): a replay with the "
        "same Idempotency-Key and another body is a conflict",
    )
    public_base: str | None = Field(
        default=None, description="the server's absolute base URL as the creator saw it"
    )
    expired: dict[str, datetime] | None = Field(
        default=None, description="retention classes already deleted -> when"
    )
    stage_seconds: dict[str, float] = Field(
        default_factory=dict, description="from the 'seconds:<stage>' fields the worker sets"
    )
    batch_id: str | None = Field(default=None, description="the batch it is an item of")
    batch_item: str | None = Field(default=None, description="its item's name in the batch")

    @property
    def batch(self) -> str | None:
        return self.options.batch

    def to_hash(self) -> dict[str, str]:
        return encode_fields(self.model_dump(mode="json", exclude={"stage_seconds"}))

    @classmethod
    def from_hash(cls, raw: dict[str, str]) -> JobRecord:
        data = decode_hash(cls, raw, _JSON_FIELDS)
        data["stage_seconds"] = {
            k.split(":", 1)[1]: float(v) for k, v in raw.items() if k.startswith("seconds:")
        }
        if data.get("stages") is None:
            data["stages"] = []
        if data.get("rq_ids") is None:
            data["rq_ids"] = []
        return cls.model_validate(data)


_JSON_FIELDS = frozenset({"stages", "error", "options", "input", "rq_ids", "mask", "expired"})


def encode_hash(values: dict[str, Any], json_fields: frozenset[str]) -> dict[str, str]:
    """Redis hash field strings for a record's fields given as JSON-mode values: the
    ``json_fields`` as compact JSON ("" for None), booleans "1"/"0", None "", datetimes in
    ISO form, enums by value, the rest ``str``. ``decode_hash`` reads them back."""
    out: dict[str, str] = {}
    for k, v in values.items():
        if k in json_fields:
            out[k] = "" if v is None else json.dumps(v, separators=(",", ":"))
        elif isinstance(v, bool):
            out[k] = "1" if v else "0"
        elif v is None:
            out[k] = ""
        elif isinstance(v, datetime):
            out[k] = v.isoformat()
        elif isinstance(v, Enum):
            out[k] = str(v.value)
        else:
            out[k] = str(v)
    return out


def decode_hash(
    model: type[BaseModel], raw: dict[str, str], json_fields: frozenset[str]
) -> dict[str, Any]:
    """The inverse of ``encode_hash`` for ``model``'s fields present in ``raw``: values
    ready for ``model_validate`` ("" is None where the field defaults to None; the one
    boolean field, ``cancel_requested``, from "1"/"0")."""
    data: dict[str, Any] = {}
    for name, field in model.model_fields.items():
        if name not in raw:
            continue
        value = raw[name]
        if name in json_fields:
            data[name] = json.loads(value) if value else None
        elif value == "" and field.default is None:
            data[name] = None
        elif name == "cancel_requested":
            data[name] = value == "1"
        else:
            data[name] = value
    return data


def encode_fields(values: dict[str, Any]) -> dict[str, str]:
    """Hash field strings for (a subset of) ``JobRecord`` fields given as JSON-mode values."""
    return encode_hash(values, _JSON_FIELDS)


def encode_event(event: BaseModel) -> tuple[str, str]:
    """(type, data JSON) stream fields of an event; its ``id`` is assigned by XADD."""
    data = event.model_dump(mode="json", exclude={"id"})
    return str(data["type"]), json.dumps(data, separators=(",", ":"))


def decode_event(entry_id: str, fields: dict[str, str]) -> Event:
    data = json.loads(fields["data"])
    data["id"] = entry_id
    return EventAdapter.validate_python(data)


# Redis stream ids are ``<ms>-<seq>``, two unsigned 64-bit integers (``<ms>`` alone means
# ``<ms>-0``); Redis refuses anything larger, so requests must be checked first.
STREAM_ID_PART_MAX = 2**64 - 1
STREAM_ID_MAX = f"{STREAM_ID_PART_MAX}-{STREAM_ID_PART_MAX}"
STREAM_ID_PATTERN = r"^[0-9]{1,20}(-[0-9]{1,20})?$"
_STREAM_ID_RE = re.compile(STREAM_ID_PATTERN)


def parse_stream_id(value: str) -> tuple[int, int] | None:
    """``(ms, seq)`` of a stream id, or None when ``value`` is not one Redis accepts."""
    if not _STREAM_ID_RE.fullmatch(value):  # ASCII digits only (str.isdigit takes "²")
        return None
    ms, _, seq = value.partition("-")
    parts = int(ms), int(seq or 0)
    return parts if max(parts) <= STREAM_ID_PART_MAX else None


def stream_id_after(a: str, b: str) -> bool:
    """True if stream id ``a`` is strictly after ``b`` (ids are ``<ms>-<seq>``)."""

    def parse(x: str) -> tuple[int, int]:
        parts = parse_stream_id(x)
        if parts is None:
            raise ValueError(f"not a stream id: {x!r}")
        return parts

    return parse(a) > parse(b)


def is_stream_id(value: str) -> bool:
    return parse_stream_id(value) is not None


# Conditional state change + field update + event, atomically.
# KEYS: job hash, events stream, stats hash, owner active set, global active set,
#       finished zset (terminal jobs by end time, for the retention sweep); for a batch
#       item also its batch's active set and event stream (an ``item`` event per state
#       change: ``api_schema.batches.BatchItemEvent``).
# ARGV: new state ('' = keep), allowed current states ('*' = any non-terminal,
#       'any' = no check, else comma list), event type ('' = none), event data,
#       stream maxlen, then field/value pairs to HSET.
# Returns the new event id, '' when applied without an event, false when refused.
TRANSITION_LUA = """
local unpack = unpack or table.unpack
local cur = redis.call('HGET', KEYS[1], 'state')
if not cur then return false end
local function terminal(s)
  return s == 'succeeded' or s == 'failed' or s == 'canceled'
end
local allowed = ARGV[2]
if allowed == '*' then
  if terminal(cur) then return false end
elseif allowed ~= 'any' then
  local ok = false
  for s in string.gmatch(allowed, '[^,]+') do
    if s == cur then ok = true end
  end
  if not ok then return false end
end
if #ARGV > 5 then
  local args = {}
  for i = 6, #ARGV do args[#args + 1] = ARGV[i] end
  redis.call('HSET', KEYS[1], unpack(args))
end
local new = ARGV[1]
if new ~= '' and new ~= cur then
  local id = redis.call('HGET', KEYS[1], 'id')
  redis.call('HSET', KEYS[1], 'state', new)
  redis.call('HINCRBY', KEYS[3], cur, -1)
  redis.call('HINCRBY', KEYS[3], new, 1)
  if terminal(new) then
    redis.call('SREM', KEYS[4], id)
    redis.call('SREM', KEYS[5], id)
    if KEYS[6] then
      local t = redis.call('TIME')
      redis.call('ZADD', KEYS[6], tonumber(t[1]) + tonumber(t[2]) / 1e6, id)
    end
    if KEYS[7] then redis.call('SREM', KEYS[7], id) end
  else
    redis.call('SADD', KEYS[4], id)
    redis.call('SADD', KEYS[5], id)
    if KEYS[6] then redis.call('ZREM', KEYS[6], id) end
    if KEYS[7] then redis.call('SADD', KEYS[7], id) end
  end
  if KEYS[8] then
    local f = redis.call('HMGET', KEYS[1], 'batch_id', 'batch_item', 'stage', 'progress', 'error')
    local t = redis.call('TIME')
    local ev = {type = 'item', batch_id = f[1], job_id = id, item = f[2] or '', state = new,
                time = tonumber(t[1]) + tonumber(t[2]) / 1e6,
                progress = tonumber(f[4]) or 0}
    if f[3] and f[3] ~= '' then ev.stage = f[3] end
    if f[5] and f[5] ~= '' then ev.error = cjson.decode(f[5]) end
    redis.call('XADD', KEYS[8], 'MAXLEN', '~', ARGV[5], '*', 'type', 'item',
               'data', cjson.encode(ev))
  end
end
local eid = ''
if ARGV[3] ~= '' then
  eid = redis.call('XADD', KEYS[2], 'MAXLEN', '~', ARGV[5], '*', 'type', ARGV[3], 'data', ARGV[4])
  -- readers close a stream after the event that ended the run
  if new ~= '' and new ~= cur and terminal(new) then
    redis.call('HSET', KEYS[1], 'terminal_event_id', eid)
  end
end
return eid
"""

# Lease: acquire (NX) or renew (only if we hold it), or release (only if we hold it).
# KEYS: lease key. ARGV: token, ttl ms, mode ('acquire' | 'renew' | 'release').
LEASE_LUA = """
local holder = redis.call('GET', KEYS[1])
if ARGV[3] == 'acquire' then
  if holder and holder ~= ARGV[1] then return 0 end
  redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
  return 1
elseif ARGV[3] == 'renew' then
  if holder ~= ARGV[1] then return 0 end
  redis.call('PEXPIRE', KEYS[1], ARGV[2])
  return 1
else
  if holder == ARGV[1] then redis.call('DEL', KEYS[1]) return 1 end
  return 0
end
"""

# Failed authentications of one client address: count one and start the window on the
# first (a counter left without a TTL gets one too). KEYS: counter. ARGV: window seconds.
# Returns {count, seconds until the window ends}.
AUTH_FAIL_LUA = """
local n = redis.call('INCR', KEYS[1])
local ttl = redis.call('TTL', KEYS[1])
if n == 1 or ttl < 0 then
  redis.call('EXPIRE', KEYS[1], ARGV[1])
  ttl = tonumber(ARGV[1])
end
return {n, ttl}
"""


def transition_argv(
    new_state: JobState | None,
    allowed: str,
    event: BaseModel | None,
    fields: dict[str, str] | None = None,
    maxlen: int = EVENTS_MAXLEN,
) -> list[str]:
    """ARGV of ``TRANSITION_LUA``."""
    etype, edata = encode_event(event) if event is not None else ("", "")
    argv = [new_state.value if new_state else "", allowed, etype, edata, str(maxlen)]
    for k, v in (fields or {}).items():
        argv += [k, v]
    return argv


def stage_attempt_field(stage: str) -> str:
    return f"attempt:{stage}"


def stage_seconds_field(stage: str) -> str:
    return f"seconds:{stage}"

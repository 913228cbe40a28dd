"""Batches: what a create request becomes (its spec checked, its dataset unpacked,
scanned and placed as one ordinary job per item and variant), how a batch is read,
canceled and deleted. ``service.batches_api`` routes the requests; the item jobs run like
any other (their stages on the ``-batch`` queues), and ``worker.batches`` writes the report
when the last one ends.

Redis layout: ``api_schema.store`` (``Keys.batch*``); records: ``api_schema.batches``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError

from api_schema import JobOptions, JobState, StatusEvent
from api_schema.batches import (
    BatchItemPublic,
    BatchItemRecord,
    BatchPublic,
    BatchRecord,
    BatchSpec,
    BatchState,
    BatchStatusEvent,
    apply_variant,
    decode_batch_event,
    encode_batch_event,
    encode_batch_fields,
    variants,
    vary_key,
)
from api_schema.errors import ErrorCode
from api_schema.settings import SettingError
from api_schema.store import (
    EVENTS_MAXLEN,
    STREAM_ID_MAX,
    JobRecord,
    new_job_id,
    parse_stream_id,
    utcnow,
)
from service import aggregate, blobs, job_input
from service.disk import Quota, private_dir, tree_bytes
from service.errors import ApiError
from service.probe import IMAGE_EXTS, ProbeLimits, ProbeResult, probe_upload
from service.state import AppState

log = logging.getLogger(__name__)
REPORT_MEDIA = {"json": "application/json", "html": "text/html", "csv": "text/csv"}


# -- the spec ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Plan:
    """A checked spec: canonical vary, and per variant its options."""

    spec: BatchSpec
    vary: dict[str, list[Any]]
    variants: list[dict[str, Any]]
    options: list[JobOptions]


def parse_spec(raw: str | None, st: AppState) -> Plan:
    try:
        spec = BatchSpec.model_validate_json(raw) if raw and raw.strip() else BatchSpec()
    except ValidationError as exc:
        errors = [{"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]} for e in exc.errors()]
        raise ApiError(
            ErrorCode.invalid_options, "the batch spec is invalid", {"errors": errors}
        ) from None
    if "until" in spec.options:
        raise _spec_error(["options", "until"], "batch items run every stage (and evaluate)")
    vary: dict[str, list[Any]] = {}
    for key, values in spec.vary.items():
        try:
            canon = vary_key(key)
        except SettingError as exc:
            raise _spec_error(["vary", key], str(exc)) from None
        if canon in vary:
            raise _spec_error(["vary", key], f"varies {canon!r} twice")
        vary[canon] = values
    combos = variants(vary)
    options = []
    for variant in combos:
        raw_opts = json.dumps(apply_variant(spec.options, variant))
        try:
            opts = job_input.parse_options(raw_opts, st)
        except ApiError as exc:
            detail = dict(exc.detail or {}) if isinstance(exc.detail, dict) else {}
            detail["variant"] = variant
            raise ApiError(exc.code, f"{exc.message} (variant {variant})", detail) from None
        options.append(opts)
    return Plan(spec=spec, vary=vary, variants=combos, options=options)


def _spec_error(loc: list[Any], msg: str) -> ApiError:
    return ApiError(
        ErrorCode.invalid_options,
        f"the batch spec is invalid: {'.'.join(str(x) for x in loc)}: {msg}",
        {"errors": [{"loc": loc, "msg": msg, "type": "value_error"}]},
    )


# -- the dataset -------------------------------------------------------------------------
def dataset_error(exc: Exception) -> ApiError:
    """A ``DatasetError`` as 422 ``invalid_dataset`` (or the archive limit it names)."""
    item = getattr(exc, "item", None)
    problem = getattr(exc, "problem", str(exc))
    code = getattr(exc, "code", ErrorCode.invalid_dataset.value)
    try:
        err = ErrorCode(code)
    except ValueError:
        err = ErrorCode.invalid_dataset
    return ApiError(err, str(exc), {"item": item, "problem": problem})


def open_dataset(zip_path: Path, dest: Path, st: AppState, max_bytes: int) -> Any:
    """Unpack and scan an uploaded dataset (``api_schema.datasets``); ApiError when bad."""
    from api_schema import datasets

    s = st.settings
    try:
        root = datasets.extract_dataset_zip(
            zip_path, dest, max_members=s.max_archive_members, max_bytes=max_bytes
        )
        return datasets.scan_dataset(root, max_items=s.max_batch_items)
    except datasets.DatasetError as exc:
        raise dataset_error(exc) from None


def _frame_files(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS]

    def order(p: Path) -> tuple[int, int | str]:
        return (0, int(p.stem)) if p.stem.isdigit() else (1, p.stem)

    return sorted((p for p in files if not p.name.startswith(".")), key=order)


def probe_item(item: Any, limits: ProbeLimits) -> ProbeResult:
    """What the upload probe says of a dataset item's input (a video or a frame folder);
    ApiError ``invalid_dataset`` naming the item."""
    try:
        if item.input.is_dir():
            frames = _frame_files(item.input)
            if not frames:
                raise ApiError(ErrorCode.invalid_dataset, "its input folder has no frames")
            if len(frames) > limits.max_frames:
                raise ApiError(
                    ErrorCode.video_too_long,
                    f"its input has {len(frames)} frames; at most {limits.max_frames}",
                )
            first = probe_upload(frames[0], limits, frames[0].name)
            return ProbeResult("frames", len(frames), first.width, first.height, None, None)
        return probe_upload(item.input, limits, item.input.name)
    except ApiError as exc:
        raise ApiError(
            ErrorCode.invalid_dataset,
            f"item {item.name!r}: {exc.message}",
            {"item": item.name, "problem": exc.message, "code": exc.code.value},
        ) from None


def _copy_private(src: Path, dst: Path) -> None:
    shutil.copyfile(src, dst)
    os.chmod(dst, 0o600)


def place_item(item: Any, probe: ProbeResult, job_dir: Path) -> int:
    """The item's input (``input/<name>`` or ``input/frames/000000.<ext>``) and truth
    (``truth/``, ``api_schema.datasets.place_truth``) in a new job folder; bytes placed."""
    from api_schema import datasets

    inp = private_dir(job_dir / "input")
    if probe.kind == "frames":
        frames = private_dir(inp / "frames")
        for i, src in enumerate(_frame_files(item.input)):
            _copy_private(src, frames / f"{i:06d}{src.suffix.lower()}")
    else:
        _copy_private(item.input, inp / item.input.name)
    if item.truth is not None:
        try:
            datasets.place_truth(item, job_dir / "truth")
        except datasets.DatasetError as exc:
            raise dataset_error(exc) from None
    return tree_bytes(job_dir)


# -- the store ---------------------------------------------------------------------------
class BatchStore:
    """Async access to batch records and their event streams (beside ``JobStore``)."""

    def __init__(self, st: AppState) -> None:
        self.st = st
        self.r = st.store.r
        self.k = st.store.keys

    async def get(self, batch_id: str) -> BatchRecord | None:
        return await aggregate.get_batch(self.st, batch_id)

    async def create(self, rec: BatchRecord) -> None:
        """Store a new batch (its item jobs exist already), index it, add its first event."""
        ev = BatchStatusEvent(batch_id=rec.id, time=rec.created_at, state=BatchState.queued)
        etype, edata = encode_batch_event(ev)
        async with self.r.pipeline(transaction=True) as pipe:
            pipe.hset(self.k.batch(rec.id), mapping=rec.to_hash())  # type: ignore[arg-type]
            pipe.zadd(self.k.owner_batches(rec.owner), {rec.id: 0})
            pipe.sadd(self.k.open_batches(), rec.id)
            pipe.xadd(
                self.k.batch_events(rec.id), {"type": etype, "data": edata}, maxlen=EVENTS_MAXLEN
            )
            await pipe.execute()

    async def set_fields(self, batch_id: str, values: dict[str, Any]) -> None:
        mapping: dict[Any, Any] = encode_batch_fields(values)
        await self.r.hset(self.k.batch(batch_id), mapping=mapping)  # type: ignore[misc]

    async def emit(self, event: BatchStatusEvent) -> str:
        etype, edata = encode_batch_event(event)
        eid = await self.r.xadd(
            self.k.batch_events(event.batch_id),
            {"type": etype, "data": edata},
            maxlen=EVENTS_MAXLEN,
        )
        return str(eid)

    async def page(self, owner: str, cursor: str | None, count: int) -> list[str]:
        top = f"({cursor}" if cursor else "+"
        ids = await self.r.zrevrangebylex(self.k.owner_batches(owner), top, "-", start=0, num=count)
        return [str(i) for i in ids]

    async def delete(self, rec: BatchRecord) -> None:
        async with self.r.pipeline(transaction=True) as pipe:
            pipe.delete(
                self.k.batch(rec.id),
                self.k.batch_jobs(rec.id),
                self.k.batch_active(rec.id),
                self.k.batch_events(rec.id),
                self.k.batch_aggregate(rec.id),
            )
            pipe.zrem(self.k.owner_batches(rec.owner), rec.id)
            pipe.srem(self.k.open_batches(), rec.id)
            await pipe.execute()

    async def events_after(self, batch_id: str, after: str, count: int) -> list[Any]:
        if parse_stream_id(after) == parse_stream_id(STREAM_ID_MAX):
            return []
        start = f"({after}" if after not in ("", "0", "0-0") else "-"
        entries: Any = await self.r.xrange(self.k.batch_events(batch_id), start, "+", count=count)
        return [decode_batch_event(str(eid), f) for eid, f in entries]

    async def read_events(self, batch_id: str, after: str, count: int, block_ms: int) -> list[Any]:
        res: Any = await self.st.store.rb.xread(
            {self.k.batch_events(batch_id): after}, count=count, block=block_ms
        )
        out: list[Any] = []
        for _stream, entries in res or []:
            out.extend(decode_batch_event(str(eid), f) for eid, f in entries)
        return out


# -- views -------------------------------------------------------------------------------
def _state(rec: BatchRecord, jobs: list[JobRecord | None]) -> BatchState:
    if rec.state in (BatchState.completed, BatchState.canceled):
        return rec.state
    started = any(j is None or j.state != JobState.queued for j in jobs)
    return BatchState.running if started else BatchState.queued


async def batch_public(st: AppState, rec: BatchRecord, base: str) -> BatchPublic:
    jobs = await st.store.get_many([it.job_id for it in rec.items])
    items = []
    counts: dict[str, int] = {}
    for it, job in zip(rec.items, jobs, strict=True):
        state = job.state if job is not None else JobState.canceled
        counts[state.value] = counts.get(state.value, 0) + 1
        items.append(
            BatchItemPublic(
                item=it.item,
                variant=it.variant,
                job_id=it.job_id,
                state=state,
                stage=job.stage if job else None,
                progress=min(max(job.progress, 0.0), 1.0) if job else 0.0,
                error=job.error if job else None,
            )
        )
    report = None
    if rec.report:
        report = {fmt: f"{base}/v1/batches/{rec.id}/report.{fmt}" for fmt in rec.report}
    return BatchPublic(
        id=rec.id,
        name=rec.name,
        state=_state(rec, jobs),
        layout=rec.layout,
        vary=rec.vary,
        options=rec.options,
        items=items,
        counts=counts,
        aggregate=rec.aggregate,
        report=report,
        error=rec.error,
        cancel_requested=rec.cancel_requested,
        created_at=rec.created_at,
        finished_at=rec.finished_at,
        events_url=f"/v1/batches/{rec.id}/events",
    )


# -- create ------------------------------------------------------------------------------
async def make_items(
    st: AppState,
    owner: str,
    batch_id: str,
    plan: Plan,
    dataset: Any,
    quota: Quota,
    placed: list[str],
    public_base: str,
) -> list[JobRecord]:
    """One job record per (dataset item, variant), its folder placed and published; the
    ids go to ``placed`` as they are made (the caller removes them on an error)."""
    s = st.settings
    now = utcnow()
    recs: list[JobRecord] = []
    used = 0
    probes: dict[tuple[str, str], ProbeResult] = {}
    receiving = st.uploads.setdefault(owner, set())
    for item in dataset.items:
        for opts in plan.options:
            key = (item.name, opts.preset)
            if key not in probes:
                size = tree_bytes(item.input) if item.input.is_dir() else item.input.stat().st_size
                limits = job_input.probe_limits(st, opts.preset, max(size, 1))
                probes[key] = await run_in_threadpool(probe_item, item, limits)
            probe = probes[key]
            job_id = new_job_id()
            placed.append(job_id)
            receiving.add(job_id)
            job_dir = s.jobs_dir / job_id
            used += await run_in_threadpool(place_item, item, probe, job_dir)
            if used > quota.left:
                raise quota.plus(used).error()
            await run_in_threadpool(blobs.publish_job_dir, blobs.store_of(st), job_dir)
            name = item.input.name if probe.kind == "video" else "frames"
            recs.append(
                JobRecord(
                    id=job_id,
                    owner=owner,
                    stages=s.batch_stages,
                    options=opts,
                    input=probe.input_info(name, size_of(item)),
                    created_at=now,
                    updated_at=now,
                    public_base=public_base,
                    batch_id=batch_id,
                    batch_item=item.name,
                )
            )
    return recs


def size_of(item: Any) -> int:
    return tree_bytes(item.input) if item.input.is_dir() else int(item.input.stat().st_size)


async def store_items(st: AppState, recs: list[JobRecord]) -> None:
    for rec in recs:
        await st.store.create(
            rec,
            StatusEvent(job_id=rec.id, time=rec.created_at, state=JobState.queued, progress=0.0),
        )


def batch_record(
    batch_id: str, owner: str, plan: Plan, layout: str, recs: list[JobRecord], public_base: str
) -> BatchRecord:
    n = len(plan.variants)
    items = [
        BatchItemRecord(item=str(r.batch_item), variant=plan.variants[i % n], job_id=r.id)
        for i, r in enumerate(recs)
    ]
    return BatchRecord(
        id=batch_id,
        owner=owner,
        name=plan.spec.name,
        layout=layout,
        vary=plan.vary,
        options=plan.spec.options,
        items=items,
        created_at=recs[0].created_at if recs else utcnow(),
        public_base=public_base,
    )


# -- cancel and delete ---------------------------------------------------------------------
async def cancel(st: AppState, rec: BatchRecord) -> None:
    """Cancel every item that has not ended (finished ones are kept); the batch is
    ``canceled`` now, and its aggregate reports what finished once the running items
    have stopped."""
    from service.jobs_api import request_cancel

    bs = BatchStore(st)
    now = utcnow()
    await bs.set_fields(
        rec.id, {"cancel_requested": True, "state": BatchState.canceled, "finished_at": now}
    )
    await bs.emit(BatchStatusEvent(batch_id=rec.id, time=now, state=BatchState.canceled))
    jobs = [j for j in await st.store.get_many([it.job_id for it in rec.items]) if j is not None]
    await request_cancel(st, jobs)
    await aggregate.trigger(st, rec.id)


async def delete(st: AppState, rec: BatchRecord) -> None:
    """Delete the batch, its item jobs (records, events, files) and its folder."""
    jobs = [j for j in await st.store.get_many([it.job_id for it in rec.items]) if j is not None]
    for job in jobs:
        await st.store.delete(job)
        await run_in_threadpool(blobs.delete_job_files, st, job.id)
    await BatchStore(st).delete(rec)

    def files() -> None:
        store = st.settings.open_store(st.settings.batches_dir)
        store.delete_prefix(f"{rec.id}/")
        shutil.rmtree(st.settings.batches_dir / rec.id, ignore_errors=True)

    await run_in_threadpool(files)

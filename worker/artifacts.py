"""Registering a stage's output files as job artifacts (hash + ``artifact`` events)."""

from __future__ import annotations

import hashlib
from pathlib import Path

from api_schema import ArtifactEvent, ArtifactPublic
from api_schema.jobs import artifact_media_type as media_type
from api_schema.store import JobRecord, utcnow
from worker.store import WorkerStore

# Bookkeeping files that are not results (the manifest is the runner's done-marker).
_SKIP_NAMES = frozenset({"checkpoint.pt", "checkpoint.json", "manifest.json"})
_SKIP_SUFFIXES = (".tmp", ".lock")


def stage_outputs(stage_dir: Path) -> list[Path]:
    """Result files of a finished stage (no checkpoints, temp or hidden files)."""
    out: list[Path] = []
    if not stage_dir.is_dir():
        return out
    for p in sorted(stage_dir.rglob("*")):
        rel = p.relative_to(stage_dir)
        if not p.is_file() or p.is_symlink():
            continue
        if any(part.startswith(".") for part in rel.parts) or ".partial" in p.name:
            continue
        if p.name in _SKIP_NAMES or p.name.endswith(_SKIP_SUFFIXES):
            continue
        out.append(p)
    return out


def register(
    store: WorkerStore, rec: JobRecord, name: str, stage: str, job_dir: Path, announce: bool = True
) -> ArtifactPublic:
    path = job_dir / name
    with path.open("rb") as fh:  # the service's ETag and the outputs' checksum
        digest = hashlib.file_digest(fh, "sha256").hexdigest()
    art = ArtifactPublic(
        name=name,
        stage=stage,
        size_bytes=path.stat().st_size,
        media_type=media_type(name),
        url=f"/v1/jobs/{rec.id}/artifacts/{name}",
        sha256=digest,
    )
    store.add_artifact(rec.id, art)
    if announce:
        store.emit(rec, ArtifactEvent(job_id=rec.id, time=utcnow(), artifact=art))
    return art


def register_stage(
    store: WorkerStore, rec: JobRecord, stage: str, job_dir: Path
) -> list[ArtifactPublic]:
    arts = []
    for p in stage_outputs(job_dir / stage):
        arts.append(register(store, rec, p.relative_to(job_dir).as_posix(), stage, job_dir))
    return arts

"""worker.sync: a job folder as a cache of a remote store (here a folder store that says
it is remote, so the worker's disk and the "bucket" are two different folders)."""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

import pytest
from dm4d_stub_runner import FuncRunner, run_stage
from rq import Retry

from api_schema import JobState
from api_schema.blobstore import LocalStore
from worker.settings import WorkerSettings
from worker.store import WorkerStore
from worker.sync import SYNC_STATE, CheckpointUploader, JobSync
from worker.tasks import StageTask


class FolderBucket(LocalStore):
    remote = True  # another folder than the job's: everything has to be copied

    def __init__(self, root: Path) -> None:
        super().__init__(root)
        self.gets: list[str] = []

    def get_file(self, key: str, dest: Path):  # type: ignore[no-untyped-def]
        self.gets.append(key)
        return super().get_file(key, dest)


def _put(bucket: FolderBucket, key: str, data: bytes) -> None:
    p = bucket.root / key
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(data)


def _stored(bucket: FolderBucket, key: str) -> bytes:
    p = bucket.root / key
    return p.read_bytes() if p.exists() else b""


def test_pull_fetches_input_and_earlier_stages_once(tmp_path: Path) -> None:
    bucket = FolderBucket(tmp_path / "bucket")
    _put(bucket, "j1/input/clip.mp4", b"video")
    _put(bucket, "j1/preprocess/manifest.json", b"{}")
    _put(bucket, "j1/dynamic/checkpoint.json", b'{"step": 10}')
    _put(bucket, "j1/export/result.usdc", b"not asked for")
    _put(bucket, "j2/input/other.mp4", b"another job")
    job = tmp_path / "disk" / "j1"
    sync = JobSync(bucket, "j1", job)
    assert sync.pull(["preprocess", "dynamic"]) == 3
    assert (job / "input" / "clip.mp4").read_bytes() == b"video"
    assert (job / "dynamic" / "checkpoint.json").read_bytes() == b'{"step": 10}'
    assert not (job / "export").exists() and not (tmp_path / "disk" / "j2").exists()
    # current files are not fetched again (the ETag record), a new version is
    assert JobSync(bucket, "j1", job).pull(["preprocess", "dynamic"]) == 0
    time.sleep(0.01)
    _put(bucket, "j1/dynamic/checkpoint.json", b'{"step": 20}')
    assert JobSync(bucket, "j1", job).pull(["preprocess", "dynamic"]) == 1
    assert json.loads((job / "dynamic" / "checkpoint.json").read_text()) == {"step": 20}
    assert set(json.loads((job / SYNC_STATE).read_text())) == {
        "input/clip.mp4",
        "preprocess/manifest.json",
        "dynamic/checkpoint.json",
    }


def test_push_stage_uploads_and_drops_what_the_stage_no_longer_has(tmp_path: Path) -> None:
    bucket = FolderBucket(tmp_path / "bucket")
    _put(bucket, "j1/dynamic/checkpoint.json", b'{"step": 50}')
    job = tmp_path / "disk" / "j1"
    (job / "dynamic").mkdir(parents=True)
    (job / "dynamic" / "deform.npz").write_bytes(b"weights")
    (job / "dynamic" / "manifest.json").write_bytes(b"{}")
    (job / "dynamic" / "x.partial.npz").write_bytes(b"half")
    (job / "stub-trace").mkdir()
    (job / "stub-trace" / "dynamic.log").write_text("1 2 3\n")
    assert JobSync(bucket, "j1", job).push_stage("dynamic") == 2
    assert [b.key for b in bucket.list_prefix("j1/")] == [
        "j1/dynamic/deform.npz",
        "j1/dynamic/manifest.json",
    ]


def test_checkpoint_uploader_sends_each_new_version_and_stops_without_the_lease(
    tmp_path: Path,
) -> None:
    bucket = FolderBucket(tmp_path / "bucket")
    job = tmp_path / "disk" / "j1"
    ckpt = job / "dynamic" / "checkpoint.json"
    ckpt.parent.mkdir(parents=True)
    allowed = [True]
    up = CheckpointUploader(JobSync(bucket, "j1", job), "dynamic", 0.02, lambda: allowed[0])
    with up:
        for step in (5, 10):
            ckpt.write_text(json.dumps({"step": step}))
            deadline = time.monotonic() + 5
            while _stored(bucket, "j1/dynamic/checkpoint.json") != ckpt.read_bytes():
                assert time.monotonic() < deadline
                time.sleep(0.01)
        allowed[0] = False  # another worker took the stage: its checkpoint must stay
        ckpt.write_text(json.dumps({"step": 15}))
        time.sleep(0.2)
    assert json.loads(_stored(bucket, "j1/dynamic/checkpoint.json")) == {"step": 10}
    assert up.uploads == 2


def test_a_stage_stopped_on_one_host_resumes_on_another_from_the_store(
    store: WorkerStore,
    settings: WorkerSettings,
    job_factory: Any,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Host A runs to ``dynamic``, shuts down gracefully mid-stage (its checkpoint is
    uploaded at once); host B, with an empty disk, pulls what it needs and resumes."""
    bucket = FolderBucket(tmp_path / "bucket")
    monkeypatch.setattr(WorkerSettings, "open_store", lambda self, jobs_dir: bucket)
    host_a = settings
    host_b = settings.model_copy(update={"data_dir": tmp_path / "host-b"})
    rec = job_factory(dynamic_steps=10, checkpoint_every=100)
    _put(bucket, f"{rec.id}/input/clip.mp4", b"abc")
    for stage in rec.stages[:4]:
        StageTask(host_a, store).run(rec.id, stage, None)

    def stop_after_4(job_dir: Path, stage: str, config: Any, **kw: Any) -> Path:
        steps = iter(range(100))
        return run_stage(
            job_dir, stage, config, sink=kw["sink"], should_stop=lambda: next(steps) >= 4
        )

    out = StageTask(host_a, store, FuncRunner(stop_after_4)).run(rec.id, "dynamic", None)
    assert isinstance(out, Retry)  # requeued, as on SIGTERM
    assert json.loads(_stored(bucket, f"{rec.id}/dynamic/checkpoint.json")) == {"step": 4}

    job_b = host_b.jobs_dir / rec.id
    assert not job_b.exists()
    for stage in ("dynamic", "export"):
        StageTask(host_b, store).run(rec.id, stage, None)
    trace = (job_b / "stub-trace" / "dynamic.log").read_text().splitlines()
    assert [int(line.split()[2]) for line in trace] == list(range(4, 10))
    assert not (job_b / "stub-trace" / "tracks.log").exists()  # pulled, not rerun
    final = store.get(rec.id)
    assert final is not None and final.state == JobState.succeeded
    arts = store.r.hgetall(store.keys.artifacts(rec.id))
    for name, raw in arts.items():  # type: ignore[union-attr]
        data = _stored(bucket, f"{rec.id}/{name}")
        assert hashlib.sha256(data).hexdigest() == json.loads(raw)["sha256"], name
    assert not _stored(bucket, f"{rec.id}/dynamic/checkpoint.json")

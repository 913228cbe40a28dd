"""Retention against a real redis-server, the API (its sweeper) and a real worker: a
finished job's inputs, intermediates and outputs are deleted when their time is up, the
job says what is gone, and downloads of deleted files answer 410."""

from __future__ import annotations

import time
from datetime import datetime, timedelta
from pathlib import Path

import pytest
from svc_stack import Stack, post_video, wait_job

pytestmark = pytest.mark.redis


def test_retention_sweep_deletes_by_class_and_the_job_says_so(
    redis_url: str, tmp_path: Path, videos: dict[str, Path]
) -> None:
    stack = Stack(
        redis_url,
        tmp_path / "data",
        retain_inputs_s=1,
        retain_intermediates_s=1,
        retain_outputs_s=4,
        sweep_interval_s=0.2,
    )
    try:
        stack.start_worker(DM4D_STUB_PREVIEW="1")
        with stack.client() as c:
            job_id = post_video(c, videos["good"], refine_steps=3, dynamic_steps=3).json()["id"]
            job = wait_job(c, job_id, lambda j: j["state"] == "succeeded")
            job_dir = stack.data_dir / "jobs" / job_id
            ended = datetime.fromisoformat(job["finished_at"])
            exp = {k: datetime.fromisoformat(v) for k, v in job["retention"]["expires_at"].items()}
            assert exp == {
                "inputs": ended + timedelta(seconds=1),
                "intermediates": ended + timedelta(seconds=1),
                "outputs": ended + timedelta(seconds=4),
            }
            # inputs and intermediates go first
            job = wait_job(c, job_id, lambda j: len(j["retention"]["deleted"]) == 2)
            assert set(job["retention"]["deleted"]) == {"inputs", "intermediates"}
            assert time.time() - ended.timestamp() >= 1.0
            assert not (job_dir / "input").exists() and not (job_dir / "preprocess").exists()
            assert sorted(p.relative_to(job_dir).as_posix() for p in job_dir.rglob("*")) == [
                "export",
                "export/poster.png",
                "export/preview.mp4",
                "export/result.usdc",
            ]
            assert {a["name"] for a in job["artifacts"]} == {
                "export/poster.png",
                "export/preview.mp4",
                "export/result.usdc",
            }
            r = c.get(f"/v1/jobs/{job_id}/artifacts/preprocess/preprocess.json")
            assert r.status_code == 410 and r.json()["code"] == "artifact_expired"
            assert c.get(f"/v1/jobs/{job_id}/outputs/usdc").status_code == 200
            r = c.post(f"/v1/jobs/{job_id}/retry")  # (it succeeded, and its files are gone)
            assert r.status_code == 409 and r.json()["code"] == "job_not_retryable"
            # then the outputs
            job = wait_job(c, job_id, lambda j: len(j["retention"]["deleted"]) == 3)
            assert time.time() - ended.timestamp() >= 4.0
            assert job["outputs"] == {} and job["artifacts"] == []
            assert not any(p.is_file() for p in job_dir.rglob("*"))
            r = c.get(f"/v1/jobs/{job_id}/outputs/preview_mp4")
            assert r.status_code == 410 and r.json()["code"] == "artifact_expired"
            assert job["state"] == "succeeded"  # the record and its history stay
            assert c.get(f"/v1/jobs/{job_id}/events/history").json()["terminal"]
            assert c.delete(f"/v1/jobs/{job_id}").status_code == 204
    finally:
        stack.close()


def test_without_retention_settings_nothing_is_deleted(
    redis_url: str, tmp_path: Path, videos: dict[str, Path]
) -> None:
    stack = Stack(redis_url, tmp_path / "data", retain_outputs_s=3600, sweep_interval_s=0.1)
    try:
        stack.start_worker()
        with stack.client() as c:
            job_id = post_video(c, videos["good"], refine_steps=3, dynamic_steps=3).json()["id"]
            job = wait_job(c, job_id, lambda j: j["state"] == "succeeded")
            time.sleep(1.0)  # ten sweeps
            job = c.get(f"/v1/jobs/{job_id}").json()
        assert list(job["retention"]["expires_at"]) == ["outputs"]
        assert job["retention"]["deleted"] == {}
        job_dir = stack.data_dir / "jobs" / job_id
        assert (job_dir / "input" / "clip.mp4").is_file()
        assert (job_dir / "export" / "result.usdc").is_file()
        assert len(job["artifacts"]) > 3
    finally:
        stack.close()

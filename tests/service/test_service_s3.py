"""No shared disk: the API and two workers each with their own data folder, the artifacts
in S3 (a real moto server on 127.0.0.1). A job runs through every stage; the worker
running ``dynamic`` is SIGKILLed and the other worker resumes it from the checkpoint in
the store, on its own disk; the download matches the worker's checksum; retention and
delete remove the objects."""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import httpx
import pytest
from svc_stack import Stack, post_video, wait_job

pytestmark = pytest.mark.redis

FAST = {
    "DM4D_STUB_STEP_S": "0.04",
    "DM4D_CHECKPOINT_SYNC_S": "0.1",
}


def _objects(s3: object, bucket: str, prefix: str) -> dict[str, bytes]:
    client = s3.client()  # type: ignore[attr-defined]
    out = {}
    for obj in client.list_objects_v2(Bucket=bucket, Prefix=prefix).get("Contents", []):
        out[obj["Key"]] = client.get_object(Bucket=bucket, Key=obj["Key"])["Body"].read()
    return out


def _s3_stack(
    redis_url: str, api_dir: Path, s3: object, **settings: object
) -> tuple[Stack, str, dict[str, str]]:
    """An API (its own data folder) on a new bucket of ``s3``: (stack, bucket, the
    environment that points a worker at the bucket)."""
    bucket = s3.make_bucket(f"dm4d-{os.urandom(4).hex()}")  # type: ignore[attr-defined]
    env = s3.env(bucket)  # type: ignore[attr-defined]
    stack = Stack(
        redis_url,
        api_dir,
        artifact_store=env["DM4D_ARTIFACT_STORE"],
        s3_endpoint_url=env["DM4D_S3_ENDPOINT_URL"],
        **settings,
    )
    return stack, bucket, env


def test_job_moves_between_hosts_through_s3(
    redis_url: str, tmp_path: Path, s3_server: object, videos: dict[str, Path]
) -> None:
    s3: object = s3_server
    api_dir, dir_a, dir_b, dir_r = (tmp_path / n for n in ("api", "host-a", "host-b", "reaper"))
    stack, bucket, s3_env = _s3_stack(redis_url, api_dir, s3)
    try:
        stack.start("--reaper", env={**s3_env, "DM4D_DATA_DIR": str(dir_r)}, name="reaper")
        host_a = stack.start_worker(**s3_env, **FAST, DM4D_DATA_DIR=str(dir_a))
        with stack.client() as c:
            r = post_video(c, videos["good"], refine_steps=3, dynamic_steps=60, checkpoint_every=5)
            assert r.status_code == 201, r.text
            job_id = r.json()["id"]
            # the API keeps nothing of the job: the upload went to the store
            assert not (api_dir / "jobs" / job_id).exists()
            upload = _objects(s3, bucket, f"dm4d/{job_id}/input/")
            assert list(upload.values()) == [videos["good"].read_bytes()]

            # host A reaches dynamic and uploads a checkpoint past step 0
            ckpt_key = f"dm4d/{job_id}/dynamic/checkpoint.json"
            deadline = time.monotonic() + 40
            step = 0
            while step < 10:
                assert time.monotonic() < deadline, stack.logs()
                got = _objects(s3, bucket, ckpt_key)
                step = json.loads(got[ckpt_key])["step"] if got else 0
                time.sleep(0.05)
            stack.kill_group(host_a)  # SIGKILL: no graceful checkpoint, no goodbye
            assert wait_job(c, job_id, lambda j: True)["state"] == "running"

            stack.start_worker(**s3_env, **FAST, DM4D_DATA_DIR=str(dir_b))
            job = wait_job(c, job_id, lambda j: j["state"] in ("succeeded", "failed"), 60)
            assert job["state"] == "succeeded", (job, stack.logs())

            # B resumed dynamic from the stored checkpoint, on its own disk
            trace_b = (dir_b / "jobs" / job_id / "stub-trace" / "dynamic.log").read_text()
            steps_b = [int(line.split()[2]) for line in trace_b.splitlines()]
            assert steps_b[0] >= step > 0 and steps_b[-1] == 59
            trace_a = (dir_a / "jobs" / job_id / "stub-trace" / "dynamic.log").read_text()
            assert int(trace_a.splitlines()[0].split()[2]) == 0
            # B never ran the stages A finished: it pulled their outputs
            assert not (dir_b / "jobs" / job_id / "stub-trace" / "preprocess.log").exists()
            assert (dir_b / "jobs" / job_id / "preprocess" / "manifest.json").is_file()
            assert not (api_dir / "jobs" / job_id).exists()

            # every artifact is in the store with the bytes the worker hashed
            arts = {a["name"]: a for a in job["artifacts"]}
            stored = _objects(s3, bucket, f"dm4d/{job_id}/")
            for name, art in arts.items():
                data = stored[f"dm4d/{job_id}/{name}"]
                assert hashlib.sha256(data).hexdigest() == art["sha256"], name
            assert ckpt_key not in stored  # the finished stage's checkpoint is gone

            # downloads stream from the store and match the worker's checksum
            usdc = arts["export/result.usdc"]
            local = (dir_b / "jobs" / job_id / "export" / "result.usdc").read_bytes()
            assert hashlib.sha256(local).hexdigest() == usdc["sha256"]
            for url in (
                f"/v1/jobs/{job_id}/outputs/usdc",
                f"/v1/jobs/{job_id}/artifacts/export/result.usdc",
            ):
                r = c.get(url)
                assert r.status_code == 200, r.text
                assert r.content == local and r.headers["etag"] == f'"{usdc["sha256"]}"'
            r = c.get(f"/v1/jobs/{job_id}/outputs/usdc", headers={"Range": "bytes=4-11"})
            assert r.status_code == 206 and r.content == local[4:12]
            r = c.get(
                f"/v1/jobs/{job_id}/outputs/usdc", headers={"If-None-Match": r.headers["etag"]}
            )
            assert r.status_code == 304

            assert c.delete(f"/v1/jobs/{job_id}").status_code == 204
            assert _objects(s3, bucket, f"dm4d/{job_id}/") == {}
    finally:
        stack.close()


def test_redirect_to_presigned_url_and_retention_in_the_store(
    redis_url: str, tmp_path: Path, s3_server: object, videos: dict[str, Path]
) -> None:
    s3: object = s3_server
    stack, bucket, s3_env = _s3_stack(
        redis_url,
        tmp_path / "api",
        s3,
        download_redirect=True,
        retain_inputs_s=1,
        sweep_interval_s=0.2,
    )
    try:
        stack.start_worker(**s3_env, DM4D_DATA_DIR=str(tmp_path / "w"))
        with stack.client() as c:
            job_id = post_video(c, videos["good"], refine_steps=2, dynamic_steps=2).json()["id"]
            job = wait_job(c, job_id, lambda j: j["state"] == "succeeded", 60)
            art = {a["name"]: a for a in job["artifacts"]}["export/result.usdc"]
            r = c.get(f"/v1/jobs/{job_id}/outputs/usdc")
            assert r.status_code == 307
            got = httpx.get(r.headers["location"])  # straight from the store, no API key
            assert got.status_code == 200
            assert got.headers["content-disposition"] == (
                f'attachment; filename="dm4d-{job_id}-result.usdc"'
            )
            assert hashlib.sha256(got.content).hexdigest() == art["sha256"]
            # the sweep deletes the input objects, nothing else
            wait_job(c, job_id, lambda j: "inputs" in j["retention"]["deleted"], 20)
            keys = _objects(s3, bucket, f"dm4d/{job_id}/").keys()
            assert not [k for k in keys if "/input/" in k]
            assert f"dm4d/{job_id}/export/result.usdc" in keys
    finally:
        stack.close()

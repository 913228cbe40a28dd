"""The REST API against a real redis-server (no worker): create/get/list/cancel/retry/
delete, idempotency, limits, every documented bad-input code, ownership, path traversal,
Range downloads, error bodies."""

from __future__ import annotations

import hashlib
import io
import json
import os
import time
import zipfile
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx
import pytest
import redis
from svc_stack import ALICE, BOB, Stack
from websockets.exceptions import ConnectionClosedError
from websockets.sync.client import connect

from api_schema.store import JobRecord, Keys
from worker.store import WorkerStore

pytestmark = pytest.mark.redis


def post(
    c: httpx.Client,
    video: Path | None,
    options: Any = None,
    headers: dict[str, str] | None = None,
    name: str | None = None,
) -> httpx.Response:
    files = {"video": (name or video.name, video.read_bytes(), "video/mp4")} if video else None
    data = {"options": options if isinstance(options, str) else json.dumps(options or {})}
    if files is None:
        return c.post("/v1/jobs", data=data, files={"other": ("x.txt", b"x")}, headers=headers)
    return c.post("/v1/jobs", files=files, data=data, headers=headers)


def assert_error(r: httpx.Response, status: int, code: str) -> dict[str, Any]:
    assert r.status_code == status, (r.status_code, r.text)
    body = r.json()
    assert set(body) == {"code", "message", "detail"} and body["code"] == code, body
    assert isinstance(body["message"], str) and body["message"]
    return body


def worker_store(stack: Stack) -> WorkerStore:
    return WorkerStore(redis.Redis.from_url(stack.redis_url, decode_responses=True), Keys())


def test_health_ready_metrics_workers(stack: Stack) -> None:
    with stack.client(None) as c:
        assert c.get("/healthz").json() == {"status": "ok"}
        ready = c.get("/readyz").json()
        assert ready["status"] == "ready" and ready["redis_ms"] >= 0
        assert_error(c.get("/v1/workers"), 401, "unauthorized")
        text = c.get("/metrics").text
    assert 'dm4d_jobs{state="queued"} 0' in text
    assert 'dm4d_http_requests_total{method="GET",route="/healthz",status="200"} 1' in text
    assert "dm4d_workers 0" in text and "dm4d_queue_length 0" in text
    with stack.client() as c:
        assert c.get("/v1/workers").json() == {"items": []}


def test_readyz_without_redis_names_no_server_path(tmp_path: Path) -> None:
    """Redis down: 503 not_ready, and the body does not carry the socket's path (which
    redis-py's error text names)."""
    secret = tmp_path / "private-dir-name"
    stack = Stack(f"unix://{secret}/redis.sock", tmp_path / "data")
    try:
        with stack.client(None) as c:
            r = c.get("/readyz")
        assert_error(r, 503, "not_ready")
        assert "private-dir-name" not in r.text and str(tmp_path) not in r.text
    finally:
        stack.close()


def test_auth_required_and_keys_checked(stack: Stack, videos: dict[str, Path]) -> None:
    with stack.client(None) as c:
        r = assert_error(c.get("/v1/jobs"), 401, "unauthorized")
        assert r["detail"] is None
        assert c.get("/v1/jobs").headers["www-authenticate"] == "Bearer"
    with stack.client("not-a-key") as c:
        assert_error(c.get("/v1/jobs"), 401, "unauthorized")
        assert_error(post(c, videos["good"]), 401, "unauthorized")
    assert not (stack.data_dir / "jobs").exists() or not any((stack.data_dir / "jobs").iterdir())


def test_create_get_list_paginate_filter(stack: Stack, videos: dict[str, Path]) -> None:
    with stack.client() as c:
        ids = []
        for i in range(3):
            r = post(c, videos["good"], {"batch": "b1" if i < 2 else None, "refine_steps": 7})
            assert r.status_code == 201 and r.headers["location"] == f"/v1/jobs/{r.json()['id']}"
            ids.append(r.json()["id"])
        job = c.get(f"/v1/jobs/{ids[0]}").json()
        assert job["state"] == "queued" and job["options"]["refine_steps"] == 7
        assert job["input"] == {
            "filename": "clip.mp4",
            "size_bytes": videos["good"].stat().st_size,
            "kind": "video",
            "frames": 12,
            "width": 64,
            "height": 48,
            "fps": 12.0,
            "codec": "h264",
        }
        assert "owner" not in job and job["stages"][-1] == "export"
        assert job["last_event_id"] and job["events_url"] == f"/v1/jobs/{ids[0]}/events"
        page1 = c.get("/v1/jobs", params={"limit": 2}).json()
        assert [j["id"] for j in page1["items"]] == ids[::-1][:2]  # newest first
        page2 = c.get("/v1/jobs", params={"limit": 2, "cursor": page1["next_cursor"]}).json()
        assert [j["id"] for j in page2["items"]] == [ids[0]] and page2["next_cursor"] is None
        batch = c.get("/v1/jobs", params={"batch": "b1"}).json()
        assert sorted(j["id"] for j in batch["items"]) == sorted(ids[:2])
        assert len(c.get("/v1/jobs", params={"state": "queued"}).json()["items"]) == 3
        assert c.get("/v1/jobs", params={"state": "succeeded"}).json()["items"] == []
        events = c.get(f"/v1/jobs/{ids[0]}/events/history").json()
        assert [e["type"] for e in events["items"]] == ["status"] and not events["terminal"]
        assert events["items"][0]["state"] == "queued"
        assert (stack.data_dir / "jobs" / ids[0] / "input" / "clip.mp4").read_bytes() == videos[
            "good"
        ].read_bytes()
    with stack.client(BOB) as c:
        assert c.get("/v1/jobs").json() == {"items": [], "next_cursor": None, "next": None}


def test_idempotency_key(stack: Stack, videos: dict[str, Path]) -> None:
    with stack.client() as c:
        a = post(c, videos["good"], {}, headers={"Idempotency-Key": "k-1"})
        b = post(c, videos["good"], {}, headers={"Idempotency-Key": "k-1"})
        assert a.status_code == 201 and b.status_code == 200
        assert b.headers["idempotent-replayed"] == "true" and a.json()["id"] == b.json()["id"]
        other = post(c, videos["good"], {}, headers={"Idempotency-Key": "k-2"})
        assert other.status_code == 201 and other.json()["id"] != a.json()["id"]
        assert len(c.get("/v1/jobs").json()["items"]) == 2
    with stack.client(BOB) as c:  # keys are per owner
        r = post(c, videos["good"], {}, headers={"Idempotency-Key": "k-1"})
        assert r.status_code == 201 and r.json()["id"] != a.json()["id"]
    with stack.client() as c:  # a rejected upload does not burn its key
        assert post(c, videos["empty"], {}, headers={"Idempotency-Key": "k-3"}).status_code == 422
        assert post(c, videos["good"], {}, headers={"Idempotency-Key": "k-3"}).status_code == 201


def test_idempotency_key_with_another_body_is_a_conflict(
    stack: Stack, videos: dict[str, Path]
) -> None:
    """Same key + same request (also written with the pipeline's dotted keys) replays;
    other options or other bytes are 409 idempotency_conflict; no job is made for them,
    and deleting the job releases the key."""
    key = {"Idempotency-Key": "conflict-1"}
    with stack.client() as c:
        a = post(c, videos["good"], {"refine_steps": 7}, headers=key)
        assert a.status_code == 201, a.text
        same = post(c, videos["good"], {"refine.steps": 7}, headers=key)
        assert same.status_code == 200 and same.json()["id"] == a.json()["id"]
        other_opts = post(c, videos["good"], {"refine_steps": 8}, headers=key)
        body = assert_error(other_opts, 409, "idempotency_conflict")
        assert body["detail"] == {"job_id": a.json()["id"]}
        other_file = post(c, videos["truncated"], {"refine_steps": 7}, headers=key)
        assert_error(other_file, 409, "idempotency_conflict")
        assert [j["id"] for j in c.get("/v1/jobs").json()["items"]] == [a.json()["id"]]
        assert not (stack.data_dir / "jobs" / ".replay").exists() or not any(
            (stack.data_dir / "jobs" / ".replay").iterdir()
        )
        assert c.post(f"/v1/jobs/{a.json()['id']}/cancel").status_code == 200
        assert c.delete(f"/v1/jobs/{a.json()['id']}").status_code == 204
        fresh = post(c, videos["good"], {"refine_steps": 8}, headers=key)  # released
        assert fresh.status_code == 201 and fresh.json()["id"] != a.json()["id"]


def test_bad_inputs_have_their_codes_and_leave_other_jobs_untouched(
    stack: Stack, videos: dict[str, Path]
) -> None:
    with stack.client() as c:
        good = post(c, videos["good"], {"n_frames": 8}).json()
        before = c.get(f"/v1/jobs/{good['id']}").json()
        events_before = c.get(f"/v1/jobs/{good['id']}/events/history").json()
        assert_error(post(c, videos["text"]), 415, "not_a_video")
        assert_error(post(c, videos["truncated"]), 422, "truncated_video")
        assert_error(post(c, videos["empty"]), 422, "empty_upload")
        big = assert_error(post(c, videos["big"]), 413, "upload_too_large")
        assert big["detail"] == {"max_bytes": 300_000}
        for bad in ({"n_frames": 0}, {"resolution": 4096}, {"colour": "red"}, {"n_frames": 65}):
            body = assert_error(post(c, videos["good"], bad), 422, "invalid_options")
            assert body["detail"]["errors"][0]["loc"]
        assert_error(post(c, videos["good"], "{not json"), 422, "invalid_options")
        assert_error(post(c, None, {}), 422, "missing_video")
        assert_error(c.post("/v1/jobs", json={"video": "x"}), 415, "unsupported_media_type")
        assert_error(c.get("/v1/jobs/0123456789abcdef0123456"), 404, "job_not_found")
        assert_error(c.get("/v1/jobs/../../etc/passwd"), 404, "not_found")
        assert_error(c.post("/v1/jobs/not-an-id/cancel"), 404, "job_not_found")
        # path traversal in artifact names (the raw paths keep their escapes on the wire)
        job_url = f"/v1/jobs/{good['id']}/artifacts/"
        for raw in ("..%2F..%2F..%2Fetc%2Fpasswd", "%2e%2e/input/clip.mp4", "a/%2E%2E/%2E%2E/x"):
            r = c.get(httpx.URL(stack.api.url + job_url + raw))
            assert_error(r, 400, "invalid_artifact_name")
        assert_error(c.get(job_url + "input/clip.mp4"), 404, "artifact_not_found")
        assert_error(c.get(job_url + ".hidden"), 400, "invalid_artifact_name")
    with stack.client(BOB) as c:  # another key's job does not exist for this key
        jid = good["id"]
        assert_error(c.get(f"/v1/jobs/{jid}"), 404, "job_not_found")
        assert_error(c.post(f"/v1/jobs/{jid}/cancel"), 404, "job_not_found")
        assert_error(c.post(f"/v1/jobs/{jid}/retry"), 404, "job_not_found")
        assert_error(c.delete(f"/v1/jobs/{jid}"), 404, "job_not_found")
        assert_error(c.get(f"/v1/jobs/{jid}/artifacts"), 404, "job_not_found")
        assert_error(c.get(f"/v1/jobs/{jid}/events/history"), 404, "job_not_found")
        assert_error(c.get(f"/v1/jobs/{jid}/events/sse"), 404, "job_not_found")
    with stack.client() as c:
        assert c.get(f"/v1/jobs/{good['id']}").json() == before
        assert c.get(f"/v1/jobs/{good['id']}/events/history").json() == events_before
        assert [j["id"] for j in c.get("/v1/jobs").json()["items"]] == [good["id"]]
        metrics = c.get("/metrics").text
    assert os.listdir(stack.data_dir / "jobs") == [good["id"]]
    assert 'dm4d_uploads_rejected_total{code="invalid_options"} 5' in metrics
    assert 'dm4d_uploads_rejected_total{code="not_a_video"} 1' in metrics


def test_websocket_errors(stack: Stack, videos: dict[str, Path]) -> None:
    with stack.client() as c:
        jid = post(c, videos["good"]).json()["id"]
    base = f"ws://127.0.0.1:{stack.api.port}/v1/jobs"
    cases = [
        (f"{base}/{jid}/events", None, 4401),
        (f"{base}/{jid}/events", BOB, 4404),
        (f"{base}/{jid}/events?after=garbage", ALICE, 4400),
        (f"{base}/0123456789abcdef0123456/events", ALICE, 4404),
    ]
    for url, key, code in cases:
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        with pytest.raises(ConnectionClosedError) as exc:
            with connect(url, additional_headers=headers) as ws:
                ws.recv(timeout=5)
        assert exc.value.rcvd is not None and exc.value.rcvd.code == code
    # browsers cannot set headers: ?access_token= works for the websocket and SSE
    with connect(f"{base}/{jid}/events?access_token={ALICE}") as ws:
        first = json.loads(ws.recv(timeout=5))
    assert first["type"] == "status" and first["state"] == "queued"


def test_limits_cancel_retry_delete(stack: Stack, videos: dict[str, Path]) -> None:
    s = worker_store(stack)
    with stack.client() as c:
        ids = [post(c, videos["good"]).json()["id"] for _ in range(4)]
        refused = post(c, videos["good"])
        limit = assert_error(refused, 429, "too_many_jobs")
        assert limit["detail"] == {"limit": 4, "retry_after_s": 30}
        assert refused.headers["Retry-After"] == "30"
        assert_error(c.delete(f"/v1/jobs/{ids[0]}"), 409, "job_active")
        assert_error(c.post(f"/v1/jobs/{ids[0]}/retry"), 409, "job_not_retryable")
        r = c.post(f"/v1/jobs/{ids[0]}/cancel")  # nothing started: canceled at once
        assert r.status_code == 200 and r.json()["state"] == "canceled"
        hist = c.get(f"/v1/jobs/{ids[0]}/events/history").json()
        assert hist["terminal"] and hist["items"][-1]["state"] == "canceled"
        q = redis.Redis.from_url(stack.redis_url)
        rq_ids = JobRecord.from_hash(s.r.hgetall(f"dm4d:job:{ids[0]}")).rq_ids  # type: ignore[arg-type]
        assert len(rq_ids) == 6 and all(
            q.hget(f"rq:job:{rid}", "status") == b"canceled" for rid in rq_ids
        )
        assert post(c, videos["good"]).status_code == 201  # the slot is free again
        assert_error(post(c, videos["good"]), 429, "too_many_jobs")
        c.post(f"/v1/jobs/{ids[1]}/cancel")
        r = c.post(f"/v1/jobs/{ids[0]}/retry")
        assert r.status_code == 200 and r.json()["state"] == "queued" and r.json()["error"] is None
        rec = JobRecord.from_hash(s.r.hgetall(f"dm4d:job:{ids[0]}"))  # type: ignore[arg-type]
        assert rec.generation == 2 and rec.rq_ids[0] == f"dm4d-{ids[0]}-g2-preprocess"
        assert q.hget(f"rq:job:{rec.rq_ids[0]}", "status") == b"queued"
        # succeeded jobs cannot be canceled; terminal jobs can be deleted with their files
        done = JobRecord.from_hash(s.r.hgetall(f"dm4d:job:{ids[2]}"))  # type: ignore[arg-type]
        from api_schema import JobState

        assert s.finish(done, JobState.succeeded, "export", progress=1.0)
        assert_error(c.post(f"/v1/jobs/{ids[2]}/cancel"), 409, "job_not_cancelable")
        assert c.delete(f"/v1/jobs/{ids[2]}").status_code == 204
        assert_error(c.get(f"/v1/jobs/{ids[2]}"), 404, "job_not_found")
        assert not (stack.data_dir / "jobs" / ids[2]).exists()
        states = {j["id"]: j["state"] for j in c.get("/v1/jobs").json()["items"]}
        assert states[ids[0]] == "queued" and states[ids[1]] == "canceled" and ids[2] not in states
        metrics = c.get("/metrics").text
    assert 'dm4d_jobs{state="succeeded"} 0' in metrics  # deleted
    assert 'dm4d_jobs{state="canceled"} 1' in metrics


def test_range_downloads(stack: Stack, videos: dict[str, Path]) -> None:
    from api_schema import ArtifactPublic

    with stack.client() as c:
        jid = post(c, videos["good"]).json()["id"]
        data = os.urandom(1000)
        out = stack.data_dir / "jobs" / jid / "export"
        out.mkdir(parents=True)
        (out / "result.usdc").write_bytes(data)
        worker_store(stack).add_artifact(
            jid,
            ArtifactPublic(
                name="export/result.usdc",
                stage="export",
                size_bytes=1000,
                media_type="application/octet-stream",
                url="",
            ),
        )
        arts = c.get(f"/v1/jobs/{jid}/artifacts").json()["items"]
        assert arts[0]["url"] == f"/v1/jobs/{jid}/artifacts/export/result.usdc"
        url = arts[0]["url"]
        full = c.get(url)
        assert full.status_code == 200 and full.content == data
        assert full.headers["content-length"] == "1000"
        cases = {
            "bytes=0-99": (206, data[:100], "bytes 0-99/1000"),
            "bytes=-10": (206, data[-10:], "bytes 990-999/1000"),
            "bytes=990-": (206, data[990:], "bytes 990-999/1000"),
            "bytes=500-5000": (206, data[500:], "bytes 500-999/1000"),
        }
        for rng, (status, body, crange) in cases.items():
            r = c.get(url, headers={"Range": rng})
            assert (r.status_code, r.content, r.headers["content-range"]) == (status, body, crange)
        for ignored in ("bytes=abc", "bytes=0-1,5-6", "items=0-3", "bytes=9-2"):
            r = c.get(url, headers={"Range": ignored})
            assert r.status_code == 200 and r.content == data
        r = c.get(url, headers={"Range": "bytes=1000-"})
        assert_error(r, 416, "range_not_satisfiable")
        assert r.headers["content-range"] == "bytes */1000"


def test_frame_archive_upload(stack: Stack, tmp_path: Path) -> None:
    import cv2
    import numpy as np

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for i, name in enumerate(["b/f2.png", "../../evil.png", "a/f1.png"]):
            ok, png = cv2.imencode(".png", np.full((20, 30, 3), 40 * i, np.uint8))
            zf.writestr(name, png.tobytes())
        zf.writestr("readme.txt", "not a frame")
    archive = tmp_path / "frames.zip"
    archive.write_bytes(buf.getvalue())
    with stack.client() as c:
        r = post(c, archive)
        assert r.status_code == 201, r.text
        info = r.json()["input"]
        assert (info["kind"], info["frames"], info["width"], info["height"]) == (
            "frames",
            3,
            30,
            20,
        )
        jid = r.json()["id"]
        broken = tmp_path / "broken.zip"
        broken.write_bytes(buf.getvalue()[:-40])
        assert_error(post(c, broken), 422, "truncated_video")
    folder = stack.data_dir / "jobs" / jid / "input" / "frames"
    assert sorted(os.listdir(folder)) == ["000000.png", "000001.png", "000002.png"]
    assert (
        not (stack.data_dir / "evil.png").exists()
        and not (stack.data_dir / "jobs" / "evil.png").exists()
    )


def test_error_bodies_for_framework_errors(stack: Stack) -> None:
    with stack.client() as c:
        body = assert_error(c.get("/v1/jobs", params={"limit": 0}), 422, "validation_error")
        assert body["detail"]["errors"][0]["loc"] == ["query", "limit"]
        assert_error(c.get("/v1/jobs", params={"state": "sleeping"}), 422, "validation_error")
        assert_error(c.get("/no/such/route"), 404, "not_found")
        assert_error(c.delete("/healthz"), 405, "method_not_allowed")


def test_prompt_options_are_checked_against_the_video_frame(
    stack: Stack, videos: dict[str, Path]
) -> None:
    """The good clip is 64x48: a box or point outside it is a 422 before any job exists."""
    with stack.client() as c:
        body = assert_error(
            post(c, videos["good"], {"box": [10, 5, 70, 40]}), 422, "prompt_outside_frame"
        )
        assert body["detail"]["width"] == 64 and body["detail"]["height"] == 48
        assert body["detail"]["errors"][0]["loc"] == ["box"]
        body = assert_error(
            post(c, videos["good"], {"box": [10, 5, 40, 40], "bg_points": [[1, 1], [64, 3]]}),
            422,
            "prompt_outside_frame",
        )
        assert body["detail"]["errors"][0]["loc"] == ["bg_points", 1]
        for bad in ({"box": [30, 5, 10, 40]}, {"box": [1, 2, 3]}, {"box": [-1, 0, 5, 5]}):
            assert_error(post(c, videos["good"], bad), 422, "invalid_options")
        unknown = assert_error(
            post(c, videos["good"], {"matting_model": "rvm"}), 422, "invalid_options"
        )
        assert unknown["detail"]["errors"][0]["loc"] == ["matting_model"]
        ok = post(c, videos["good"], {"box": [8, 4, 56, 44], "fg_points": [[32, 24]]})
        assert ok.status_code == 201, ok.text
        opts = ok.json()["options"]
        assert opts["box"] == [8, 4, 56, 44] and opts["fg_points"] == [[32, 24]]
        assert [j["id"] for j in c.get("/v1/jobs").json()["items"]] == [ok.json()["id"]]


# -- hardening ---------------------------------------------------------------------------
U64 = 2**64


def test_event_ids_outside_redis_range_are_rejected(stack: Stack, videos: dict[str, Path]) -> None:
    """Redis stream ids are two unsigned 64-bit integers: anything else is a 422 (HTTP) or a
    4400 close (websocket), never a 500 or a dropped socket."""
    with stack.client() as c:
        jid = post(c, videos["good"]).json()["id"]
        bad_ids = [f"{U64}-0", f"0-{U64}", f"{U64}", "99999999999999999999-1", "\u00b2-0"]
        for bad in bad_ids:
            for route in ("history", "sse"):
                r = c.get(f"/v1/jobs/{jid}/events/{route}", params={"after": bad})
                body = assert_error(r, 422, "validation_error")
                assert body["detail"]["errors"][0]["loc"] == ["query", "after"], body
        r = c.get(f"/v1/jobs/{jid}/events/sse", headers={"Last-Event-ID": f"{U64}-0"})
        body = assert_error(r, 422, "validation_error")
        assert body["detail"]["errors"][0]["loc"] == ["header", "Last-Event-ID"]
        # the largest ids Redis has are fine: nothing comes after them
        for top in (f"{U64 - 1}-{U64 - 1}", f"{U64 - 1}", f"{U64 - 1}-7"):
            page = c.get(f"/v1/jobs/{jid}/events/history", params={"after": top})
            assert page.status_code == 200, page.text
            assert page.json() == {"items": [], "last_id": None, "terminal": False}
    base = f"ws://127.0.0.1:{stack.api.port}/v1/jobs/{jid}/events"
    for bad in [*bad_ids, "", "-", "1-", "1-2-3", "$"]:
        with pytest.raises(ConnectionClosedError) as exc:
            with connect(
                f"{base}?after={quote(bad)}",
                additional_headers={"Authorization": f"Bearer {ALICE}"},
            ) as ws:
                ws.recv(timeout=5)
        assert exc.value.rcvd is not None and exc.value.rcvd.code == 4400, (bad, exc.value)


def test_overlong_artifact_names_are_not_found(stack: Stack, videos: dict[str, Path]) -> None:
    with stack.client() as c:
        jid = post(c, videos["good"]).json()["id"]
        url = f"/v1/jobs/{jid}/artifacts/"
        for name in ("a" * 300, "export/" + "b" * 256, "/".join(["c" * 200] * 6)):
            body = assert_error(c.get(url + name), 404, "artifact_not_found")
            assert body["detail"]["max_part_bytes"] == 255 and body["detail"]["max_bytes"] == 1024
        body = assert_error(c.get(url + "export/" + "d" * 255), 404, "artifact_not_found")
        assert body["detail"] == {"name": "export/" + "d" * 255}  # a long but possible name


def test_job_options_are_strict(stack: Stack, videos: dict[str, Path]) -> None:
    """Numbers must be JSON numbers (no strings, booleans or floats); the documented text
    forms of box and points still work."""
    with stack.client() as c:
        for bad in (
            {"n_frames": True},
            {"n_frames": "64"},
            {"n_frames": 8.0},
            {"seed": False},
            {"refine_steps": "7"},
            {"box": ["8", "4", "56", "44"]},
            {"box": [8, 4, True, 44]},
            {"fg_points": [["32", "24"]]},
            {"box": "8,4,56.5,44"},
        ):
            body = assert_error(post(c, videos["good"], bad), 422, "invalid_options")
            assert body["detail"]["errors"][0]["loc"][0] == next(iter(bad)), (bad, body)
        ok = post(
            c, videos["good"], {"n_frames": 8, "box": " 8, 4,56,44", "fg_points": "32,24;1,2"}
        )
        assert ok.status_code == 201, ok.text
        opts = ok.json()["options"]
        assert opts["n_frames"] == 8 and opts["box"] == [8, 4, 56, 44]
        assert opts["fg_points"] == [[32, 24], [1, 2]]


def test_deleting_a_job_releases_its_idempotency_key(stack: Stack, videos: dict[str, Path]) -> None:
    key = {"Idempotency-Key": "upload-42"}
    with stack.client() as c:
        first = post(c, videos["good"], {}, headers=key)
        assert first.status_code == 201
        jid = first.json()["id"]
        assert c.post(f"/v1/jobs/{jid}/cancel").json()["state"] == "canceled"
        assert c.delete(f"/v1/jobs/{jid}").status_code == 204
        again = post(c, videos["good"], {}, headers=key)
        assert again.status_code == 201, again.text
        assert again.json()["id"] != jid and "idempotent-replayed" not in again.headers
        replay = post(c, videos["good"], {}, headers=key)  # the key now names the new job
        assert replay.status_code == 200 and replay.json()["id"] == again.json()["id"]
    idem = f"dm4d:idem:alice:{hashlib.sha256(b'upload-42').hexdigest()}"
    assert redis.Redis.from_url(stack.redis_url).get(idem) == again.json()["id"].encode()


def test_query_tokens_are_redacted_from_logs(stack: Stack) -> None:
    """uvicorn's access and websocket lines and our own loggers go through the filter the
    app installs; a real access-log record is formatted as uvicorn formats it."""
    import logging

    from uvicorn.logging import AccessFormatter

    access = logging.getLogger("uvicorn.access")
    record = access.makeRecord(
        access.name,
        logging.INFO,
        __file__,
        1,
        '%s - "%s %s HTTP/%s" %d',
        (
            "127.0.0.1:5000",
            "GET",
            f"/v1/jobs/x/events/sse?after=1-0&access_token={ALICE}&api_key=k1&x=token",
            "1.1",
            200,
        ),
        None,
    )
    assert access.filter(record)
    line = AccessFormatter('%(client_addr)s - "%(request_line)s" %(status_code)s').format(record)
    assert line == (
        '127.0.0.1:5000 - "GET /v1/jobs/x/events/sse?after=1-0&access_token=[redacted]'
        '&api_key=[redacted]&x=token HTTP/1.1" 200 OK'
    )
    # a real request, as uvicorn logs it (the websocket line goes to uvicorn.error)
    lines: list[str] = []

    class Keep(logging.Handler):
        def emit(self, rec: logging.LogRecord) -> None:
            lines.append(self.format(rec))

    keep = Keep()
    for name in ("uvicorn.access", "uvicorn.error", "service.events_api"):
        logging.getLogger(name).addHandler(keep)
    old = access.level, logging.getLogger("uvicorn.error").level
    access.setLevel(logging.INFO)
    logging.getLogger("uvicorn.error").setLevel(logging.INFO)
    try:
        with stack.client(None) as c:
            c.get("/v1/jobs", params={"access_token": ALICE, "limit": 5})
        with pytest.raises(ConnectionClosedError):
            with connect(
                f"ws://127.0.0.1:{stack.api.port}/v1/jobs/0123456789abcdef0123456/events"
                f"?access_token={ALICE}&Token=t2"
            ) as ws:
                ws.recv(timeout=5)
        logging.getLogger("service.events_api").warning("GET %s", f"/x?token={BOB}")
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not any("WebSocket" in ln for ln in lines):
            time.sleep(0.02)
    finally:
        for name in ("uvicorn.access", "uvicorn.error", "service.events_api"):
            logging.getLogger(name).removeHandler(keep)
        access.setLevel(old[0])
        logging.getLogger("uvicorn.error").setLevel(old[1])
    text = "\n".join(lines)
    assert "GET /v1/jobs?access_token=[redacted]&limit=5" in text, text
    assert "events?access_token=[redacted]&Token=[redacted]" in text, text
    assert "/x?token=[redacted]" in text, text
    assert ALICE not in text and BOB not in text and "t2" not in text


def test_probe_errors_carry_no_server_paths(stack: Stack, videos: dict[str, Path]) -> None:
    data_dir = str(stack.data_dir.resolve())
    with stack.client() as c:
        for video, status, code in (
            (videos["text"], 415, "not_a_video"),
            (videos["truncated"], 422, "truncated_video"),
        ):
            r = post(c, video, name="my clip.mp4")
            body = assert_error(r, status, code)
            assert data_dir not in r.text and "/" + stack.data_dir.name + "/" not in r.text, body
            assert "upload.bin" not in r.text, body
        body = assert_error(post(c, videos["text"], name="my clip.mp4"), 415, "not_a_video")
        assert "my_clip.mp4" in body["detail"]["reason"], body


def test_failed_authentications_are_limited_per_client_address(
    redis_url: str, tmp_path: Path
) -> None:
    # uvicorn trusts X-Forwarded-For from 127.0.0.1 (its default FORWARDED_ALLOW_IPS), so
    # the header stands in for clients behind a local proxy.
    stack = Stack(redis_url, tmp_path / "data", auth_fail_limit=3, auth_fail_window_s=30)
    here, there = {"X-Forwarded-For": "203.0.113.7"}, {"X-Forwarded-For": "198.51.100.9"}
    try:
        with stack.client("not-a-key") as bad, stack.client(None) as anon, stack.client() as c:
            assert_error(bad.get("/v1/jobs", headers=here), 401, "unauthorized")
            assert_error(anon.get("/v1/workers", headers=here), 401, "unauthorized")
            assert_error(bad.get("/v1/jobs/x/events/history", headers=here), 401, "unauthorized")
            for client in (bad, anon):
                r = client.get("/v1/jobs", headers=here)
                body = assert_error(r, 429, "too_many_auth_failures")
                assert 1 <= int(r.headers["retry-after"]) <= 30
                assert body["detail"]["limit"] == 3 and body["detail"]["window_s"] == 30
            # a valid key from the same address is never limited, nor counted
            for _ in range(5):
                assert c.get("/v1/jobs", headers=here).status_code == 200
            assert bad.get("/healthz", headers=here).status_code == 200  # needs no key
            # another address has its own count
            assert_error(bad.get("/v1/jobs", headers=there), 401, "unauthorized")
        r = redis.Redis.from_url(redis_url, decode_responses=True)
        assert int(r.get(Keys().auth_failures("203.0.113.7")) or 0) == 5
        assert 0 < r.ttl(Keys().auth_failures("203.0.113.7")) <= 30
        assert int(r.get(Keys().auth_failures("198.51.100.9")) or 0) == 1
        r.close()
        ws_url = stack.api.url.replace("http", "ws") + "/v1/jobs/x/events"
        with connect(ws_url, additional_headers=here) as ws, pytest.raises(ConnectionClosedError):
            ws.recv(5)
        assert ws.close_code == 4429
    finally:
        stack.close()


def test_failed_authentication_limit_off(redis_url: str, tmp_path: Path) -> None:
    stack = Stack(redis_url, tmp_path / "data", auth_fail_limit=0)
    try:
        with stack.client("not-a-key") as bad:
            for _ in range(5):
                assert_error(bad.get("/v1/jobs"), 401, "unauthorized")
        r = redis.Redis.from_url(redis_url)
        assert not r.keys(Keys().auth_failures("*"))
        r.close()
    finally:
        stack.close()


def test_a_multipart_body_without_its_closing_boundary_is_refused(
    stack: Stack, videos: dict[str, Path]
) -> None:
    boundary = "dm4d-test-boundary"
    body = (
        f"--{boundary}\r\nContent-Disposition: form-data; name=options\r\n\r\n{{}}\r\n"
        f"--{boundary}\r\nContent-Disposition: form-data; name=video; filename=clip.mp4\r\n"
        "Content-Type: video/mp4\r\n\r\n"
    ).encode() + videos["good"].read_bytes()
    headers = {"Content-Type": f"multipart/form-data; boundary={boundary}"}
    with stack.client() as c:
        for cut in (body, body + b"\r\n", body + f"\r\n--{boundary}".encode()):
            r = c.post("/v1/jobs", content=cut, headers=headers)
            assert_error(r, 400, "invalid_request")
            assert "closing boundary" in r.json()["message"]
        assert c.get("/v1/jobs").json()["items"] == []
        whole = body + f"\r\n--{boundary}--\r\n".encode()
        assert c.post("/v1/jobs", content=whole, headers=headers).status_code == 201
    assert len(list((stack.data_dir / "jobs").iterdir())) == 1  # the refused left nothing

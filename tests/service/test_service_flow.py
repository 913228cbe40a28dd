"""Acceptance tests against a real redis-server, the API and real worker processes
(stub stages): upload -> events -> succeeded -> download; late and reconnecting event
clients; crash recovery; cancel; graceful shutdown."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import httpx
import pytest
from svc_stack import ALICE, BOB, Stack, alive, post_video
from websockets.exceptions import ConnectionClosedOK
from websockets.sync.client import connect

pytestmark = pytest.mark.redis
TERMINAL = {"succeeded", "failed", "canceled"}
WS_RECV_TIMEOUT_S = 60.0


def create(stack: Stack, video: Path, **options: Any) -> dict[str, Any]:
    with stack.client() as c:
        r = post_video(c, video, **options)
    assert r.status_code == 201, r.text
    return r.json()


def wait_for(stack: Stack, job_id: str, pred: Any, timeout: float = 30.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    with stack.client() as c:
        while True:
            job = c.get(f"/v1/jobs/{job_id}").json()
            if pred(job):
                return job
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out; job is {job}\n{stack.logs()}")
            time.sleep(0.05)


def history(stack: Stack, job_id: str) -> list[dict[str, Any]]:
    with stack.client() as c:
        return c.get(f"/v1/jobs/{job_id}/events/history", params={"limit": 1000}).json()["items"]


def ws_url(stack: Stack, job_id: str, after: str = "0-0") -> str:
    return f"ws://127.0.0.1:{stack.api.port}/v1/jobs/{job_id}/events?after={after}"


def ws_events(
    stack: Stack, job_id: str, after: str = "0-0", limit: int | None = None
) -> list[dict]:
    out = []
    with connect(
        ws_url(stack, job_id, after), additional_headers={"Authorization": f"Bearer {ALICE}"}
    ) as ws:
        while limit is None or len(out) < limit:
            try:
                raw = ws.recv(timeout=WS_RECV_TIMEOUT_S)  # a lost event fails, never hangs
            except ConnectionClosedOK:
                break
            out.append(json.loads(raw))
    return out


def stream_key(eid: str) -> tuple[int, int]:
    ms, seq = eid.split("-")
    return int(ms), int(seq)


def trace(stack: Stack, job_id: str, stage: str) -> list[tuple[int, float, int]]:
    path = stack.data_dir / "jobs" / job_id / "stub-trace" / f"{stage}.log"
    rows = []
    for line in path.read_text().splitlines():
        pid, t, step = line.split()
        rows.append((int(pid), float(t), int(step)))
    return rows


def intervals_by_pid(rows: list[tuple[int, float, int]]) -> dict[int, tuple[float, float]]:
    spans: dict[int, list[float]] = defaultdict(list)
    for pid, t, _ in rows:
        spans[pid].append(t)
    return {pid: (min(ts), max(ts)) for pid, ts in spans.items()}


def test_upload_events_succeeded_download(stack: Stack, videos: dict[str, Path]) -> None:
    stack.start_worker()
    job = create(stack, videos["good"], refine_steps=4, dynamic_steps=6)
    # the worker is already running, so it may have picked the job up before the reply
    assert job["state"] in ("queued", "running") and job["input"]["frames"] == 12
    events = ws_events(stack, job["id"])  # live from the start until the server closes
    types = [e["type"] for e in events]
    assert events[-1]["type"] == "status" and events[-1]["state"] == "succeeded"
    assert [e["stage"] for e in events if e["type"] == "stage_finished"] == [
        "preprocess",
        "coarse",
        "refine",
        "tracks",
        "dynamic",
        "export",
    ]
    assert "progress" in types and "artifact" in types
    ids = [stream_key(e["id"]) for e in events]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    assert [e["id"] for e in events] == [e["id"] for e in history(stack, job["id"])]

    with stack.client() as c:
        final = c.get(f"/v1/jobs/{job['id']}").json()
        assert final["state"] == "succeeded" and final["progress"] == 1.0
        names = {a["name"]: a for a in final["artifacts"]}
        assert "export/result.usdc" in names and "preprocess/manifest.json" not in names
        r = c.get(names["export/result.usdc"]["url"])
        assert r.status_code == 200 and r.headers["accept-ranges"] == "bytes"
        body = r.content
        assert len(body) == names["export/result.usdc"]["size_bytes"]
        part = c.get(names["export/result.usdc"]["url"], headers={"Range": "bytes=10-109"})
        assert part.status_code == 206 and part.content == body[10:110]
        assert part.headers["content-range"] == f"bytes 10-109/{len(body)}"
    out = stack.data_dir.parent / "result.usdc"
    out.write_bytes(body)
    from pxr import Usd

    usd = Usd.Stage.Open(str(out))
    assert usd.GetDefaultPrim().GetPath().pathString == "/Result"
    assert usd.GetPrimAtPath("/Result/Mesh").IsValid()


def test_late_client_and_reconnect_see_every_event_once(
    stack: Stack, videos: dict[str, Path]
) -> None:
    stack.start_worker()
    job = create(stack, videos["good"], refine_steps=3, dynamic_steps=40)
    jid = job["id"]
    wait_for(
        stack,
        jid,
        lambda j: j["stage"] == "dynamic" and (j["stage_progress"] or {}).get("step", 0) > 3,
    )
    # reconnect mid-run: read a few events, drop the connection, resume with after=<last id>
    first = ws_events(stack, jid, limit=6)
    time.sleep(0.3)
    second = ws_events(stack, jid, after=first[-1]["id"])
    combined = [e["id"] for e in first + second]
    assert len(combined) == len(set(combined)), "duplicates after reconnect"
    full = [e["id"] for e in history(stack, jid)]
    assert combined == full, "gap or reordering after reconnect"
    assert second[-1]["type"] == "status" and second[-1]["state"] == "succeeded"
    # a client that arrives after the end receives the whole history, then the close
    late = ws_events(stack, jid)
    assert [e["id"] for e in late] == full
    # ... and one that already has everything is closed at once
    t0 = time.monotonic()
    assert ws_events(stack, jid, after=full[-1]) == []
    assert time.monotonic() - t0 < 2.0
    # SSE replays from Last-Event-ID the same way
    mid = full[len(full) // 2]
    got = []
    with httpx.Client(base_url=stack.api.url, timeout=10) as c:
        with c.stream(
            "GET",
            f"/v1/jobs/{jid}/events/sse",
            headers={"Authorization": f"Bearer {ALICE}", "Last-Event-ID": mid},
        ) as r:
            assert r.headers["content-type"].startswith("text/event-stream")
            for line in r.iter_lines():
                if line.startswith("id: "):
                    got.append(line[4:])
    assert got == full[full.index(mid) + 1 :]


def test_crash_resumes_from_checkpoint_without_double_execution(
    stack: Stack, videos: dict[str, Path]
) -> None:
    stack.start_reaper()
    worker_a = stack.start_worker()
    job = create(stack, videos["good"], refine_steps=3, dynamic_steps=60, checkpoint_every=5)
    jid = job["id"]
    wait_for(
        stack,
        jid,
        lambda j: j["stage"] == "dynamic" and (j["stage_progress"] or {}).get("step", 0) >= 12,
    )
    stack.kill_group(worker_a)  # SIGKILL the worker's process group (the horse has its own)
    t_kill = time.time()
    horse_pids = {pid for pid, _, _ in trace(stack, jid, "dynamic")}
    time.sleep(0.5)
    for pid in horse_pids:  # the work-horse died with its parent (PR_SET_PDEATHSIG)
        assert not alive(pid)
    stack.start_worker()
    final = wait_for(stack, jid, lambda j: j["state"] in TERMINAL, timeout=60)
    assert final["state"] == "succeeded", final
    events = history(stack, jid)
    retry = [e for e in events if e["type"] == "retrying"]
    assert len(retry) == 1, [e for e in events if e["type"] not in ("progress", "artifact")]
    assert retry[0]["stage"] == "dynamic" and retry[0]["attempt"] == 2
    assert retry[0]["reason"] == "worker_lost"
    assert retry[0]["resumed_from_step"] >= 10 and retry[0]["resumed_from_step"] % 5 == 0
    t_retry = time.mktime(time.strptime(retry[0]["time"][:19], "%Y-%m-%dT%H:%M:%S")) - time.timezone
    assert t_retry - t_kill < 12.0, "the stage of the dead worker was not retried quickly"
    starts = [e for e in events if e["type"] == "stage_started" and e["stage"] == "dynamic"]
    assert [s["resumed_from_step"] for s in starts] == [0, retry[0]["resumed_from_step"]]
    # the finished stages ran once, in one process each
    for stage in ("preprocess", "coarse", "refine"):
        assert len({pid for pid, _, _ in trace(stack, jid, stage)}) == 1
        assert [e["stage"] for e in events if e["type"] == "stage_started"].count(stage) == 1
    # the dynamic stage ran in two processes, never at the same time
    rows = trace(stack, jid, "dynamic")
    spans = sorted(intervals_by_pid(rows).values())
    assert len(spans) == 2 and spans[0][1] < spans[1][0]
    second_pid_steps = [s for pid, _, s in rows if pid not in horse_pids]
    assert second_pid_steps[0] == retry[0]["resumed_from_step"] and second_pid_steps[-1] == 59
    assert all(t < t_kill + 0.2 for pid, t, _ in rows if pid in horse_pids)


def test_cancel_mid_stage_frees_the_worker(stack: Stack, videos: dict[str, Path]) -> None:
    stack.start_worker()
    job = create(stack, videos["good"], refine_steps=3, dynamic_steps=2000)
    jid = job["id"]
    wait_for(
        stack,
        jid,
        lambda j: j["stage"] == "dynamic" and (j["stage_progress"] or {}).get("step", 0) > 2,
    )
    with stack.client() as c:
        r = c.post(f"/v1/jobs/{jid}/cancel")
        assert r.status_code == 202 and r.json()["cancel_requested"] is True
    t0 = time.monotonic()
    final = wait_for(stack, jid, lambda j: j["state"] in TERMINAL, timeout=10)
    assert final["state"] == "canceled" and time.monotonic() - t0 < 3.0
    events = history(stack, jid)
    assert events[-1]["type"] == "status" and events[-1]["state"] == "canceled"
    assert not any(e["type"] == "stage_started" and e["stage"] == "export" for e in events)
    # the same worker picks up the next job
    nxt = create(stack, videos["good"], refine_steps=2, dynamic_steps=2)
    done = wait_for(stack, nxt["id"], lambda j: j["state"] in TERMINAL, timeout=30)
    assert done["state"] == "succeeded"
    with stack.client() as c:
        assert c.post(f"/v1/jobs/{jid}/cancel").json()["state"] == "canceled"  # idempotent


def test_graceful_shutdown_checkpoints_and_requeues(stack: Stack, videos: dict[str, Path]) -> None:
    worker = stack.start_worker()
    job = create(stack, videos["good"], refine_steps=3, dynamic_steps=150, checkpoint_every=100)
    jid = job["id"]
    wait_for(
        stack,
        jid,
        lambda j: j["stage"] == "dynamic" and (j["stage_progress"] or {}).get("step", 0) >= 7,
    )
    os.kill(worker.pid, signal.SIGTERM)  # warm shutdown of the worker only
    try:
        assert worker.wait(15) == 0
    except subprocess.TimeoutExpired:
        os.kill(worker.pid, signal.SIGABRT)  # faulthandler dumps the stacks into the log
        time.sleep(1)
        raise AssertionError(f"worker did not stop\n{stack.logs()}") from None
    rec = wait_for(stack, jid, lambda j: True)
    assert rec["state"] == "running"
    stack.start_worker()
    final = wait_for(stack, jid, lambda j: j["state"] in TERMINAL, timeout=30)
    assert final["state"] == "succeeded"
    events = history(stack, jid)
    retry = [e for e in events if e["type"] == "retrying"]
    assert len(retry) == 1 and retry[0]["reason"] == "shutdown"
    # stopped at the next step and checkpointed there (not at a multiple of 100)
    assert 7 <= retry[0]["resumed_from_step"] < 100


def test_workers_show_a_job_id_to_its_owner_only(stack: Stack, videos: dict[str, Path]) -> None:
    stack.start_worker()
    jid = create(stack, videos["good"], refine_steps=3, dynamic_steps=2000)["id"]
    wait_for(stack, jid, lambda j: j["stage"] == "dynamic")
    with stack.client() as c:
        mine = c.get("/v1/workers").json()["items"]
    with stack.client(BOB) as c:
        theirs = c.get("/v1/workers").json()["items"]
    assert [w["current_job"] for w in mine] == [jid]
    assert [w["current_job"] for w in theirs] == [None]
    assert [w["name"] for w in theirs] == [w["name"] for w in mine]  # the rest is shown
    assert theirs[0]["state"] == mine[0]["state"] == "busy"
    with stack.client() as c:
        assert c.post(f"/v1/jobs/{jid}/cancel").status_code == 202
    wait_for(stack, jid, lambda j: j["state"] in TERMINAL, timeout=10)

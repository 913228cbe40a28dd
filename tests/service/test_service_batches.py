"""Batch evaluation jobs (``/v1/batches``) against a real redis-server, the API and real
worker processes (stub stages, whose evaluate stub writes metrics derived from the
options): create from a zipped dataset, items as ordinary jobs, the aggregate and report,
events, a worker killed mid-batch, cancel, delete, fairness to single jobs, per-key limits
and bad datasets."""

from __future__ import annotations

import csv
import io
import json
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis
from dm4d_stub_runner import stub_metric_values
from svc_stack import ALICE, BOB, Stack, post_video, write_video
from websockets.exceptions import ConnectionClosedOK
from websockets.sync.client import connect

from api_schema.batches import BatchRecord
from api_schema.store import Keys

pytestmark = pytest.mark.redis
TERMINAL = {"succeeded", "failed", "canceled"}
SKINNINGS = ["lbs", "dqs", "hybrid"]
# the stub runs refine and dynamic for their configured steps (hundreds by default)
FAST = {"refine_steps": 2, "dynamic_steps": 2}


# -- helpers -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def clips(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    """Two small, different mp4 clips (the items of a videos-layout dataset)."""
    d = tmp_path_factory.mktemp("clips")
    return {
        "walk": write_video(d / "walk.mp4", n=12).read_bytes(),
        "jump": write_video(d / "jump.mp4", n=10, w=48, h=48).read_bytes(),
    }


def make_zip(files: dict[str, bytes], wrapper: str | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in files.items():
            zf.writestr(f"{wrapper}/{name}" if wrapper else name, data)
    return buf.getvalue()


def videos_zip(clips: dict[str, bytes], names: list[str] | None = None) -> bytes:
    return make_zip({f"{n}.mp4": clips[n] for n in names or list(clips)}, wrapper="dataset")


def post_batch(c: httpx.Client, data: bytes, spec: dict[str, Any] | str | None) -> httpx.Response:
    form = {} if spec is None else {"spec": spec if isinstance(spec, str) else json.dumps(spec)}
    return c.post(
        "/v1/batches", files={"dataset": ("dataset.zip", data, "application/zip")}, data=form
    )


def create_batch(stack: Stack, data: bytes, spec: dict[str, Any]) -> dict[str, Any]:
    with stack.client() as c:
        r = post_batch(c, data, spec)
    assert r.status_code == 201, r.text
    assert r.headers["location"] == f"/v1/batches/{r.json()['id']}"
    return dict(r.json())


def wait_batch(stack: Stack, batch_id: str, pred: Any, timeout: float = 60.0) -> dict[str, Any]:
    """The batch once ``pred(batch)`` holds (polled every 50 ms); fails after ``timeout``."""
    deadline = time.monotonic() + timeout
    with stack.client() as c:
        while True:
            b = c.get(f"/v1/batches/{batch_id}").json()
            if pred(b):
                return dict(b)
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out; batch is {b}\n{debug(stack, batch_id)}")
            time.sleep(0.05)


def debug(stack: Stack, batch_id: str) -> str:
    """The batch's Redis state and the process logs, for a failure message."""
    r = redis.Redis.from_url(stack.redis_url, decode_responses=True)
    k = Keys()
    try:
        state = {
            "record": r.hgetall(k.batch(batch_id)),
            "active": r.smembers(k.batch_active(batch_id)),
            "guard": r.get(k.batch_aggregate(batch_id)),
            "open": r.smembers(k.open_batches()),
        }
    finally:
        r.close()
    return f"{state}\n{stack.logs()}"


def reported(b: dict[str, Any]) -> bool:
    return b.get("report") is not None


def assert_error(r: httpx.Response, status: int, code: str) -> dict[str, Any]:
    assert r.status_code == status, (r.status_code, r.text)
    body = dict(r.json())
    assert body["code"] == code and body["message"], body
    return body


def record(stack: Stack, batch_id: str) -> BatchRecord:
    """The batch record as stored in Redis (fields the API does not show)."""
    r = redis.Redis.from_url(stack.redis_url, decode_responses=True)
    try:
        raw: Any = r.hgetall(Keys().batch(batch_id))
    finally:
        r.close()
    assert raw, f"no batch {batch_id} in Redis"
    return BatchRecord.from_hash(raw)


def stream(stack: Stack, batch_id: str) -> list[dict[str, Any]]:
    """Every event of the batch's stream, from Redis (id added)."""
    r = redis.Redis.from_url(stack.redis_url, decode_responses=True)
    try:
        entries: Any = r.xrange(Keys().batch_events(batch_id))
    finally:
        r.close()
    return [{**json.loads(f["data"]), "id": eid} for eid, f in entries]


def redis_keys(stack: Stack, pattern: str) -> list[str]:
    r = redis.Redis.from_url(stack.redis_url, decode_responses=True)
    try:
        return sorted(str(k) for k in r.scan_iter(pattern))
    finally:
        r.close()


def sse_events(
    stack: Stack, batch_id: str, after: str | None = None, timeout: float = 60.0
) -> list[dict[str, Any]]:
    """The batch's SSE stream until the server ends it (``after``: Last-Event-ID)."""
    headers = {"Authorization": f"Bearer {ALICE}"}
    if after:
        headers["Last-Event-ID"] = after
    out: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout  # keep-alives come every events_block_ms
    with httpx.Client(base_url=stack.api.url, timeout=timeout) as c:
        with c.stream("GET", f"/v1/batches/{batch_id}/events/sse", headers=headers) as r:
            assert r.status_code == 200, r.read()
            assert r.headers["content-type"].startswith("text/event-stream")
            eid = etype = None
            for line in r.iter_lines():
                assert time.monotonic() < deadline, f"the stream did not end: {out[-3:]}"
                if line.startswith("id: "):
                    eid = line[4:]
                elif line.startswith("event: "):
                    etype = line[7:]
                elif line.startswith("data: "):
                    ev = json.loads(line[6:])
                    assert ev["id"] == eid and ev["type"] == etype, (ev, eid, etype)
                    out.append(ev)
    return out


def ws_events(stack: Stack, batch_id: str, after: str = "0-0") -> list[dict[str, Any]]:
    url = f"ws://127.0.0.1:{stack.api.port}/v1/batches/{batch_id}/events?after={after}"
    out = []
    with connect(
        url, additional_headers={"Authorization": f"Bearer {ALICE}"}, open_timeout=10
    ) as ws:
        while True:
            try:
                raw = ws.recv(timeout=30)
            except ConnectionClosedOK:  # 1000 after the final event
                break
            out.append(json.loads(raw))
    return out


def running_stages(c: httpx.Client, batch_id: str) -> list[dict[str, Any]]:
    """The batch's item jobs whose stage is executing now (mid-steps)."""
    jobs = c.get("/v1/jobs", params={"batch_id": batch_id, "limit": 100}).json()["items"]
    return [
        j
        for j in jobs
        if j["state"] == "running"
        and j["stage_progress"]
        and j["stage_progress"]["step"] < j["stage_progress"]["total"]
    ]


def trace_starts(stack: Stack, job_id: str) -> dict[str, float]:
    """stage -> the time of its first executed step (the stub's trace)."""
    out = {}
    for path in (stack.data_dir / "jobs" / job_id / "stub-trace").glob("*.log"):
        lines = path.read_text().splitlines()
        if lines:
            out[path.stem] = float(lines[0].split()[1])
    return out


def left_behind(stack: Stack) -> dict[str, Any]:
    """What a refused create might have left: jobs and batches (API and Redis) and files."""
    jobs_dir, batches_dir = stack.data_dir / "jobs", stack.data_dir / "batches"
    with stack.client() as c:
        return {
            "jobs": c.get("/v1/jobs").json()["items"],
            "batches": c.get("/v1/batches").json()["items"],
            "job_keys": redis_keys(stack, "dm4d:job:*"),
            "batch_keys": redis_keys(stack, "dm4d:batch*"),
            "job_dirs": sorted(p.name for p in jobs_dir.iterdir()) if jobs_dir.exists() else [],
            "batch_dirs": (
                sorted(p.name for p in batches_dir.iterdir()) if batches_dir.exists() else []
            ),
        }


NOTHING: dict[str, Any] = {
    k: [] for k in ("jobs", "batches", "job_keys", "batch_keys", "job_dirs", "batch_dirs")
}


@pytest.fixture
def big_stack(redis_url: str, tmp_path: Path) -> Iterator[Stack]:
    """A stack whose key may hold many active jobs (every batch item counts), with a
    reaper running (as every deployment has)."""
    s = Stack(redis_url, tmp_path / "data", max_active_jobs_per_key=40, max_batch_items=40)
    s.start_reaper()
    yield s
    s.close()


# -- 1. create, items, aggregate, report, list, ownership ---------------------------------
def test_batch_of_a_videos_dataset_runs_every_variant_and_reports(
    big_stack: Stack, clips: dict[str, bytes]
) -> None:
    stack = big_stack
    stack.start_worker()
    stack.start_worker()
    spec = {"name": "skinning ablation", "options": FAST, "vary": {"skinning": SKINNINGS}}
    b = create_batch(stack, videos_zip(clips), spec)
    bid = b["id"]
    assert b["layout"] == "videos" and b["name"] == "skinning ablation"
    assert b["vary"] == {"dynamic.skinning": SKINNINGS}
    assert b["state"] in ("queued", "running") and b["report"] is None and b["aggregate"] is None
    # items = dataset items x variants, in order (first dataset item, every variant, ...)
    assert len(b["items"]) == 6
    assert [(it["item"], it["variant"]) for it in b["items"]] == [
        (name, {"dynamic.skinning": s}) for name in sorted(clips) for s in SKINNINGS
    ]
    job_ids = [it["job_id"] for it in b["items"]]
    assert len(set(job_ids)) == 6

    done = wait_batch(stack, bid, reported, timeout=90)
    assert done["state"] == "completed" and done["finished_at"] is not None
    assert [it["state"] for it in done["items"]] == ["succeeded"] * 6, done["items"]
    assert all(it["progress"] == 1.0 and it["error"] is None for it in done["items"])
    assert done["counts"] == {"succeeded": 6}

    # each item is an ordinary job: listed, with its batch and its variant in its options
    with stack.client() as c:
        listed = c.get("/v1/jobs", params={"limit": 100}).json()["items"]
        assert {j["id"] for j in listed} == set(job_ids)
        by_batch = c.get("/v1/jobs", params={"batch_id": bid, "limit": 100}).json()["items"]
        assert sorted(j["id"] for j in by_batch) == sorted(job_ids)
        for it in done["items"]:
            job = c.get(f"/v1/jobs/{it['job_id']}").json()
            assert job["batch_id"] == bid and job["state"] == "succeeded"
            assert (
                job["options"]["settings"]["dynamic.skinning"] == it["variant"]["dynamic.skinning"]
            )
            assert job["stages"][-1] == "evaluate", job["stages"]
            assert job["input"]["frames"] == (12 if it["item"] == "walk" else 10)
            metrics = json.loads(
                (stack.data_dir / "jobs" / it["job_id"] / "evaluate" / "metrics.json").read_text()
            )
            want = stub_metric_values(it["variant"]["dynamic.skinning"])
            assert metrics["metrics"]["ref_psnr"] == pytest.approx(want["ref_psnr"])

    # the aggregate: means over all items and per variant, from the stub's numbers
    agg = done["aggregate"]
    assert agg["items"] == 6 and agg["items_with_metrics"] == 6
    per = {s: stub_metric_values(s) for s in SKINNINGS}
    for key in ("ref_psnr", "ref_ssim", "ref_mask_iou", "temporal_smoothness"):
        assert agg["metrics"][key] == pytest.approx(sum(p[key] for p in per.values()) / 3)
    assert agg["metrics"]["chamfer"] is None and agg["metrics"]["lpips"] is None
    assert [v["variant"] for v in agg["variants"]] == [{"dynamic.skinning": s} for s in SKINNINGS]
    for v in agg["variants"]:
        s = v["variant"]["dynamic.skinning"]
        assert v["items"] == 2 and v["succeeded"] == 2
        assert v["metrics"]["ref_psnr"] == pytest.approx(per[s]["ref_psnr"])
        assert v["metrics"]["ref_ssim"] == pytest.approx(per[s]["ref_ssim"])

    # the report files
    assert set(done["report"]) == {"json", "html", "csv"}
    with stack.client() as c:
        rj = c.get(done["report"]["json"])
        assert rj.status_code == 200 and rj.headers["content-type"].startswith("application/json")
        report = rj.json()
        assert report["batch"]["id"] == bid and report["counts"] == {"succeeded": 6}
        assert len(report["items"]) == 6
        assert [a["label"] for a in report["ablation"]] == [
            f"dynamic.skinning={s}" for s in SKINNINGS
        ]
        for a in report["ablation"]:
            s = a["variant"]["dynamic.skinning"]
            assert a["items"] == 2 and a["succeeded"] == 2
            assert a["metrics"]["ref_psnr"]["mean"] == pytest.approx(per[s]["ref_psnr"])
        assert report["best"]["ref_psnr"] == ["dynamic.skinning=hybrid"]
        assert report["best"]["temporal_smoothness"] == ["dynamic.skinning=hybrid"]
        rc = c.get(done["report"]["csv"])
        assert rc.status_code == 200 and rc.headers["content-type"].startswith("text/csv")
        rows = list(csv.DictReader(io.StringIO(rc.text)))
        assert len(rows) == 6
        assert sorted(r["job_id"] for r in rows) == sorted(job_ids)
        assert {r["state"] for r in rows} == {"succeeded"}
        rh = c.get(done["report"]["html"])
        assert rh.status_code == 200 and rh.headers["content-type"].startswith("text/html")
        assert "sandbox" in rh.headers["content-security-policy"]
        assert "skinning ablation" in rh.text and "<script src" not in rh.text
    ablation = (stack.data_dir / "batches" / bid / "report_ablation.csv").read_text()
    abl_rows = list(csv.DictReader(io.StringIO(ablation)))
    assert len(abl_rows) == 3, ablation

    # list: newest first, paginated with a cursor
    more = [
        create_batch(stack, videos_zip(clips, ["jump"]), {"name": f"extra {i}", "options": FAST})[
            "id"
        ]
        for i in range(2)
    ]
    with stack.client() as c:
        p1 = c.get("/v1/batches", params={"limit": 2}).json()
        assert [x["id"] for x in p1["items"]] == [more[1], more[0]]
        assert p1["next_cursor"] == more[0] and p1["next"].endswith(f"cursor={more[0]}")
        p2 = c.get("/v1/batches", params={"limit": 2, "cursor": p1["next_cursor"]}).json()
        assert [x["id"] for x in p2["items"]] == [bid] and p2["next_cursor"] is None
        assert len(p2["items"][0]["items"]) == 6
    for extra in more:
        assert wait_batch(stack, extra, reported)["state"] == "completed"

    # another key sees none of it
    with stack.client(BOB) as c:
        assert_error(c.get(f"/v1/batches/{bid}"), 404, "batch_not_found")
        assert_error(c.get(f"/v1/batches/{bid}/report.json"), 404, "batch_not_found")
        assert_error(c.post(f"/v1/batches/{bid}/cancel"), 404, "batch_not_found")
        assert_error(c.delete(f"/v1/batches/{bid}"), 404, "batch_not_found")
        assert c.get("/v1/batches").json()["items"] == []
        assert c.get("/v1/jobs", params={"batch_id": bid}).json()["items"] == []
        assert_error(c.get(f"/v1/jobs/{job_ids[0]}"), 404, "job_not_found")
        r = c.get(f"/v1/batches/{bid}/events/sse")
        assert_error(r, 404, "batch_not_found")
    # the aggregate ran once
    assert record(stack, bid).aggregate_runs == 1


def test_consistent4d_batch_places_frames_and_truth(big_stack: Stack, tmp_path: Path) -> None:
    """A Consistent4D-layout dataset (frame folders and test views): each item's input is
    its frames and its ground truth is placed beside it for the evaluate stage."""
    from dm4d_c4d_fixture import write_consistent4d

    root = tmp_path / "c4d"
    write_consistent4d(root, ("tube", "ring"), n_frames=3, resolution=32, supersample=1)
    files = {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}
    stack = big_stack
    stack.start_worker()
    b = create_batch(stack, make_zip(files, "c4d"), {"options": {**FAST, "seed": 3}})
    assert b["layout"] == "consistent4d"
    assert [(it["item"], it["variant"]) for it in b["items"]] == [("ring", {}), ("tube", {})]
    done = wait_batch(stack, b["id"], reported)
    assert done["state"] == "completed" and done["counts"] == {"succeeded": 2}
    assert done["aggregate"]["metrics"]["ref_psnr"] == pytest.approx(
        stub_metric_values("hybrid", 3)["ref_psnr"]
    )
    with stack.client() as c:
        for it in done["items"]:
            job = c.get(f"/v1/jobs/{it['job_id']}").json()
            assert job["input"]["kind"] == "frames" and job["input"]["frames"] == 3, job["input"]
            assert (job["input"]["width"], job["input"]["height"]) == (32, 32)
            job_dir = stack.data_dir / "jobs" / it["job_id"]
            frames = sorted(p.name for p in (job_dir / "input" / "frames").iterdir())
            assert frames == ["000000.png", "000001.png", "000002.png"]
            truth = json.loads((job_dir / "truth" / "truth.json").read_text())
            assert truth["layout"] == "consistent4d" and truth["item"] == it["item"]
            assert sorted(truth["views"]) == ["eval_0", "eval_1", "eval_2", "eval_3"]
            assert len(list((job_dir / "truth" / "views" / "eval_2").glob("*.png"))) == 3
    # the unpacked upload is gone; the batch folder holds the report
    assert not (stack.data_dir / "batches" / b["id"] / ".upload").exists()


# -- 2. events -----------------------------------------------------------------------------
def test_batch_events_sse_and_websocket_with_replay(
    big_stack: Stack, clips: dict[str, bytes]
) -> None:
    stack = big_stack
    stack.start_worker()
    b = create_batch(
        stack, videos_zip(clips, ["jump"]), {"options": FAST, "vary": {"seed": [1, 2]}}
    )
    bid, jobs = b["id"], {it["job_id"] for it in b["items"]}
    live = sse_events(stack, bid)  # from the start, live, until the server ends the stream
    final = live[-1]
    assert final["type"] == "batch_status" and final["final"] is True
    assert final["state"] == "completed" and set(final["report"]) == {"json", "html", "csv"}
    assert final["aggregate"]["items"] == 2
    assert final["aggregate"]["metrics"]["ref_psnr"] == pytest.approx(
        (stub_metric_values("hybrid", 1)["ref_psnr"] + stub_metric_values("hybrid", 2)["ref_psnr"])
        / 2
    )
    assert live[0]["type"] == "batch_status" and live[0]["state"] == "queued"
    assert not live[0]["final"]
    statuses = [e for e in live if e["type"] == "batch_status"]
    assert [e["final"] for e in statuses].count(True) == 1
    items = [e for e in live if e["type"] == "item"]
    for job_id in jobs:  # each item: running, then succeeded (an event per state change)
        states = [e["state"] for e in items if e["job_id"] == job_id]
        assert states == ["running", "succeeded"], states
        assert all(e["item"] == "jump" and e["batch_id"] == bid for e in items)
    ids = [tuple(map(int, e["id"].split("-"))) for e in live]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    assert [e["id"] for e in live] == [e["id"] for e in stream(stack, bid)]
    # replay: everything after a given id, then the end
    mid = live[len(live) // 2]["id"]
    assert [e["id"] for e in sse_events(stack, bid, after=mid)] == [
        e["id"] for e in live[len(live) // 2 + 1 :]
    ]
    with httpx.Client(base_url=stack.api.url, timeout=10) as c:  # ?after= as well
        r = c.get(
            f"/v1/batches/{bid}/events/sse",
            params={"after": live[-2]["id"]},
            headers={"Authorization": f"Bearer {ALICE}"},
        )
        assert [ln[4:] for ln in r.text.splitlines() if ln.startswith("id: ")] == [final["id"]]
    # a client that has everything is closed at once
    t0 = time.monotonic()
    assert sse_events(stack, bid, after=final["id"]) == []
    assert time.monotonic() - t0 < 2.0
    # the websocket gives the same events, and replays with ?after=
    assert [e["id"] for e in ws_events(stack, bid)] == [e["id"] for e in live]
    assert [e["id"] for e in ws_events(stack, bid, after=mid)] == [
        e["id"] for e in live[len(live) // 2 + 1 :]
    ]
    with httpx.Client(base_url=stack.api.url, timeout=10) as c:
        r = c.get(f"/v1/batches/{bid}/events/sse", headers={"Authorization": f"Bearer {BOB}"})
        assert_error(r, 404, "batch_not_found")


# -- 3. a worker killed mid-batch ----------------------------------------------------------
def test_worker_killed_mid_batch_all_items_succeed_and_aggregate_runs_once(
    big_stack: Stack, clips: dict[str, bytes]
) -> None:
    stack = big_stack
    worker_a = stack.start_worker()
    spec = {"options": {"refine_steps": 2, "dynamic_steps": 30, "checkpoint_every": 5},
            "vary": {"skinning": SKINNINGS}}  # fmt: skip
    b = create_batch(stack, videos_zip(clips, ["walk"]), spec)
    bid = b["id"]
    with stack.client() as c:  # one item is in the middle of its dynamic stage
        deadline = time.monotonic() + 60
        while True:
            assert time.monotonic() < deadline, debug(stack, bid)
            now = running_stages(c, bid)
            if now and now[0]["stage"] == "dynamic" and 10 <= now[0]["stage_progress"]["step"] < 25:
                break
            time.sleep(0.02)
        victim = now[0]["id"]
        assert c.get(f"/v1/batches/{bid}").json()["report"] is None
    stack.kill_group(worker_a)  # SIGKILL its process group (the work-horse dies with it)
    t_kill = time.monotonic()
    stack.start_worker()
    done = wait_batch(stack, bid, reported, timeout=60)
    took = time.monotonic() - t_kill
    assert done["state"] == "completed"
    assert [it["state"] for it in done["items"]] == ["succeeded"] * 3
    assert done["aggregate"]["items_with_metrics"] == 3
    # the dead worker's stage was retried (a worker_lost retry), and only that one
    with stack.client() as c:
        retried = []
        for it in done["items"]:
            hist = c.get(f"/v1/jobs/{it['job_id']}/events/history", params={"limit": 1000})
            retried += [e for e in hist.json()["items"] if e["type"] == "retrying"]
    assert len(retried) == 1 and retried[0]["reason"] == "worker_lost", retried
    assert retried[0]["job_id"] == victim and retried[0]["stage"] == "dynamic"
    assert retried[0]["resumed_from_step"] >= 10 and retried[0]["resumed_from_step"] % 5 == 0
    # the aggregate ran once: one run committed, one final event, one report write
    rec = record(stack, bid)
    assert rec.aggregate_runs == 1 and rec.aggregate_tries == 1
    finals = [e for e in stream(stack, bid) if e["type"] == "batch_status" and e["final"]]
    assert len(finals) == 1 and finals[0]["state"] == "completed"
    assert rec.terminal_event_id == finals[0]["id"]
    time.sleep(2.5)  # two more maintenance passes (every 1 s) must not start another run
    rec = record(stack, bid)
    assert rec.aggregate_runs == 1 and rec.aggregate_tries == 1
    print(f"\nbatch finished {took:.1f} s after the kill")


@pytest.mark.slow
def test_worker_killed_in_the_aggregate_run_is_rerun_and_reports_once(
    big_stack: Stack, clips: dict[str, bytes]
) -> None:
    """The aggregate run's worker dies while writing the report: the maintenance loop
    re-claims the lost run, another worker writes the report, once."""
    stack = big_stack
    slow = stack.start_worker(
        DM4D_REPORT_WRITER="dm4d_stub_runner:slow_write_report", DM4D_STUB_REPORT_S="60"
    )
    b = create_batch(
        stack, videos_zip(clips, ["jump"]), {"options": FAST, "vary": {"seed": [1, 2]}}
    )
    bid = b["id"]
    folder = stack.data_dir / "batches" / bid
    deadline = time.monotonic() + 60
    while not list(folder.glob(".aggregate-started-*")):
        assert time.monotonic() < deadline, debug(stack, bid)
        time.sleep(0.05)
    assert record(stack, bid).aggregate_tries == 1
    stack.kill_group(slow)
    t_kill = time.monotonic()
    stack.start_worker()
    done = wait_batch(stack, bid, reported, timeout=60)
    took = time.monotonic() - t_kill
    assert done["state"] == "completed" and done["counts"] == {"succeeded": 2}
    assert done["aggregate"]["items_with_metrics"] == 2
    rec = record(stack, bid)
    assert rec.aggregate_tries == 2 and rec.aggregate_runs == 1
    finals = [e for e in stream(stack, bid) if e["type"] == "batch_status" and e["final"]]
    assert len(finals) == 1 and finals[0]["state"] == "completed"
    assert len(list(folder.glob(".aggregate-started-*"))) == 1  # the second run is not slow
    print(f"\nreport written {took:.1f} s after its first run's worker was killed")


def test_reaper_enqueues_a_stage_that_rq_left_ready(stack: Stack) -> None:
    """RQ leaves a dependent whose enqueue lost a race (two workers finishing stages of one
    queue at once: "Ready job ... changed while enqueueing; skipping for now") in the
    queue's ReadyJobRegistry until a worker's 10-minute maintenance; a batch (many chains
    on one queue) met it. The reaper enqueues such a stage within a tick or two."""
    from rq import Queue
    from rq.job import Job
    from rq.serializers import JSONSerializer

    conn = redis.Redis.from_url(stack.redis_url)
    try:
        q = Queue("dm4d-batch", connection=conn, serializer=JSONSerializer)
        job = Job.create(
            "worker.tasks.run_stage",
            args=("1a29c0000000000000000ab", "coarse"),
            connection=conn,
            serializer=JSONSerializer,
            origin=q.name,
            id="dm4d-1a29c0000000000000000ab-g1-coarse",
        )
        with conn.pipeline() as pipe:
            job.save(pipeline=pipe)
            q.ready_job_registry.register_jobs([job], pipe)
            pipe.execute()
        assert q.count == 0 and q.ready_job_registry.get_job_ids(cleanup=False) == [job.id]
        stack.start_reaper()
        deadline = time.monotonic() + 15
        while q.count == 0:
            assert time.monotonic() < deadline, stack.logs()
            time.sleep(0.05)
        assert q.get_job_ids() == [job.id] and q.ready_job_registry.get_job_ids(cleanup=False) == []
    finally:
        conn.close()


# -- 4. cancel -----------------------------------------------------------------------------
def test_cancel_a_running_batch_keeps_finished_items_and_reports_them(
    big_stack: Stack, clips: dict[str, bytes]
) -> None:
    stack = big_stack
    # a batch canceled before any worker runs: every item was pending and is canceled
    early = create_batch(
        stack, videos_zip(clips, ["jump"]), {"options": FAST, "vary": {"seed": [1, 2]}}
    )
    with stack.client() as c:
        r = c.post(f"/v1/batches/{early['id']}/cancel")
        assert r.status_code == 200, r.text
        assert r.json()["state"] == "canceled" and r.json()["cancel_requested"] is True
        assert [it["state"] for it in r.json()["items"]] == ["canceled", "canceled"]
        # no worker has run its aggregate yet: no report
        assert_error(c.get(f"/v1/batches/{early['id']}/report.csv"), 404, "report_not_found")
    stack.start_worker()
    stack.start_worker()
    # one slow variant (dynamic runs 1000 steps): the two fast ones finish beside it
    spec = {"options": {"refine_steps": 2}, "vary": {"dynamic_steps": [2, 3, 1000]}}
    b = create_batch(stack, videos_zip(clips, ["walk"]), spec)
    bid = b["id"]
    slow = b["items"][2]["job_id"]
    mid = wait_batch(
        stack, bid, lambda x: [it["state"] for it in x["items"]][:2] == ["succeeded"] * 2
    )
    assert mid["items"][2]["state"] == "running" and mid["items"][2]["stage"] == "dynamic"
    with stack.client() as c:
        assert_error(c.delete(f"/v1/batches/{bid}"), 409, "batch_active")
        r = c.post(f"/v1/batches/{bid}/cancel")
        assert r.status_code == 200, r.text
        assert r.json()["state"] == "canceled" and r.json()["cancel_requested"] is True
    t0 = time.monotonic()
    done = wait_batch(stack, bid, reported, timeout=30)
    assert time.monotonic() - t0 < 10
    assert done["state"] == "canceled" and done["finished_at"] is not None
    assert [it["state"] for it in done["items"]] == ["succeeded", "succeeded", "canceled"]
    assert done["counts"] == {"succeeded": 2, "canceled": 1}
    agg = done["aggregate"]
    assert agg["items"] == 3 and agg["items_with_metrics"] == 2
    assert [v["succeeded"] for v in agg["variants"]] == [1, 1, 0]
    assert agg["variants"][2]["metrics"]["ref_psnr"] is None
    assert agg["metrics"]["ref_psnr"] == pytest.approx(stub_metric_values("hybrid")["ref_psnr"])
    with stack.client() as c:
        report = c.get(done["report"]["json"]).json()
        assert report["counts"] == {"succeeded": 2, "canceled": 1}
        assert [f["job_id"] for f in report["failed"]] == [slow]
        rows = list(csv.DictReader(io.StringIO(c.get(done["report"]["csv"]).text)))
        assert sorted(r["state"] for r in rows) == ["canceled", "succeeded", "succeeded"]
        # the slow item stopped in dynamic and never exported
        job = c.get(f"/v1/jobs/{slow}").json()
        assert job["state"] == "canceled" and job["stage"] == "dynamic"
        assert not (stack.data_dir / "jobs" / slow / "export" / "manifest.json").exists()
        # canceling again is idempotent
        assert c.post(f"/v1/batches/{bid}/cancel").json()["state"] == "canceled"
    finals = [e for e in stream(stack, bid) if e["type"] == "batch_status" and e["final"]]
    assert len(finals) == 1 and finals[0]["state"] == "canceled"
    # the early one: canceled with nothing finished, its report written once a worker ran it
    early_done = wait_batch(stack, early["id"], reported, timeout=30)
    assert early_done["state"] == "canceled" and early_done["counts"] == {"canceled": 2}
    assert early_done["aggregate"]["items_with_metrics"] == 0
    assert record(stack, early["id"]).aggregate_runs == 1


# -- 5. delete -----------------------------------------------------------------------------
def test_delete_removes_the_batch_its_items_and_files(
    big_stack: Stack, clips: dict[str, bytes]
) -> None:
    stack = big_stack
    stack.start_worker()
    b = create_batch(stack, videos_zip(clips), {"options": FAST})
    bid, job_ids = b["id"], [it["job_id"] for it in b["items"]]
    assert len(job_ids) == 2
    wait_batch(stack, bid, reported)
    jobs_dir, batch_dir = stack.data_dir / "jobs", stack.data_dir / "batches" / bid
    assert (batch_dir / "report.json").is_file()
    assert all((jobs_dir / j / "evaluate" / "metrics.json").is_file() for j in job_ids)
    with stack.client() as c:
        # an item is deleted with its batch, not on its own
        assert_error(c.delete(f"/v1/jobs/{job_ids[0]}"), 409, "part_of_batch")
        assert c.delete(f"/v1/batches/{bid}").status_code == 204
        assert_error(c.get(f"/v1/batches/{bid}"), 404, "batch_not_found")
        assert_error(c.get(f"/v1/batches/{bid}/report.csv"), 404, "batch_not_found")
        assert_error(c.delete(f"/v1/batches/{bid}"), 404, "batch_not_found")
        for j in job_ids:
            assert_error(c.get(f"/v1/jobs/{j}"), 404, "job_not_found")
        assert c.get("/v1/jobs").json()["items"] == []
        assert c.get("/v1/batches").json()["items"] == []
    assert not batch_dir.exists()
    assert not any((jobs_dir / j).exists() for j in job_ids)
    assert redis_keys(stack, f"dm4d:batch:{bid}*") == []
    assert [k for k in redis_keys(stack, "dm4d:job:*") if any(j in k for j in job_ids)] == []


# -- 6. fairness -----------------------------------------------------------------------------
def test_a_single_job_behind_a_big_batch_starts_within_one_stage_time(
    redis_url: str, tmp_path: Path, clips: dict[str, bytes], videos: dict[str, Path]
) -> None:
    """The issue's measure: with ONE worker busy on a 20-item batch, a single job submitted
    mid-stage starts when that batch stage ends (within one stage time), and no other batch
    stage runs before the single job has finished."""
    steps, step_s = 10, 0.2  # 0.2 s steps: a margin for a busy machine
    stage_s = steps * step_s  # every stage of the batch's items: refine/dynamic too
    stack = Stack(redis_url, tmp_path / "data", max_active_jobs_per_key=40, max_batch_items=40)
    try:
        stack.env.update({"DM4D_STUB_STEPS": str(steps), "DM4D_STUB_STEP_S": str(step_s)})
        stack.start_reaper()
        stack.start_worker()  # ONE worker
        opts = {"refine_steps": steps, "dynamic_steps": steps}
        b = create_batch(
            stack, videos_zip(clips), {"options": opts, "vary": {"seed": list(range(10))}}
        )
        assert len(b["items"]) == 20
        batch_jobs = [it["job_id"] for it in b["items"]]
        with stack.client() as c:
            # a batch stage past its first steps (not the first one: the worker is warm)
            deadline = time.monotonic() + 30
            while True:
                assert time.monotonic() < deadline, stack.logs()
                running = running_stages(c, b["id"])  # one worker: one at most
                sp = running[0]["stage_progress"] if len(running) == 1 else None
                if sp and sp["total"] == steps and 6 <= sp["step"] <= 8:
                    if sum(len(trace_starts(stack, j)) for j in batch_jobs) >= 2:
                        break
                time.sleep(0.02)
            left_s = (steps - sp["step"]) * step_s  # what the running batch stage has left
            t_submit = time.time()
            r = post_video(c, videos["good"], **FAST)
            assert r.status_code == 201, r.text
            single = r.json()["id"]
            deadline = time.monotonic() + 60
            while c.get(f"/v1/jobs/{single}").json()["state"] not in TERMINAL:
                assert time.monotonic() < deadline, stack.logs()
                time.sleep(0.05)
            assert c.get(f"/v1/jobs/{single}").json()["state"] == "succeeded"
        starts = trace_starts(stack, single)
        wait = starts["preprocess"] - step_s - t_submit  # its first step ends step_s in
        t_done = max(starts.values())
        # no batch stage started while the single job was waiting or running
        batch_starts = sorted(t for j in batch_jobs for t in trace_starts(stack, j).values())
        during = [t for t in batch_starts if t_submit < t - step_s < t_done]
        print(
            f"\nfairness: the single job started {wait:.2f} s after its submission behind a "
            f"20-item batch (ONE worker; stage time {stage_s:.2f} s = {steps} steps x {step_s} s;"
            f" the running batch stage had ~{left_s:.2f} s left); {len(during)} batch stages "
            "started while it waited or ran"
        )
        assert 0 <= wait < stage_s, (wait, stage_s)
        assert during == [], during
        with stack.client() as c:
            assert c.post(f"/v1/batches/{b['id']}/cancel").status_code == 200
    finally:
        stack.close()


# -- 7. per-key limits -----------------------------------------------------------------------
def test_batch_over_the_key_limits_is_refused_and_leaves_nothing(
    redis_url: str, tmp_path: Path, clips: dict[str, bytes], videos: dict[str, Path]
) -> None:
    stack = Stack(redis_url, tmp_path / "data", max_active_jobs_per_key=4, max_batch_items=6)
    try:
        data = videos_zip(clips, ["walk"])
        with stack.client() as c:
            r = post_batch(c, data, {"options": FAST, "vary": {"seed": [1, 2, 3, 4, 5]}})
            body = assert_error(r, 429, "too_many_jobs")
            assert body["detail"]["items"] == 5 and body["detail"]["active"] == 0
            assert "retry-after" in r.headers
            assert left_behind(stack) == NOTHING
            r = post_batch(c, data, {"options": FAST, "vary": {"seed": list(range(7))}})
            body = assert_error(r, 413, "batch_too_large")
            assert body["detail"]["items"] == 7 and body["detail"]["max_items"] == 6
            assert left_behind(stack) == NOTHING
            # active jobs count: 2 single jobs + a 3-item batch is over 4
            for _ in range(2):
                assert post_video(c, videos["good"], **FAST).status_code == 201
            r = post_batch(c, data, {"options": FAST, "vary": {"seed": [1, 2, 3]}})
            body = assert_error(r, 429, "too_many_jobs")
            assert body["detail"]["items"] == 3 and body["detail"]["active"] == 2
            assert len(c.get("/v1/jobs").json()["items"]) == 2
            assert c.get("/v1/batches").json()["items"] == []
            # 2 items fit
            r = post_batch(c, data, {"options": FAST, "vary": {"seed": [1, 2]}})
            assert r.status_code == 201, r.text
            assert len(c.get("/v1/jobs").json()["items"]) == 4
    finally:
        stack.close()


# -- 8. bad datasets -------------------------------------------------------------------------
def test_bad_datasets_are_refused_naming_the_item_and_leave_nothing(
    stack: Stack, clips: dict[str, bytes], videos: dict[str, Path]
) -> None:
    good = clips["jump"]
    cases: list[tuple[bytes, int, str, str | None, list[str]]] = [
        # (zip, status, code, item, words the message must hold)
        (make_zip({"good.mp4": good, "broken.mp4": videos["truncated"].read_bytes()}, "ds"),
         422, "invalid_dataset", "broken", ["broken"]),
        (make_zip({"good.mp4": good, "hollow.mp4": b""}, "ds"),
         422, "invalid_dataset", "hollow", ["hollow", "empty"]),
        (make_zip({"good.mp4": good, "notes.mp4": videos["text"].read_bytes()}, "ds"),
         422, "invalid_dataset", "notes", ["notes"]),
        (make_zip({"good.mp4": good, "readme.txt": b"hello"}, "ds"),
         422, "invalid_dataset", None, ["readme.txt"]),
        (make_zip({"obj/input/0.png": b"not a png", "obj/eval_0/0.png": b"x"}, "ds"),
         422, "invalid_dataset", "obj", ["obj"]),
    ]  # fmt: skip
    with stack.client() as c:
        for data, status, code, item, words in cases:
            r = post_batch(c, data, {"options": FAST})
            body = assert_error(r, status, code)
            assert body["detail"]["item"] == item, body
            for w in words:
                assert w in body["message"], body
            assert left_behind(stack) == NOTHING, body
        # not a zip at all
        r = post_batch(c, b"this is not a zip archive\n" * 10, {"options": FAST})
        body = assert_error(r, 422, "invalid_dataset")
        assert "zip" in body["message"], body
        assert left_behind(stack) == NOTHING
        # a spec that is not JSON, and one that varies an unknown setting
        r = post_batch(c, make_zip({"good.mp4": good}), "{not json")
        assert_error(r, 422, "invalid_options")
        r = post_batch(c, make_zip({"good.mp4": good}), {"vary": {"no_such_knob": [1, 2]}})
        body = assert_error(r, 422, "invalid_options")
        assert "no_such_knob" in body["message"], body
        # no dataset part
        r = c.post("/v1/batches", data={"spec": "{}"}, files={"other": ("x.txt", b"x")})
        assert_error(r, 422, "invalid_dataset")
        assert left_behind(stack) == NOTHING

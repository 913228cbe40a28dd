"""Service benchmark: N concurrent clients creating jobs and polling them, event
fan-out to many websocket clients, and artifact transfers through the local folder store
and the S3 one. Prints tables and JSON.

Starts its own private redis-server, the API (``dm4d api`` in a subprocess, as deployed)
and, with ``--workers``, stub-stage workers. No pipeline work is timed: this measures
the HTTP/Redis path. The artifact part starts a real S3 server (moto's, from the dev
extra) on 127.0.0.1 and, per backend, an API on it: it times the store's upload and
download of one ``--artifact-mb`` file (multipart for S3), then streams that file as a
job's output through the API, reading the API process's peak RSS (``VmHWM``) before and
after, so flat memory shows as an unchanged peak (``--artifact-mb 1024`` for 1 GB).

    .venv/bin/python bench/service.py --clients 8 --jobs 4 --polls 20 --fanout 50
    .venv/bin/python bench/service.py --only-artifacts --artifact-mb 1024
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

# Run as a script, this file's folder comes first on sys.path and "service" would be this
# file instead of the package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

import httpx  # noqa: E402
import redis  # noqa: E402
import websockets  # noqa: E402

from api_schema import ArtifactPublic, LogEvent  # noqa: E402

SUPPORT = Path(__file__).resolve().parents[1] / "tests" / "support"  # the stub stage runner
sys.path.append(str(SUPPORT))  # ...and the S3 test server
from api_schema.blobstore import StoreSettings, file_sha256  # noqa: E402
from api_schema.store import Keys, utcnow  # noqa: E402
from service.embedded import RedisServer, free_port  # noqa: E402
from worker.store import WorkerStore  # noqa: E402

KEY = "bench-secret-key-0000000001"
DM4D = [
    sys.executable,
    "-c",
    "import sys; from pipeline.cli import main; sys.exit(main(sys.argv[1:]))",
]


def make_video(path: Path) -> Path:
    import av
    import numpy as np

    c = av.open(str(path), "w")
    s = c.add_stream("libx264", rate=12)
    s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
    for i in range(12):
        img = np.full((48, 64, 3), 255, np.uint8)
        img[10:30, 10 + i : 30 + i] = (200, 60, 40)
        for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
            c.mux(p)
    for p in s.encode():
        c.mux(p)
    c.close()
    return path


def pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def summary(name: str, lat: list[float], wall: float) -> dict[str, Any]:
    return {
        "name": name,
        "n": len(lat),
        "rps": len(lat) / wall if wall > 0 else float("nan"),
        "p50_ms": 1000 * pct(lat, 0.50),
        "p99_ms": 1000 * pct(lat, 0.99),
        "mean_ms": 1000 * statistics.fmean(lat) if lat else float("nan"),
    }


async def create_and_poll(
    url: str, video: bytes, clients: int, jobs: int, polls: int
) -> tuple[dict, dict]:
    create_lat: list[float] = []
    get_lat: list[float] = []
    headers = {"Authorization": f"Bearer {KEY}"}

    async def client(i: int, ac: httpx.AsyncClient) -> list[str]:
        ids = []
        for j in range(jobs):
            t0 = time.perf_counter()
            r = await ac.post(
                "/v1/jobs",
                files={"video": ("clip.mp4", video, "video/mp4")},
                data={"options": json.dumps({"name": f"c{i}-{j}"})},
            )
            create_lat.append(time.perf_counter() - t0)
            r.raise_for_status()
            ids.append(r.json()["id"])
        return ids

    async def poller(ids: list[str], ac: httpx.AsyncClient) -> None:
        for k in range(polls):
            t0 = time.perf_counter()
            r = await ac.get(f"/v1/jobs/{ids[k % len(ids)]}")
            get_lat.append(time.perf_counter() - t0)
            r.raise_for_status()

    limits = httpx.Limits(max_connections=clients * 2)
    async with httpx.AsyncClient(base_url=url, headers=headers, limits=limits, timeout=60) as ac:
        t0 = time.perf_counter()
        all_ids = await asyncio.gather(*(client(i, ac) for i in range(clients)))
        t_create = time.perf_counter() - t0
        t0 = time.perf_counter()
        await asyncio.gather(*(poller(ids, ac) for ids in all_ids))
        t_get = time.perf_counter() - t0
    return summary("create (multipart upload)", create_lat, t_create), summary(
        "get job", get_lat, t_get
    )


async def fanout(url: str, store: WorkerStore, job_id: str, n_clients: int, n_events: int) -> dict:
    ws_url = url.replace("http", "ws") + f"/v1/jobs/{job_id}/events"
    lat: list[float] = []
    ready = asyncio.Event()
    connected = 0

    async def listener() -> None:
        nonlocal connected
        async with websockets.connect(
            ws_url, additional_headers={"Authorization": f"Bearer {KEY}"}, max_queue=None
        ) as ws:
            first = json.loads(await ws.recv())  # the job's first (queued) event
            assert first["type"] == "status"
            connected += 1
            if connected == n_clients:
                ready.set()
            got = 0
            while got < n_events:
                ev = json.loads(await ws.recv())
                if ev["type"] == "log" and ev["message"].startswith("bench "):
                    sent = float(ev["message"].split()[1])
                    lat.append(time.time() - sent)
                    got += 1

    rec = store.get(job_id)
    assert rec is not None
    tasks = [asyncio.create_task(listener()) for _ in range(n_clients)]
    await asyncio.wait_for(ready.wait(), 60)
    t0 = time.perf_counter()
    for _ in range(n_events):
        await asyncio.to_thread(
            store.emit,
            rec,
            LogEvent(job_id=job_id, time=utcnow(), message=f"bench {time.time():.6f}"),
        )
        await asyncio.sleep(0.005)
    await asyncio.wait_for(asyncio.gather(*tasks), 120)
    wall = time.perf_counter() - t0
    out = summary(f"event fan-out ({n_clients} websockets)", lat, wall)
    out["deliveries_per_s"] = out.pop("rps")
    return out


def _peak_rss_mb(pid: int) -> float:
    """The process's peak resident set (``VmHWM``) in MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _wait_ready(url: str) -> None:
    deadline = time.monotonic() + 30
    while True:
        try:
            if httpx.get(f"{url}/readyz").status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError("API did not start")
        time.sleep(0.1)


def _random_file(path: Path, size_mb: int) -> Path:
    with path.open("wb") as fh:
        for _ in range(size_mb):
            fh.write(os.urandom(1024 * 1024))
    return path


def artifact_bench(tmp: Path, redis_url: str, env: dict[str, str], size_mb: int) -> list[dict]:
    """Per backend: the store's upload/download MB/s, then one output streamed through
    ``dm4d api`` (MB/s, the API's peak RSS before and after)."""
    from dm4d_s3_server import S3_ENV, S3Server

    s3 = S3Server(tmp / "moto.log")
    os.environ.update(S3_ENV)
    src = _random_file(tmp / "artifact.bin", size_mb)
    digest = file_sha256(src)
    rows = []
    try:
        bucket = s3.make_bucket("bench")
        video = make_video(tmp / "clip.mp4").read_bytes()
        store = WorkerStore(redis.Redis.from_url(redis_url, decode_responses=True), Keys())
        for backend in ("local", "s3"):
            data_dir = tmp / f"{backend}-api"
            # moto joins a multipart upload's parts in Python: a 1 GB CompleteMultipartUpload
            # takes longer than the default read timeout, and its retry fails
            benv = {**env, "DM4D_DATA_DIR": str(data_dir), "DM4D_S3_TIMEOUT_S": "600"}
            if backend == "s3":
                benv |= s3.env(bucket)
            settings = StoreSettings(
                artifact_store=benv.get("DM4D_ARTIFACT_STORE", ""),
                s3_endpoint_url=benv.get("DM4D_S3_ENDPOINT_URL"),
                s3_timeout_s=600,
            )
            blobs = settings.open_store(data_dir / "jobs")
            port = free_port()
            url = f"http://127.0.0.1:{port}"
            api = subprocess.Popen(
                [*DM4D, "api", "--port", str(port), "--log-level", "warning"], env=benv
            )
            try:
                _wait_ready(url)
                headers = {"Authorization": f"Bearer {KEY}"}
                job_id = httpx.post(
                    f"{url}/v1/jobs",
                    headers=headers,
                    files={"video": ("clip.mp4", video, "video/mp4")},
                ).json()["id"]
                key = f"{job_id}/export/result.usdc"
                t0 = time.perf_counter()
                blobs.put_file(key, src, digest)
                t_up = time.perf_counter() - t0
                t0 = time.perf_counter()
                blobs.get_file(key, tmp / f"back-{backend}.bin")
                t_down = time.perf_counter() - t0
                (tmp / f"back-{backend}.bin").unlink()
                store.add_artifact(
                    job_id,
                    ArtifactPublic(
                        name="export/result.usdc",
                        stage="export",
                        size_bytes=size_mb * 1024 * 1024,
                        media_type="model/vnd.usd",
                        url="",
                        sha256=digest,
                    ),
                )
                rss_before = _peak_rss_mb(api.pid)
                h = hashlib.sha256()
                t0 = time.perf_counter()
                with httpx.stream(
                    "GET", f"{url}/v1/jobs/{job_id}/outputs/usdc", headers=headers, timeout=600
                ) as r:
                    r.raise_for_status()
                    for chunk in r.iter_bytes(1024 * 1024):
                        h.update(chunk)
                t_api = time.perf_counter() - t0
                assert h.hexdigest() == digest, "the streamed bytes differ"
                rows.append(
                    {
                        "backend": backend,
                        "mb": size_mb,
                        "store_upload_mb_s": size_mb / t_up,
                        "store_download_mb_s": size_mb / t_down,
                        "api_stream_mb_s": size_mb / t_api,
                        "api_peak_rss_mb_before": rss_before,
                        "api_peak_rss_mb_after": _peak_rss_mb(api.pid),
                        # this process did the store's transfers (what a worker does)
                        "bench_peak_rss_mb": _peak_rss_mb(os.getpid()),
                    }
                )
            finally:
                api.send_signal(signal.SIGTERM)
                api.wait(30)
    finally:
        s3.stop()
    return rows


def print_artifacts(rows: list[dict]) -> None:
    print(
        f"\n{'artifact store':16s} {'MB':>6s} {'upload MB/s':>12s} {'download MB/s':>14s} "
        f"{'API stream MB/s':>16s} {'API peak RSS MB before -> after':>32s} "
        f"{'transfer peak RSS MB':>21s}"
    )
    for r in rows:
        rss = f"{r['api_peak_rss_mb_before']:.0f} -> {r['api_peak_rss_mb_after']:.0f}"
        print(
            f"{r['backend']:16s} {r['mb']:6d} {r['store_upload_mb_s']:12.1f} "
            f"{r['store_download_mb_s']:14.1f} {r['api_stream_mb_s']:16.1f} {rss:>32s} "
            f"{r['bench_peak_rss_mb']:21.0f}"
        )
    by = {r["backend"]: r for r in rows}
    if {"local", "s3"} <= set(by):
        for k in ("store_upload_mb_s", "store_download_mb_s", "api_stream_mb_s"):
            print(f"ratio s3/local {k}: {by['s3'][k] / by['local'][k]:.3f}")


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--clients", type=int, default=8, help="concurrent clients")
    ap.add_argument("--jobs", type=int, default=4, help="jobs created per client")
    ap.add_argument("--polls", type=int, default=25, help="GETs per client")
    ap.add_argument("--fanout", type=int, default=50, help="websocket clients on one job")
    ap.add_argument("--events", type=int, default=100, help="events published for fan-out")
    ap.add_argument("--workers", type=int, default=0, help="stub-stage workers to run meanwhile")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument(
        "--artifact-mb", type=int, default=32, help="artifact size (1024: the 1 GB run; 0: skip)"
    )
    ap.add_argument("--only-artifacts", action="store_true", help="run the artifact transfers only")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="dm4d-bench-"))
    srv = RedisServer(tmp / "redis", port=free_port()).start()
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {
        **os.environ,
        "REDIS_URL": srv.url,
        "DM4D_DATA_DIR": str(tmp / "data"),
        "DM4D_MODE": "development",
        "DM4D_API_KEYS": f"bench:{KEY}",
        "DM4D_MAX_ACTIVE_JOBS_PER_KEY": "100000",
        # the tests' stand-in runner (tests/support), loaded by dotted path
        "DM4D_STAGE_RUNNER": "dm4d_stub_runner:RUNNER",
        "PYTHONPATH": os.pathsep.join([str(SUPPORT), os.environ.get("PYTHONPATH", "")]),
        "DM4D_STUB_STEP_S": "0.001",
    }
    if args.only_artifacts:
        try:
            arts = artifact_bench(tmp, srv.url, env, args.artifact_mb)
        finally:
            srv.stop()
        print_artifacts(arts)
        print(json.dumps({"config": vars(args) | {"json": None}, "artifacts": arts}, indent=2))
        return 0
    procs = [
        subprocess.Popen([*DM4D, "api", "--port", str(port), "--log-level", "warning"], env=env)
    ]
    procs += [
        subprocess.Popen(
            [*DM4D, "worker"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        for _ in range(args.workers)
    ]
    try:
        _wait_ready(url)
        video = make_video(tmp / "clip.mp4").read_bytes()
        create, get = asyncio.run(create_and_poll(url, video, args.clients, args.jobs, args.polls))
        store = WorkerStore(redis.Redis.from_url(srv.url, decode_responses=True), Keys())
        job_id = httpx.post(
            f"{url}/v1/jobs",
            headers={"Authorization": f"Bearer {KEY}"},
            files={"video": ("clip.mp4", video, "video/mp4")},
        ).json()["id"]
        fan = asyncio.run(fanout(url, store, job_id, args.fanout, args.events))
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(30)
        procs = []
        arts = artifact_bench(tmp, srv.url, env, args.artifact_mb) if args.artifact_mb else []
    finally:
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(30)
        srv.stop()
    rows = [create, get, fan]
    print(f"{'benchmark':38s} {'n':>6s} {'req/s':>9s} {'p50 ms':>8s} {'p99 ms':>8s}")
    for r in rows:
        rate = r.get("rps", r.get("deliveries_per_s"))
        print(f"{r['name']:38s} {r['n']:6d} {rate:9.1f} {r['p50_ms']:8.2f} {r['p99_ms']:8.2f}")
    print_artifacts(arts)
    result = {
        "config": vars(args) | {"json": str(args.json) if args.json else None},
        "results": rows,
        "artifacts": arts,
        "machine": {"cpus": os.cpu_count()},
    }
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

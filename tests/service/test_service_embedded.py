"""``dm4d serve`` (private Redis + API + worker + reaper) and ``dm4d submit``, as a user
runs them; Redis persistence across restarts; no process outlives ``serve``."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from svc_stack import DM4D, SERVE_ENV, alive, descendants

from service.embedded import RedisServer, find_redis_server, free_port

pytestmark = pytest.mark.redis


def serve(data: Path, port: int) -> tuple[subprocess.Popen[str], str]:
    env = {k: v for k, v in os.environ.items() if k not in ("REDIS_URL", "DM4D_API_KEYS")}
    env.update(SERVE_ENV)
    proc = subprocess.Popen(
        [*DM4D, "serve", "--port", str(port), "--data-dir", str(data)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    key = None
    assert proc.stdout is not None
    deadline = time.monotonic() + 60
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        lines.append(line)
        if line.startswith("API key (development mode): "):
            key = line.split(": ", 1)[1].strip()
        if "press Ctrl-C" in line:
            break
        if not line and proc.poll() is not None:
            break
    assert key, "".join(lines)
    # a key that began with "-" made "--api-key KEY" a parse error (a flaky CI failure)
    assert all(c in "0123456789abcdef" for c in key) and len(key) == 48, key
    return proc, key


def test_serve_submit_and_stop_without_orphans(tmp_path: Path, videos: dict[str, Path]) -> None:
    if find_redis_server() is None:
        pytest.skip("needs a redis-server binary")
    data = tmp_path / "data"
    port = free_port()
    proc, key = serve(data, port)
    url = f"http://127.0.0.1:{port}"
    try:
        kids = descendants(proc.pid)
        assert len(kids) >= 4  # redis, api, worker, reaper
        # the children run with OpenCV's FFmpeg quiet (no "moov atom not found" chatter)
        py = [k for k in kids if b"redis" not in Path(f"/proc/{k}/cmdline").read_bytes()]
        envs = [Path(f"/proc/{k}/environ").read_bytes().split(b"\0") for k in py]
        assert len(envs) >= 3 and all(b"OPENCV_FFMPEG_LOGLEVEL=-8" in e for e in envs)
        out = tmp_path / "out"
        sub = subprocess.run(
            [
                *DM4D,
                "submit",
                str(videos["good"]),
                "--server",
                url,
                "--api-key",
                key,
                "--wait",
                "--out",
                str(out),
                "--set",
                "refine_steps=2",
                "--set",
                "dynamic_steps=4",
            ],
            capture_output=True,
            text=True,
            timeout=90,
        )
        assert sub.returncode == 0, sub.stdout + sub.stderr
        assert "succeeded" in sub.stderr and "downloaded" in sub.stdout
        from pxr import Usd

        stage = Usd.Stage.Open(str(out / "export" / "result.usdc"))
        assert stage.GetPrimAtPath("/Result/Mesh").IsValid()
        bad = subprocess.run(
            [*DM4D, "submit", str(videos["text"]), "--server", url, "--api-key", key],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert bad.returncode == 1 and "not_a_video" in bad.stderr
        assert bad.stderr.count("\n") == 1, bad.stderr  # one line, no traceback
        wrong = subprocess.run(
            [*DM4D, "submit", str(videos["good"]), "--server", url, "--api-key", "nope"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert wrong.returncode == 1 and "unauthorized" in wrong.stderr
        assert wrong.stderr.count("\n") == 1, wrong.stderr
        kids = descendants(proc.pid)
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        rc = proc.wait(60)
    assert rc == 0
    time.sleep(0.3)
    assert not [k for k in kids if alive(k)], "processes outlived dm4d serve"
    aof = list((data / "redis").glob("appendonly*"))
    assert aof, "redis ran without AOF persistence"
    # owner-only: the data folder, the logs (a log line can carry a request) and Redis's data
    import stat

    def mode(p: Path) -> int:
        return stat.S_IMODE(p.stat().st_mode)

    for folder in (data, data / "logs", data / "redis", *[p for p in aof if p.is_dir()]):
        assert mode(folder) == 0o700, (folder.name, oct(mode(folder)))
    files = [*(data / "logs").glob("*.log"), *(data / "redis").rglob("appendonly*")]
    files = [p for p in files if p.is_file()]
    assert len(files) >= 4 and all(mode(p) == 0o600 for p in files), [
        (p.name, oct(mode(p))) for p in files
    ]

    # SIGKILL serve: its children get SIGTERM from the kernel (parent-death signal) and go
    proc2, key2 = serve(data, port)
    try:
        import httpx

        jobs = httpx.get(f"{url}/v1/jobs", headers={"Authorization": f"Bearer {key2}"}).json()
        assert len(jobs["items"]) == 1 and jobs["items"][0]["state"] == "succeeded"  # persisted
        kids2 = descendants(proc2.pid)
    finally:
        proc2.kill()
        proc2.wait(10)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(alive(k) for k in kids2):
        time.sleep(0.1)
    assert not [k for k in kids2 if alive(k)], "children outlived a killed dm4d serve"


def test_redis_server_helper(tmp_path: Path) -> None:
    if find_redis_server() is None:
        pytest.skip("needs a redis-server binary")
    import redis

    with RedisServer(tmp_path / "r") as srv:
        assert srv.url.startswith("unix://")
        r = redis.Redis.from_url(srv.url)
        assert r.config_get("appendonly") == {"appendonly": "yes"}
        assert r.config_get("maxmemory-policy") == {"maxmemory-policy": "noeviction"}
        assert r.config_get("port") == {"port": "0"}  # no TCP listener
        r.set("k", "v")
        r.close()
    with RedisServer(tmp_path / "r") as srv:  # the AOF brings the data back
        assert redis.Redis.from_url(srv.url).get("k") == b"v"

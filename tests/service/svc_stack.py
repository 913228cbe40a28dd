"""Helpers of the service tests: the API on a free port (uvicorn in a thread), stub-stage
workers and the reaper as real subprocesses, small test videos."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
from dm4d_stub_runner import SPEC as STUB

from service.embedded import free_port

ALICE = "alice-secret-key-000001"
BOB = "bob-secret-key-0000002"
DM4D = [
    sys.executable,
    "-c",
    "import sys; from pipeline.cli import main; sys.exit(main(sys.argv[1:]))",
]


def write_video(path: Path, n: int = 12, w: int = 64, h: int = 48, fps: int = 12) -> Path:
    import av
    import numpy as np

    c = av.open(str(path), "w")
    s = c.add_stream("libx264", rate=fps)
    s.width, s.height, s.pix_fmt = w, h, "yuv420p"
    yy, xx = np.mgrid[0:h, 0:w]
    for i in range(n):
        img = np.full((h, w, 3), 255, np.uint8)
        cx, cy = w / 2 + 8 * np.cos(i / 3), h / 2
        img[(xx - cx) ** 2 + (yy - cy) ** 2 < (h / 4) ** 2] = (200, 60, 40)
        for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
            c.mux(p)
    for p in s.encode():
        c.mux(p)
    c.close()
    return path


class LiveApi:
    """The API app served by uvicorn in a background thread."""

    def __init__(self, settings: object) -> None:
        import uvicorn

        from service.app import create_app

        self.settings = settings
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.app = create_app(settings)  # type: ignore[arg-type]
        cfg = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning")
        self.server = uvicorn.Server(cfg)
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 10
        while not self.server.started:
            if time.monotonic() > deadline:
                raise TimeoutError("uvicorn did not start")
            time.sleep(0.01)

    def client(self, key: str | None = ALICE) -> httpx.Client:
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=30)

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)


class Stack:
    """Redis + API + worker/reaper processes sharing one data folder."""

    def __init__(self, redis_url: str, data_dir: Path, **overrides: object) -> None:
        from service.settings import ServiceSettings

        self.redis_url = redis_url
        self.data_dir = data_dir
        values: dict[str, object] = {
            "mode": "development",
            "redis_url": redis_url,
            "data_dir": data_dir,
            "api_keys": [f"alice:{ALICE}", f"bob:{BOB}"],
            "max_upload_bytes": 300_000,
            "max_input_frames": 200,
            "max_frames": 64,
            "max_active_jobs_per_key": 4,
            "retry_intervals": [0],
            "events_block_ms": 300,
        }
        values.update(overrides)
        self.settings = ServiceSettings(**values)  # type: ignore[arg-type]
        self.api = LiveApi(self.settings)
        self.procs: list[subprocess.Popen[bytes]] = []
        self.env = {
            **os.environ,
            "REDIS_URL": redis_url,
            "DM4D_DATA_DIR": str(data_dir),
            "DM4D_STAGE_RUNNER": STUB,
            "PYTHONFAULTHANDLER": "1",
            "DM4D_HEARTBEAT_S": "1",
            "DM4D_HEARTBEAT_GRACE_S": "3",
            "DM4D_WORKER_TTL": "6",
            "DM4D_LEASE_TTL_S": "2",
            "DM4D_PROGRESS_INTERVAL_S": "0.05",
            "DM4D_STOP_POLL_S": "0.05",
            "DM4D_REAPER_INTERVAL_S": "0.5",
            "DM4D_CANCEL_GRACE_S": "5",
            "DM4D_STUB_STEPS": "3",
            "DM4D_STUB_STEP_S": "0.03",
        }

    def client(self, key: str | None = ALICE) -> httpx.Client:
        return self.api.client(key)

    def start(
        self, *args: str, env: dict[str, str] | None = None, name: str = "w"
    ) -> subprocess.Popen[bytes]:
        log = (self.data_dir / f"{name}-{len(self.procs)}.log").open("ab")
        proc = subprocess.Popen(
            [*DM4D, "worker", *args],
            env={**self.env, **(env or {})},
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group, as a real deployment
        )
        log.close()
        self.procs.append(proc)
        return proc

    def start_worker(self, **env: str) -> subprocess.Popen[bytes]:
        return self.start(env=env, name="worker")

    def start_reaper(self) -> subprocess.Popen[bytes]:
        return self.start("--reaper", name="reaper")

    def kill_group(self, proc: subprocess.Popen[bytes], sig: int = signal.SIGKILL) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(10)

    def logs(self) -> str:
        return "\n".join(
            f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}"
            for p in sorted(self.data_dir.glob("*.log"))
        )

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
        self.api.stop()

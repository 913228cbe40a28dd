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
import warnings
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
        maintenance = getattr(self.app.state, "maintenance", None)
        if maintenance is not None:
            # first, so that its Redis lock is free for the next test whatever uvicorn does
            maintenance.stop()
            deadline = time.monotonic() + 5
            while not maintenance.closed and time.monotonic() < deadline:
                time.sleep(0.02)
        self.server.should_exit = True
        self.thread.join(10)
        if self.thread.is_alive():
            # a connection that never ends (a stream a client left open) holds a graceful
            # shutdown forever; the server's background work (the maintenance loop, which
            # holds a Redis lock) would go on into the next tests
            warnings.warn(
                f"uvicorn did not stop in 10 s ({os.environ.get('PYTEST_CURRENT_TEST')}); "
                "forcing it",
                stacklevel=2,
            )
            self.server.force_exit = True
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


# -- `dm4d serve` as a real process (the supervisor, embedded and soak tests) --------------
def _proc_stat(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def alive(pid: int) -> bool:
    """Running (not a zombie waiting for a reaper that may not exist in a container)."""
    try:
        return _proc_stat(pid)[0] not in ("Z", "X")
    except (FileNotFoundError, ProcessLookupError):
        return False


def _parents() -> dict[int, int]:
    out: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                out[int(d.name)] = int(_proc_stat(int(d.name))[1])
            except (OSError, IndexError, ValueError):
                continue
    return out


def children(pid: int) -> list[int]:
    """The live direct children of ``pid`` (from /proc)."""
    return [c for c, p in _parents().items() if p == pid and alive(c)]


def descendants(pid: int) -> set[int]:
    """Every process whose parent chain leads to ``pid`` (from /proc)."""
    parents = _parents()
    out: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {c for c, p in parents.items() if p in frontier} - out
        out |= frontier
    return out


def wait_job(c: httpx.Client, job_id: str, pred: object, timeout: float = 30.0) -> dict:
    """The job once ``pred(job)`` holds (polled every 50 ms); fails after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        job = dict(c.get(f"/v1/jobs/{job_id}").json())
        if pred(job):  # type: ignore[operator]
            return job
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out; job is {job}")
        time.sleep(0.05)


def assert_waiting(c: httpx.Client, job_id: str, ran: str, waits: str) -> dict:
    """The job is running, ``ran`` is the last stage it ran and ``waits`` (its next stage,
    waiting in its queue) has produced nothing; the job."""
    job = dict(c.get(f"/v1/jobs/{job_id}").json())
    assert job["state"] == "running" and job["stage"] == ran, job
    assert not [a for a in job["artifacts"] if a["stage"] == waits], job
    return job


def gauge(text: str, name: str, queue: str) -> float:
    """The value of ``name{queue="..."}`` in a /metrics text."""
    import re

    m = re.search(rf'^{name}{{queue="{queue}"}} ([0-9.]+)$', text, re.M)
    assert m, text
    return float(m.group(1))


def post_video(c: httpx.Client, video: Path, **options: object) -> httpx.Response:
    """``POST /v1/jobs`` with ``video`` and the JSON ``options``."""
    import json

    return c.post(
        "/v1/jobs",
        files={"video": (video.name, video.read_bytes(), "video/mp4")},
        data={"options": json.dumps(options)},
    )


# the fast settings every `dm4d serve` of the tests runs with (stub stages, short beats)
SERVE_ENV = {
    "DM4D_STUB_STEP_S": "0.02",
    "DM4D_HEARTBEAT_S": "1",
    "DM4D_HEARTBEAT_GRACE_S": "3",
    "DM4D_REAPER_INTERVAL_S": "0.5",
    "DM4D_EVENTS_BLOCK_MS": "300",
    "DM4D_STAGE_RUNNER": STUB,
}


class ServeProcess:
    """A running ``dm4d serve`` (its own Redis) with the stub stages and ``SERVE_ENV``
    plus ``env``; its output goes to ``<data>/../serve.out``."""

    def __init__(self, data: Path, *, workers: int = 1, **env: str) -> None:
        import json

        self._json = json
        self.data = data
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        full = {k: v for k, v in os.environ.items() if k not in ("REDIS_URL", "DM4D_API_KEYS")}
        full.update(SERVE_ENV)
        full.update(env)
        data.mkdir(parents=True, exist_ok=True)
        self.out_path = data.parent / "serve.out"
        self.out = self.out_path.open("w+")
        argv = [*DM4D, "serve", "--port", str(self.port), "--data-dir", str(data)]
        self.proc = subprocess.Popen(
            [*argv, "--workers", str(workers)],
            env=full,
            stdout=self.out,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.key = ""
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and self.proc.poll() is None:
            text = self.output()
            if "press Ctrl-C" in text:
                self.key = text.split("API key (development mode): ", 1)[1].split()[0]
                break
            time.sleep(0.1)
        assert self.key, self.output()

    def output(self) -> str:
        return self.out_path.read_text(errors="replace")

    def status(self) -> dict:
        from service.supervisor import STATUS_FILE

        return dict(self._json.loads((self.data / STATUS_FILE).read_text()))

    def pids(self) -> dict[str, int]:
        return {n: p["pid"] for n, p in self.status()["processes"].items()}

    def wait_restarted(self, name: str, old_pid: int | None, timeout: float = 30.0) -> int:
        """The new pid of child ``name`` once the supervisor reports it running again."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            p = self.status()["processes"][name]
            if p["state"] == "running" and p["pid"] not in (None, old_pid) and alive(p["pid"]):
                return int(p["pid"])
            time.sleep(0.05)
        raise AssertionError(f"{name} was not restarted\n{self.output()}\n{self.logs()}")

    def client(self, timeout: float = 30) -> httpx.Client:
        return httpx.Client(
            base_url=self.url, headers={"Authorization": f"Bearer {self.key}"}, timeout=timeout
        )

    def logs(self) -> str:
        return "\n".join(
            f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}"
            for p in sorted((self.data / "logs").glob("*.log"))
        )

    def create(self, video: Path, **options: object) -> str:
        with self.client() as c:
            r = post_video(c, video, **options)
        assert r.status_code == 201, r.text
        return str(r.json()["id"])

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(90)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(10)
        finally:
            self.out.close()

"""``dm4d serve``, ``dm4d api`` and ``dm4d submit`` (plugins of the ``dm4d`` command).

Registration imports nothing heavy; each command imports what it needs when it runs.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import secrets
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def _out(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def _err(text: str) -> None:
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


# -- dm4d api ------------------------------------------------------------------------------
def register_api(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "api",
        help="run the HTTP API against REDIS_URL (no worker)",
        description="Serve the dm4d HTTP API (uvicorn). Settings come from DM4D_* variables.",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="port to bind (default 8000)")
    p.add_argument("--log-level", default="info", help="uvicorn log level (default info)")
    p.set_defaults(func=_api)


def _api(args: argparse.Namespace) -> int:
    import uvicorn

    from service.app import create_app
    from service.settings import ServiceSettings

    app = create_app(ServiceSettings())
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, ws_ping_interval=20)
    return 0


# -- dm4d serve ----------------------------------------------------------------------------
def register_serve(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "serve",
        help="start everything locally: private Redis, API, worker(s), reaper",
        description=(
            "Start a complete local service. Without REDIS_URL a private redis-server is "
            "started on a unix socket in the data folder (AOF persistence). Without "
            "DM4D_API_KEYS a random key is made and printed (development mode). Ctrl-C "
            "stops everything: running stages checkpoint and are requeued."
        ),
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="0 picks a free port (default 8000)")
    p.add_argument(
        "--data-dir",
        default=os.environ.get("DM4D_DATA_DIR", "dm4d-data"),
        help="job folders, Redis data and logs (default $DM4D_DATA_DIR or ./dm4d-data)",
    )
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument(
        "--demo",
        type=Path,
        default=None,
        metavar="VIDEO",
        help="upload VIDEO through the HTTP API once the service is up, follow its progress, "
        "download the result to --demo-out, then stop everything (exit code = the job's)",
    )
    p.add_argument("--demo-out", type=Path, default=Path("out/job"), help="where --demo downloads")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="job options for --demo (as in dm4d submit)",
    )
    p.set_defaults(func=_serve)


def dm4d_argv() -> list[str]:
    """argv prefix that runs ``dm4d`` with this interpreter (no PATH lookup)."""
    return [
        sys.executable,
        "-c",
        "import sys; from pipeline.cli import main; sys.exit(main(sys.argv[1:]))",
    ]


def _wait_ready(url: str, timeout_s: float, procs: list[Any]) -> bool:
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(p.poll() is not None for p in procs):
            return False
        try:
            if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    return False


def _serve(args: argparse.Namespace) -> int:
    from service.disk import private_dir
    from service.embedded import RedisServer, spawn
    from service.supervisor import (
        STATUS_ENV,
        STATUS_FILE,
        STORM_EXIT,
        Child,
        RestartPolicy,
        Supervisor,
    )

    logging.getLogger("httpx").setLevel(logging.WARNING)
    try:
        policy = RestartPolicy.from_env(os.environ)
    except ValueError as exc:
        _err(str(exc))
        return 2
    if args.port == 0:
        from service.embedded import free_port

        args.port = free_port()
    data_dir = Path(args.data_dir).resolve()
    private_dir(data_dir)
    logs = private_dir(data_dir / "logs")
    env = dict(os.environ)
    env["DM4D_DATA_DIR"] = str(data_dir)
    # OpenCV's bundled ffmpeg prints decoder chatter ("moov atom not found") to stderr
    # while the workers read videos; their errors reach the job record anyway
    env.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    key = None
    if not env.get("DM4D_API_KEYS"):
        # hex, so a key never starts with "-" (argparse would read "--api-key -x…" as a flag)
        key = secrets.token_hex(24)
        env["DM4D_API_KEYS"] = f"local:{key}"
        env.setdefault("DM4D_MODE", "development")
    redis_server = None
    if not env.get("REDIS_URL"):
        redis_server = RedisServer(data_dir / "redis").start()
        env["REDIS_URL"] = redis_server.url
    status_path = data_dir / STATUS_FILE
    env[STATUS_ENV] = str(status_path)  # the API's /readyz reads the restart counts there
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    say = _ServeLog(logs / "serve.log")
    hooks = _RedisHooks(env["REDIS_URL"], env.get("DM4D_QUEUE", "dm4d"), env.get("DM4D_MODELS", ""))
    sup = Supervisor(policy, status_path, say, redis_ok=hooks.ping)
    cli = dm4d_argv()
    if redis_server is not None:
        server = redis_server
        sup.add(
            Child(
                "redis",
                "redis",
                launch=lambda n: _started(server.start()),
                log_name=f"{data_dir / 'redis'}/redis.log",
                proc=redis_server.proc,
            )
        )
    api_argv = [*cli, "api", "--host", args.host, "--port", str(args.port)]
    sup.add(
        Child(
            "api",
            "api",
            launch=lambda n: spawn(api_argv, env, logs / "api.log"),
            log_name=f"{logs}/api.log",
        )
    )
    for i in range(max(args.workers, 1)):

        def launch_worker(n: int, i: int = i) -> Any:
            name = _worker_name(i, n)
            return spawn([*cli, "worker", "--name", name], env, logs / f"worker-{i}.log")

        def forget_worker(c: Child, i: int = i) -> None:  # the dead one's registration
            hooks.forget_worker(_worker_name(i, c.incarnation))

        sup.add(
            Child(
                f"worker-{i}",
                "worker",
                launch=launch_worker,
                log_name=f"{logs}/worker-{i}.log",
                stop_timeout_s=60.0,
                before_restart=forget_worker,
            )
        )
    sup.add(
        Child(
            "reaper",
            "reaper",
            launch=lambda n: spawn([*cli, "worker", "--reaper"], env, logs / "reaper.log"),
            log_name=f"{logs}/reaper.log",
            before_restart=lambda c: hooks.release_scheduler_lock(),
        )
    )
    url = f"http://{args.host}:{args.port}"
    code = 0
    try:
        sup.start_all()
        if not _wait_ready(url, 60.0, sup.procs()):
            _err(f"the API did not come up; see {logs}/api.log")
            code = 1
        else:
            _out(f"dm4d is running at {url}  (data: {data_dir}, logs: {logs})")
            if key:
                _out(f"API key (development mode): {key}")
                _out(f"dashboard: {url}/dashboard#key={key}")
            demo_code: list[int] = []
            if args.demo is not None:
                demo = argparse.Namespace(
                    video=args.demo,
                    server=url,
                    api_key=key or os.environ.get("DM4D_API_KEY"),
                    wait=True,
                    out=args.demo_out,
                    set=args.set,
                    idempotency_key=None,
                )
                # the demo runs beside the supervisor, which keeps the main thread (it
                # forks the restarted children and receives the signals)
                threading.Thread(
                    target=_run_demo, args=(demo, demo_code, stop), daemon=True
                ).start()
            else:
                _out("press Ctrl-C to stop")
            code = sup.run(stop)
            if code == STORM_EXIT:
                _err("dm4d serve gave up restarting; stopping everything")
            elif args.demo is not None:
                code = demo_code[0] if demo_code else 1
    finally:
        _err("stopping: API, workers (checkpointing), reaper, redis")
        sup.stop_all()
        hooks.close()
        say.close()
    return code


def _worker_name(i: int, incarnation: int) -> str:
    """A restarted worker gets a new name: RQ refuses a name whose registration lives."""
    base = f"local-{i}-{os.getpid()}"
    return base if incarnation == 0 else f"{base}-{incarnation}"


def _started(server: Any) -> Any:
    return server.proc


def _run_demo(demo: argparse.Namespace, result: list[int], stop: threading.Event) -> None:
    try:
        result.append(_submit(demo))
    except Exception:  # noqa: BLE001 - reported, and serve stops
        log.exception("the demo failed")
        result.append(1)
    finally:
        stop.set()


class _ServeLog:
    """The supervisor's messages: on stderr and appended to ``<logs>/serve.log``."""

    def __init__(self, path: Path) -> None:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        os.fchmod(fd, 0o600)
        self.file = os.fdopen(fd, "a", encoding="utf-8")

    def __call__(self, text: str) -> None:
        _err(f"dm4d serve: {text}")
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        self.file.write(f"{stamp} {text}\n")
        self.file.flush()

    def close(self) -> None:
        self.file.close()


class _RedisHooks:
    """The supervisor's few Redis calls (short timeouts; every failure is the caller's to
    ignore): is Redis answering, forget a dead worker, release a dead reaper's lock."""

    def __init__(self, url: str, queue: str, models: str = "") -> None:
        self.url = url
        self.queue = queue
        self.models = models  # DM4D_MODELS: the reaper also schedules their queues
        self._conn: Any = None

    @property
    def conn(self) -> Any:
        if self._conn is None:
            import redis

            self._conn = redis.Redis.from_url(
                self.url, socket_timeout=1.0, socket_connect_timeout=1.0
            )
        return self._conn

    def ping(self) -> bool:
        return bool(self.conn.ping())

    def forget_worker(self, name: str) -> None:
        from service.queueing import forget_worker

        forget_worker(self.conn, name)

    def release_scheduler_lock(self) -> None:
        from api_schema.jobs import model_registry_names
        from service.queueing import release_scheduler_lock

        release_scheduler_lock(self.conn, self.queue, model_registry_names(self.models))

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()


# -- dm4d submit ---------------------------------------------------------------------------
SUBMIT_EPILOG = """\
environment:
  DM4D_SERVER    the server's URL when --server is not given (default http://127.0.0.1:8000)
  DM4D_API_KEY   the API key when --api-key is not given

job options (--set KEY=VALUE; values are JSON where they parse): the pipeline's dotted
keys, as `dm4d run --set` takes them, or the service's names for them:
{keys}
  and preset=preview|paper, until=STAGE, matting_model=NAME, guidance_model=NAME,
  batch=LABEL, name=TEXT, webhook=URL, webhook_events=start,stage,completed

errors are one line on stderr; exit status 2: bad arguments, 1: the server refused the
job, could not be reached, or the job failed."""


def _option_lines() -> str:
    from api_schema import JobOptions

    pairs = sorted(JobOptions.config_keys().items(), key=lambda kv: kv[1])
    return "\n".join(f"  {key:<26} ({name})" for name, key in pairs)


def register_submit(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "submit",
        help="upload a video to a dm4d server, follow its progress, download the result",
        description=(
            "Upload VIDEO as a new job. With --wait, follow the job's events (progress bar) "
            "and download result.usdc (or whatever the last stage produced) on success; the "
            "exit code is 0 on success, 1 when the job failed or was canceled."
        ),
        epilog=SUBMIT_EPILOG.format(keys=_option_lines()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("video", type=Path)
    p.add_argument(
        "--server",
        default=os.environ.get("DM4D_SERVER", "http://127.0.0.1:8000"),
        help="the server's URL (default: $DM4D_SERVER, else http://127.0.0.1:8000)",
    )
    p.add_argument(
        "--api-key",
        default=os.environ.get("DM4D_API_KEY"),
        help="API key (default: $DM4D_API_KEY)",
    )
    p.add_argument("--wait", action="store_true", help="follow the job to its end")
    p.add_argument("--out", type=Path, default=None, help="download folder (default ./<job id>)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="job option, e.g. --set refine.steps=100 --set preset=paper (repeatable; "
        "the keys are listed below)",
    )
    p.add_argument("--idempotency-key", default=None)
    p.set_defaults(func=_submit)


def parse_sets(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set must look like key=value, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


def job_options(items: list[str]) -> dict[str, Any]:
    """``--set`` items as the options the server takes, checked here first: an unknown key
    gets a "did you mean", a pipeline setting goes to ``settings`` by its dotted key (one a
    job may not set, e.g. a ``*_path``, says why), and a bad value the option's own message
    (``ValueError``, one line)."""
    from pydantic import ValidationError

    from api_schema import JobOptions
    from api_schema.jobs import option_names, suggest_option
    from api_schema.settings import pipeline_settings

    options = parse_sets(items)
    if isinstance(options.get("webhook_events"), str):
        options["webhook_events"] = [e.strip() for e in options["webhook_events"].split(",")]
    known = set(option_names())
    for key in options:
        if key in known or key in pipeline_settings():
            continue
        hint = suggest_option(key)
        raise ValueError(f"unknown option {key!r}" + (f"; did you mean {hint!r}?" if hint else ""))
    try:
        JobOptions.model_validate(options)
    except ValidationError as exc:
        raise ValueError(one_line_errors([dict(e) for e in exc.errors()])) from None
    return options


def one_line_errors(errors: list[dict[str, Any]]) -> str:
    return "; ".join(
        f"{'.'.join(str(p) for p in e.get('loc', ())) or 'options'}: {e.get('msg', '')}"
        for e in errors
    )


def client_error_line(exc: Any, server: str) -> str:
    """A ``ClientError`` (or an httpx transport error) as one line."""
    import httpx

    if isinstance(exc, httpx.ConnectError):
        return (
            f"cannot reach the dm4d server at {server} (connection refused or no such host); "
            "is it running? (--server or DM4D_SERVER)"
        )
    if isinstance(exc, httpx.TimeoutException):
        return f"the dm4d server at {server} did not answer in time"
    if isinstance(exc, httpx.HTTPError):
        return f"talking to the dm4d server at {server} failed: {type(exc).__name__}"
    line = f"the server refused: {exc.status} {exc.code}: {exc.message}"
    if exc.status == 401:
        line += " (check --api-key or DM4D_API_KEY)"
    detail = exc.detail
    if isinstance(detail, dict) and isinstance(detail.get("errors"), list):
        line += f" ({one_line_errors(detail['errors'])})"
    return line


class _Bar:
    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self.last = ""

    def show(self, text: str) -> None:
        if text == self.last:
            return
        self.last = text
        if self.tty:
            sys.stderr.write("\r\x1b[K" + text)
        else:
            sys.stderr.write(text + "\n")
        sys.stderr.flush()

    def done(self) -> None:
        if self.tty and self.last:
            sys.stderr.write("\n")


def _bar(progress: float, width: int = 30) -> str:
    n = int(round(progress * width))
    return "[" + "#" * n + "-" * (width - n) + f"] {progress * 100:5.1f}%"


def _submit(args: argparse.Namespace) -> int:
    import httpx

    from service.client import ClientError

    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request is noise here
    if not args.api_key:
        _err("dm4d submit: an API key is needed: --api-key KEY or DM4D_API_KEY")
        return 2
    if not args.video.is_file():
        _err(f"dm4d submit: no such file: {args.video}")
        return 2
    try:
        options = job_options(args.set)
    except ValueError as exc:
        _err(f"dm4d submit: {exc}")
        return 2
    try:
        return _submit_job(args, options)
    except (ClientError, httpx.HTTPError) as exc:
        _err(f"dm4d submit: {client_error_line(exc, args.server)}")
        return 1


def _submit_job(args: argparse.Namespace, options: dict[str, Any]) -> int:
    from api_schema import (
        ProgressEvent,
        RetryingEvent,
        StageFinishedEvent,
        StageStartedEvent,
        StatusEvent,
    )
    from service.client import ClientError, Dm4dClient, result_artifacts

    with Dm4dClient(args.server, args.api_key) as client:
        job = client.create_job(args.video, options, args.idempotency_key)
        _out(f"job {job.id} {job.state.value}")
        if not args.wait:
            _out(job.model_dump_json(indent=2))
            return 0
        bar = _Bar()
        stage = "-"
        try:
            for ev in client.events(job.id):
                if isinstance(ev, StageStartedEvent):
                    stage = ev.stage
                    bar.show(f"{stage}: started (from step {ev.resumed_from_step})")
                elif isinstance(ev, ProgressEvent):
                    bar.show(f"{_bar(ev.progress)} {ev.stage} {ev.step}/{ev.total}")
                elif isinstance(ev, StageFinishedEvent):
                    bar.show(
                        f"{ev.stage}: {'skipped' if ev.skipped else 'done'} ({ev.seconds:.1f} s)"
                    )
                elif isinstance(ev, RetryingEvent):
                    bar.show(f"{ev.stage}: retrying (attempt {ev.attempt}, {ev.reason})")
                elif isinstance(ev, StatusEvent):
                    bar.show(f"{_bar(ev.progress)} {ev.state.value}")
        except ClientError as exc:
            bar.done()
            _err(f"dm4d submit: lost the event stream: {exc}")
            return 1
        bar.done()
        job = client.get_job(job.id)
        if job.state.value != "succeeded":
            err = job.error
            _err(
                f"job {job.id} {job.state.value}" + (f": {err.code}: {err.message}" if err else "")
            )
            return 1
        out_dir = args.out or Path(job.id)
        names = result_artifacts(job)
        by_name = {a.name: a for a in job.artifacts}
        for name in names:
            dest = client.download(by_name[name].url, out_dir / name)
            _out(f"downloaded {dest}")
        if not names:
            _out("the job produced no artifacts")
    return 0

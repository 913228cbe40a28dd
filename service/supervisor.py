"""The supervisor of ``dm4d serve``: watch every child, restart the dead, know when to stop.

``dm4d serve`` starts a private redis-server (unless ``REDIS_URL`` is set), the API, the
workers and the reaper; this module keeps them running:

- **Every child is watched**, Redis included (every ``poll_s``). A dead child is
  restarted after a backoff that starts at ``DM4D_RESTART_BACKOFF_S`` and doubles with
  each consecutive death of that child, up to ``DM4D_RESTART_BACKOFF_MAX_S``; a child
  that stayed up ``DM4D_RESTART_RESET_S`` starts again from the first step.
- **Redis first.** While Redis is dead, nothing else is restarted (it could not
  connect), and a death of another child while Redis is down, within
  ``DM4D_RESTART_REDIS_GRACE_S`` after it came back, or while it does not answer a ping,
  is an outage's side effect: it is restarted but not counted against the storm limit.
- **Storm limit.** When a child dies again after ``DM4D_RESTART_LIMIT`` counted restarts
  within ``DM4D_RESTART_WINDOW_S``, the supervisor gives up: it says which child and why,
  ``serve`` stops everything in order and exits with status ``STORM_EXIT`` (3).
- **Status.** Every change is written atomically (``service.disk.write_json_atomic``) to
  ``<data-dir>/supervisor.json``; ``serve`` passes its path to the children in
  ``DM4D_SUPERVISOR_STATUS`` and the API's ``/readyz`` reports ``restarts`` and
  ``processes`` from it (``read_summary``). Messages name a child, its pid, its exit
  status and its log file; never the environment or a key.

Nothing here imports the worker or the pipeline.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, ClassVar

from pydantic import ValidationError

from api_schema.jobs import SupervisedProcess
from service.disk import write_json_atomic
from service.embedded import stop_process

log = logging.getLogger(__name__)

STATUS_FILE = "supervisor.json"
STATUS_ENV = "DM4D_SUPERVISOR_STATUS"
STORM_EXIT = 3
ROLES = ("redis", "api", "worker", "reaper")


@dataclass(frozen=True)
class RestartPolicy:
    """When and how often dead children are restarted (``DM4D_RESTART_*``)."""

    backoff_s: float = 0.5
    backoff_max_s: float = 30.0
    reset_after_s: float = 60.0
    limit: int = 5
    window_s: float = 120.0
    redis_grace_s: float = 10.0

    ENV: ClassVar[dict[str, str]] = {
        "backoff_s": "DM4D_RESTART_BACKOFF_S",
        "backoff_max_s": "DM4D_RESTART_BACKOFF_MAX_S",
        "reset_after_s": "DM4D_RESTART_RESET_S",
        "limit": "DM4D_RESTART_LIMIT",
        "window_s": "DM4D_RESTART_WINDOW_S",
        "redis_grace_s": "DM4D_RESTART_REDIS_GRACE_S",
    }

    @classmethod
    def from_env(cls, env: Mapping[str, str]) -> RestartPolicy:
        values: dict[str, Any] = {}
        for attr, var in cls.ENV.items():
            raw = env.get(var)
            if raw is None or raw.strip() == "":
                continue
            try:
                value: float = int(raw) if attr == "limit" else float(raw)
            except ValueError:
                raise ValueError(f"{var} must be a number, got {raw!r}") from None
            if value < 0 or (attr in ("window_s", "backoff_max_s") and value <= 0):
                raise ValueError(f"{var} is out of range: {raw!r}")
            values[attr] = value
        return cls(**values)


def describe_exit(code: int | None) -> str:
    if code is None:
        return "did not start"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


def _iso(t: datetime | None) -> str | None:
    return t.isoformat().replace("+00:00", "Z") if t else None


@dataclass
class Child:
    """One supervised process. ``launch(n)`` starts incarnation ``n`` (0 first) and
    returns the process, or raises when it cannot start; ``before_restart`` runs first
    (clean up after the dead one); ``log_name`` is shown in messages."""

    name: str
    role: str
    launch: Callable[[int], subprocess.Popen[bytes]]
    log_name: str
    stop_timeout_s: float = 10.0
    before_restart: Callable[[Child], None] | None = None
    proc: subprocess.Popen[bytes] | None = None
    incarnation: int = 0
    restarts: int = 0
    due: float | None = None  # monotonic time its restart is due; None while running
    started_at: float = 0.0
    up_since: datetime | None = None
    last_exit: int | None = None
    consecutive: int = 0
    counted: deque[float] = field(default_factory=deque)
    stopped: bool = False

    @property
    def state(self) -> str:
        if self.stopped:
            return "stopped"
        return "restarting" if self.due is not None or self.proc is None else "running"


class Supervisor:
    def __init__(
        self,
        policy: RestartPolicy,
        status_path: Path | None,
        say: Callable[[str], None],
        redis_ok: Callable[[], bool] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.policy = policy
        self.status_path = status_path
        self.say = say
        self.redis_ok = redis_ok
        self.clock = clock
        self.children: list[Child] = []
        self.state = "starting"
        self.gave_up: Child | None = None

    # -- setup -----------------------------------------------------------------------
    def add(self, child: Child) -> Child:
        if child.role not in ROLES:
            raise ValueError(f"unknown role {child.role!r}")
        self.children.append(child)
        return child

    @property
    def redis(self) -> Child | None:
        return next((c for c in self.children if c.role == "redis"), None)

    def start_all(self) -> None:
        """Start every child that has no process yet (in the order they were added)."""
        for c in self.children:
            if c.proc is None:
                c.proc = c.launch(c.incarnation)
            c.started_at = self.clock()
            c.up_since = datetime.now(UTC)
        self.state = "running"
        self.write_status()

    def procs(self) -> list[subprocess.Popen[bytes]]:
        return [c.proc for c in self.children if c.proc is not None]

    # -- the loop --------------------------------------------------------------------
    def run(self, stop: Any, poll_s: float = 0.2) -> int:
        """Supervise until ``stop`` (a ``threading.Event``) is set: 0, or ``STORM_EXIT``
        when a child hit the storm limit."""
        while not stop.wait(poll_s):
            code = self.check()
            if code is not None:
                return code
        return 0

    def check(self) -> int | None:
        """One pass: notice deaths (Redis first), restart what is due. ``STORM_EXIT``
        when giving up, else None."""
        now = self.clock()
        changed = False
        rc = self.redis
        for c in sorted(self.children, key=lambda c: c.role != "redis"):
            if c.due is None and c.proc is not None and c.proc.poll() is not None:
                changed = True
                if self._died(c, now, c.proc.returncode):
                    return self._give_up(c)
        if rc is not None and rc.due is not None:
            if now >= rc.due:
                changed = True
                if self._restart(rc):
                    return self._give_up(rc)
            if rc.due is not None:  # Redis is still down: the rest waits for it
                if changed:
                    self.write_status()
                return None
        for c in self.children:
            if c is not rc and c.due is not None and self.clock() >= c.due:
                changed = True
                if self._restart(c):
                    return self._give_up(c)
        if changed:
            self.write_status()
        return None

    def _redis_trouble(self, now: float) -> bool:
        rc = self.redis
        if rc is not None:
            if rc.due is not None or rc.proc is None or rc.proc.poll() is not None:
                return True
            if rc.restarts and now - rc.started_at < self.policy.redis_grace_s:
                return True
        if self.redis_ok is None:
            return False
        try:
            return not self.redis_ok()
        except Exception:  # noqa: BLE001 - any failure to ping means trouble
            return True

    def _died(self, c: Child, now: float, code: int | None, why: str = "") -> bool:
        """Record a death and schedule the restart; True when the storm limit is hit."""
        p = self.policy
        c.last_exit = code
        uptime = now - c.started_at
        if uptime >= p.reset_after_s:
            c.consecutive = 0
        while c.counted and now - c.counted[0] > p.window_s:
            c.counted.popleft()
        excused = c.role != "redis" and self._redis_trouble(now)
        what = why or describe_exit(code)
        if not excused and len(c.counted) >= p.limit:
            self.say(
                f"the {c.name} process died again ({what}) after {len(c.counted)} restarts "
                f"within {p.window_s:g} s; giving up (see {c.log_name}; the limit is "
                f"DM4D_RESTART_LIMIT={p.limit} per DM4D_RESTART_WINDOW_S={p.window_s:g})"
            )
            return True
        delay = min(p.backoff_s * 2**c.consecutive, p.backoff_max_s)
        c.consecutive += 1
        if excused:
            note = "not counted: Redis was down"
        else:
            c.counted.append(now)
            note = f"restart {len(c.counted)} of at most {p.limit} within {p.window_s:g} s"
        c.due = now + delay
        if code is None:
            head = f"the {c.name} process {what}"
        else:
            pid = f" (pid {c.proc.pid})" if c.proc is not None else ""
            head = f"the {c.name} process{pid} died ({what}) after {uptime:.1f} s"
        self.say(f"{head}; restarting it in {delay:.1f} s ({note}; see {c.log_name})")
        return False

    def _restart(self, c: Child) -> bool:
        """Start the next incarnation of ``c``; True when it could not start and that hit
        the storm limit."""
        c.due = None
        if c.before_restart is not None:
            try:
                c.before_restart(c)
            except Exception as exc:  # noqa: BLE001 - best effort cleanup
                log.debug("cleanup before restarting %s failed: %s", c.name, exc)
        c.incarnation += 1
        c.started_at = self.clock()
        try:
            c.proc = c.launch(c.incarnation)
        except Exception as exc:  # noqa: BLE001 - e.g. redis-server exited at once
            c.proc = None
            return self._died(c, self.clock(), None, f"could not start: {str(exc)[:300]}")
        c.restarts += 1
        c.started_at = self.clock()
        c.up_since = datetime.now(UTC)
        self.say(f"restarted the {c.name} process (pid {c.proc.pid}, restart {c.restarts})")
        return False

    def _give_up(self, c: Child) -> int:
        self.gave_up = c
        self.state = "gave_up"
        self.write_status()
        return STORM_EXIT

    # -- shutdown --------------------------------------------------------------------
    def stop_all(self) -> None:
        """API, then the workers (a warm shutdown: running stages checkpoint and are
        requeued), the reaper, Redis last."""
        if self.state != "gave_up":
            self.state = "stopping"
        for c in self.children:
            c.due = None
        self.write_status()

        def alive(role: str) -> list[Child]:
            return [c for c in self.children if c.role == role and c.proc is not None]

        for c in alive("api"):
            stop_process(c.proc, c.stop_timeout_s)  # type: ignore[arg-type]
        workers = alive("worker")
        for c in workers:
            if c.proc is not None and c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
        for c in workers:
            stop_process(c.proc, c.stop_timeout_s)  # type: ignore[arg-type]
        for role in ("reaper", "redis"):
            for c in alive(role):
                stop_process(c.proc, c.stop_timeout_s)  # type: ignore[arg-type]
        for c in self.children:
            c.stopped = True
        if self.state == "stopping":
            self.state = "stopped"
        self.write_status()

    # -- status file -----------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        return {
            "pid": os.getpid(),
            "state": self.state,
            "updated_at": _iso(datetime.now(UTC)),
            "restarts": {c.name: c.restarts for c in self.children},
            "processes": {
                c.name: {
                    "role": c.role,
                    "state": c.state,
                    "restarts": c.restarts,
                    "last_exit": c.last_exit,
                    "up_since": _iso(c.up_since) if c.state == "running" else None,
                    "pid": c.proc.pid if c.proc is not None and c.state == "running" else None,
                }
                for c in self.children
            },
        }

    def write_status(self) -> None:
        if self.status_path is None:
            return
        try:
            write_json_atomic(self.status_path, self.status())
        except OSError as exc:
            log.warning("could not write the supervisor status: %s", exc)


def read_status(path: str | Path | None = None) -> dict[str, Any] | None:
    """The supervisor's status file (``DM4D_SUPERVISOR_STATUS`` unless ``path``), or None
    when not under ``dm4d serve`` or the file is missing or unreadable."""
    where = path if path is not None else os.environ.get(STATUS_ENV)
    if not where:
        return None
    try:
        data = json.loads(Path(where).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def read_summary(
    path: str | Path | None = None,
) -> tuple[dict[str, int] | None, dict[str, SupervisedProcess] | None]:
    """``(restarts, processes)`` for ``/readyz``; ``(None, None)`` when not supervised."""
    data = read_status(path)
    if data is None:
        return None, None
    try:
        restarts = {str(k): int(v) for k, v in dict(data.get("restarts") or {}).items()}
        processes = {
            str(k): SupervisedProcess.model_validate(v)
            for k, v in dict(data.get("processes") or {}).items()
        }
    except (TypeError, ValueError, ValidationError):
        return None, None
    return restarts, processes

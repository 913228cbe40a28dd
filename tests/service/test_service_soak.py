"""Soak test of ``dm4d serve``: 12 stub jobs on 2 workers while work-horses, workers, the
API and redis-server are SIGKILLed at random (seeded), one at a time, each restored
before the next. Run it with ``pytest -m slow tests/service/test_service_soak.py -s``.

How it kills: the pids of the API, the workers and redis-server come from the
supervisor's ``<data>/supervisor.json``; a work-horse is a child of a worker process
(found in ``/proc``) whose pid is the last writer of a stage's stub trace. After every
kill the test waits for the supervisor to report a new running pid (``supervisor.json``)
and for ``/healthz`` and ``/readyz`` to answer 200.

How it checks that no stage ever ran twice at once: the stub runner appends
``<pid> <time> <step>`` to ``<job>/stub-trace/<stage>.log`` for every step it executes
(``O_APPEND``: the file order is the write order). In each of those files every pid's
lines must form one contiguous block with non-decreasing times — a second process
running the same stage while the first still ran would interleave its lines with the
first's — and together the blocks must cover every step of the stage.

Resume latency: with 10 jobs queued behind the 2 running ones, the work-horse of a running
``dynamic`` stage is SIGKILLed; the latency is the time from the kill to that stage's next
``stage_started`` event (the retry running again, resumed from its checkpoint). The dead
horse's execution lease has to lapse first: with the default ``DM4D_LEASE_TTL_S`` (8 s)
measured 7.45 s; 3.4 s with it at 4 s.
"""

from __future__ import annotations

import os
import random
import signal
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import pytest
from svc_stack import ServeProcess, children

from service.embedded import find_redis_server

TERMINAL = {"succeeded", "failed", "canceled"}
STAGES = ("preprocess", "coarse", "refine", "tracks", "dynamic", "export")
N_JOBS = 12
OPTIONS = {"refine_steps": 8, "dynamic_steps": 30, "checkpoint_every": 5}
STUB_STEPS = 6  # the stages without a steps option
STEP_S = 0.08


def parse_time(s: str) -> float:
    return datetime.fromisoformat(s.replace("Z", "+00:00")).timestamp()


class Serve(ServeProcess):
    """``dm4d serve --workers 2`` with the soak's settings."""

    def __init__(self, data: Path) -> None:
        super().__init__(
            data,
            workers=2,
            DM4D_STUB_STEP_S=str(STEP_S),
            DM4D_STUB_STEPS=str(STUB_STEPS),
            DM4D_RETRY_INTERVALS="1",
            DM4D_RETRY_MAX="6",  # several kills may hit one stage
            DM4D_REDIS_RETRY_MAX_S="1",
            DM4D_RESTART_BACKOFF_S="0.2",
            DM4D_RESTART_LIMIT="20",
            DM4D_MAX_ACTIVE_JOBS_PER_KEY=str(N_JOBS),
        )

    def client(self, timeout: float = 10) -> httpx.Client:
        return super().client(timeout)

    def wait_restored(self, name: str | None, old_pid: int | None, timeout: float = 40) -> None:
        """Child ``name`` running again (when given), then /healthz and /readyz answering."""
        deadline = time.monotonic() + timeout
        if name is not None:
            self.wait_restarted(name, old_pid, timeout)
        with httpx.Client(base_url=self.url, timeout=2) as c:
            for path in ("/healthz", "/readyz"):
                while True:
                    try:
                        if c.get(path).status_code == 200:
                            break
                    except httpx.HTTPError:
                        pass
                    assert time.monotonic() < deadline, f"{path} did not answer\n{self.logs()}"
                    time.sleep(0.05)

    def get(self, c: httpx.Client, path: str, **params: Any) -> Any:
        """GET with retries (503 or a refused connection while a child restarts)."""
        for _ in range(200):
            try:
                r = c.get(path, params=params)
                if r.status_code == 200:
                    return r.json()
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise AssertionError(f"GET {path} kept failing\n{self.logs()}")


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[Serve]:
    if find_redis_server() is None:
        pytest.skip("needs a redis-server binary")
    s = Serve(tmp_path / "data")
    yield s
    s.stop()


def running_horses(s: Serve, stage: str | None = None) -> list[tuple[int, str, str]]:
    """(horse pid, job id, stage) of each live work-horse that is writing a stage trace."""
    pids = s.pids()
    horses = {h for n, w in pids.items() if n.startswith("worker-") for h in children(w)}
    found = []
    for trace in (s.data / "jobs").glob("*/stub-trace/*.log"):
        lines = trace.read_text().splitlines()
        if not lines or (stage is not None and trace.stem != stage):
            continue
        pid = int(lines[-1].split()[0])
        if pid in horses and not (trace.parent.parent / trace.stem / "manifest.json").exists():
            found.append((pid, trace.parent.parent.name, trace.stem))
    return found


def check_trace(trace: Path, total: int) -> int:
    """No two processes ran this stage at once; all steps ran. Returns the attempt count."""
    rows = [line.split() for line in trace.read_text().splitlines()]
    order: list[int] = []
    last_t = 0.0
    steps = set()
    for pid_s, t_s, step_s in rows:
        pid, t = int(pid_s), float(t_s)
        if not order or order[-1] != pid:
            assert pid not in order, f"{trace}: pid {pid} ran again after {order[-1]} started"
            order.append(pid)
        assert t >= last_t, f"{trace}: time went back at step {step_s}"
        last_t = t
        steps.add(int(step_s))
    assert steps == set(range(total)), f"{trace}: steps {sorted(steps)} of {total}"
    return len(order)


@pytest.mark.slow
@pytest.mark.redis
@pytest.mark.timeout(420)
def test_soak_random_kills(serve: Serve, videos: dict[str, Path]) -> None:
    s = serve
    t_start = time.monotonic()
    rng = random.Random(20261222)
    jobs = [s.create(videos["good"], **OPTIONS) for _ in range(N_JOBS)]
    with s.client() as c:
        # -- resume latency: kill the horse of a running dynamic stage, 10 jobs behind ----
        deadline = time.monotonic() + 120
        while True:
            horses = [
                h
                for h in running_horses(s, "dynamic")
                if len((s.data / "jobs" / h[1] / "stub-trace/dynamic.log").read_text().split("\n"))
                > 8
            ]
            if horses:
                break
            assert time.monotonic() < deadline, s.logs()
            time.sleep(0.05)
        horse, jid, stage = horses[0]
        # every job is "running" once its first stage ran (the stages of all jobs share one
        # queue); the ones behind are those not finished and not on one of the 2 horses
        states = [job["state"] for job in s.get(c, "/v1/jobs", limit=100)["items"]]
        queued = sum(st not in TERMINAL for st in states) - 2
        t_kill = time.time()
        os.kill(horse, signal.SIGKILL)
        latency = None
        while latency is None:
            events = s.get(c, f"/v1/jobs/{jid}/events/history", limit=1000)["items"]
            for e in events:
                if e["type"] == "stage_started" and e["stage"] == stage:
                    if parse_time(e["time"]) > t_kill:
                        latency = parse_time(e["time"]) - t_kill
                        resumed = e["resumed_from_step"]
            assert time.time() - t_kill < 60, f"{stage} of {jid} did not start again\n{s.logs()}"
            time.sleep(0.05)
        print(
            f"\nresume latency: {latency:.2f} s after SIGKILL of the {stage} horse "
            f"(resumed from step {resumed}, {queued} jobs queued behind)"
        )
        assert queued >= 9, states  # the brief: ~10 jobs behind
        assert latency <= 10, f"the stage took {latency:.1f} s to run again"

        # -- random kills while jobs remain -------------------------------------------------
        kills: list[str] = []
        kinds = ["horse", "worker", "api", "redis"]
        while len(kills) < 12:
            listing = s.get(c, "/v1/jobs", limit=100)["items"]
            if all(j["state"] in TERMINAL for j in listing if j["id"] in jobs):
                break
            kind = rng.choice(kinds)
            time.sleep(rng.uniform(0.5, 2.5))
            pids = s.pids()
            if kind == "horse":
                hs = running_horses(s)
                if not hs:
                    continue
                pid = rng.choice(hs)[0]
                os.kill(pid, signal.SIGKILL)
                s.wait_restored(None, None)
                kills.append(f"horse:{pid}")
                continue
            name = rng.choice(["worker-0", "worker-1"]) if kind == "worker" else kind
            os.kill(pids[name], signal.SIGKILL)
            s.wait_restored(name, pids[name])
            kills.append(f"{name}:{pids[name]}")
        print(f"kills ({len(kills)}): {' '.join(kills)}")
        killed = {k.split(":")[0].split("-")[0] for k in kills}
        assert killed >= {"horse", "worker", "api", "redis"}, kills

        # -- every job succeeds -----------------------------------------------------------
        deadline = time.monotonic() + 300
        while True:
            listing = {j["id"]: j for j in s.get(c, "/v1/jobs", limit=100)["items"]}
            if all(listing[j]["state"] in TERMINAL for j in jobs):
                break
            assert time.monotonic() < deadline, (
                {j: listing[j]["state"] for j in jobs},
                s.logs(),
            )
            time.sleep(0.3)
        bad = {j: listing[j] for j in jobs if listing[j]["state"] != "succeeded"}
        assert not bad, (bad, s.logs())

        # -- no stage ran twice at once; the results are there ------------------------------
        totals = {"refine": OPTIONS["refine_steps"], "dynamic": OPTIONS["dynamic_steps"]}
        attempts = 0
        for j in jobs:
            job_dir = s.data / "jobs" / j
            for st in STAGES:
                attempts += check_trace(
                    job_dir / "stub-trace" / f"{st}.log", totals.get(st, STUB_STEPS)
                )
                assert (job_dir / st / "manifest.json").exists(), (j, st)
            arts = {a["name"]: a for a in s.get(c, f"/v1/jobs/{j}/artifacts")["items"]}
            assert "export/result.usdc" in arts, (j, sorted(arts))
            usd = job_dir / "export" / "result.usdc"
            assert usd.stat().st_size > 0
            r = c.get(arts["export/result.usdc"]["url"])
            assert r.status_code == 200 and r.content == usd.read_bytes()
        from pxr import Usd

        assert Usd.Stage.Open(str(s.data / "jobs" / jobs[0] / "export" / "result.usdc"))
    print(
        f"soak: {N_JOBS} jobs succeeded, {len(kills) + 1} kills, "
        f"{attempts} stage attempts for {N_JOBS * len(STAGES)} stages, "
        f"{time.monotonic() - t_start:.1f} s"
    )
    assert s.stop() == 0

"""``dm4d serve`` heals: its supervisor restarts a dead child (Redis first, with backoff),
reports the restarts in ``/readyz``, and gives up on a restart storm. The first tests
drive ``Supervisor`` with stand-in processes and a fake clock; the rest run the real
``dm4d serve`` and kill its children with SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from svc_stack import ServeProcess, alive

from service.embedded import find_redis_server
from service.supervisor import (
    STATUS_FILE,
    STORM_EXIT,
    Child,
    RestartPolicy,
    Supervisor,
    read_summary,
)

TERMINAL = {"succeeded", "failed", "canceled"}


# -- the supervisor's rules, with stand-in processes ---------------------------------------
class FakeProc:
    _next_pid = 1000

    def __init__(self) -> None:
        FakeProc._next_pid += 1
        self.pid = FakeProc._next_pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        return self.returncode

    def die(self, code: int = -9) -> None:
        self.returncode = code


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def make_supervisor(
    tmp_path: Path, policy: RestartPolicy, redis_ok: bool = True
) -> tuple[Supervisor, Clock, dict[str, list[FakeProc]], list[str]]:
    clock = Clock()
    said: list[str] = []
    launched: dict[str, list[FakeProc]] = {}
    sup = Supervisor(
        policy, tmp_path / STATUS_FILE, said.append, redis_ok=lambda: redis_ok, clock=clock
    )

    def launcher(name: str) -> Any:
        def launch(n: int) -> FakeProc:
            p = FakeProc()
            launched.setdefault(name, []).append(p)
            return p

        return launch

    for name, role in [("redis", "redis"), ("api", "api"), ("worker-0", "worker")]:
        sup.add(Child(name, role, launch=launcher(name), log_name=f"{name}.log"))
    sup.start_all()
    return sup, clock, launched, said


def test_backoff_doubles_and_resets_after_a_stable_run(tmp_path: Path) -> None:
    policy = RestartPolicy(backoff_s=1, backoff_max_s=5, reset_after_s=50, limit=10, window_s=30)
    sup, clock, procs, said = make_supervisor(tmp_path, policy)
    delays = []
    for _ in range(5):
        procs["api"][-1].die()
        assert sup.check() is None
        api = sup.children[1]
        delays.append(api.due - clock.t)  # type: ignore[operator]
        clock.t += delays[-1] - 0.01
        sup.check()
        assert len(procs["api"]) == len(delays)  # not yet
        clock.t += 0.02
        sup.check()
        assert len(procs["api"]) == len(delays) + 1  # restarted
    assert delays == [1, 2, 4, 5, 5]
    clock.t += 60  # a stable run resets the backoff
    procs["api"][-1].die()
    sup.check()
    assert sup.children[1].due - clock.t == 1  # type: ignore[operator]
    assert any("restarting it in 1.0 s" in s and "killed by SIGKILL" in s for s in said)
    restarts, processes = read_summary(tmp_path / STATUS_FILE)
    assert restarts == {"redis": 0, "api": 5, "worker-0": 0}
    assert processes is not None and processes["api"].state == "restarting"
    assert processes["api"].last_exit == -9 and processes["worker-0"].state == "running"


def test_redis_first_and_outage_deaths_are_not_counted(tmp_path: Path) -> None:
    policy = RestartPolicy(backoff_s=1, limit=1, window_s=100, redis_grace_s=10)
    sup, clock, procs, said = make_supervisor(tmp_path, policy)
    procs["redis"][-1].die()
    procs["worker-0"][-1].die(1)  # it lost its connection
    assert sup.check() is None
    clock.t += 1.5  # both are due; only Redis restarts first ...
    sup.check()
    assert len(procs["redis"]) == 2
    worker = sup.children[2]
    assert len(procs["worker-0"]) == 2 and worker.restarts == 1  # ... then the rest
    assert not worker.counted, "a death while Redis was down counted against the limit"
    procs["api"][-1].die(1)  # within the grace after Redis came back: not counted either
    sup.check()
    clock.t += 1.5
    sup.check()
    assert len(procs["api"]) == 2 and not sup.children[1].counted
    assert sum("not counted: Redis was down" in s for s in said) == 2
    clock.t += 20  # after the grace a death counts; with limit=1 the second one gives up
    procs["api"][-1].die(1)
    assert sup.check() is None
    clock.t += 5
    sup.check()
    procs["api"][-1].die(1)
    assert sup.check() == STORM_EXIT
    assert "giving up" in said[-1] and "DM4D_RESTART_LIMIT=1" in said[-1]
    assert json.loads((tmp_path / STATUS_FILE).read_text())["state"] == "gave_up"


def test_a_death_while_redis_does_not_answer_is_not_counted(tmp_path: Path) -> None:
    sup, clock, procs, said = make_supervisor(
        tmp_path, RestartPolicy(limit=0, window_s=100), redis_ok=False
    )
    procs["api"][-1].die(1)
    assert sup.check() is None  # limit 0 would give up at once, were it counted
    assert "not counted" in said[-1]


def test_policy_from_env() -> None:
    p = RestartPolicy.from_env({"DM4D_RESTART_LIMIT": "7", "DM4D_RESTART_BACKOFF_S": "0.2"})
    assert p.limit == 7 and p.backoff_s == 0.2 and p.window_s == 120
    with pytest.raises(ValueError, match="DM4D_RESTART_WINDOW_S"):
        RestartPolicy.from_env({"DM4D_RESTART_WINDOW_S": "0"})
    with pytest.raises(ValueError, match="DM4D_RESTART_LIMIT"):
        RestartPolicy.from_env({"DM4D_RESTART_LIMIT": "many"})


def test_readyz_summary_only_under_serve(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DM4D_SUPERVISOR_STATUS", raising=False)
    assert read_summary() == (None, None)  # a standalone dm4d api
    bad = tmp_path / "bad.json"
    bad.write_text('{"restarts": {"api": "x"}}')
    assert read_summary(bad) == (None, None)
    assert read_summary(tmp_path / "missing.json") == (None, None)


# -- the real dm4d serve ---------------------------------------------------------------------
class Serve(ServeProcess):
    """``dm4d serve`` with fast retries and restarts."""

    def __init__(self, data: Path, **env: str) -> None:
        fast = {
            "DM4D_RETRY_INTERVALS": "1",
            "DM4D_REDIS_RETRY_MAX_S": "1",
            "DM4D_RESTART_BACKOFF_S": "0.2",
        }
        super().__init__(data, **(fast | env))

    def wait_job(self, jid: str, pred: Any, timeout: float = 60.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        with self.client() as c:
            while True:
                try:
                    job = c.get(f"/v1/jobs/{jid}").json()
                    if pred(job):
                        return dict(job)
                except (httpx.HTTPError, ValueError, KeyError):  # e.g. 503 while Redis restarts
                    job = None
                if time.monotonic() > deadline:
                    raise AssertionError(f"timed out; job is {job}\n{self.logs()}")
                time.sleep(0.1)


@pytest.fixture
def serve(tmp_path: Path) -> Iterator[Any]:
    if find_redis_server() is None:
        pytest.skip("needs a redis-server binary")
    started: list[Serve] = []

    def start(**env: str) -> Serve:
        s = Serve(tmp_path / "data", **env)
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop()


@pytest.mark.redis
@pytest.mark.timeout(180)
def test_killed_api_comes_back_and_readyz_shows_the_restart(serve: Any) -> None:
    s = serve()
    before = s.pids()
    assert set(before) == {"redis", "api", "worker-0", "reaper"}
    with httpx.Client(base_url=s.url, timeout=5) as c:
        ready = c.get("/readyz").json()
        assert ready["restarts"] == {"redis": 0, "api": 0, "worker-0": 0, "reaper": 0}
        os.kill(before["api"], signal.SIGKILL)
        t0 = time.monotonic()
        new = s.wait_restarted("api", before["api"])
        while True:
            try:
                if c.get("/healthz").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() - t0 < 20, s.output()
            time.sleep(0.05)
        took = time.monotonic() - t0
        ready = c.get("/readyz").json()
    print(f"the API answered /healthz {took:.2f} s after SIGKILL")
    assert took < 15, f"the API took {took:.1f} s to come back"
    assert ready["status"] == "ready"
    assert ready["restarts"] == {"redis": 0, "api": 1, "worker-0": 0, "reaper": 0}
    api = ready["processes"]["api"]
    assert api["state"] == "running" and api["last_exit"] == -9 and api["restarts"] == 1
    assert "pid" not in api  # /readyz is public: no pids
    after = s.pids()
    assert after["api"] == new != before["api"]
    assert {k: v for k, v in after.items() if k != "api"} == {
        k: v for k, v in before.items() if k != "api"
    }
    assert "the api process (pid" in s.output() and "killed by SIGKILL" in s.output()
    assert s.stop() == 0


@pytest.mark.redis
@pytest.mark.timeout(180)
def test_killed_redis_comes_back_and_workers_ride_it_out(
    serve: Any, videos: dict[str, Path]
) -> None:
    s = serve()
    running = s.create(videos["good"], refine_steps=2, dynamic_steps=150, checkpoint_every=10)
    s.wait_job(
        running,
        lambda j: j["stage"] == "dynamic" and (j["stage_progress"] or {}).get("step", 0) >= 12,
    )
    before = s.pids()
    os.kill(before["redis"], signal.SIGKILL)
    s.wait_restarted("redis", before["redis"])
    # the worker (busy when Redis died), the API and the reaper are the same processes
    time.sleep(1.0)
    after = s.pids()
    for name in ("api", "worker-0", "reaper"):
        assert after[name] == before[name] and alive(before[name]), (name, s.logs())
    # the interrupted stage is not lost: it is requeued and the job finishes
    final = s.wait_job(running, lambda j: j["state"] in TERMINAL, timeout=90)
    assert final["state"] == "succeeded", (final, s.logs())
    with s.client() as c:
        events = c.get(f"/v1/jobs/{running}/events/history", params={"limit": 1000}).json()
    retried = [e for e in events["items"] if e["type"] == "retrying"]
    if retried:  # the horse died with Redis: the stage resumed from its checkpoint
        assert retried[0]["stage"] == "dynamic" and retried[0]["resumed_from_step"] >= 10
    # and a job submitted after the restart runs
    nxt = s.create(videos["good"], refine_steps=2, dynamic_steps=2)
    assert s.wait_job(nxt, lambda j: j["state"] in TERMINAL, timeout=60)["state"] == "succeeded"
    with httpx.Client(base_url=s.url, timeout=5) as c:
        ready = c.get("/readyz").json()
    assert ready["restarts"] == {"redis": 1, "api": 0, "worker-0": 0, "reaper": 0}
    assert s.pids()["worker-0"] == before["worker-0"]
    # Whether the worker saw the outage depends on timing: redis-py reconnects once on its
    # own, so a Redis back before the worker's next call is never noticed. An outage it did
    # see is logged once and closed once, and nothing in its log is an unhandled error.
    worker_log = (s.data / "logs" / "worker-0.log").read_text()
    assert worker_log.count("lost Redis") == worker_log.count("Redis is back"), worker_log
    assert "Traceback" not in worker_log, worker_log
    assert s.stop() == 0


@pytest.mark.redis
@pytest.mark.timeout(180)
def test_killed_worker_is_replaced_and_its_stage_resumes(
    serve: Any, videos: dict[str, Path]
) -> None:
    s = serve()
    jid = s.create(videos["good"], refine_steps=2, dynamic_steps=120, checkpoint_every=10)
    s.wait_job(
        jid, lambda j: j["stage"] == "dynamic" and (j["stage_progress"] or {}).get("step", 0) >= 12
    )
    before = s.pids()
    os.killpg(before["worker-0"], signal.SIGKILL)  # the worker's session (its horse has its own)
    s.wait_restarted("worker-0", before["worker-0"])
    final = s.wait_job(jid, lambda j: j["state"] in TERMINAL, timeout=90)
    assert final["state"] == "succeeded", (final, s.logs())
    with s.client() as c:
        events = c.get(f"/v1/jobs/{jid}/events/history", params={"limit": 1000}).json()["items"]
        workers = c.get("/v1/workers").json()["items"]
        ready = c.get("/readyz").json()
    retried = [e for e in events if e["type"] == "retrying"]
    assert retried and retried[0]["reason"] == "worker_lost"
    assert retried[0]["resumed_from_step"] >= 10
    # the replacement has a new name, and the dead worker's registration is gone
    assert [w["name"] for w in workers] == [f"local-0-{s.proc.pid}-1"], workers
    assert ready["restarts"]["worker-0"] == 1 and ready["restarts"]["api"] == 0
    assert s.stop() == 0


@pytest.mark.redis
@pytest.mark.timeout(180)
def test_restart_storm_ends_serve_with_a_clear_message(serve: Any) -> None:
    s = serve(DM4D_RESTART_LIMIT="2", DM4D_RESTART_WINDOW_S="120", DM4D_RESTART_BACKOFF_S="0.1")
    kids = set(s.pids().values())
    pid = s.pids()["reaper"]
    for _ in range(2):
        os.kill(pid, signal.SIGKILL)
        pid = s.wait_restarted("reaper", pid)
        kids.add(pid)
    os.kill(pid, signal.SIGKILL)
    rc = s.proc.wait(60)
    out = s.output()
    assert rc == STORM_EXIT, out
    assert "the reaper process died again (killed by SIGKILL) after 2 restarts" in out
    assert "giving up" in out and "DM4D_RESTART_LIMIT=2" in out
    assert s.status()["state"] == "gave_up"
    time.sleep(0.3)
    assert not [k for k in kids if alive(k)], "processes outlived dm4d serve"

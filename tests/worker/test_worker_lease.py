"""The per-job lease, the stop check, the stub stages' runner behaviour, artifact
filtering and the RQ worker's short heartbeat TTL."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import dm4d_stub_runner as stub_stages
import pytest

from api_schema import JobOptions
from worker import artifacts
from worker.lease import Lease, LeaseBusy
from worker.stages import build_config
from worker.store import WorkerStore
from worker.tasks import StopCheck


def test_lease_is_exclusive_renewed_and_released(store: WorkerStore) -> None:
    a = Lease(store, "job1", ttl_s=0.6)
    b = Lease(store, "job1", ttl_s=0.6)
    a.acquire(wait_s=0)
    t0 = time.monotonic()
    with pytest.raises(LeaseBusy):
        b.acquire(wait_s=0.3)
    assert 0.3 <= time.monotonic() - t0 < 1.0
    time.sleep(1.0)  # longer than the TTL: the heartbeat thread kept it
    assert store.r.get(store.keys.lease("job1")) == a.token and not a.lost.is_set()
    a.release()
    assert not store.r.exists(store.keys.lease("job1"))
    b.acquire(wait_s=0)
    assert store.r.get(store.keys.lease("job1")) == b.token
    b.release()


def test_lease_waits_for_a_lapsed_holder_and_detects_loss(store: WorkerStore) -> None:
    # a holder that died: its key expires after the TTL and the next one gets in
    store.r.set(store.keys.lease("job2"), "dead-holder", px=400)
    lease = Lease(store, "job2", ttl_s=0.6)
    t0 = time.monotonic()
    lease.acquire(wait_s=2.0)
    assert 0.2 < time.monotonic() - t0 < 1.5
    store.r.set(store.keys.lease("job2"), "usurper")  # somebody else took it over
    assert lease.lost.wait(1.0)
    lease.release()
    assert store.r.get(store.keys.lease("job2")) == "usurper"  # not ours: untouched


def test_stop_check_polls_redis_at_most_every_poll_s(store: WorkerStore) -> None:
    calls = {"n": 0}
    real = store.cancel_requested

    def counting(job_id: str) -> bool:
        calls["n"] += 1
        return real(job_id)

    store.cancel_requested = counting  # type: ignore[method-assign]
    stop = StopCheck(store, "job3", None, poll_s=0.2)
    t0 = time.monotonic()
    n = 0
    while time.monotonic() - t0 < 0.5:
        assert stop() is False
        n += 1
    assert n > 100 and 2 <= calls["n"] <= 4
    store.r.hset(store.keys.job("job3"), "cancel_requested", "1")
    time.sleep(0.25)
    assert stop() is True and stop.canceled


class Sink:
    def __init__(self) -> None:
        self.calls: list[tuple[Any, ...]] = []

    def stage_started(self, stage: str, resumed_from_step: int) -> None:
        self.calls.append(("started", stage, resumed_from_step))

    def progress(self, p: Any) -> None:
        self.calls.append(("progress", p.step, p.total))

    def stage_finished(self, stage: str, skipped: bool, seconds: float) -> None:
        self.calls.append(("finished", stage, skipped))

    def log(self, stage: str, message: str) -> None:
        self.calls.append(("log", message))


def test_stub_stage_resumes_skips_and_reruns_like_the_runner(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("DM4D_STUB_STEP_S", "0")
    cfg = build_config(JobOptions(refine_steps=10, checkpoint_every=4))
    sink = Sink()
    polls = iter(range(100))
    with pytest.raises(stub_stages.StubInterrupted):
        stub_stages.run_stage(
            tmp_path, "refine", cfg, sink=sink, should_stop=lambda: next(polls) == 6
        )
    assert json.loads((tmp_path / "refine" / "checkpoint.json").read_text()) == {"step": 6}
    assert not (tmp_path / "refine" / "manifest.json").exists()
    sink2 = Sink()
    stub_stages.run_stage(tmp_path, "refine", cfg, sink=sink2)
    assert sink2.calls[0] == ("started", "refine", 6)
    assert [c[1] for c in sink2.calls if c[0] == "progress"] == [7, 8, 9, 10]
    assert sink2.calls[-1] == ("finished", "refine", False)
    assert not (tmp_path / "refine" / "checkpoint.json").exists()
    sink3 = Sink()
    stub_stages.run_stage(tmp_path, "refine", cfg, sink=sink3)
    assert sink3.calls == [("finished", "refine", True)]  # manifest matches: skipped
    sink4 = Sink()
    stub_stages.run_stage(tmp_path, "refine", build_config(JobOptions(refine_steps=3)), sink=sink4)
    assert sink4.calls[0] == ("started", "refine", 0)  # another config: runs again
    with pytest.raises(ValueError, match="stage must be one of"):
        stub_stages.run_stage(tmp_path, "paint", cfg)


def test_stage_outputs_skip_bookkeeping_files(tmp_path: Path) -> None:
    d = tmp_path / "refine"
    (d / "sub").mkdir(parents=True)
    for name in (
        "model.npz",
        "sub/preview.png",
        "manifest.json",
        "checkpoint.pt",
        "x.tmp",
        ".hidden",
        "result.partial.usdc",
    ):
        (d / name).write_bytes(b"1")
    (d / "link").symlink_to(d / "model.npz")
    assert [p.relative_to(d).as_posix() for p in artifacts.stage_outputs(d)] == [
        "model.npz",
        "sub/preview.png",
    ]
    assert artifacts.media_type("a/result.usdz") == "model/vnd.usdz+zip"
    assert artifacts.stage_outputs(tmp_path / "missing") == []


def test_worker_heartbeat_ttl_is_short(store: WorkerStore) -> None:
    pytest.importorskip("fakeredis")
    import fakeredis

    from worker.rq_glue import make_worker
    from worker.settings import WorkerSettings

    conn = fakeredis.FakeRedis()
    w = make_worker(WorkerSettings(heartbeat_s=2, heartbeat_grace_s=3), conn, name="w1")
    assert w.get_heartbeat_ttl(None) == 5  # type: ignore[arg-type]
    assert w.job_monitoring_interval == 2 and w.worker_ttl == 20


def test_die_with_parent_exits_an_orphan() -> None:
    import os

    from worker.rq_glue import die_with_parent

    r, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - child
        die_with_parent(os.getppid() + 10_000)  # "the parent has already died"
        os.write(wfd, b"survived")
        os._exit(0)
    os.close(wfd)
    _, status = os.waitpid(pid, 0)
    assert os.read(r, 100) == b"" and os.WEXITSTATUS(status) == 1
    os.close(r)

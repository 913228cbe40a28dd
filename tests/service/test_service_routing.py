"""Queues by capability: a paper-preset job's GPU stages wait in the ``gpu`` queue while a
CPU-only worker takes other jobs, ``/metrics`` shows each queue's depth and oldest age,
a GPU worker drains it; with ``require_gpu_worker`` such a job is refused at submit time
while no GPU worker is registered."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from svc_stack import Stack, assert_waiting, gauge, post_video, wait_job

pytestmark = pytest.mark.redis


def test_gpu_stages_wait_for_a_gpu_worker(stack: Stack, videos: dict[str, Path]) -> None:
    stack.start_worker(DM4D_SERVES="cpu")
    with stack.client() as c:
        paper = post_video(c, videos["good"], preset="paper", refine_steps=2, dynamic_steps=2)
        assert paper.status_code == 201, paper.text
        paper_id = paper.json()["id"]
        # preprocess is a CPU stage; coarse (a GPU stage of the paper preset) then waits
        wait_job(c, paper_id, lambda j: j["stage"] == "preprocess" and j["progress"] > 0)
        time.sleep(1.0)
        preview_id = post_video(c, videos["good"], refine_steps=2, dynamic_steps=2).json()["id"]
        done = wait_job(c, preview_id, lambda j: j["state"] == "succeeded", 40)
        assert "export/result.usdc" in {a["name"] for a in done["artifacts"]}
        assert_waiting(c, paper_id, "preprocess", "coarse")
        text = c.get("/metrics").text
        assert gauge(text, "dm4d_queue_depth", "gpu") == 1
        assert gauge(text, "dm4d_queue_depth", "cpu") == 0
        assert gauge(text, "dm4d_queue_oldest_age_seconds", "gpu") >= 1.0
        assert gauge(text, "dm4d_queue_workers", "cpu") == 1
        assert gauge(text, "dm4d_queue_workers", "gpu") == 0
        workers = c.get("/v1/workers").json()["items"]
        assert [w["queues"] for w in workers] == [["dm4d", "dm4d-batch"]]

        stack.start_worker(DM4D_SERVES="gpu")
        wait_job(c, paper_id, lambda j: j["state"] == "succeeded", 40)
        ran = {}
        for log in sorted(stack.data_dir.glob("worker-*.log")):
            ran[log.name] = log.read_text()
        gpu_log = ran["worker-1.log"]
        # the GPU-only worker ran the paper job's GPU stages and none of its CPU stages
        for stage in ("coarse", "refine", "dynamic"):
            assert f"{paper_id}-g1-{stage}" in gpu_log, gpu_log
        for stage in ("preprocess", "tracks", "export"):
            assert f"{paper_id}-g1-{stage}" not in gpu_log
        assert f"{paper_id}-g1-export" in ran["worker-0.log"]
        text = c.get("/metrics").text
        assert gauge(text, "dm4d_queue_depth", "gpu") == 0
        assert gauge(text, "dm4d_queue_oldest_age_seconds", "gpu") == 0


def test_refused_without_a_gpu_worker_when_the_operator_says_so(
    redis_url: str, tmp_path: Path, videos: dict[str, Path]
) -> None:
    stack = Stack(redis_url, tmp_path / "data", require_gpu_worker=True)
    try:
        stack.start_worker(DM4D_SERVES="cpu")
        with stack.client() as c:
            deadline = time.monotonic() + 20
            while not c.get("/v1/workers").json()["items"]:
                assert time.monotonic() < deadline
                time.sleep(0.1)
            r = post_video(c, videos["good"], preset="paper")
            assert r.status_code == 503 and r.json()["code"] == "no_capable_worker", r.text
            assert r.json()["detail"] == {
                "capability": "gpu",
                "stages": ["coarse", "refine", "dynamic"],
            }
            assert c.get("/v1/jobs").json()["items"] == []  # nothing was kept
            assert not list((stack.data_dir / "jobs").glob("*/input"))
            # a job that needs no GPU is taken; a paper job that stops before the GPU too
            assert post_video(c, videos["good"]).status_code == 201
            assert (
                post_video(c, videos["good"], preset="paper", until="preprocess").status_code == 201
            )
    finally:
        stack.close()

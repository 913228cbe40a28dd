"""Guidance models as a server-side setting (docs/service.md "Guidance models"): jobs pick
a name the operator registered in ``DM4D_MODELS``, never a path; guidance on a server with
none is a 422 ``guidance_unavailable`` at submit; the worker maps the name to its folder
(``guidance.model_path``); the guided stages go to ``<queue>-gpu-<name>``, which only the
GPU workers that hold the model serve."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from dm4d_stub_runner import RECORDING_SPEC
from svc_stack import Stack, assert_waiting, gauge, post_video, wait_job

from service.settings import ServiceSettings

pytestmark = pytest.mark.redis

MODELS = "zero123xl=/models/zero123-xl,stable=/models/stable-zero123"
GUIDED = {"refine.guidance": "zero123", "dynamic_guidance": "zero123"}


@pytest.fixture
def mstack(redis_url: str, tmp_path: Path) -> Iterator[Stack]:
    """A stack whose API has ``MODELS`` registered (its workers: as each test starts them)."""
    s = Stack(redis_url, tmp_path / "data", models=MODELS)
    yield s
    s.close()


def _error(r: httpx.Response, status: int, code: str) -> dict:
    assert r.status_code == status, (r.status_code, r.text)
    body = dict(r.json())
    assert body["code"] == code, body
    return body


def _wait_workers(c: httpx.Client, n: int) -> list[dict]:
    deadline = time.monotonic() + 20
    while len(items := c.get("/v1/workers").json()["items"]) < n:
        assert time.monotonic() < deadline, items
        time.sleep(0.1)
    return list(items)


def _post_guided(c: httpx.Client, video: Path, model: str) -> str:
    """A short job with guidance in refine and dynamic from ``model``; its id."""
    r = post_video(c, video, guidance_model=model, refine_steps=2, dynamic_steps=2, **GUIDED)
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def test_guidance_without_a_registered_model_is_refused_at_submit(
    stack: Stack, videos: dict[str, Path]
) -> None:
    with stack.client() as c:
        for opts in ({"refine.guidance": "zero123"}, {"dynamic_guidance": "zero123"}):
            body = _error(post_video(c, videos["good"], **opts), 422, "guidance_unavailable")
            assert "DM4D_MODELS" in body["message"], body
            assert body["detail"]["registered"] == []
        body = _error(post_video(c, videos["good"], guidance_model="zero123xl"), 422,
                      "guidance_unavailable")  # fmt: skip
        # a client never names a folder: guidance.model_path is no option
        body = _error(
            post_video(c, videos["good"], **{"guidance.model_path": "/etc"}), 422, "invalid_options"
        )
        err = body["detail"]["errors"][0]
        assert err["loc"] == ["settings"], err  # a dotted key is a setting, and refused
        assert "'guidance.model_path' cannot be set by a job" in err["msg"], err
        # guidance=none asks for nothing
        assert post_video(c, videos["good"], **{"refine.guidance": "none"}).status_code == 201
        assert len(c.get("/v1/jobs").json()["items"]) == 1


def test_model_names_are_checked_against_the_registry(
    mstack: Stack, videos: dict[str, Path]
) -> None:
    with mstack.client() as c:
        body = _error(
            post_video(c, videos["good"], guidance_model="../zero123-xl", **GUIDED),
            422,
            "invalid_options",
        )
        body = _error(
            post_video(c, videos["good"], guidance_model="zero123", **GUIDED),
            422,
            "invalid_options",
        )
        assert "registered: zero123xl, stable" in body["message"], body
        assert body["detail"]["registered"] == ["zero123xl", "stable"]
        assert body["detail"]["errors"][0]["loc"] == ["guidance_model"]
        # a model without a guided stage is a mistake, not a silent no-op
        _error(post_video(c, videos["good"], guidance_model="stable"), 422, "invalid_options")
        picked = post_video(c, videos["good"], guidance_model="stable", **GUIDED)
        assert picked.status_code == 201, picked.text
        opts = picked.json()["options"]
        assert (opts["guidance_model"], opts["refine_guidance"]) == ("stable", "zero123")
        # without a name: the first registered model, written into the job's options
        default = post_video(c, videos["good"], **{"refine.guidance": "zero123"})
        assert default.status_code == 201, default.text
        assert default.json()["options"]["guidance_model"] == "zero123xl"
    with pytest.raises(ValueError, match="must be name=path"):
        ServiceSettings(mode="development", models="zero123xl")


def test_the_worker_maps_the_name_to_its_folder(mstack: Stack, videos: dict[str, Path]) -> None:
    # the worker's own registry decides the folder (the API only knows names)
    mstack.start_worker(DM4D_STAGE_RUNNER=RECORDING_SPEC, DM4D_MODELS="stable=/srv/sz123")
    with mstack.client() as c:
        (w,) = _wait_workers(c, 1)
        assert w["queues"] == [
            "dm4d-gpu-stable",
            "dm4d-gpu",
            "dm4d",
            "dm4d-gpu-stable-batch",
            "dm4d-gpu-batch",
            "dm4d-batch",
        ]
        job_id = _post_guided(c, videos["good"], "stable")
        job = wait_job(c, job_id, lambda j: j["state"] == "succeeded", 40)
    trace = mstack.data_dir / "jobs" / job["id"] / "stub-trace"
    for stage in ("refine", "dynamic"):
        cfg = json.loads((trace / f"{stage}.config.json").read_text())
        assert cfg["guidance"]["model_path"] == "/srv/sz123", cfg["guidance"]
        assert cfg[stage]["guidance"] == "zero123"
    coarse = json.loads((trace / "coarse.config.json").read_text())
    assert coarse["coarse"]["guidance"] == "none"


def test_guided_stages_wait_for_a_worker_that_holds_the_model(
    mstack: Stack, videos: dict[str, Path]
) -> None:
    mstack.start_worker()  # serves gpu,cpu and holds no model
    with mstack.client() as c:
        _wait_workers(c, 1)
        guided_id = _post_guided(c, videos["good"], "zero123xl")
        # preprocess and coarse run; refine then waits in dm4d-gpu-zero123xl
        wait_job(c, guided_id, lambda j: j["stage"] == "coarse" and j["stage_progress"])
        time.sleep(1.0)
        other = post_video(c, videos["good"], refine_steps=2, dynamic_steps=2).json()["id"]
        wait_job(c, other, lambda j: j["state"] == "succeeded", 40)
        assert_waiting(c, guided_id, "coarse", "refine")
        text = c.get("/metrics").text
        assert gauge(text, "dm4d_queue_depth", "gpu-zero123xl") == 1
        assert gauge(text, "dm4d_queue_workers", "gpu-zero123xl") == 0
        assert gauge(text, "dm4d_queue_depth", "gpu-stable") == 0

        mstack.start_worker(DM4D_MODELS="zero123xl=/models/zero123-xl", DM4D_SERVES="gpu")
        wait_job(c, guided_id, lambda j: j["state"] == "succeeded", 40)
    logs = {p.name: p.read_text() for p in mstack.data_dir.glob("worker-*.log")}
    for stage in ("refine", "dynamic"):
        assert f"{guided_id}-g1-{stage}" in logs["worker-1.log"], logs
        assert f"{guided_id}-g1-{stage}" not in logs["worker-0.log"]
    assert f"{guided_id}-g1-coarse" in logs["worker-0.log"]


def test_refused_without_a_worker_holding_the_model_when_the_operator_says_so(
    redis_url: str, tmp_path: Path, videos: dict[str, Path]
) -> None:
    stack = Stack(redis_url, tmp_path / "data", models=MODELS, require_gpu_worker=True)
    try:
        stack.start_worker(DM4D_MODELS="stable=/models/stable-zero123")
        with stack.client() as c:
            _wait_workers(c, 1)
            r = post_video(c, videos["good"], guidance_model="zero123xl", **GUIDED)
            body = _error(r, 503, "no_capable_worker")
            assert body["detail"] == {
                "capability": "gpu",
                "model": "zero123xl",
                "stages": ["refine", "dynamic"],
            }
            assert c.get("/v1/jobs").json()["items"] == []
            # the model a worker holds is taken; so is a job that stops before its guided stage
            assert (
                post_video(c, videos["good"], guidance_model="stable", **GUIDED).status_code == 201
            )
            r = post_video(c, videos["good"], guidance_model="zero123xl", until="coarse", **GUIDED)
            assert r.status_code == 201, r.text
    finally:
        stack.close()

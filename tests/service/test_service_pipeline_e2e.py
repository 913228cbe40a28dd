"""End to end with the real pipeline (tiny settings): upload -> worker runs the pipeline
stages through ``pipeline.runner`` -> succeeded -> download.

``test_real_pipeline_first_stages`` (default suite) runs preprocess and coarse, the fast
part. ``test_real_pipeline_to_usd`` (``slow``: minutes on 2 CPU cores) runs every stage the
pipeline has (``pipeline.runner.STAGE_FUNCS``); when the export stage is there it
downloads ``export/result.usdc`` and opens it, otherwise it checks the last available
stage's artifacts, so nothing here needs to change as stages are added.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from svc_stack import Stack

pytestmark = pytest.mark.redis


def available(wanted: tuple[str, ...]) -> list[str]:
    runner = pytest.importorskip("pipeline.runner")
    stages = [s for s in wanted if s in runner.STAGE_FUNCS]
    if not stages:
        pytest.skip("the pipeline has none of these stages yet")
    return stages


def test_real_pipeline_first_stages(
    redis_url: str, tmp_path: Path, videos: dict[str, Path]
) -> None:
    run_pipeline_job(redis_url, tmp_path, videos, available(("preprocess", "coarse")))


@pytest.mark.slow
def test_real_pipeline_to_usd(redis_url: str, tmp_path: Path, videos: dict[str, Path]) -> None:
    stages = available(("preprocess", "coarse", "refine", "tracks", "dynamic", "export"))
    run_pipeline_job(redis_url, tmp_path, videos, stages, timeout_s=1200)


def run_pipeline_job(
    redis_url: str,
    tmp_path: Path,
    videos: dict[str, Path],
    pipeline_stages: list[str],
    timeout_s: float = 240,
) -> None:
    stack = Stack(redis_url, tmp_path / "data", stages=pipeline_stages)
    try:
        stack.start_worker(DM4D_STAGE_RUNNER="pipeline", DM4D_PROGRESS_INTERVAL_S="0.2")
        opts = {
            "n_frames": 4,
            "resolution": 64,
            "refine_steps": 3,
            "dynamic_steps": 3,
            "checkpoint_every": 2,
        }
        with stack.client() as c:
            r = c.post(
                "/v1/jobs",
                files={"video": ("clip.mp4", videos["good"].read_bytes(), "video/mp4")},
                data={"options": json.dumps(opts)},
            )
            assert r.status_code == 201, r.text
            jid = r.json()["id"]
            deadline = time.monotonic() + timeout_s
            while True:
                job = c.get(f"/v1/jobs/{jid}").json()
                if job["state"] in ("succeeded", "failed", "canceled"):
                    break
                assert time.monotonic() < deadline, f"{job}\n{stack.logs()}"
                time.sleep(0.3)
            assert job["state"] == "succeeded", f"{job}\n{stack.logs()}"
            events = c.get(f"/v1/jobs/{jid}/events/history", params={"limit": 1000}).json()["items"]
            finished = [e["stage"] for e in events if e["type"] == "stage_finished"]
            assert finished == pipeline_stages
            names = {a["name"]: a for a in job["artifacts"]}
            last = pipeline_stages[-1]
            assert any(n.startswith(f"{last}/") for n in names), names
            # the mask preview is announced as soon as preprocess is done, before coarse starts
            kinds = [
                (e["type"], e.get("artifact", {}).get("name") or e.get("stage"))
                for e in events
                if e["type"] in ("artifact", "stage_started")
            ]
            preview = ("artifact", "preprocess/mask_preview.png")
            assert preview in kinds, kinds
            if "coarse" in pipeline_stages:
                assert kinds.index(preview) < kinds.index(("stage_started", "coarse")), kinds
            # the job record says how the object was found (a render on white: its border)
            assert job["mask"]["method"] == "background", job["mask"]
            assert "border is one colour" in job["mask"]["reason"]
            png = c.get(names["preprocess/mask_preview.png"]["url"])
            assert png.content[:8] == b"\x89PNG\r\n\x1a\n"
            assert png.headers["content-type"] == "image/png"
            for a in list(names.values())[:3]:
                body = c.get(a["url"]).content
                assert len(body) == a["size_bytes"]
            if "export" in pipeline_stages:
                usd = c.get(names["export/result.usdc"]["url"]).content
                path = tmp_path / "result.usdc"
                path.write_bytes(usd)
                from pxr import Usd

                stage = Usd.Stage.Open(str(path))
                assert stage.GetDefaultPrim().GetPath().pathString == "/Result"
        manifest = json.loads((stack.data_dir / "jobs" / jid / last / "manifest.json").read_text())
        assert manifest["stage"] == last
        cfg = json.loads((stack.data_dir / "jobs" / jid / "config.json").read_text())
        assert cfg["preprocess"]["n_frames"] == 4 and cfg["refine"]["steps"] == 3
    finally:
        stack.close()

"""The client of docs/service.md ("A complete client") runs as written against a real
stack: its Python block end to end, and its openssl recipe on a signed message."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from svc_stack import ALICE, Stack

from service.embedded import free_port

DOC = Path(__file__).parents[2] / "docs" / "service.md"


def block(lang: str) -> str:
    section = DOC.read_text().split("## A complete client", 1)[1]
    match = re.search(rf"```{lang}\n(.*?)```", section, re.S)
    assert match, f"no {lang} block"
    return match.group(1)


@pytest.mark.redis
def test_the_python_client_of_the_docs_runs(
    redis_url: str, tmp_path: Path, videos: dict[str, Path]
) -> None:
    code = block("python")
    assert len(code.strip().splitlines()) <= 20  # the "a complete client in 20 lines"
    stack = Stack(
        redis_url, tmp_path / "data", webhook_allow_networks=["127.0.0.1/32"], webhook_poll_s=0.05
    )
    try:
        stack.start_worker(DM4D_STUB_PREVIEW="1", DM4D_STUB_STEPS="2", DM4D_STUB_STEP_S="0.002")
        out = tmp_path / "client"
        out.mkdir()
        env = {
            **os.environ,
            "DM4D_SERVER": stack.api.url,
            "DM4D_API_KEY": ALICE,
            "VIDEO": str(videos["good"]),
            "HOOK_PORT": str(free_port()),
        }
        run = subprocess.run(
            [sys.executable, "-c", code], cwd=out, env=env, capture_output=True, text=True,
            timeout=120,
        )  # fmt: skip
        assert run.returncode == 0, run.stderr + stack.logs()
        assert run.stdout == "succeeded ['poster', 'preview_mp4', 'usdc']\n"
        with stack.client() as c:
            (job,) = c.get("/v1/jobs").json()["items"]
        job_id = job["id"]
        job_dir = stack.data_dir / "jobs" / job_id / "export"
        for name, file in (("usdc", "result.usdc"), ("preview_mp4", "preview.mp4")):
            assert (out / f"{job_id}-{name}").read_bytes() == (job_dir / file).read_bytes()
    finally:
        stack.close()


def test_the_openssl_recipe_of_the_docs_verifies(tmp_path: Path) -> None:
    from service.webhooks import new_secret, signed_headers

    lines = block("bash").splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("KEYHEX="))
    recipe = "\n".join(lines[start : start + 4]) + "\necho verified\n"
    secret = new_secret()
    body = b'{"type":"job.completed","data":{"x":"\\u00e9 \\n"}}'
    (tmp_path / "body.json").write_bytes(body)
    h = signed_headers(secret, "msg_abc_1-0", body)
    env = {
        "PATH": os.environ["PATH"],
        "SECRET": secret,
        "WEBHOOK_ID": h["webhook-id"],
        "WEBHOOK_TIMESTAMP": h["webhook-timestamp"],
        "WEBHOOK_SIGNATURE": h["webhook-signature"],
    }
    ok = subprocess.run(["bash", "-c", recipe], cwd=tmp_path, env=env, capture_output=True)
    assert ok.returncode == 0 and ok.stdout == b"verified\n", ok.stderr
    (tmp_path / "body.json").write_bytes(body.replace(b"completed", b"Completed"))
    bad = subprocess.run(["bash", "-c", recipe], cwd=tmp_path, env=env, capture_output=True)
    assert bad.returncode == 1 and b"bad signature" in bad.stderr


def test_every_store_and_routing_variable_is_documented_and_composed() -> None:
    """The "three hosts" recipe and the configuration tables name every variable of the
    artifact store and the queues; compose has MinIO (profile s3) and a GPU worker."""
    import yaml

    from api_schema.blobstore import StoreSettings
    from worker.settings import WorkerSettings

    text = DOC.read_text()
    names = set(StoreSettings.model_fields) | {"serves", "checkpoint_sync_s"}
    names |= {"download_redirect", "download_url_ttl_s", "gpu_presets", "gpu_stages"}
    names |= {"require_gpu_worker"}
    for name in sorted(names):
        assert f"`DM4D_{name.upper()}`" in text, name
    recipe = text.split("### Three hosts", 1)[1].split("\n## ", 1)[0]
    for var in ("REDIS_URL", "DM4D_ARTIFACT_STORE", "DM4D_S3_ENDPOINT_URL", "AWS_ACCESS_KEY_ID"):
        assert var in recipe
    assert "--serves cpu" in recipe and "--serves gpu" in recipe
    assert WorkerSettings(serves="cpu").queues == ["dm4d"]
    assert WorkerSettings().queues == ["dm4d-gpu", "dm4d"]
    spec = yaml.safe_load((DOC.parents[1] / "docker" / "compose.yaml").read_text())
    services = spec["services"]
    assert services["minio"]["profiles"] == ["s3"] and "minio-data" in spec["volumes"]
    assert services["minio-init"]["depends_on"]["minio"]["condition"] == "service_healthy"
    assert services["worker-cuda"]["profiles"] == ["gpu"]
    assert services["worker-cuda"]["environment"]["DM4D_SERVES"].startswith("${")
    for name in ("api", "worker", "reaper", "worker-cuda"):
        env = services[name]["environment"]
        assert {"DM4D_ARTIFACT_STORE", "DM4D_S3_ENDPOINT_URL", "AWS_ACCESS_KEY_ID"} <= set(env)

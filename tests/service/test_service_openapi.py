"""The OpenAPI document generated from the app, and the settings' safety checks (no Redis
needed: the app opens no connection until a request arrives)."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from api_schema import ErrorCode
from service.app import create_app
from service.auth import KeyRing
from service.settings import ServiceSettings, hash_key, parse_api_key

KEY = "k" * 24


def dev(**kw: object) -> ServiceSettings:
    kw.setdefault("data_dir", "/nonexistent-dm4d-data")  # never created: no request needs it
    return ServiceSettings(mode="development", api_keys=[f"alice:{KEY}"], **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def spec() -> dict:
    return create_app(dev()).openapi()


def test_schema_has_the_contract_components(spec: dict) -> None:
    names = set(spec["components"]["schemas"])
    for model in (
        "JobPublic",
        "JobOptions",
        "JobList",
        "ErrorBody",
        "ArtifactList",
        "ArtifactPublic",
        "EventList",
        "StatusEvent",
        "StageStartedEvent",
        "StageFinishedEvent",
        "ProgressEvent",
        "ArtifactEvent",
        "RetryingEvent",
        "LogEvent",
        "WorkerList",
        "JobState",
        "InputInfo",
    ):
        assert model in names, model
    items = spec["components"]["schemas"]["EventList"]["properties"]["items"]["items"]
    assert items["discriminator"]["propertyName"] == "type"
    assert set(items["discriminator"]["mapping"]) == {
        "status",
        "stage_started",
        "stage_finished",
        "progress",
        "artifact",
        "retrying",
        "log",
    }
    states = spec["components"]["schemas"]["JobState"]["enum"]
    assert states == ["queued", "running", "succeeded", "failed", "canceled"]
    opts = spec["components"]["schemas"]["JobOptions"]
    assert opts["additionalProperties"] is False
    n_frames = opts["properties"]["n_frames"]["anyOf"][0]
    assert (n_frames["minimum"], n_frames["maximum"]) == (1, 512)
    assert spec["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"


def _error_ref(resp: dict) -> str:
    return resp["content"]["application/json"]["schema"]["$ref"]


def test_every_route_documents_its_errors(spec: dict) -> None:
    paths = spec["paths"]
    public = {"/healthz", "/readyz", "/metrics"}
    for path, ops in paths.items():
        for method, op in ops.items():
            codes = {int(c) for c in op["responses"] if c != "default"}
            errors = {c for c in codes if c >= 400}
            if path not in public:
                assert 401 in errors, (method, path)
            if "{job_id}" in path:
                assert 404 in errors, (method, path)
            if op.get("parameters") or op.get("requestBody"):
                assert 422 in errors, (method, path)
            for c in errors:
                assert _error_ref(op["responses"][str(c)]).endswith("/ErrorBody"), (method, path, c)
    create = paths["/v1/jobs"]["post"]
    assert {400, 401, 409, 413, 415, 422, 429} <= {int(c) for c in create["responses"]}
    for code in ("upload_too_large", "not_a_video", "truncated_video", "empty_upload"):
        assert any(code in r.get("description", "") for r in create["responses"].values()), code
    body = create["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert body["required"] == ["video"] and body["properties"]["video"]["format"] == "binary"
    download = paths["/v1/jobs/{job_id}/artifacts/{name}"]["get"]
    assert {200, 206, 400, 404, 416} <= {int(c) for c in download["responses"]}
    assert "/v1/jobs/{job_id}/events/sse" in paths and "/v1/workers" in paths


def test_insecure_settings_are_refused_outside_development() -> None:
    with pytest.raises(ValidationError, match="no API keys"):
        ServiceSettings(mode="production")
    with pytest.raises(ValidationError, match="shorter than 16"):
        ServiceSettings(mode="production", api_keys=["alice:short"])
    with pytest.raises(ValidationError, match="CORS origin"):
        ServiceSettings(mode="production", api_keys=[f"alice:{KEY}"], cors_origins=["*"])
    with pytest.raises(ValidationError, match="64 lowercase hex"):
        ServiceSettings(mode="development", api_keys=["alice:sha256:abc"])
    ok = ServiceSettings(mode="production", api_keys=[f"alice:sha256:{hash_key(KEY)}", "b" * 20])
    assert [k.owner for k in ok.parsed_keys()] == ["alice", f"key-{hash_key('b' * 20)[:8]}"]
    assert dev().stages == ["preprocess", "coarse", "refine", "tracks", "dynamic", "export"]


def test_settings_from_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("REDIS_URL", "redis://example:6380/2")
    monkeypatch.setenv("DM4D_MODE", "development")
    monkeypatch.setenv("DM4D_API_KEYS", f"alice:{KEY}, bob:{KEY}x")
    monkeypatch.setenv("DM4D_STAGES", "refine,preprocess")
    monkeypatch.setenv("DM4D_RETRY_INTERVALS", "1,2")
    monkeypatch.setenv("DM4D_MAX_UPLOAD_BYTES", "1000")
    s = ServiceSettings()
    assert s.redis_url == "redis://example:6380/2" and s.max_upload_bytes == 1000
    assert [k.owner for k in s.parsed_keys()] == ["alice", "bob"]
    assert s.stages == ["preprocess", "refine"] and s.retry_intervals == [1, 2]
    monkeypatch.setenv("DM4D_STAGES", "preprocess,paint")
    with pytest.raises(ValidationError, match="stages"):
        ServiceSettings()


def test_keyring_holds_hashes_only() -> None:
    ring = KeyRing(
        [parse_api_key(f"alice:{KEY}"), parse_api_key(f"bob:sha256:{hash_key('x' * 20)}")]
    )
    assert ring.owner_of(KEY) == "alice" and ring.owner_of("x" * 20) == "bob"
    assert (
        ring.owner_of(KEY[:-1]) is None
        and ring.owner_of("") is None
        and ring.owner_of(None) is None
    )
    assert KEY not in repr(vars(ring))


def test_cors_off_by_default_and_on_when_configured(tmp_path: Path) -> None:
    pre = {"Origin": "https://example.org", "Access-Control-Request-Method": "GET"}
    with TestClient(create_app(dev(data_dir=tmp_path))) as c:
        r = c.options("/healthz", headers=pre)
        assert "access-control-allow-origin" not in r.headers
        assert "access-control-allow-origin" not in c.get("/healthz", headers=pre).headers
    with TestClient(create_app(dev(data_dir=tmp_path, cors_origins=["https://example.org"]))) as c:
        r = c.options("/v1/jobs", headers=pre)
        assert r.headers["access-control-allow-origin"] == "https://example.org"
        assert (
            c.options("/v1/jobs", headers={**pre, "Origin": "https://evil.example"}).status_code
            == 400
        )


def test_error_codes_are_unique_and_documented() -> None:
    from api_schema.errors import ERROR_STATUS

    values = [c.value for c in ErrorCode]
    assert len(values) == len(set(values))
    job_only = {
        "stage_failed",
        "stage_unavailable",
        "stage_timeout",
        "worker_lost",
        "invalid_input",
    }
    assert {c.value for c in ERROR_STATUS} == set(values) - job_only
    doc = (Path(__file__).parents[2] / "docs" / "service.md").read_text()
    for v in values:
        assert f"`{v}`" in doc, f"docs/service.md does not document {v}"


def test_the_api_reports_the_package_version() -> None:
    from importlib.metadata import version

    from service.app import VERSION

    assert VERSION == version("dm4d")  # from pyproject, not a copy in the service

"""Named outputs, signed URLs and HTTP manners against a real redis-server, the API and a
real worker (stub stages that write a real H.264 preview): the outputs map and metrics,
signed URLs with and without a header (Range, HEAD, expiry, a changed byte, key rotation),
ETag/If-None-Match, Content-Disposition, OPTIONS, pagination ``next``, ``Prefer: wait``,
and the preview playing in Chromium's ``<video>`` from its signed URL."""

from __future__ import annotations

import contextlib
import hashlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import httpx
import pytest
from svc_stack import LiveApi, Stack, post_video, wait_job

pytestmark = pytest.mark.redis
KEYS = ["k1:" + "a" * 32]
FAST = {"refine_steps": 3, "dynamic_steps": 3}
TERMINAL = ("succeeded", "failed", "canceled")


@contextlib.contextmanager
def finished_job(
    redis_url: str, data: Path, video: Path, **overrides: Any
) -> Iterator[tuple[Stack, dict[str, Any]]]:
    """A stack (signing key ``KEYS``) and one succeeded job with a preview."""
    s = Stack(redis_url, data, url_signing_keys=KEYS, **overrides)
    try:
        s.start_worker(DM4D_STUB_PREVIEW="1")
        with s.client() as c:
            r = post_video(c, video, **FAST)
            assert r.status_code == 201, r.text
            job = wait_job(c, r.json()["id"], lambda j: j["state"] in TERMINAL, timeout=60)
            assert job["state"] == "succeeded", s.logs()
        yield s, job
    finally:
        s.close()


@pytest.fixture
def done(
    redis_url: str, tmp_path: Path, videos: dict[str, Path]
) -> Iterator[tuple[Stack, dict[str, Any]]]:
    with finished_job(redis_url, tmp_path / "data", videos["good"]) as pair:
        yield pair


def test_outputs_map_and_metrics(done: tuple[Stack, dict[str, Any]]) -> None:
    stack, job = done
    outs = job["outputs"]
    assert set(outs) == {"usdc", "preview_mp4", "poster"}
    job_dir = stack.data_dir / "jobs" / job["id"]
    for name, artifact, media in (
        ("usdc", "export/result.usdc", "application/octet-stream"),
        ("preview_mp4", "export/preview.mp4", "video/mp4"),
        ("poster", "export/poster.png", "image/png"),
    ):
        o = outs[name]
        data = (job_dir / artifact).read_bytes()
        assert o["artifact"] == artifact and o["media_type"] == media
        assert o["size"] == len(data) and o["sha256"] == hashlib.sha256(data).hexdigest()
        assert o["url"] == f"{stack.api.url}/v1/jobs/{job['id']}/outputs/{name}"
        assert o["signed_url"].startswith(o["url"] + "?sig=k1.")
    # intermediates stay under artifacts only
    names = {a["name"] for a in job["artifacts"]}
    assert "preprocess/preprocess.json" in names and "export/preview.mp4" in names
    assert all(a["sha256"] and len(a["sha256"]) == 64 for a in job["artifacts"])
    m = job["metrics"]
    assert set(m["stages"]) == set(job["stages"]) and all(v > 0 for v in m["stages"].values())
    assert m["predict_time"] == pytest.approx(sum(m["stages"].values()), abs=1e-5)
    assert m["total_time"] >= m["predict_time"]


def test_signed_urls_open_one_output_until_they_expire(
    done: tuple[Stack, dict[str, Any]],
) -> None:
    from service.signing import UrlSigner

    stack, job = done
    o = job["outputs"]["preview_mp4"]
    data = (stack.data_dir / "jobs" / job["id"] / "export/preview.mp4").read_bytes()
    with httpx.Client(timeout=30) as anon:  # no Authorization header
        r = anon.get(o["signed_url"])
        assert r.status_code == 200 and r.content == data
        assert r.headers["content-type"] == "video/mp4"
        assert r.headers["etag"] == f'"{o["sha256"]}"'
        assert r.headers["content-disposition"] == (
            f'inline; filename="dm4d-{job["id"]}-preview.mp4"'
        )
        r = anon.get(o["signed_url"], headers={"Range": "bytes=10-19"})
        assert r.status_code == 206 and r.content == data[10:20]
        assert r.headers["content-range"] == f"bytes 10-19/{len(data)}"
        r = anon.head(o["signed_url"])
        assert r.status_code == 200 and r.content == b""
        assert r.headers["content-length"] == str(len(data))
        # the plain URL needs the key
        r = anon.get(o["url"])
        assert r.status_code == 401 and r.json()["code"] == "unauthorized"
        sig = parse_qs(urlsplit(o["signed_url"]).query)["sig"][0]
        base = o["url"]
        # a changed byte anywhere in the token
        for i in (0, len(sig) // 2, len(sig) - 1):
            bad = sig[:i] + ("A" if sig[i] != "A" else "B") + sig[i + 1 :]
            r = anon.get(f"{base}?sig={bad}")
            assert r.status_code == 403 and r.json()["code"] == "invalid_signature", bad
        # another output or another job with the same token
        r = anon.get(base.replace("preview_mp4", "usdc") + f"?sig={sig}")
        assert r.status_code == 403 and r.json()["code"] == "invalid_signature"
        other_job = "0" * 23
        r = anon.get(base.replace(job["id"], other_job) + f"?sig={sig}")
        assert r.status_code == 403 and r.json()["code"] == "invalid_signature"
        # expired (signed with the server's key, expiry a second ago)
        signer = UrlSigner.from_setting(KEYS)
        old = signer.sign(job["id"], "preview_mp4", int(time.time()) - 1)
        r = anon.get(f"{base}?sig={old}")
        assert r.status_code == 403 and r.json()["code"] == "signature_expired"
        fresh = signer.sign(job["id"], "preview_mp4", int(time.time()) + 60)
        assert anon.get(f"{base}?sig={fresh}").content == data
    # rotating the key revokes every URL the old one signed
    rotated = stack.settings.model_copy(
        update={"url_signing_keys": ["k2:" + "b" * 32], "maintenance": False}
    )
    api2 = LiveApi(rotated)
    try:
        with httpx.Client(timeout=30) as anon:
            moved = o["signed_url"].replace(stack.api.url, api2.url)
            r = anon.get(moved)
            assert r.status_code == 403 and r.json()["code"] == "invalid_signature"
        with api2.client() as c:
            new = c.get(f"/v1/jobs/{job['id']}").json()["outputs"]["preview_mp4"]["signed_url"]
        assert "?sig=k2." in new and httpx.get(new, timeout=30).content == data
    finally:
        api2.stop()


def test_etag_304_head_and_disposition(done: tuple[Stack, dict[str, Any]]) -> None:
    stack, job = done
    art = next(a for a in job["artifacts"] if a["name"] == "export/result.usdc")
    with stack.client() as c:
        url = f"/v1/jobs/{job['id']}/artifacts/export/result.usdc"
        r = c.get(url)
        etag = r.headers["etag"]
        assert r.status_code == 200 and etag == f'"{art["sha256"]}"'
        assert hashlib.sha256(r.content).hexdigest() == art["sha256"]
        assert r.headers["content-disposition"] == (
            f'attachment; filename="{job["id"]}-export-result.usdc"'
        )
        r = c.get(url, headers={"If-None-Match": etag})
        assert r.status_code == 304 and r.content == b"" and r.headers["etag"] == etag
        r = c.get(url, headers={"If-None-Match": f'"other", W/{etag}'})
        assert r.status_code == 304
        r = c.get(url, headers={"If-None-Match": '"0000"'})
        assert r.status_code == 200 and len(r.content) == art["size_bytes"]
        h = c.head(url)
        assert h.status_code == 200 and h.content == b""
        assert h.headers["content-length"] == str(art["size_bytes"]) and h.headers["etag"] == etag
        # If-Range with a stale tag sends the whole file, with the current one the range
        r = c.get(url, headers={"Range": "bytes=0-3", "If-Range": '"stale"'})
        assert r.status_code == 200 and len(r.content) == art["size_bytes"]
        r = c.get(url, headers={"Range": "bytes=0-3", "If-Range": etag})
        assert r.status_code == 206 and len(r.content) == 4
        # outputs: same ETag with the key; a HEAD of a missing output is 404
        r = c.get(f"/v1/jobs/{job['id']}/outputs/usdc", headers={"If-None-Match": etag})
        assert r.status_code == 304
        assert c.head(f"/v1/jobs/{job['id']}/outputs/glb").status_code == 404
        r = c.get(f"/v1/jobs/{job['id']}/outputs/glb")
        assert r.status_code == 404 and r.json()["code"] == "output_not_found"
        r = c.get(f"/v1/jobs/{job['id']}/outputs/nonsense")
        assert r.status_code == 404 and r.json()["code"] == "output_not_found"
        assert r.json()["detail"]["names"][:2] == ["glb", "metrics_json"]


def test_options_lists_the_methods_of_a_path(stack: Stack) -> None:
    with stack.client() as c:
        cases = {
            "/v1/jobs": "GET, OPTIONS, POST",
            "/v1/jobs/0123456789abcdef0123456": "DELETE, GET, OPTIONS",
            "/v1/jobs/0123456789abcdef0123456/outputs/usdc": "GET, HEAD, OPTIONS",
            "/v1/jobs/0123456789abcdef0123456/artifacts/export/result.usdc": "GET, HEAD, OPTIONS",
            "/v1/jobs/0123456789abcdef0123456/cancel": "OPTIONS, POST",
        }
        for path, allow in cases.items():
            r = c.options(path)
            assert r.status_code == 204 and r.headers["allow"] == allow, (path, r.headers)
        assert c.options("/v1/nothing-here").status_code in (404, 405)


def test_pagination_next_urls_and_prefer_wait(stack: Stack, videos: dict[str, Path]) -> None:
    stack.start_worker()
    with stack.client() as c:
        t0 = time.monotonic()
        r = c.post(
            "/v1/jobs",
            files={"video": ("clip.mp4", videos["good"].read_bytes(), "video/mp4")},
            data={"options": '{"refine_steps": 3, "dynamic_steps": 3, "batch": "b1"}'},
            headers={"Prefer": "wait=30"},
        )
        waited = time.monotonic() - t0
        assert r.status_code == 201, r.text
        assert r.headers["preference-applied"] == "wait=30"
        assert r.json()["state"] == "succeeded" and waited < 30
        ids = {r.json()["id"]}
        for _ in range(2):
            ids.add(post_video(c, videos["good"], batch="b1", **FAST).json()["id"])
        seen: list[str] = []
        page = c.get("/v1/jobs", params={"limit": 1, "batch": "b1"}).json()
        while True:
            seen += [j["id"] for j in page["items"]]
            if page["next"] is None:
                break
            assert page["next"].startswith(f"{stack.api.url}/v1/jobs?")
            q = parse_qs(urlsplit(page["next"]).query)
            assert q["limit"] == ["1"] and q["batch"] == ["b1"]
            assert q["cursor"] == [page["next_cursor"]]
            page = c.get(page["next"]).json()
        assert len(seen) == 3 and set(seen) == ids and seen == sorted(seen, reverse=True)


@pytest.mark.browser
def test_signed_preview_plays_in_chromium_video(done: tuple[Stack, dict[str, Any]]) -> None:
    """The signed URL is the ``src`` of a ``<video>`` on a page of another origin: no
    header, Range requests from the browser; it decodes frames of the right size."""
    from test_service_dashboard import ARGS, CHROMIUM

    if not Path(CHROMIUM).exists():
        pytest.skip("needs Chromium")
    sync_api = pytest.importorskip("playwright.sync_api")
    stack, job = done
    src = job["outputs"]["preview_mp4"]["signed_url"]
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            page = browser.new_page()
            page.set_content("<video id='v' muted playsinline preload='auto'></video>")
            result = page.evaluate(
                """async (src) => {
                    const v = document.getElementById('v');
                    const done = new Promise((resolve) => {
                        v.addEventListener('loadeddata', () => resolve('loaded'));
                        v.addEventListener('error', () => resolve('error ' + v.error.code));
                    });
                    v.src = src;
                    const how = await done;
                    let played = false;
                    if (how === 'loaded') {
                        await v.play();
                        await new Promise((r) => setTimeout(r, 500));
                        played = v.currentTime > 0;
                    }
                    return {how, w: v.videoWidth, h: v.videoHeight, d: v.duration, played};
                }""",
                src,
            )
            assert result["how"] == "loaded", result
            assert (result["w"], result["h"]) == (64, 64)
            assert result["d"] == pytest.approx(2.0, abs=0.1) and result["played"]
            # a changed byte of the MAC, or an expired token: the browser gets no video
            from service.signing import UrlSigner

            expired = UrlSigner.from_setting(KEYS).sign(
                job["id"], "preview_mp4", int(time.time()) - 1
            )
            base = src.split("?", 1)[0]
            flipped = src[:-1] + ("A" if src[-1] != "A" else "B")
            for url, want in (
                (flipped, "error"),
                (f"{base}?sig={expired}", "error"),
                (src, "loaded"),
            ):
                how = page.evaluate(
                    """async (src) => {
                        const v = document.createElement('video');
                        const r = new Promise((resolve) => {
                            v.addEventListener('loadeddata', () => resolve('loaded'));
                            v.addEventListener('error', () => resolve('error'));
                        });
                        v.src = src;
                        return await r;
                    }""",
                    url,
                )
                assert how == want, url
        finally:
            browser.close()


def test_url_tokens_bind_key_job_output_and_expiry() -> None:
    from service.errors import ApiError
    from service.signing import UrlSigner

    old = UrlSigner.from_setting(["old:" + "o" * 20])
    both = UrlSigner.from_setting(["new:" + "n" * 20, "old:" + "o" * 20])
    job = "0123456789abcdef0123456"
    t = old.sign(job, "usdc", 2_000_000_000)
    both.verify(t, job, "usdc", now=1_999_999_999)  # the old key still verifies
    assert both.sign(job, "usdc", 2_000_000_000).startswith("new.2000000000.")

    def code(signer: UrlSigner, token: str, job_id: str = job, name: str = "usdc") -> str:
        try:
            signer.verify(token, job_id, name, now=1_999_999_999)
        except ApiError as exc:
            return exc.code.value
        return "ok"

    assert code(UrlSigner.from_setting(["new:" + "n" * 20]), t) == "invalid_signature"
    assert code(both, t, name="glb") == "invalid_signature"
    assert code(both, t, job_id="f" * 23) == "invalid_signature"
    assert code(both, t.replace(".2000000000.", ".2000000001.")) == "invalid_signature"
    assert code(both, "garbage") == "invalid_signature"
    late = old.sign(job, "usdc", 1_999_999_999)
    assert code(both, late) == "signature_expired"


def test_output_names_are_the_export_stages_files() -> None:
    """Every named output is a file the export stage writes (its *_NAME constants), and
    every result file it writes at the top of export/ has a name."""
    from api_schema.jobs import OUTPUT_ARTIFACTS

    export = pytest.importorskip("pipeline.stages.export")
    written = {v for k, v in vars(export).items() if k.endswith("_NAME") and isinstance(v, str)}
    assert {a.removeprefix("export/") for a in OUTPUT_ARTIFACTS.values()} == written

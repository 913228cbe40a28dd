"""Webhooks against a real redis-server, the API, a real worker (stub stages) and a local
receiver: signed (checked with the `standardwebhooks` package, the recipe docs/service.md
documents), in order, each event once; retried with backoff; private destinations refused
unless the operator allows them; a slow receiver never holds up a stage."""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from receiver import Receiver
from svc_stack import LiveApi, Stack, post_video, wait_job

pytestmark = pytest.mark.redis
ALLOW = {"webhook_allow_networks": ["127.0.0.1/32"], "webhook_poll_s": 0.05}
FAST = {"refine_steps": 3, "dynamic_steps": 3}  # stub stages of a few steps


@contextlib.contextmanager
def receiving(
    redis_url: str, data: Path, rx: Receiver, **overrides: Any
) -> Iterator[tuple[Stack, httpx.Client]]:
    """A stack that may send to 127.0.0.1, with a worker, and a client of it; stops the
    receiver ``rx`` too."""
    s = Stack(redis_url, data, **{**ALLOW, **overrides})
    try:
        s.start_worker()
        with s.client() as c:
            yield s, c
    finally:
        s.close()
        rx.close()


def hooked_job(c: httpx.Client, video: Path, rx: Receiver, **options: Any) -> str:
    r = post_video(c, video, webhook=rx.url, **FAST, **options)
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def secret_of(c: httpx.Client) -> str:
    r = c.get("/v1/webhook-secret")
    assert r.status_code == 200
    return str(r.json()["secret"])


def test_webhooks_arrive_signed_in_order_once(
    redis_url: str, tmp_path: Path, videos: dict[str, Path]
) -> None:
    from standardwebhooks.webhooks import Webhook, WebhookVerificationError

    rx = Receiver()
    with receiving(redis_url, tmp_path / "data", rx) as (stack, c):
        secret = secret_of(c)
        assert secret.startswith("whsec_") and secret == secret_of(c)  # stable
        job_id = hooked_job(c, videos["good"], rx)
        job = wait_job(c, job_id, lambda j: j["state"] == "succeeded")
        n = 2 + len(job["stages"])  # start, one per stage, completed
        got = rx.wait_for(n)
        time.sleep(0.5)  # nothing more comes
        assert len(rx.got) == n
        hook = Webhook(secret)
        payloads = [hook.verify(m.body, m.headers) for m in got]  # raises if unsigned
        assert [p["type"] for p in payloads] == (
            ["job.start"] + ["job.stage"] * len(job["stages"]) + ["job.completed"]
        )
        assert [p["data"]["event"]["stage"] for p in payloads[1:-1]] == job["stages"]
        ids = [m.headers["webhook-id"] for m in got]
        assert len(set(ids)) == n
        event_ids = [p["data"]["event"]["id"] for p in payloads]
        assert event_ids == sorted(event_ids, key=lambda e: tuple(map(int, e.split("-"))))
        last = payloads[-1]["data"]["job"]
        assert last["state"] == "succeeded" and last["id"] == job_id
        assert last["outputs"]["usdc"]["url"].startswith("http://127.0.0.1:")
        # a changed byte, or another key's secret, does not verify
        tampered = got[-1].body.replace(b"succeeded", b"succeedeD")
        with pytest.raises(WebhookVerificationError):
            hook.verify(tampered, got[-1].headers)
        other = c.post("/v1/webhook-secret/rotate").json()["secret"]
        assert other != secret
        with pytest.raises(WebhookVerificationError):
            Webhook(other).verify(got[-1].body, got[-1].headers)
        # the delivery log on the job
        log = wait_job(c, job_id, lambda j: len(j["webhook_deliveries"]) == n)
        deliveries = log["webhook_deliveries"]
        assert [d["id"] for d in deliveries] == ids
        assert all(d["state"] == "delivered" and d["attempts"] == 1 for d in deliveries)
        assert {d["last_status"] for d in deliveries} == {204}


def test_a_failing_receiver_gets_the_event_on_the_third_try(
    redis_url: str, tmp_path: Path, videos: dict[str, Path]
) -> None:
    from standardwebhooks.webhooks import Webhook

    rx = Receiver(fail_first=2)
    retries = [0.3, 0.6, 5.0]
    with receiving(redis_url, tmp_path / "data", rx, webhook_retry_s=retries) as (_, c):
        job_id = hooked_job(c, videos["good"], rx, webhook_events=["completed"])
        got = rx.wait_for(3)
        time.sleep(0.5)
        assert len(rx.got) == 3  # one event, tried three times, delivered once
        assert [m.status for m in got] == [500, 500, 204]
        assert len({m.headers["webhook-id"] for m in got}) == 1
        hook = Webhook(secret_of(c))
        assert {hook.verify(m.body, m.headers)["type"] for m in got} == {"job.completed"}
        gaps = [b.at - a.at for a, b in zip(got, got[1:], strict=False)]
        print(f"retry gaps: {[round(g, 3) for g in gaps]} s (backoff {retries[:2]})")
        assert gaps[0] >= retries[0] - 0.01 and gaps[1] >= retries[1] - 0.01
        assert gaps[0] < retries[0] + 1.0 and gaps[1] < retries[1] + 1.0
        job = wait_job(c, job_id, lambda j: j["webhook_deliveries"][0]["state"] == "delivered")
        (d,) = job["webhook_deliveries"]
        assert d["attempts"] == 3 and d["last_status"] == 204 and d["event"] == "completed"


def test_a_receiver_that_never_answers_well_is_given_up(
    redis_url: str, tmp_path: Path, videos: dict[str, Path]
) -> None:
    rx = Receiver(fail_first=100)
    with receiving(redis_url, tmp_path / "data", rx, webhook_retry_s=[0.1]) as (_, c):
        job_id = hooked_job(c, videos["good"], rx, webhook_events=["start", "completed"])
        job = wait_job(
            c,
            job_id,
            lambda j: (
                len(j["webhook_deliveries"]) == 2
                and all(d["state"] == "failed" for d in j["webhook_deliveries"])
            ),
        )
        assert [d["attempts"] for d in job["webhook_deliveries"]] == [2, 2]
        assert job["webhook_deliveries"][0]["last_error"] == "HTTP 500"
        assert len(rx.got) == 4


def test_a_slow_receiver_never_holds_up_a_stage(
    redis_url: str, tmp_path: Path, videos: dict[str, Path]
) -> None:
    rx = Receiver(delay_s=3.0)
    with receiving(redis_url, tmp_path / "data", rx) as (_, c):
        job_id = hooked_job(c, videos["good"], rx)
        job = wait_job(c, job_id, lambda j: j["state"] == "succeeded")
        received_by_then = len(rx.got)
        n = len(job["stages"]) + 2
        # the messages go one after the other (3 s each); the stages did not wait
        assert received_by_then < n - 1, received_by_then


@pytest.mark.parametrize(
    "url",
    [
        "http://127.0.0.1:{port}/hook",
        "http://localhost:{port}/hook",
        "http://[::1]:{port}/hook",
        "http://10.1.2.3/hook",
        "http://169.254.169.254/latest/meta-data",
        "http://user:pw@example.com/hook",
    ],
)
def test_private_destinations_are_refused_unless_allowed(
    stack: Stack, videos: dict[str, Path], url: str
) -> None:
    rx = Receiver()
    try:
        port = rx.url.split(":")[2].split("/")[0]
        with stack.client() as c:
            r = post_video(c, videos["good"], webhook=url.format(port=port))
            assert r.status_code == 422, r.text
            body = r.json()
            assert body["code"] == "webhook_not_allowed"
            assert body["detail"]["errors"][0]["loc"] == ["webhook"]
            assert c.get("/v1/jobs").json()["items"] == []  # no job was made
        assert rx.got == []
        assert str(stack.data_dir) not in r.text
    finally:
        rx.close()


def test_webhook_options_are_validated(stack: Stack, videos: dict[str, Path]) -> None:
    with stack.client() as c:
        for bad in (
            {"webhook": "ftp://example.com/x"},
            {"webhook": "not a url"},
            {"webhook_events": ["finished"]},
            {"webhook_events": []},
        ):
            r = post_video(c, videos["good"], **bad)
            assert r.status_code == 422 and r.json()["code"] == "invalid_options", (bad, r.text)
    with stack.client(None) as c:
        assert c.get("/v1/webhook-secret").status_code == 401


def test_signing_matches_the_documented_recipe() -> None:
    """The signature is base64(HMAC-SHA256(secret bytes, "<id>.<timestamp>.<body>"))."""
    import base64
    import hashlib
    import hmac

    from standardwebhooks.webhooks import Webhook

    from service.webhooks import new_secret, signed_headers

    secret = new_secret()
    body = json.dumps({"type": "job.completed"}).encode()
    headers = signed_headers(secret, "msg_1", body, now=time.time())
    key = base64.b64decode(secret.removeprefix("whsec_"))
    mac = hmac.new(key, f"msg_1.{headers['webhook-timestamp']}.".encode() + body, hashlib.sha256)
    assert headers["webhook-signature"] == "v1," + base64.b64encode(mac.digest()).decode()
    assert Webhook(secret).verify(body, headers) == {"type": "job.completed"}


def test_the_queue_survives_an_api_restart_and_two_apis_send_once(
    redis_url: str, tmp_path: Path, videos: dict[str, Path]
) -> None:
    """A message whose first try failed is in Redis, not in the process: a new API process
    (on the same Redis) delivers it. Two API processes at once send each message once
    (one holds the maintenance lock)."""
    rx = Receiver(fail_first=1)
    with receiving(redis_url, tmp_path / "data", rx, webhook_retry_s=[1.5]) as (stack, c):
        job_id = hooked_job(c, videos["good"], rx, webhook_events=["completed"])
        rx.wait_for(1)  # the first try failed; the retry is due in 1.5 s
        stack.api.stop()  # the process that queued it goes away
        stack.api = LiveApi(stack.settings)
        second = LiveApi(stack.settings)
        try:
            got = rx.wait_for(2)
            time.sleep(1.0)
            assert len(rx.got) == 2 and [m.status for m in got] == [500, 204]
            assert got[0].headers["webhook-id"] == got[1].headers["webhook-id"]
            with stack.client() as c2:
                job = wait_job(
                    c2, job_id, lambda j: j["webhook_deliveries"][0]["state"] == "delivered"
                )
            assert job["webhook_deliveries"][0]["attempts"] == 2
            # a second job while both APIs run: its three messages arrive once each
            with stack.client() as c2:
                hooked_job(c2, videos["good"], rx, webhook_events=["start", "completed"])
            more = rx.wait_for(4)
            time.sleep(1.0)
            assert len(rx.got) == 4 and len({m.headers["webhook-id"] for m in more}) == 3
        finally:
            second.stop()


def test_destination_policy_by_address() -> None:
    import asyncio

    from service.webhooks import DestinationRefused, check_destination

    def refused(url: str, allow: list[str]) -> bool:
        try:
            asyncio.run(check_destination(url, allow))
        except DestinationRefused:
            return True
        return False

    for url in (
        "http://127.0.0.1/x",
        "http://127.5.5.5/x",
        "http://0.0.0.0/x",
        "http://[::ffff:127.0.0.1]/x",
        "http://192.168.1.10/x",
        "http://100.64.0.1/x",
        "http://[fd00::1]/x",
        "http://[fe80::1]/x",
        "http://224.0.0.1/x",
    ):
        assert refused(url, []), url
    assert not refused("http://93.184.215.14/x", [])  # a global address (no DNS needed)
    assert not refused("http://127.0.0.1:9/x", ["127.0.0.1/32"])
    assert refused("http://127.0.0.2/x", ["127.0.0.1/32"])
    assert not refused("http://10.1.2.3/x", ["10.0.0.0/8"])
    assert refused("http://[::1]/x", ["127.0.0.0/8"])  # the allowance is per family
    assert refused("http://no-such-host.invalid/x", [])

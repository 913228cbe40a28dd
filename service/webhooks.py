"""Webhooks: a job's events as signed POSTs to its ``webhook`` URL, from a queue in Redis.

The worker writes nothing for webhooks: the dispatcher (run by ``service.maintenance`` in
one API process at a time) reads the job's event stream, the same one the websocket
serves, and turns the events its ``webhook_events`` asks for into messages:

=============  =====================================  ===================
event          job event                              payload ``type``
=============  =====================================  ===================
``start``      ``status`` with state ``running``      ``job.start``
``stage``      ``stage_finished``                     ``job.stage``
``completed``  ``status`` with a terminal state       ``job.completed``
=============  =====================================  ===================

Each message is queued per job (``Keys.webhook_queue``) and sent in order: the next one
waits until the one before was delivered (a 2xx answer) or gave up after the retries of
``DM4D_WEBHOOK_RETRY_S``. A job's retries never hold up another job's messages, and no
worker stage ever waits for a delivery. Delivery is at least once: the ``webhook-id`` is
the same on every attempt, so a receiver can drop a repeat.

Signing follows Standard Webhooks (standardwebhooks.com): ``webhook-id``,
``webhook-timestamp`` (unix seconds) and ``webhook-signature: v1,<base64 HMAC-SHA256 of
"<id>.<timestamp>.<body>">`` with the owner's secret (``whsec_<base64>``, from ``GET
/v1/webhook-secret``).

Destinations are checked when the job is created and again before every attempt (the
name may resolve elsewhere later): addresses that are not globally routable (loopback,
private, link-local, ...) are refused unless ``DM4D_WEBHOOK_ALLOW_NETWORKS`` lists them.
Redirects are not followed.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import hmac
import ipaddress
import json
import logging
import secrets
import socket
import time
from datetime import UTC, datetime
from typing import Any
from urllib.parse import urlsplit

import httpx

from api_schema import Event, StageFinishedEvent, StatusEvent
from api_schema.errors import ErrorCode
from api_schema.jobs import WEBHOOK_EVENTS, JobState, WebhookDelivery, WebhookEvent
from api_schema.store import JobRecord, stream_id_after, utcnow
from service.errors import ApiError
from service.state import AppState
from service.views import job_public

log = logging.getLogger(__name__)
SECRET_PREFIX = "whsec_"
USER_AGENT = "dm4d-webhooks/1"
READ_BATCH = 100
MAX_CONCURRENT = 16
RESOLVE_TIMEOUT_S = 5.0


# -- signing ---------------------------------------------------------------------------
def new_secret() -> str:
    return SECRET_PREFIX + base64.b64encode(secrets.token_bytes(32)).decode()


def signature(secret: str, msg_id: str, timestamp: int, body: bytes) -> str:
    """The ``webhook-signature`` value of a message (Standard Webhooks, ``v1``)."""
    key = base64.b64decode(secret.removeprefix(SECRET_PREFIX))
    mac = hmac.new(key, f"{msg_id}.{timestamp}.".encode() + body, hashlib.sha256).digest()
    return "v1," + base64.b64encode(mac).decode()


def signed_headers(secret: str, msg_id: str, body: bytes, now: float | None = None) -> dict:
    ts = int(time.time() if now is None else now)
    return {
        "content-type": "application/json",
        "user-agent": USER_AGENT,
        "webhook-id": msg_id,
        "webhook-timestamp": str(ts),
        "webhook-signature": signature(secret, msg_id, ts, body),
    }


async def owner_secret(st: AppState, owner: str, *, rotate: bool = False) -> str:
    """The owner's signing secret, made on first use; ``rotate`` replaces it."""
    key = st.store.keys.webhook_secret(owner)
    if rotate:
        await st.store.r.set(key, new_secret())
    else:
        await st.store.r.set(key, new_secret(), nx=True)
    return str(await st.store.r.get(key))


# -- destination policy ----------------------------------------------------------------
class DestinationRefused(ValueError):
    """The webhook URL points where this server may not send."""


async def check_destination(url: str, allow: list[str]) -> None:
    """Raise ``DestinationRefused`` unless every address ``url``'s host resolves to is
    globally routable or inside one of the ``allow`` networks."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise DestinationRefused("the webhook must be an http:// or https:// URL with a host")
    if parts.username or parts.password:
        raise DestinationRefused("the webhook URL must not carry credentials")
    try:
        port = parts.port or (443 if parts.scheme == "https" else 80)
    except ValueError:
        raise DestinationRefused("the webhook URL has an invalid port") from None
    try:
        infos = await asyncio.wait_for(
            asyncio.get_running_loop().getaddrinfo(parts.hostname, port, type=socket.SOCK_STREAM),
            RESOLVE_TIMEOUT_S,
        )
    except (OSError, TimeoutError):
        raise DestinationRefused(f"the webhook host {parts.hostname!r} does not resolve") from None
    nets = [ipaddress.ip_network(n, strict=False) for n in allow]
    for info in infos:
        addr = ipaddress.ip_address(info[4][0])
        if addr.is_global and not addr.is_multicast:
            continue
        if any(addr.version == n.version and addr in n for n in nets):
            continue
        kind = "loopback" if addr.is_loopback else "private or reserved"
        raise DestinationRefused(
            f"the webhook host {parts.hostname!r} resolves to the {kind} address {addr}, "
            "which this server does not send to"
        )


async def check_webhook(url: str, st: AppState) -> None:
    """``check_destination`` as the create route's 422 ``webhook_not_allowed``."""
    try:
        await check_destination(url, st.settings.webhook_allow_networks)
    except DestinationRefused as exc:
        raise ApiError(
            ErrorCode.webhook_not_allowed,
            str(exc),
            {"errors": [{"loc": ["webhook"], "msg": str(exc), "type": "webhook_not_allowed"}]},
        ) from None


# -- events -> messages ----------------------------------------------------------------
def webhook_event(ev: Event) -> WebhookEvent | None:
    """Which webhook event a job event is (None: not sent)."""
    if isinstance(ev, StageFinishedEvent):
        return "stage"
    if isinstance(ev, StatusEvent):
        if ev.state == JobState.running:
            return "start"
        if ev.state.terminal:
            return "completed"
    return None


def delivery_id(job_id: str, event_id: str) -> str:
    return f"msg_{job_id}_{event_id}"


class Dispatcher:
    """Turns events into queued messages and delivers them; ``tick`` never waits on a
    receiver (each job's head message is sent by its own task)."""

    def __init__(self, st: AppState, client: httpx.AsyncClient | None = None) -> None:
        self.st = st
        self.keys = st.store.keys
        self.r = st.store.r
        self.client = client or httpx.AsyncClient(
            follow_redirects=False, timeout=st.settings.webhook_timeout_s
        )
        self._inflight: dict[str, asyncio.Task[None]] = {}
        self._slots = asyncio.Semaphore(MAX_CONCURRENT)

    async def close(self) -> None:
        for task in self._inflight.values():
            task.cancel()
        await asyncio.gather(*self._inflight.values(), return_exceptions=True)
        await self.client.aclose()

    async def tick(self) -> None:
        for job_id in [str(j) for j in await self.r.smembers(self.keys.webhook_jobs())]:
            await self.translate(job_id)
        due = await self.r.zrangebyscore(self.keys.webhook_due(), "-inf", time.time())
        for job_id in (str(j) for j in due):
            if job_id not in self._inflight:
                task = asyncio.create_task(self._send_head(job_id))
                self._inflight[job_id] = task
                task.add_done_callback(self._finished)

    def _finished(self, task: asyncio.Task[None]) -> None:
        for job_id, t in list(self._inflight.items()):
            if t is task:
                del self._inflight[job_id]
        if not task.cancelled() and task.exception() is not None:
            log.warning("webhook delivery pass failed: %r", task.exception())

    async def translate(self, job_id: str) -> None:
        """Queue a message for each new event of the job its filter asks for."""
        cursor = str(await self.r.get(self.keys.webhook_cursor(job_id)) or "0-0")
        events = await self.st.store.events_after(job_id, cursor, READ_BATCH)
        # the record is read after the events, so the job in a payload is never older
        # than its event (a job.completed shows the terminal state)
        rec = await self.st.store.get(job_id)
        if rec is None or not rec.options.webhook:
            await self.r.srem(self.keys.webhook_jobs(), job_id)
            return
        wanted = set(rec.options.webhook_events or WEBHOOK_EVENTS)
        base = rec.public_base or self.st.settings.public_url or ""
        for ev in events:
            kind = webhook_event(ev)
            if kind in wanted:
                await self._queue(rec, ev, kind, base)
            else:
                await self.r.set(self.keys.webhook_cursor(job_id), ev.id)
        last = events[-1].id if events else cursor
        end = rec.terminal_event_id
        if rec.state.terminal and end is not None and not stream_id_after(end, last):
            # the run's last event is queued; a retry of the job adds it again
            await self.r.srem(self.keys.webhook_jobs(), job_id)

    async def _queue(self, rec: JobRecord, ev: Event, kind: WebhookEvent, base: str) -> None:
        did = delivery_id(rec.id, ev.id)
        job = await job_public(self.st, rec, base)
        payload = {
            "type": f"job.{kind}",
            "timestamp": ev.time.isoformat(),
            "data": {"event": json.loads(ev.model_dump_json()), "job": job.model_dump(mode="json")},
        }
        body = json.dumps(payload, separators=(",", ":"))
        entry = WebhookDelivery(
            id=did, event=kind, type=f"job.{kind}", event_id=ev.id, state="pending"
        )
        k = self.keys
        async with self.r.pipeline(transaction=True) as pipe:
            pipe.hset(
                k.webhook_message(did),
                mapping={"job": rec.id, "owner": rec.owner, "url": rec.options.webhook or ""},
            )
            pipe.hset(k.webhook_message(did), mapping={"body": body, "attempts": 0})
            pipe.rpush(k.webhook_queue(rec.id), did)
            pipe.zadd(k.webhook_due(), {rec.id: time.time()}, nx=True)
            pipe.hset(k.webhook_log(rec.id), did, entry.model_dump_json())
            pipe.set(k.webhook_cursor(rec.id), ev.id)
            await pipe.execute()

    async def _send_head(self, job_id: str) -> None:
        k = self.keys
        async with self._slots:
            head = await self.r.lindex(k.webhook_queue(job_id), 0)
            if await self.st.store.get(job_id) is None:
                await self._drop(job_id)
                return
            if head is None:  # nothing queued (the due entry outlived its queue)
                await self._next(job_id)
                return
            did = str(head)
            raw: Any = await self.r.hgetall(k.webhook_message(did))
            msg: dict[str, str] = dict(raw)
            if not msg:  # its message is gone: skip it
                await self.r.lpop(k.webhook_queue(job_id))
                await self._next(job_id)
                return
            attempts = int(msg.get("attempts", 0)) + 1
            status, error = await self._post(msg, did)
            entry = WebhookDelivery.model_validate_json(
                await self.r.hget(k.webhook_log(job_id), did) or "{}"
            )
            entry.attempts, entry.last_status, entry.last_error = attempts, status, error
            retries = self.st.settings.webhook_retry_s
            if status is not None and 200 <= status < 300:
                entry.state, entry.delivered_at, entry.next_attempt_at = "delivered", utcnow(), None
            elif (error is not None and error.startswith("refused:")) or attempts > len(retries):
                entry.state, entry.next_attempt_at = "failed", None
            else:
                wait = retries[attempts - 1]
                entry.next_attempt_at = datetime.fromtimestamp(time.time() + wait, UTC)
                async with self.r.pipeline(transaction=True) as pipe:
                    pipe.hset(k.webhook_message(did), "attempts", attempts)
                    pipe.hset(k.webhook_log(job_id), did, entry.model_dump_json())
                    pipe.zadd(k.webhook_due(), {job_id: time.time() + wait})
                    await pipe.execute()
                return
            await self._done(job_id, did, entry)

    async def _post(self, msg: dict[str, str], did: str) -> tuple[int | None, str | None]:
        url = msg["url"]
        host = urlsplit(url).hostname
        try:
            await check_destination(url, self.st.settings.webhook_allow_networks)
        except DestinationRefused as exc:
            return None, f"refused: {exc}"
        body = msg["body"].encode()
        secret = await owner_secret(self.st, msg["owner"])
        try:
            resp = await self.client.post(
                url, content=body, headers=signed_headers(secret, did, body)
            )
        except httpx.HTTPError as exc:
            log.info("webhook %s to %s: %s", did, host, type(exc).__name__)
            return None, type(exc).__name__
        if resp.status_code >= 300:
            log.info("webhook %s to %s: HTTP %d", did, host, resp.status_code)
        return resp.status_code, None if resp.status_code < 300 else f"HTTP {resp.status_code}"

    async def _done(self, job_id: str, did: str, entry: WebhookDelivery) -> None:
        """The head message is finished (delivered or given up): the next one is due now."""
        k = self.keys
        async with self.r.pipeline(transaction=True) as pipe:
            pipe.hset(k.webhook_log(job_id), did, entry.model_dump_json())
            pipe.lpop(k.webhook_queue(job_id))
            pipe.delete(k.webhook_message(did))
            await pipe.execute()
        await self._next(job_id)

    async def _next(self, job_id: str) -> None:
        """Make the job's next message due now, or take the job off the due set. The
        removal comes before the length check: a message queued meanwhile (pushed and
        made due in one transaction) is either seen here or made due after it."""
        k = self.keys
        await self.r.zrem(k.webhook_due(), job_id)
        if await self.r.llen(k.webhook_queue(job_id)):
            await self.r.zadd(k.webhook_due(), {job_id: time.time()})

    async def _drop(self, job_id: str) -> None:
        """The job is gone: forget its messages."""
        k = self.keys
        ids = [str(i) for i in await self.r.lrange(k.webhook_queue(job_id), 0, -1)]
        async with self.r.pipeline(transaction=True) as pipe:
            for i in ids:
                pipe.delete(k.webhook_message(i))
            pipe.delete(k.webhook_queue(job_id))
            pipe.zrem(k.webhook_due(), job_id)
            await pipe.execute()

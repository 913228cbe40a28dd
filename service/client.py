"""A small client of the dm4d API (what ``dm4d submit`` uses): upload, follow the event
websocket (reconnecting with ``after=`` so nothing is missed), download results."""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx

from api_schema import Event, EventAdapter, JobPublic, StatusEvent

log = logging.getLogger(__name__)


class ClientError(Exception):
    """An error response from the server: carries its ``{code, message, detail}``."""

    def __init__(self, status: int, code: str, message: str, detail: Any = None) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message
        self.detail = detail


def _raise_for(resp: httpx.Response) -> None:
    if resp.status_code < 400:
        return
    try:
        body = resp.json()
        raise ClientError(resp.status_code, body["code"], body["message"], body.get("detail"))
    except (ValueError, KeyError, TypeError):
        raise ClientError(resp.status_code, "http_error", resp.text[:500]) from None


_WS_ERRORS = {
    4400: (400, "invalid_request"),
    4401: (401, "unauthorized"),
    4404: (404, "job_not_found"),
}


class Dm4dClient:
    def __init__(self, server: str, api_key: str, timeout_s: float = 60.0) -> None:
        self.server = server.rstrip("/")
        self.api_key = api_key
        self.http = httpx.Client(
            base_url=self.server,
            headers={"Authorization": f"Bearer {api_key}"},
            timeout=timeout_s,
        )

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Dm4dClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def create_job(
        self, video: Path, options: dict[str, Any] | None = None, idempotency_key: str | None = None
    ) -> JobPublic:
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        with video.open("rb") as fh:
            resp = self.http.post(
                "/v1/jobs",
                files={"video": (video.name, fh, "application/octet-stream")},
                data={"options": json.dumps(options or {})},
                headers=headers,
            )
        _raise_for(resp)
        return JobPublic.model_validate(resp.json())

    def get_job(self, job_id: str) -> JobPublic:
        resp = self.http.get(f"/v1/jobs/{job_id}")
        _raise_for(resp)
        return JobPublic.model_validate(resp.json())

    def cancel(self, job_id: str) -> JobPublic:
        resp = self.http.post(f"/v1/jobs/{job_id}/cancel")
        _raise_for(resp)
        return JobPublic.model_validate(resp.json())

    def events(self, job_id: str, after: str = "0-0", max_reconnects: int = 20) -> Iterator[Event]:
        """Events of a job until its terminal status, over the websocket; a dropped
        connection is resumed from the last delivered id."""
        from websockets.exceptions import ConnectionClosed, InvalidHandshake
        from websockets.sync.client import connect

        ws_base = "ws" + self.server[4:] if self.server.startswith("http") else self.server
        last = after
        failures = 0
        while True:
            url = f"{ws_base}/v1/jobs/{job_id}/events?after={quote(last)}"
            code: int | None = None
            try:
                with connect(
                    url, additional_headers={"Authorization": f"Bearer {self.api_key}"}
                ) as ws:
                    failures = 0
                    for raw in ws:
                        ev = EventAdapter.validate_json(raw)
                        last = ev.id
                        yield ev
                        if isinstance(ev, StatusEvent) and ev.state.terminal:
                            return
                    code = ws.close_code
            except ConnectionClosed as exc:
                code = exc.rcvd.code if exc.rcvd is not None else None
            except (InvalidHandshake, OSError):
                code = None
            if code in _WS_ERRORS:
                status, err = _WS_ERRORS[code]
                raise ClientError(status, err, f"websocket closed with {code}")
            if code == 1000:
                return  # the job ended before this connection (or was deleted)
            failures += 1
            if failures > max_reconnects:
                raise ClientError(503, "events_unavailable", "the event stream keeps dropping")
            time.sleep(min(0.2 * failures, 2.0))

    def download(
        self,
        url: str,
        dest: Path,
        progress: Callable[[int, int], None] | None = None,
    ) -> Path:
        """Stream an artifact to ``dest``; resumes a partial file with a Range request."""
        dest.parent.mkdir(parents=True, exist_ok=True)
        part = dest.with_name(dest.name + ".part")
        have = part.stat().st_size if part.exists() else 0
        headers = {"Range": f"bytes={have}-"} if have else {}
        with self.http.stream("GET", url, headers=headers) as resp:
            if resp.status_code == 416:
                part.unlink(missing_ok=True)
                return self.download(url, dest, progress)
            if resp.status_code >= 400:
                resp.read()
                _raise_for(resp)
            mode = "ab" if resp.status_code == 206 else "wb"
            total = int(resp.headers.get("content-length", "0")) + (have if mode == "ab" else 0)
            done = have if mode == "ab" else 0
            with part.open(mode) as fh:
                for chunk in resp.iter_bytes(1 << 20):
                    fh.write(chunk)
                    done += len(chunk)
                    if progress:
                        progress(done, total)
        part.replace(dest)
        return dest


def result_artifacts(job: JobPublic) -> list[str]:
    """What ``submit`` downloads: ``result.usdc`` (and its siblings of the export stage)
    when present, else everything the last finished stage produced."""
    names = [a.name for a in job.artifacts]
    if any(n.endswith("/result.usdc") for n in names):
        return [n for n in names if n.startswith("export/")]
    if not job.artifacts:
        return []
    stages = [a.stage for a in job.artifacts if not a.name.startswith("previews/")]
    last = next((s for s in reversed(job.stages) if s in stages), None)
    return [a.name for a in job.artifacts if a.stage == last and not a.name.startswith("previews/")]

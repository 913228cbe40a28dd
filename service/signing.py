"""Signed output URLs: ``/v1/jobs/{id}/outputs/{name}?sig=<kid>.<expires>.<mac>``.

``mac`` is the URL-safe base64 of HMAC-SHA256(key ``kid``, ``dm4d-output-v1\\n<job id>\\n
<output name>\\n<expires>\\n<kid>``): the token names its key, its expiry (unix seconds),
the job and the output, so it opens that one file until it expires and nothing else.
The first of ``DM4D_URL_SIGNING_KEYS`` signs and every listed key verifies; dropping a
key from the list revokes every URL it signed. Without the setting the API keeps one
random key in Redis (``<prefix>:urlkey``, kid ``auto``), shared by every API process:
deleting that key revokes its URLs (a new one is made on the next start).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import re
import secrets
import time
from dataclasses import dataclass
from typing import Any

from api_schema.errors import ErrorCode
from service.errors import ApiError

AUTO_KID = "auto"
_TOKEN_RE = re.compile(r"^([A-Za-z0-9_-]{1,32})\.([0-9]{1,12})\.([A-Za-z0-9_-]{43})$")


def _mac(secret: bytes, kid: str, job_id: str, name: str, expires: int) -> str:
    msg = f"dm4d-output-v1\n{job_id}\n{name}\n{expires}\n{kid}".encode()
    digest = hmac.new(secret, msg, hashlib.sha256).digest()
    return base64.urlsafe_b64encode(digest).rstrip(b"=").decode()


@dataclass(frozen=True)
class UrlSigner:
    """Signs with the first key, verifies with any (kid -> secret, in order)."""

    keys: tuple[tuple[str, bytes], ...]

    @classmethod
    def from_setting(cls, entries: list[str]) -> UrlSigner:
        pairs = [e.split(":", 1) for e in entries]
        return cls(tuple((kid, secret.encode()) for kid, secret in pairs))

    @staticmethod
    def new_secret() -> str:
        return secrets.token_urlsafe(32)

    def sign(self, job_id: str, name: str, expires: int) -> str:
        kid, secret = self.keys[0]
        return f"{kid}.{expires}.{_mac(secret, kid, job_id, name, expires)}"

    def verify(self, token: str, job_id: str, name: str, now: float | None = None) -> None:
        """Raises ``ApiError`` (403) unless ``token`` opens output ``name`` of ``job_id`` now."""
        m = _TOKEN_RE.fullmatch(token)
        secret = dict(self.keys).get(m.group(1)) if m else None
        if m is None or secret is None:
            raise ApiError(ErrorCode.invalid_signature, "the signed URL is not valid")
        kid, expires, mac = m.group(1), int(m.group(2)), m.group(3)
        if not hmac.compare_digest(mac, _mac(secret, kid, job_id, name, expires)):
            raise ApiError(ErrorCode.invalid_signature, "the signed URL is not valid")
        if (time.time() if now is None else now) >= expires:
            raise ApiError(
                ErrorCode.signature_expired,
                "the signed URL has expired; read the job again for a fresh one",
                {"expired_at": expires},
            )


class SignerCache:
    """The API process's signer: from the settings, or the random key in Redis (re-read
    every ``AUTO_RELOAD_S``, so deleting it revokes URLs within that time everywhere)."""

    AUTO_RELOAD_S = 30.0

    def __init__(self, configured: list[str]) -> None:
        self._fixed = UrlSigner.from_setting(configured) if configured else None
        self._auto: UrlSigner | None = None
        self._loaded = 0.0

    async def get(self, r: Any, key: str) -> UrlSigner:
        if self._fixed is not None:
            return self._fixed
        now = time.monotonic()
        if self._auto is None or now - self._loaded > self.AUTO_RELOAD_S:
            await r.set(key, UrlSigner.new_secret(), nx=True)
            secret = await r.get(key)
            self._auto = UrlSigner(((AUTO_KID, str(secret).encode()),))
            self._loaded = now
        return self._auto

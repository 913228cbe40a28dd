"""Bearer API keys. Keys are held as sha256 digests; a request's key is hashed and looked
up, so plain keys never sit in memory after start-up. Each key names an owner, and every
job belongs to the owner of the key that created it.

Browsers cannot set headers on ``WebSocket``/``EventSource``, so those two endpoints also
accept ``?access_token=`` (documented in docs/service.md).

Failed authentications (missing or unknown key) are counted per client address in Redis
(``Keys.auth_failures``, shared by every API process); past ``DM4D_AUTH_FAIL_LIMIT`` within
``DM4D_AUTH_FAIL_WINDOW_S`` they are answered 429 ``too_many_auth_failures`` with
``Retry-After`` instead of 401. A request with a valid key is never counted or refused.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Annotated

from fastapi import Depends, Request, WebSocket
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from redis.exceptions import RedisError
from starlette.requests import HTTPConnection

from api_schema.errors import ErrorCode
from service.errors import ApiError
from service.settings import ApiKey, hash_key

if TYPE_CHECKING:
    from service.state import AppState

log = logging.getLogger(__name__)

bearer_scheme = HTTPBearer(
    auto_error=False, description="an API key: 'Authorization: Bearer <key>'"
)


class KeyRing:
    """sha256 digest -> owner."""

    def __init__(self, keys: list[ApiKey]) -> None:
        self._by_hash = {k.sha256: k.owner for k in keys}

    def owner_of(self, secret: str | None) -> str | None:
        if not secret:
            return None
        # The lookup is keyed by the digest, so its timing says nothing about the secret.
        return self._by_hash.get(hash_key(secret))

    def __len__(self) -> int:
        return len(self._by_hash)


def _unauthorized() -> ApiError:
    return ApiError(
        ErrorCode.unauthorized,
        "missing or invalid API key",
        headers={"WWW-Authenticate": "Bearer"},
    )


async def auth_failure(conn: HTTPConnection) -> ApiError:
    """Count a failed authentication of the client's address; the error to answer with:
    ``unauthorized``, or ``too_many_auth_failures`` once the address is over the limit."""
    st: AppState = conn.app.state.dm4d
    limit, window = st.settings.auth_fail_limit, st.settings.auth_fail_window_s
    if not limit:
        return _unauthorized()
    address = conn.client.host if conn.client else "unknown"
    try:
        failures, retry_after = await st.store.count_auth_failure(address, window)
    except RedisError as exc:  # the key check needs no Redis: answer 401 as without a limit
        log.warning("cannot count a failed authentication: %s", exc)
        return _unauthorized()
    if failures <= limit:
        return _unauthorized()
    return ApiError(
        ErrorCode.too_many_auth_failures,
        f"too many failed authentications from this address; retry in {retry_after} s",
        {"limit": limit, "window_s": window, "retry_after_s": retry_after},
        headers={"Retry-After": str(retry_after)},
    )


async def require_owner(
    request: Request,
    creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
) -> str:
    ring: KeyRing = request.app.state.keyring
    owner = ring.owner_of(creds.credentials if creds else None)
    if owner is None:
        raise await auth_failure(request)
    return owner


async def require_owner_or_token(
    request: Request,
    creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
    access_token: str | None = None,
) -> str:
    """Header first, then ``?access_token=`` (for EventSource)."""
    ring: KeyRing = request.app.state.keyring
    owner = ring.owner_of(creds.credentials if creds else access_token)
    if owner is None:
        raise await auth_failure(request)
    return owner


def websocket_owner(ws: WebSocket) -> str | None:
    ring: KeyRing = ws.app.state.keyring
    header = ws.headers.get("authorization", "")
    token = header[7:].strip() if header.lower().startswith("bearer ") else None
    return ring.owner_of(token or ws.query_params.get("access_token"))


Owner = Annotated[str, Depends(require_owner)]
OwnerOrToken = Annotated[str, Depends(require_owner_or_token)]

"""Bearer API keys. Keys are held as sha256 digests; a request's key is hashed and looked
up, so plain keys never sit in memory after start-up. Each key names an owner, and every
job belongs to the owner of the key that created it.

Browsers cannot set headers on ``WebSocket``/``EventSource``, so those two endpoints also
accept ``?access_token=`` (documented in docs/service.md).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request, WebSocket
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from api_schema.errors import ErrorCode
from service.errors import ApiError
from service.settings import ApiKey, hash_key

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


async def require_owner(
    request: Request,
    creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
) -> str:
    ring: KeyRing = request.app.state.keyring
    owner = ring.owner_of(creds.credentials if creds else None)
    if owner is None:
        raise _unauthorized()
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
        raise _unauthorized()
    return owner


def websocket_owner(ws: WebSocket) -> str | None:
    ring: KeyRing = ws.app.state.keyring
    header = ws.headers.get("authorization", "")
    token = header[7:].strip() if header.lower().startswith("bearer ") else None
    return ring.owner_of(token or ws.query_params.get("access_token"))


Owner = Annotated[str, Depends(require_owner)]
OwnerOrToken = Annotated[str, Depends(require_owner_or_token)]

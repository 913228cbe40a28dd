"""What a running API process holds: settings, Redis clients, the job store, metrics."""

from __future__ import annotations

from dataclasses import dataclass, field

import redis
from fastapi import Request

from service.auth import KeyRing
from service.metrics import Metrics
from service.settings import ServiceSettings
from service.signing import SignerCache, UrlSigner
from service.store import JobStore


@dataclass
class AppState:
    settings: ServiceSettings
    store: JobStore
    rq: redis.Redis  # synchronous, bytes: what RQ needs (used from threads)
    metrics: Metrics
    keyring: KeyRing
    # job ids of the uploads this process is receiving, per owner: their folders count
    # against the owner's disk quota before the job exists
    uploads: dict[str, set[str]] = field(default_factory=dict)
    signers: SignerCache | None = None

    async def signer(self) -> UrlSigner:
        if self.signers is None:
            self.signers = SignerCache(self.settings.url_signing_keys)
        return await self.signers.get(self.store.r, self.store.keys.url_key())


def app_state(request: Request) -> AppState:
    st: AppState = request.app.state.dm4d
    return st

"""What a running API process holds: settings, Redis clients, the job store, metrics."""

from __future__ import annotations

from dataclasses import dataclass

import redis
from fastapi import Request

from service.auth import KeyRing
from service.metrics import Metrics
from service.settings import ServiceSettings
from service.store import JobStore


@dataclass
class AppState:
    settings: ServiceSettings
    store: JobStore
    rq: redis.Redis  # synchronous, bytes: what RQ needs (used from threads)
    metrics: Metrics
    keyring: KeyRing


def app_state(request: Request) -> AppState:
    st: AppState = request.app.state.dm4d
    return st

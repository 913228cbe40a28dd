"""The API process's background work: webhook deliveries, the retention sweep, and the
aggregate runs of batches that lost theirs (``service.aggregate.check_open``).

Every API process runs this loop (``DM4D_MAINTENANCE``, default on), but only the one
holding the Redis lock ``Keys.maintenance_lock`` works: it renews the lock on every pass,
and another process takes over within ``LOCK_TTL_S`` of it dying. Delivery happens in
tasks of this loop, never in a worker, so a slow receiver cannot hold up a stage.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import time

from redis.exceptions import RedisError

from service import aggregate, retention
from service.state import AppState
from service.webhooks import Dispatcher

log = logging.getLogger(__name__)
LOCK_TTL_S = 10.0
BATCH_CHECK_S = 1.0  # how often batches whose items all ended are checked for a lost aggregate

# take or renew the lock: KEYS lock, ARGV token, ttl ms
_LOCK_LUA = """
local holder = redis.call('GET', KEYS[1])
if holder and holder ~= ARGV[1] then return 0 end
redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2])
return 1
"""


class Maintenance:
    def __init__(self, st: AppState) -> None:
        self.st = st
        self.token = secrets.token_hex(8)
        self.dispatcher = Dispatcher(st)
        self._lock = st.store.r.register_script(_LOCK_LUA)
        self._next_sweep = 0.0
        self._next_batch_check = 0.0
        self.holding = False
        # set from any thread (``stop``): the loop ends at its next pass and lets the lock
        # go, even where the server's own shutdown never reaches the lifespan's end (a
        # forced exit with streams still open)
        self.stopping = False
        self._closed = False

    async def tick(self) -> None:
        key = self.st.store.keys.maintenance_lock()
        self.holding = bool(await self._lock(keys=[key], args=[self.token, int(LOCK_TTL_S * 1000)]))
        if not self.holding:
            return
        await self.dispatcher.tick()
        now = time.monotonic()
        if now >= self._next_batch_check:
            self._next_batch_check = now + BATCH_CHECK_S
            await aggregate.check_open(self.st)
        if now >= self._next_sweep:
            self._next_sweep = now + self.st.settings.sweep_interval_s
            await retention.sweep(self.st)

    @property
    def closed(self) -> bool:
        return self._closed

    def stop(self) -> None:
        """Ask the loop to end (thread-safe: a flag the loop reads on every pass)."""
        self.stopping = True

    async def run(self) -> None:
        while not self.stopping:
            try:
                await self.tick()
            except RedisError as exc:  # Redis restarts: carry on when it is back
                log.warning("maintenance pass failed: %s", exc)
            except Exception:
                log.exception("maintenance pass failed")
            await asyncio.sleep(self.st.settings.webhook_poll_s)
        await self.close()

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        await self.dispatcher.close()
        if self.holding:
            with contextlib.suppress(RedisError):
                key = self.st.store.keys.maintenance_lock()
                if await self.st.store.r.get(key) == self.token:
                    await self.st.store.r.delete(key)

"""Per-job execution lease: ``SET NX PX`` taken before a stage runs and renewed by a
heartbeat thread, so no stage of a job ever runs in two processes at once (even if a
work-horse outlived its worker). Losing the lease makes ``should_stop`` true."""

from __future__ import annotations

import logging
import secrets
import threading
import time

from worker.store import WorkerStore

log = logging.getLogger(__name__)


class LeaseBusy(RuntimeError):
    """Another process holds the job's lease."""


class Lease:
    def __init__(self, store: WorkerStore, job_id: str, ttl_s: float) -> None:
        self.store = store
        self.job_id = job_id
        self.ttl_ms = max(int(ttl_s * 1000), 500)
        self.token = f"{secrets.token_hex(8)}"
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def acquire(self, wait_s: float) -> None:
        """Take the lease, waiting up to ``wait_s`` for a previous holder's lease to lapse."""
        deadline = time.monotonic() + wait_s
        while not self.store.lease(self.job_id, self.token, self.ttl_ms, "acquire"):
            if time.monotonic() >= deadline:
                raise LeaseBusy(f"job {self.job_id} is being executed by another process")
            time.sleep(min(0.2, self.ttl_ms / 4000))
        self._thread = threading.Thread(target=self._renew, name="dm4d-lease", daemon=True)
        self._thread.start()

    def _renew(self) -> None:
        period = self.ttl_ms / 3000.0
        while not self._stop.wait(period):
            try:
                ok = self.store.lease(self.job_id, self.token, self.ttl_ms, "renew")
            except Exception as exc:  # a Redis hiccup: try again next period
                log.warning("lease renewal for %s failed: %s", self.job_id, exc)
                continue
            if not ok:
                log.error("lease for job %s was lost", self.job_id)
                self.lost.set()
                return

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        try:
            self.store.lease(self.job_id, self.token, self.ttl_ms, "release")
        except Exception as exc:
            log.warning("lease release for %s failed: %s", self.job_id, exc)

    def __enter__(self) -> Lease:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

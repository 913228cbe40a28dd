"""Prometheus text exposition (format 0.0.4), written by hand: request counters and
latency histograms per route template, plus job, queue and worker gauges read at scrape
time."""

from __future__ import annotations

import threading
from collections import defaultdict

BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


def _labels(**kv: str) -> str:
    parts = []
    for k, v in kv.items():
        v = v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
        parts.append(f'{k}="{v}"')
    return "{" + ",".join(parts) + "}"


class Metrics:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._requests: dict[tuple[str, str, str], int] = defaultdict(int)
        self._hist: dict[tuple[str, str], list[int]] = {}
        self._sum: dict[tuple[str, str], float] = defaultdict(float)
        self._count: dict[tuple[str, str], int] = defaultdict(int)
        self.jobs_created = 0
        self.uploads_rejected: dict[str, int] = defaultdict(int)
        self.event_clients = 0

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        with self._lock:
            self._requests[(method, route, str(status))] += 1
            key = (method, route)
            counts = self._hist.setdefault(key, [0] * len(BUCKETS))
            for i, b in enumerate(BUCKETS):
                if seconds <= b:
                    counts[i] += 1
            self._sum[key] += seconds
            self._count[key] += 1

    def render(
        self,
        job_states: dict[str, int],
        queue_length: int | None,
        workers: int | None,
        queues: dict[str, tuple[int, float | None, int]] | None = None,
    ) -> str:
        """``queues``: capability -> (jobs waiting, age of the oldest in seconds, workers
        serving it)."""
        lines: list[str] = []
        with self._lock:
            lines += [
                "# HELP dm4d_http_requests_total HTTP requests by method, route and status.",
                "# TYPE dm4d_http_requests_total counter",
            ]
            for (m, r, s), n in sorted(self._requests.items()):
                lines.append(f"dm4d_http_requests_total{_labels(method=m, route=r, status=s)} {n}")
            lines += [
                "# HELP dm4d_http_request_duration_seconds HTTP request latency.",
                "# TYPE dm4d_http_request_duration_seconds histogram",
            ]
            for (m, r), counts in sorted(self._hist.items()):
                for b, c in zip(BUCKETS, counts, strict=True):
                    lab = _labels(method=m, route=r, le=repr(b))
                    lines.append(f"dm4d_http_request_duration_seconds_bucket{lab} {c}")
                n = self._count[(m, r)]
                lab = _labels(method=m, route=r, le="+Inf")
                lines.append(f"dm4d_http_request_duration_seconds_bucket{lab} {n}")
                lab = _labels(method=m, route=r)
                lines.append(f"dm4d_http_request_duration_seconds_sum{lab} {self._sum[(m, r)]}")
                lines.append(f"dm4d_http_request_duration_seconds_count{lab} {n}")
            lines += [
                "# HELP dm4d_jobs_created_total Jobs accepted by this API process.",
                "# TYPE dm4d_jobs_created_total counter",
                f"dm4d_jobs_created_total {self.jobs_created}",
                "# HELP dm4d_uploads_rejected_total Uploads rejected, by error code.",
                "# TYPE dm4d_uploads_rejected_total counter",
            ]
            for code, n in sorted(self.uploads_rejected.items()):
                lines.append(f"dm4d_uploads_rejected_total{_labels(code=code)} {n}")
            lines += [
                "# HELP dm4d_event_clients Open websocket/SSE event streams.",
                "# TYPE dm4d_event_clients gauge",
                f"dm4d_event_clients {self.event_clients}",
            ]
        lines += ["# HELP dm4d_jobs Jobs by state.", "# TYPE dm4d_jobs gauge"]
        for state in ("queued", "running", "succeeded", "failed", "canceled"):
            lines.append(f"dm4d_jobs{_labels(state=state)} {max(job_states.get(state, 0), 0)}")
        if queue_length is not None:
            lines += [
                "# HELP dm4d_queue_length RQ jobs waiting in the stage queue.",
                "# TYPE dm4d_queue_length gauge",
                f"dm4d_queue_length {queue_length}",
            ]
        if workers is not None:
            lines += [
                "# HELP dm4d_workers Live RQ workers.",
                "# TYPE dm4d_workers gauge",
                f"dm4d_workers {workers}",
            ]
        if queues is not None:
            lines += [
                "# HELP dm4d_queue_depth Stages waiting, per capability queue (cpu, gpu).",
                "# TYPE dm4d_queue_depth gauge",
            ]
            lines += [f"dm4d_queue_depth{_labels(queue=q)} {d}" for q, (d, _, _) in queues.items()]
            lines += [
                "# HELP dm4d_queue_oldest_age_seconds How long the oldest waiting stage has "
                "waited (0 when none waits).",
                "# TYPE dm4d_queue_oldest_age_seconds gauge",
            ]
            lines += [
                f"dm4d_queue_oldest_age_seconds{_labels(queue=q)} {age or 0.0:.3f}"
                for q, (_, age, _) in queues.items()
            ]
            lines += [
                "# HELP dm4d_queue_workers Live workers serving each capability queue.",
                "# TYPE dm4d_queue_workers gauge",
            ]
            lines += [
                f"dm4d_queue_workers{_labels(queue=q)} {w}" for q, (_, _, w) in queues.items()
            ]
        return "\n".join(lines) + "\n"

"""The RQ chain of a job, as both sides see it: job ids, and cancelling what has not started.

The service enqueues one RQ job per stage with the id ``dm4d-<job id>-g<generation>-<stage>``;
the worker reads the generation back to skip stages of an older try, and both cancel the
chain's jobs that have not started (the service on a cancel request, the worker when a job
fails or is canceled). ``rq`` is imported inside ``cancel_pending`` only, so importing this
module loads no Redis client.
"""

from __future__ import annotations

from typing import Any, Literal

PREFIX = "dm4d"

Capability = Literal["cpu", "gpu"]
CAPABILITIES: tuple[Capability, ...] = ("cpu", "gpu")


def queue_name(base: str, capability: str) -> str:
    """The RQ queue of a capability: ``<base>`` for cpu (the one queue of a single-host
    deployment, unchanged), ``<base>-gpu`` for gpu."""
    return base if capability == "cpu" else f"{base}-{capability}"


def model_queue_name(base: str, model: str) -> str:
    """The RQ queue of the stages that need guidance model ``model`` (a name registered in
    ``DM4D_MODELS``): ``<base>-gpu-<model>``, served only by GPU workers that hold it."""
    return f"{queue_name(base, 'gpu')}-{model}"


BATCH_SUFFIX = "-batch"


def batch_queue_name(queue: str) -> str:
    """The twin of a stage queue that batch items' stages go to (``<queue>-batch``):
    workers listen to every normal queue before any batch queue, so a single job waits
    for at most the stage running when it came, never for a batch."""
    return f"{queue}{BATCH_SUFFIX}"


AGGREGATE_TASK = "worker.batches.aggregate"
AGGREGATE_TIMEOUT_S = 1800
RESULT_TTL_S = 7 * 24 * 3600  # RQ keeps a finished or failed job's record this long


def aggregate_call(batch_id: str, rq_id: str) -> dict[str, Any]:
    """``Queue.enqueue_call`` keywords of a batch's claimed aggregate run ``rq_id``
    (the API's maintenance loop and the worker that ends the last item both enqueue it)."""
    return {
        "func": AGGREGATE_TASK,
        "args": (batch_id,),
        "timeout": AGGREGATE_TIMEOUT_S,
        "result_ttl": RESULT_TTL_S,
        "failure_ttl": RESULT_TTL_S,
        "description": f"dm4d batch {batch_id} aggregate",
        "job_id": rq_id,
    }


def aggregate_rq_id(batch_id: str, attempt: int) -> str:
    """The RQ id of a batch's ``attempt``-th aggregate run (``job_id_of`` gives None)."""
    return f"{PREFIX}batch-{batch_id}-a{attempt}"


def rq_job_id(job_id: str, generation: int, stage: str) -> str:
    return f"{PREFIX}-{job_id}-g{generation}-{stage}"


def job_id_of(rq_id: str) -> str | None:
    """The dm4d job id inside an RQ job id made by ``rq_job_id``."""
    parts = rq_id.split("-")
    return parts[1] if len(parts) >= 4 and parts[0] == PREFIX else None


def generation_of(rq_id: str) -> int | None:
    """The generation inside an RQ job id made by ``rq_job_id`` (None for another id)."""
    parts = rq_id.split("-")
    if len(parts) < 4 or parts[0] != PREFIX or not parts[2].startswith("g"):
        return None
    return int(parts[2][1:]) if parts[2][1:].isdigit() else None


def cancel_pending(conn: Any, rq_ids: list[str]) -> list[str]:
    """Cancel the chain's RQ jobs that have not started (queued, deferred, scheduled);
    returns the ids of those still running (they stop at their next step when they see the
    job's cancel flag). Ids RQ no longer knows are skipped."""
    from rq.exceptions import InvalidJobOperation, NoSuchJobError
    from rq.job import Job, JobStatus
    from rq.serializers import JSONSerializer

    running = []
    for rid in rq_ids:
        try:
            job = Job.fetch(rid, connection=conn, serializer=JSONSerializer)
        except NoSuchJobError:
            continue
        status = job.get_status(refresh=False)
        if status in (JobStatus.QUEUED, JobStatus.DEFERRED, JobStatus.SCHEDULED):
            try:
                job.cancel()
            except InvalidJobOperation:
                pass
        elif status == JobStatus.STARTED:
            running.append(rid)
    return running

"""dm4d worker: runs pipeline stages for jobs queued by the service (RQ glue).

Owns the RQ task (``worker.tasks.run_stage``), the progress sink that turns runner
callbacks into job events, the per-job lease, the RQ worker class (short heartbeats,
work-horse dies with its parent, graceful shutdown requeues), the reaper that retries
stages of dead workers, and the runner seam (``worker.runner``). Our job record in Redis is the
truth; RQ only executes.

Import direction: imports ``api_schema`` and ``pipeline`` (lazily, inside the work-horse,
so the forking parent never imports torch); never ``service``.
"""

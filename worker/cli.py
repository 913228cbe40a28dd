"""``dm4d worker``: an RQ worker for the stage queue, or (``--reaper``) the reaper."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
from typing import Any

log = logging.getLogger(__name__)


def register_worker(subparsers: Any) -> None:
    p: argparse.ArgumentParser = subparsers.add_parser(
        "worker",
        help="run stages of queued jobs (or, with --reaper, recover stages of dead workers)",
        description=(
            "Run an RQ worker for the dm4d stage queue against REDIS_URL, with the job "
            "folders in DM4D_DATA_DIR. With --reaper, run the reaper/scheduler instead "
            "(run exactly one per deployment; several are harmless but redundant)."
        ),
    )
    p.add_argument("--reaper", action="store_true", help="run the reaper instead of a worker")
    p.add_argument("--name", default=None, help="worker name (default: random)")
    p.add_argument("--burst", action="store_true", help="exit when the queue is empty")
    p.add_argument("--redis-url", default=None, help="overrides REDIS_URL")
    p.add_argument("--data-dir", default=None, help="overrides DM4D_DATA_DIR")
    p.add_argument(
        "--serves",
        default=None,
        choices=["cpu", "gpu", "gpu,cpu", "cpu,gpu"],
        help="overrides DM4D_SERVES: the stage queues to take work from (default gpu,cpu)",
    )
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    # Flags become environment variables, so the work-horse and the runner see them too.
    if args.redis_url:
        os.environ["REDIS_URL"] = args.redis_url
    if args.data_dir:
        os.environ["DM4D_DATA_DIR"] = args.data_dir
    if args.serves:
        os.environ["DM4D_SERVES"] = args.serves
    from worker.settings import WorkerSettings

    settings = WorkerSettings()
    if args.reaper:
        from worker.reaper import Reaper

        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        Reaper(settings).run(stop)
        return 0
    import redis

    from worker.rq_glue import make_worker, wait_for_redis
    from worker.tasks import record_killed_horse

    _preload_runner(settings.stage_runner)
    conn = redis.Redis.from_url(settings.redis_url)
    wait_for_redis(conn, settings.redis_retry_max_s)
    worker = make_worker(settings, conn, name=args.name, on_horse_killed=record_killed_horse)
    log.info(
        "worker %s on queues %s (runner: %s)",
        worker.name,
        ",".join(settings.listen_queues),
        settings.stage_runner,
    )
    worker.work(burst=args.burst, logging_level=logging.getLevelName(logging.getLogger().level))
    return 0


def _preload_runner(spec: str) -> None:
    """Import the stage runner (for ``pipeline``: torch and every stage module) in this
    process: each stage runs in a work-horse forked from it, which then inherits the
    modules instead of importing them again (~2.5 s a stage on 2 cores). Nothing runs on
    torch here, so no thread pool exists at the fork. A runner that cannot be loaded is
    left to each job to report."""
    from worker.runner import load_runner

    try:
        load_runner(spec).interrupted  # noqa: B018 - the property imports the runner
    except Exception as exc:  # the job that needs it fails with the reason
        log.warning("stage runner %s not preloaded: %s", spec, exc)

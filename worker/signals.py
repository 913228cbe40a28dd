"""Process signal state of a work-horse, in one module both sides import.

``worker.rq_glue`` installs the horse's SIGTERM handler, which sets :data:`SHUTDOWN`;
``worker.tasks`` reads it in ``should_stop`` (stop at the next step, checkpoint, requeue).
"""

from __future__ import annotations

import threading
from typing import Any

SHUTDOWN = threading.Event()


def request_shutdown(signum: int = 0, frame: Any = None) -> None:
    """The work-horse's SIGTERM handler."""
    SHUTDOWN.set()

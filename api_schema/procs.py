"""Process plumbing both sides share: the Linux parent-death signal.

``service.embedded`` asks for SIGTERM in the children ``dm4d serve`` starts (they stop
cleanly when it dies); ``worker.rq_glue`` asks for SIGKILL in the RQ work-horse (it must not
outlive its worker beside the retry). One ``prctl`` call, here.
"""

from __future__ import annotations

import ctypes
import signal
import sys
from typing import Any

PR_SET_PDEATHSIG = 1


_PRCTL: Any = None


def load_prctl() -> str | None:
    """Resolve libc's ``prctl`` now (``dlopen``/``dlsym``), so a child between fork and
    exec only calls it: a thread of the parent may hold the loader's lock at fork time.
    Returns None on success, else why it is unavailable."""
    global _PRCTL
    if not sys.platform.startswith("linux"):
        return f"parent-death signals need Linux, not {sys.platform}"
    if _PRCTL is None:
        try:
            _PRCTL = ctypes.CDLL("libc.so.6", use_errno=True).prctl
        except (OSError, AttributeError) as exc:
            return f"libc unavailable: {exc}"
    return None


def set_parent_death_signal(sig: int | signal.Signals) -> str | None:
    """Ask the kernel to send ``sig`` to this process when its parent dies.

    Returns None on success, else why it did not take effect (not Linux, no libc, or the
    errno). Safe to call between fork and exec: no allocation beyond ctypes, no logging
    (call ``load_prctl`` in the parent first so the child need not load libc).
    """
    problem = load_prctl()
    if problem:
        return problem
    if _PRCTL(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        return f"prctl(PR_SET_PDEATHSIG) failed: errno {ctypes.get_errno()}"
    return None

"""Progress sinks: a terminal progress bar (the CLI's), plus the no-op and collecting ones.

:class:`TerminalSink` draws one bar per stage on a stream (stderr by default): redrawn in
place on a terminal, or one line every ``line_interval_s`` seconds when the stream is a file
or pipe, so logs stay readable.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from pipeline.stages.context import CollectingSink, NullSink, Progress

__all__ = ["CollectingSink", "NullSink", "TerminalSink", "format_eta", "format_bar"]


def format_eta(seconds: float | None) -> str:
    if seconds is None or seconds != seconds or seconds < 0:
        return "--:--"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def format_bar(p: Progress, width: int = 24) -> str:
    """``[refine] |#######.........|  120/300  40% loss=1.2e-02 rgb=3.1e-03 ETA 00:45``."""
    frac = min(max(p.step / p.total, 0.0), 1.0) if p.total > 0 else 1.0
    filled = int(round(frac * width))
    losses = " ".join(f"{k}={v:.3g}" for k, v in p.losses.items())
    return (
        f"[{p.stage}] |{'#' * filled}{'.' * (width - filled)}| {p.step:>{len(str(p.total))}}"
        f"/{p.total} {frac * 100:3.0f}% {losses} ETA {format_eta(p.eta_s)}"
    ).rstrip()


class TerminalSink:
    """Renders progress as a bar with losses and ETA on ``stream`` (stderr by default)."""

    def __init__(self, stream: TextIO | None = None, line_interval_s: float = 5.0) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.line_interval_s = float(line_interval_s)
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar_open = False
        self._last_line = -float("inf")

    def _write(self, text: str) -> None:
        self.stream.write(text)
        self.stream.flush()

    def _end_bar(self) -> None:
        if self._bar_open:
            self._write("\n")
            self._bar_open = False

    def stage_started(self, stage: str, resumed_from_step: int) -> None:
        self._end_bar()
        extra = f" (resumed from step {resumed_from_step})" if resumed_from_step else ""
        self._write(f"[{stage}] started{extra}\n")
        self._last_line = -float("inf")

    def progress(self, p: Progress) -> None:
        line = format_bar(p)
        if self._tty:
            self._write("\r\x1b[2K" + line)
            self._bar_open = True
            return
        now = time.monotonic()
        if now - self._last_line >= self.line_interval_s or p.step >= p.total:
            self._last_line = now
            self._write(line + "\n")

    def stage_finished(self, stage: str, skipped: bool, seconds: float) -> None:
        self._end_bar()
        if skipped:
            self._write(f"[{stage}] skipped (up to date)\n")
        else:
            self._write(f"[{stage}] done in {seconds:.1f} s\n")

    def log(self, stage: str, message: str) -> None:
        self._end_bar()
        self._write(f"[{stage}] {message}\n")

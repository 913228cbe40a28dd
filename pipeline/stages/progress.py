"""Progress events of a running stage and the sinks that receive them.

:class:`Progress` is one report; a :class:`ProgressSink` receives the stage events (the CLI
draws a bar, the worker publishes them); :class:`NullSink` drops them and
:class:`CollectingSink` keeps them. :func:`preview_png` encodes the small image a report may
carry. The rate limiting and ETA of reports live in
:meth:`~pipeline.stages.context.StageContext.report`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import torch


@dataclass(frozen=True)
class Progress:
    """One progress report of a running stage."""

    stage: str
    step: int
    total: int
    losses: dict[str, float]
    eta_s: float | None = None
    preview_png: bytes | None = None  # small PNG, optional


@runtime_checkable
class ProgressSink(Protocol):
    """Receives stage events; the CLI draws a bar, the worker publishes them."""

    def stage_started(self, stage: str, resumed_from_step: int) -> None: ...

    def progress(self, p: Progress) -> None: ...

    def stage_finished(self, stage: str, skipped: bool, seconds: float) -> None: ...

    def log(self, stage: str, message: str) -> None: ...


class NullSink:
    """Drops every event."""

    def stage_started(self, stage: str, resumed_from_step: int) -> None:
        pass

    def progress(self, p: Progress) -> None:
        pass

    def stage_finished(self, stage: str, skipped: bool, seconds: float) -> None:
        pass

    def log(self, stage: str, message: str) -> None:
        pass


@dataclass
class CollectingSink:
    """Keeps every event in lists (for tests and for callers that summarise a run)."""

    started: list[tuple[str, int]] = field(default_factory=list)
    reports: list[Progress] = field(default_factory=list)
    finished: list[tuple[str, bool, float]] = field(default_factory=list)
    messages: list[tuple[str, str]] = field(default_factory=list)

    def stage_started(self, stage: str, resumed_from_step: int) -> None:
        self.started.append((stage, resumed_from_step))

    def progress(self, p: Progress) -> None:
        self.reports.append(p)

    def stage_finished(self, stage: str, skipped: bool, seconds: float) -> None:
        self.finished.append((stage, skipped, seconds))

    def log(self, stage: str, message: str) -> None:
        self.messages.append((stage, message))


def preview_png(rgb: torch.Tensor, max_side: int = 128) -> bytes:
    """A progress preview: an [H, W, 3] image in [0, 1] as PNG bytes, at most ``max_side``
    pixels on its longer side (b"" if encoding fails)."""
    import cv2

    img = np.asarray((rgb.detach().clamp(0, 1).cpu().numpy() * 255).round(), np.uint8)
    h, w = img.shape[:2]
    s = min(1.0, max_side / max(h, w))
    if s < 1:
        size = (max(1, round(w * s)), max(1, round(h * s)))
        img = np.asarray(cv2.resize(img, size, interpolation=cv2.INTER_AREA), np.uint8)
    ok, data = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))
    return data.tobytes() if ok else b""

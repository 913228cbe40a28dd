"""What a stage function receives besides its config and inputs: folder, progress, checkpoints.

The runner builds one :class:`StageContext` per stage run; the classes here are re-exported
by :mod:`pipeline.runner`, which is where callers should import them from. They live in the
stages layer because stage code uses them and must not import the runner above it.

Checkpoints are atomic (:mod:`pipeline.fileio`: temporary file in the same folder, fsync,
``os.replace``) and carry the stage's fingerprint (config hash, input hashes, code version):
a checkpoint left by a different configuration is ignored rather than resumed.

The progress events and sinks live in :mod:`pipeline.stages.progress`, the training-loop
helpers (LR schedule, RNG state) in :mod:`pipeline.stages.training`; both are re-exported
here.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from pipeline import fileio
from pipeline.stages.progress import (
    CollectingSink,
    NullSink,
    Progress,
    ProgressSink,
    preview_png,
)
from pipeline.stages.training import lr_factor, restore_rng_state, rng_state

__all__ = [
    "CHECKPOINT_NAME",
    "CollectingSink",
    "NullSink",
    "Progress",
    "ProgressSink",
    "StageContext",
    "StageInterrupted",
    "atomic_torch_save",
    "lr_factor",
    "preview_png",
    "restore_rng_state",
    "rng_state",
]

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint.pt"


class StageInterrupted(Exception):
    """should_stop() returned True; an in-stage checkpoint was written before raising."""

    def __init__(self, stage: str, step: int) -> None:
        super().__init__(f"stage {stage!r} interrupted at step {step}; checkpoint written")
        self.stage = stage
        self.step = step


class StageContext:
    """Per-run services for a stage: its folder, progress sink, stop flag and checkpoints."""

    def __init__(
        self,
        stage: str,
        stage_dir: Path,
        sink: ProgressSink | None = None,
        should_stop: Callable[[], bool] | None = None,
        *,
        fingerprint: dict[str, Any] | None = None,
        report_interval_s: float = 0.5,
    ) -> None:
        self.stage = stage
        self.stage_dir = Path(stage_dir)
        self.stage_dir.mkdir(parents=True, exist_ok=True)
        self.sink: ProgressSink = sink if sink is not None else NullSink()
        self._should_stop = should_stop
        self.fingerprint = dict(fingerprint or {})
        self.report_interval_s = float(report_interval_s)
        self._last_report = -float("inf")
        self._eta_origin: tuple[float, int] | None = None
        self._checkpoint: dict | None = None
        self._checkpoint_loaded = False
        self._t0 = time.monotonic()
        self._elapsed_before = 0.0  # stage time spent before the checkpoint we resume

    @property
    def elapsed_s(self) -> float:
        """Seconds this stage has run, including runs before a resume."""
        return self._elapsed_before + (time.monotonic() - self._t0)

    # -- control -------------------------------------------------------------------------
    def should_stop(self) -> bool:
        """True when a cancel or graceful shutdown was requested."""
        return bool(self._should_stop and self._should_stop())

    def log(self, message: str, level: int = logging.DEBUG) -> None:
        """A human-readable line for the sink (and, at ``level``, the Python log: DEBUG by
        default because the sink is what people read)."""
        log.log(level, "[%s] %s", self.stage, message)
        self.sink.log(self.stage, message)

    # -- checkpoints ---------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.stage_dir / CHECKPOINT_NAME

    def load_checkpoint(self) -> dict | None:
        """The stage's last checkpoint, or None (none written, or from another config)."""
        if self._checkpoint_loaded:
            return self._checkpoint
        self._checkpoint_loaded = True
        path = self.checkpoint_path
        if not path.exists():
            return None
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - a damaged checkpoint means start over
            self.log(f"ignoring unreadable checkpoint ({exc.__class__.__name__}: {exc})")
            return None
        if not isinstance(state, dict) or state.get("_fingerprint") != self.fingerprint:
            self.log("ignoring a checkpoint written for a different configuration or input")
            return None
        self._checkpoint = state
        self._elapsed_before = float(state.get("_elapsed_s", 0.0))
        return state

    @property
    def resumed_from_step(self) -> int:
        """Step stored in the usable checkpoint (0 when starting fresh)."""
        state = self.load_checkpoint()
        return int(state.get("step", 0)) if state else 0

    def save_checkpoint(self, state: dict) -> None:
        """Write ``state`` atomically (tmp file in the same folder, fsync, os.replace)."""
        if not isinstance(state, dict):
            raise TypeError(f"state must be a dict, got {type(state).__name__}")
        payload = dict(state)
        payload["_fingerprint"] = self.fingerprint
        payload["_elapsed_s"] = self.elapsed_s
        atomic_torch_save(payload, self.checkpoint_path)
        self._checkpoint = payload
        self._checkpoint_loaded = True

    def clear_checkpoint(self) -> None:
        self.checkpoint_path.unlink(missing_ok=True)
        self._checkpoint = None

    # -- progress ------------------------------------------------------------------------
    def step_done(
        self,
        done: int,
        total: int,
        loss: torch.Tensor,
        terms: dict[str, torch.Tensor],
        *,
        checkpoint_every: int,
        save: Callable[[int], None],
        preview_rgb: torch.Tensor,
    ) -> None:
        """End of an optimisation step of a training loop: every ``checkpoint_every`` steps
        (but not the last, whose result the stage writes itself) ``save(done)`` and a
        forced report with a preview of ``preview_rgb``; otherwise a rate-limited report."""
        losses = {"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in terms.items()}}
        if done % checkpoint_every == 0 and done < total:
            save(done)
            self.report(done, total, losses, preview_png(preview_rgb), force=True)
        else:
            self.report(done, total, losses)

    def report(
        self,
        step: int,
        total: int,
        losses: dict[str, float],
        preview_png: bytes | None = None,
        *,
        force: bool = False,
    ) -> None:
        """Send progress to the sink, at most once per ``report_interval_s`` (the last step
        and ``force=True`` always go through). The ETA extrapolates from this run's rate."""
        now = time.monotonic()
        if self._eta_origin is None:
            self._eta_origin = (now, step)
        if not (force or step >= total or now - self._last_report >= self.report_interval_s):
            return
        self._last_report = now
        t0, s0 = self._eta_origin
        eta = None
        if step > s0 and total >= step:
            eta = (now - t0) / (step - s0) * (total - step)
        clean = {k: float(v) for k, v in losses.items()}
        self.sink.progress(Progress(self.stage, int(step), int(total), clean, eta, preview_png))


def atomic_torch_save(obj: Any, path: Path) -> None:
    """``torch.save`` to ``path`` atomically (``pipeline.fileio``)."""
    fileio.atomic_write(path, lambda fh: torch.save(obj, fh))

"""What a stage function receives besides its config and inputs: folder, progress, checkpoints.

The runner builds one :class:`StageContext` per stage run; the classes here are re-exported
by :mod:`pipeline.runner`, which is where callers should import them from. They live in the
stages layer because stage code uses them and must not import the runner above it.

Checkpoints are atomic (temporary file in the same folder, fsync, ``os.replace``) and carry
the stage's fingerprint (config hash, input hashes, code version): a checkpoint left by a
different configuration is ignored rather than resumed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from pipeline import fileio

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint.pt"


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


def lr_factor(step: int, total: int, final: float) -> float:
    """Learning-rate factor of a training loop: exponential decay from 1 to ``final`` over
    the run (stateless, so a resumed run is exact)."""
    return 1.0 if total <= 1 else final ** (step / (total - 1))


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


def atomic_write_bytes(data: bytes, path: Path) -> None:
    """Write ``data`` to ``path`` atomically (``pipeline.fileio``)."""
    fileio.atomic_write_bytes(path, data)


def atomic_torch_save(obj: Any, path: Path) -> None:
    """``torch.save`` to ``path`` atomically (``pipeline.fileio``)."""
    fileio.atomic_write(path, lambda fh: torch.save(obj, fh))


def rng_state(np_rng: np.random.Generator, torch_gen: torch.Generator | None = None) -> dict:
    """RNG state as checkpoint-safe values (tensors, ints, strings): the stage's own
    generators plus torch's and numpy's global ones."""
    legacy: Any = np.random.get_state()
    out: dict[str, Any] = {
        "torch_global": torch.get_rng_state(),
        "numpy_global": {
            "kind": str(legacy[0]),
            "keys": torch.from_numpy(np.asarray(legacy[1], dtype=np.int64)),
            "pos": int(legacy[2]),
            "has_gauss": int(legacy[3]),
            "cached": float(legacy[4]),
        },
        "numpy_gen": _to_plain(np_rng.bit_generator.state),
    }
    if torch_gen is not None:
        out["torch_gen"] = torch_gen.get_state()
    return out


def restore_rng_state(
    state: dict, np_rng: np.random.Generator, torch_gen: torch.Generator | None = None
) -> None:
    """Inverse of :func:`rng_state`."""
    torch.set_rng_state(state["torch_global"])
    g = state["numpy_global"]
    np.random.set_state(
        (g["kind"], g["keys"].numpy().astype(np.uint32), g["pos"], g["has_gauss"], g["cached"])
    )
    np_rng.bit_generator.state = state["numpy_gen"]
    if torch_gen is not None and "torch_gen" in state:
        torch_gen.set_state(state["torch_gen"])


def _to_plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _to_plain(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x.copy())
    if isinstance(x, np.integer):
        return int(x)
    return x

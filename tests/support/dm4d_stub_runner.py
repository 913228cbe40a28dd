"""A stand-in stage runner for the worker and service tests (``worker.runner``'s seam).

Workers load it by dotted path: ``DM4D_STAGE_RUNNER=dm4d_stub_runner:RUNNER`` with this
folder on ``PYTHONPATH`` (``tests/conftest.py`` puts it there for every test and the
processes they start). It ships in no package.

``run_stage(job_dir, stage, config, *, sink, should_stop)`` works like
``pipeline.runner.run_stage``: it skips a stage whose manifest matches (config hash and
the previous stage's manifest), resumes from ``<stage>/checkpoint.json``, checkpoints
every ``config.checkpoint_every`` steps and whenever ``should_stop()`` turns true (then
raises ``StubInterrupted``), reports progress, and writes ``manifest.json`` last. The
export stub writes a real (tiny) ``result.usdc``; with ``DM4D_STUB_PREVIEW=1`` also a real
``preview.mp4`` and ``poster.png``, and with ``DM4D_STUB_3D=1`` an animated ``result.glb``
(morph targets, vertex colours) and ``result_splats.ply`` (frame 0's Gaussians): the
project's writers on ``dm4d_export_examples``' twisting torus, for the dashboard's viewer.

``DM4D_STUB_FAIL_SEED=<n>``: a job whose ``seed`` is n fails in preprocess with a coded
error (``StubFailure``, deterministic: no retry), as a video without a foreground does.

The evaluate stub also writes ``evaluate/metrics.json`` in the evaluate stage's schema
(``pipeline/stages/evaluate.py``) with numbers derived from the options only
(:func:`stub_metric_values`: the skinning and the seed), so tests can predict a batch's
aggregate; the truth metrics are absent (``null`` with a reason), as for a job without
ground truth.

Steps per stage: ``config.<stage>.steps`` where the section has one (refine, dynamic),
else ``DM4D_STUB_STEPS``; each step sleeps ``DM4D_STUB_STEP_S``. Every executed step
appends ``<pid> <time> <step>`` to ``<job_dir>/stub-trace/<stage>.log`` so tests can check
that no stage ever ran in two processes at once.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import fileio
from pipeline.config import STAGES

STAGE_ORDER = STAGES
CODE_VERSION = "stub-1"


class StubInterrupted(Exception):
    """should_stop() returned True; a checkpoint was written before raising."""


class StubFailure(Exception):
    """A deterministic failure with the pipeline's ``code``/``message`` shape."""

    code = "no_foreground"
    message = "no foreground object was found in the video (stub failure for DM4D_STUB_FAIL_SEED)"


@dataclass(frozen=True)
class StubProgress:
    stage: str
    step: int
    total: int
    losses: dict[str, float] = field(default_factory=dict)
    eta_s: float | None = None
    preview_png: bytes | None = None


def _atomic_json(path: Path, data: dict[str, Any]) -> None:
    fileio.atomic_write_text(path, json.dumps(data, sort_keys=True))


def _file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.exists() else ""


def _steps(config: Any, stage: str) -> int:
    section = getattr(config, stage, None)
    steps = getattr(section, "steps", None)
    if isinstance(steps, int):
        return max(steps, 1)
    return max(int(os.environ.get("DM4D_STUB_STEPS", "3")), 1)


def _write_usd(path: Path) -> None:
    from pxr import Usd, UsdGeom

    with fileio.atomic_path(path) as tmp:
        stage = Usd.Stage.CreateNew(str(tmp))
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        root = UsdGeom.Xform.Define(stage, "/Result")
        stage.SetDefaultPrim(root.GetPrim())
        mesh = UsdGeom.Mesh.Define(stage, "/Result/Mesh")
        mesh.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
        mesh.CreateFaceVertexCountsAttr([3])
        mesh.CreateFaceVertexIndicesAttr([0, 1, 2])
        stage.GetRootLayer().Save()
        del stage


def _write_preview(video: Path, poster: Path, n: int = 24, size: int = 64) -> None:
    """``DM4D_STUB_PREVIEW=1``: a real H.264 ``preview.mp4`` (a bar sweeping right, for
    browser playback tests) and a ``poster.png``, as the export stage writes them."""
    import av
    import numpy as np
    from PIL import Image

    frames = []
    for i in range(n):
        img = np.full((size, size, 3), 255, np.uint8)
        x = i * (size - 8) // max(n - 1, 1)
        img[:, x : x + 8] = (30, 90, 200)
        frames.append(img)
    with fileio.atomic_path(video) as tmp:
        c = av.open(str(tmp), "w", format="mp4", options={"movflags": "+faststart"})
        s = c.add_stream("libx264", rate=12)
        s.width, s.height, s.pix_fmt = size, size, "yuv420p"
        for img in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
        c.close()
    with fileio.atomic_path(poster) as tmp:
        Image.fromarray(frames[0]).save(tmp, format="PNG")


SKINNINGS = ("lbs", "dqs", "hybrid")


def stub_metric_values(skinning: str, seed: int = 0) -> dict[str, float]:
    """The metrics the evaluate stub reports for a job with this ``dynamic.skinning`` and
    ``seed`` (the others are absent)."""
    k = SKINNINGS.index(skinning)
    return {
        "ref_psnr": 20.0 + 2.0 * k + 0.5 * seed,
        "ref_ssim": 0.80 + 0.05 * k,
        "ref_mask_iou": 0.90 + 0.02 * k,
        "temporal_smoothness": 0.01 * (3 - k),
    }


def _write_metrics(job_dir: Path, config: Any) -> None:
    from api_schema.batches import METRIC_NAMES

    skinning = str(getattr(getattr(config, "dynamic", None), "skinning", "hybrid"))
    known = stub_metric_values(skinning, int(getattr(config, "seed", 0)))
    values: dict[str, float | None] = {key: known.get(key) for key in METRIC_NAMES}
    no_truth = "no ground truth (the job has no truth/ folder)"
    stages = {}
    for stage in STAGE_ORDER:
        path = job_dir / stage / "manifest.json"
        if stage != "evaluate" and path.exists():
            m = json.loads(path.read_text())
            stages[stage] = {"seconds": m.get("seconds"), "peak_rss_mb": None, "peak_cuda_mb": None}
    metrics = {
        "version": 1,
        "metrics": values,
        "absent": {k: no_truth for k, v in values.items() if v is None},
        "per_frame": {
            k: [known[k] - 0.01, known[k], known[k] + 0.01] for k in ("ref_psnr", "ref_ssim")
        },
        "per_view": {},
        "stages": stages,
        "thumbnails": {},
    }
    _atomic_json(job_dir / "evaluate" / "metrics.json", metrics)


def _write_3d(export_dir: Path) -> None:
    """A real animated GLB (12 morph-target frames of a vertex-coloured torus) and frame 0's
    Gaussians as a 3DGS PLY."""
    from dm4d_export_examples import synthetic_result

    from pipeline.export.gltf import write_glb
    from pipeline.export.splats import write_splat_ply

    result = synthetic_result(n_frames=12, rings=16, segments=24, per_face=2)
    write_glb(result, export_dir / "result.glb")
    write_splat_ply(result.static, result.frame(0), export_dir / "result_splats.ply")


def run_stage(
    job_dir: Path,
    stage: str,
    config: Any,
    *,
    sink: Any = None,
    should_stop: Callable[[], bool] | None = None,
) -> Path:
    if stage not in STAGE_ORDER:
        raise ValueError(f"stage must be one of {STAGE_ORDER}, got {stage!r}")
    fail_seed = os.environ.get("DM4D_STUB_FAIL_SEED")
    if stage == "preprocess" and fail_seed and str(getattr(config, "seed", "")) == fail_seed:
        raise StubFailure(StubFailure.message)
    stage_dir = job_dir / stage
    stage_dir.mkdir(parents=True, exist_ok=True)
    prev = STAGE_ORDER[STAGE_ORDER.index(stage) - 1] if stage != "preprocess" else None
    want = {
        "stage": stage,
        "config_hash": config.stage_hash(stage),
        "input_hashes": {prev: _file_hash(job_dir / prev / "manifest.json")} if prev else {},
        "code_version": CODE_VERSION,
    }
    manifest = stage_dir / "manifest.json"
    if manifest.exists():
        have = json.loads(manifest.read_text())
        if all(have.get(k) == v for k, v in want.items()):
            if sink is not None:
                sink.stage_finished(stage, True, 0.0)
            return stage_dir
    total = _steps(config, stage)
    every = max(int(getattr(config, "checkpoint_every", 10)), 1)
    ckpt_path = stage_dir / "checkpoint.json"
    start = 0
    if ckpt_path.exists():
        start = int(json.loads(ckpt_path.read_text())["step"])
    trace_dir = job_dir / "stub-trace"
    trace_dir.mkdir(exist_ok=True)
    step_s = float(os.environ.get("DM4D_STUB_STEP_S", "0.02"))
    t0 = time.monotonic()
    if sink is not None:
        sink.stage_started(stage, start)
    fd = os.open(trace_dir / f"{stage}.log", os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        for step in range(start, total):
            if should_stop is not None and should_stop():
                _atomic_json(ckpt_path, {"step": step})
                raise StubInterrupted(f"{stage} stopped at step {step}")
            time.sleep(step_s)
            os.write(fd, f"{os.getpid()} {time.time():.6f} {step}\n".encode())
            if (step + 1) % every == 0 and step + 1 < total:
                _atomic_json(ckpt_path, {"step": step + 1})
            if sink is not None:
                sink.progress(StubProgress(stage, step + 1, total, {"loss": 1.0 / (step + 2)}))
    finally:
        os.close(fd)
    (stage_dir / f"{stage}.json").write_text(json.dumps({"stage": stage, "steps": total}))
    if stage == "export":
        _write_usd(stage_dir / "result.usdc")
        if os.environ.get("DM4D_STUB_PREVIEW") == "1":
            _write_preview(stage_dir / "preview.mp4", stage_dir / "poster.png")
        if os.environ.get("DM4D_STUB_3D") == "1":
            _write_3d(stage_dir)
    if stage == "evaluate":
        _write_metrics(job_dir, config)
    _atomic_json(manifest, {**want, "seconds": time.monotonic() - t0, "finished_at": time.time()})
    ckpt_path.unlink(missing_ok=True)
    if sink is not None:
        sink.stage_finished(stage, False, time.monotonic() - t0)
    return stage_dir


class FuncRunner:
    """The runner object ``worker.runner.load_runner`` gets (``RUNNER``: the stub stages,
    every stage present, nothing deterministic, ``StubInterrupted`` the checkpointed stop);
    tests that intercept a stage wrap their own ``fn`` and choose ``deterministic`` error
    types and the stages it lacks."""

    interrupted: tuple[type[BaseException], ...] = (StubInterrupted,)

    def __init__(
        self,
        fn: Callable[..., Path] = run_stage,
        deterministic: tuple[type[BaseException], ...] = (),
        missing: tuple[str, ...] = (),
    ) -> None:
        self.fn = fn
        self.deterministic = deterministic
        self.missing = missing

    def run_stage(self, job_dir: Path, stage: str, config: Any, **kw: Any) -> Path:
        return self.fn(job_dir, stage, config, **kw)

    def has_stage(self, stage: str) -> bool:
        return stage in STAGE_ORDER and stage not in self.missing


RUNNER = FuncRunner(deterministic=(StubFailure,))
SPEC = "dm4d_stub_runner:RUNNER"  # the DM4D_STAGE_RUNNER value that loads it


def recording_run_stage(job_dir: Path, stage: str, config: Any, **kw: Any) -> Path:
    """``run_stage`` that first writes the config the stage got to
    ``<job_dir>/stub-trace/<stage>.config.json`` (what the worker made of the options)."""
    trace_dir = job_dir / "stub-trace"
    trace_dir.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write_text(trace_dir / f"{stage}.config.json", config.model_dump_json())
    return run_stage(job_dir, stage, config, **kw)


RECORDING = FuncRunner(recording_run_stage, deterministic=(StubFailure,))
RECORDING_SPEC = "dm4d_stub_runner:RECORDING"


def slow_write_report(*args: Any, **kw: Any) -> Any:
    """A report writer (``DM4D_REPORT_WRITER=dm4d_stub_runner:slow_write_report``) that
    first leaves ``<out_dir>/.aggregate-started-<pid>`` and sleeps
    ``DM4D_STUB_REPORT_S`` seconds (a window to kill the aggregate run's worker in), then
    writes the real report."""
    from worker.report import write_report

    out_dir = Path(args[2] if len(args) > 2 else kw["out_dir"])
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f".aggregate-started-{os.getpid()}").write_text(f"{time.time():.6f}\n")
    time.sleep(float(os.environ.get("DM4D_STUB_REPORT_S", "30")))
    return write_report(*args, **kw)

"""A tiny finished job (synthetic clip -> every stage, export included) shared by the export
stage tests and the ``dm4d render`` / ``inspect`` / ``export`` tests.

Built once per test session under pytest's base temp folder (``finished_job``), through the
real runner and the real stage chain, with CPU-sized settings (``TINY``). Test modules
load this file by path (tests run with --import-mode=importlib).
"""

from __future__ import annotations

from pathlib import Path

N_FRAMES = 4
RES = 64
TURNTABLE = 8
TINY = [
    f"preprocess.n_frames={N_FRAMES}",
    f"preprocess.resolution={RES}",
    "coarse.grid=32",
    "coarse.target_faces=300",
    "refine.steps=10",
    "dynamic.steps=6",
    "dynamic.n_nodes=16",
    "dynamic.frames_per_step=2",
    f"export.preview_resolution={RES}",
    f"export.turntable_frames={TURNTABLE}",
]


def tiny_config():
    from pipeline.config import preset

    return preset("preview").with_overrides(TINY)


def clip(base: Path) -> Path:
    """A 4-frame synthetic 'twist' clip (dm4d synth) at 64 px: ``<base>/scene/ref.mp4``."""
    from pipeline.synthetic import get_scene, write_dataset

    out = Path(base) / "scene"
    if not (out / "ref.mp4").is_file():
        write_dataset(get_scene("twist"), out, n_frames=N_FRAMES, resolution=RES)
    return out / "ref.mp4"


def finished_job(base: Path) -> Path:
    """``<base>/job``: the whole pipeline run on :func:`clip` with :data:`TINY` settings
    (re-running is a no-op: every stage is skipped once its manifest matches)."""
    from pipeline.runner import run_pipeline

    job = Path(base) / "job"
    if not (job / "export" / "manifest.json").is_file():
        run_pipeline(clip(base), job, tiny_config())
    return job

"""Run stages in a job folder: skip what is up to date, resume from checkpoints, write
manifests last.

Job folder layout::

    <job_dir>/input/<original name>      the user's video, frame folder or zip (copied once)
    <job_dir>/truth/                     ground truth to score against (optional; read by
                                         the evaluate stage, docs/evaluation.md)
    <job_dir>/input.json                 its name, size, mtime and sha256 (hash cache)
    <job_dir>/config.json                the PipelineConfig of the latest run
    <job_dir>/<stage>/manifest.json      written last: the stage's done marker
    <job_dir>/<stage>/checkpoint.pt      only while the stage is unfinished
    <job_dir>/<stage>/...                the stage's typed artifacts

A stage is skipped when its manifest records the same config hash
(``PipelineConfig.stage_hash``), the same input hashes (sha256 of the previous stages'
manifests, which list their artifacts' hashes; for preprocess, of the input itself), the
same code version, and its artifacts still hash as recorded. The manifest also records
the stage's wall time (``seconds``) and peak memory: ``peak_rss_mb`` (the process's peak
resident set, ``getrusage``; a process that ran earlier stages carries their peak) and
``peak_cuda_mb`` (``torch.cuda.max_memory_allocated`` since the stage started; None when
the stage never used CUDA).

A run without ``until`` runs the stages of ``DEFAULT_STAGES`` (all but ``evaluate``); with
``until`` every stage up to it.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import importlib
import importlib.util
import json
import logging
import os
import resource
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass, fields
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from pipeline import fileio
from pipeline.config import DEFAULT_STAGES, STAGES, PipelineConfig
from pipeline.deform.errors import DeformError
from pipeline.export.errors import ExportError
from pipeline.geometry.inflate import InflateError
from pipeline.losses.errors import LossError
from pipeline.render.types import RenderError
from pipeline.stages.context import (
    CHECKPOINT_NAME,
    NullSink,
    ProgressSink,
    StageContext,
)
from pipeline.stages.errors import BadJobFolder, MissingStageOutput, StageFailed, StageUnavailable
from pipeline.structures.containers import StructureError
from pipeline.synthetic.errors import SyntheticError
from pipeline.tracking.errors import TrackingError

log = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.json"

# The library layers' own errors (each a ValueError: bad shapes, NaN, an unencodable frame)
# are deterministic: raised inside a stage they become StageFailed with the layer's code,
# so the worker fails the job at once instead of retrying it.
LAYER_ERRORS: dict[type[ValueError], str] = {
    ExportError: "export_failed",
    RenderError: "render_failed",
    DeformError: "deform_failed",
    LossError: "loss_failed",
    StructureError: "invalid_data",
    InflateError: "coarse_failed",
    TrackingError: "tracks_failed",
    SyntheticError: "synthetic_failed",
}
INPUT_DIR = "input"
INPUT_FIELD = "input_path"  # the Inputs field that receives <job_dir>/input/<name>
TRUTH_DIR = "truth"
TRUTH_FIELD = "truth_path"  # the Inputs field that receives <job_dir>/truth (None if absent)


@dataclass(frozen=True)
class StageSpec:
    """How to run one stage: its ``run`` and ``load`` functions and its ``Inputs`` type.

    ``inputs`` is a dataclass whose fields are named after the stages whose artifacts it
    takes (plus ``input_path`` for the stage that reads the user's input, ``truth_path``
    for one that reads the optional ground truth).
    """

    name: str
    run: Callable[..., Any]
    load: Callable[[Path], Any]
    inputs: type

    @property
    def depends(self) -> tuple[str, ...]:
        return tuple(f.name for f in fields(self.inputs) if f.name in STAGES)

    @property
    def needs_input(self) -> bool:
        return any(f.name == INPUT_FIELD for f in fields(self.inputs))

    @property
    def reads_truth(self) -> bool:
        return any(f.name == TRUTH_FIELD for f in fields(self.inputs))


def _spec_from_module(name: str) -> StageSpec:
    mod = importlib.import_module(f"pipeline.stages.{name}")
    for attr in ("run", "load", "Inputs"):
        if not hasattr(mod, attr):
            raise TypeError(f"pipeline.stages.{name} must define {attr!r} to be a stage")
    return StageSpec(name, mod.run, mod.load, mod.Inputs)


def _discover() -> dict[str, StageSpec]:
    out: dict[str, StageSpec] = {}
    for name in STAGES:
        # A stage module that is not written yet is simply absent; one that exists but fails
        # to import is a bug and must surface, so only the existence check is forgiving.
        if importlib.util.find_spec(f"pipeline.stages.{name}") is not None:
            out[name] = _spec_from_module(name)
    return out


# The stage registry: filled by importing pipeline.stages.<stage> for each stage that exists.
STAGE_FUNCS: dict[str, StageSpec] = _discover()


# -- hashing ------------------------------------------------------------------------------
def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def sha256_tree(path: Path) -> str:
    """Hash of a file, or of a folder's relative paths and file contents (sorted)."""
    path = Path(path)
    if path.is_file():
        return sha256_file(path)
    h = hashlib.sha256()
    for p in sorted(q for q in path.rglob("*") if q.is_file()):
        h.update(p.relative_to(path).as_posix().encode() + b"\0")
        h.update(sha256_file(p).encode())
    return h.hexdigest()


@lru_cache(maxsize=1)
def code_version() -> str:
    """Package version plus a digest of the pipeline's source (the CLI excluded)."""
    try:
        ver = version("dm4d")
    except PackageNotFoundError:
        ver = "0+unknown"
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        rel = p.relative_to(root).as_posix()
        if rel.startswith("cli/"):
            continue
        h.update(rel.encode() + b"\0" + p.read_bytes())
    return f"{ver}+{h.hexdigest()[:12]}"


# -- job folder ---------------------------------------------------------------------------
def _write_json(path: Path, obj: Any) -> None:
    fileio.atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def read_manifest(stage_dir: Path) -> dict | None:
    path = Path(stage_dir) / MANIFEST_NAME
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def job_input_path(job_dir: Path) -> Path:
    """The single entry of ``<job_dir>/input/``."""
    d = Path(job_dir) / INPUT_DIR
    entries = sorted(p for p in d.iterdir() if not p.name.startswith(".")) if d.is_dir() else []
    if len(entries) != 1:
        raise BadJobFolder(
            f"{d} must hold exactly one input (video, folder or zip), found {len(entries)}"
        )
    return entries[0]


def _input_hash(job_dir: Path) -> str:
    """sha256 of the job input, cached in input.json against size and mtime."""
    path = job_input_path(job_dir)
    st = _tree_stat(path)
    cache_path = Path(job_dir) / "input.json"
    try:
        cached = json.loads(cache_path.read_text())
        if cached.get("name") == path.name and cached.get("stat") == st:
            return str(cached["sha256"])
    except (OSError, json.JSONDecodeError, KeyError):
        pass
    digest = sha256_tree(path)
    _write_json(cache_path, {"name": path.name, "stat": st, "sha256": digest})
    return digest


def _tree_stat(path: Path) -> list:
    files = [path] if path.is_file() else sorted(q for q in path.rglob("*") if q.is_file())
    return [[f.name, f.stat().st_size, f.stat().st_mtime_ns] for f in files]


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def import_input(input_path: Path, job_dir: Path) -> Path:
    """Copy (hard-link where possible) the input into ``<job_dir>/input/`` unless the same
    content is already there; returns the path inside the job folder."""
    src = Path(input_path)
    if not src.exists():
        raise BadJobFolder(f"input {str(src)!r} does not exist")
    dest_dir = Path(job_dir) / INPUT_DIR
    dest = dest_dir / src.name
    if dest_dir.exists():
        if src.resolve() == dest.resolve():
            return dest
        names = [p.name for p in dest_dir.iterdir() if not p.name.startswith(".")]
        if names == [src.name] and sha256_tree(src) == _input_hash(job_dir):
            return dest
        shutil.rmtree(dest_dir)
    dest_dir.mkdir(parents=True)
    if src.is_dir():
        shutil.copytree(src, dest, copy_function=_link_or_copy)
    else:
        _link_or_copy(str(src), str(dest))
    return dest


def _artifact_hashes(stage_dir: Path) -> dict[str, str]:
    out = {}
    for p in sorted(q for q in stage_dir.rglob("*") if q.is_file()):
        rel = p.relative_to(stage_dir).as_posix()
        if rel in (MANIFEST_NAME, CHECKPOINT_NAME) or p.name.startswith("."):
            continue
        out[rel] = sha256_file(p)
    return out


def _manifest_matches(manifest: dict | None, fingerprint: dict, stage_dir: Path) -> bool:
    if not manifest:
        return False
    if any(manifest.get(k) != v for k, v in fingerprint.items()):
        return False
    recorded = manifest.get("artifacts")
    if not isinstance(recorded, dict):
        return False
    for rel, digest in recorded.items():
        p = stage_dir / rel
        if not p.is_file() or sha256_file(p) != digest:
            return False
    return True


# -- running ------------------------------------------------------------------------------
def _check_stage(stage: str) -> StageSpec:
    if stage not in STAGES:
        raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
    spec = STAGE_FUNCS.get(stage)
    if spec is None:
        raise StageUnavailable(
            f"stage {stage!r} is not available in this build (no pipeline.stages.{stage})"
        )
    return spec


def _user_files(stage: str, config: PipelineConfig) -> dict[str, Path]:
    """Files outside the job folder that a stage reads, by input-hash key."""
    if stage == "coarse" and config.coarse.method == "provided" and config.coarse.mesh_path:
        return {"coarse.mesh_path": Path(config.coarse.mesh_path).expanduser()}
    return {}


def _gather_inputs(
    job_dir: Path, spec: StageSpec, config: PipelineConfig
) -> tuple[Any, dict[str, str]]:
    values: dict[str, Any] = {}
    hashes: dict[str, str] = {}
    if spec.needs_input:
        values[INPUT_FIELD] = job_input_path(job_dir)
        hashes["input"] = _input_hash(job_dir)
    if spec.reads_truth:
        truth = Path(job_dir) / TRUTH_DIR
        values[TRUTH_FIELD] = truth if truth.is_dir() else None
        hashes["truth"] = sha256_tree(truth) if truth.is_dir() else "absent"
    for key, path in _user_files(spec.name, config).items():
        # a file the settings only name by path: its contents are an input too, so that
        # replacing the file (same path) re-runs the stage
        hashes[key] = sha256_file(path) if path.is_file() else "missing"
    for dep in spec.depends:
        dep_dir = job_dir / dep
        manifest = read_manifest(dep_dir)
        if manifest is None:
            raise MissingStageOutput(
                f"stage {spec.name!r} needs the output of {dep!r}, which has not finished "
                f"in {job_dir}"
            )
        if manifest.get("config_hash") != config.stage_hash(dep):  # type: ignore[arg-type]
            raise MissingStageOutput(
                f"stage {spec.name!r} needs {dep!r}, whose output in {job_dir} was made with "
                "a different configuration; run it again first"
            )
        dep_spec = _check_stage(dep)
        values[dep] = dep_spec.load(dep_dir)
        hashes[dep] = sha256_file(dep_dir / MANIFEST_NAME)
    return spec.inputs(**values), hashes


def run_stage(
    job_dir: Path,
    stage: str,
    config: PipelineConfig,
    *,
    sink: ProgressSink | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> Path:
    """Run one stage (skipped if its manifest matches config hash + input hashes + code
    version); resumes from its checkpoint; writes manifest.json last; returns stage_dir."""
    if not isinstance(config, PipelineConfig):
        raise TypeError(f"config must be a PipelineConfig, got {type(config).__name__}")
    spec = _check_stage(stage)
    job_dir = Path(job_dir)
    sink = sink if sink is not None else NullSink()
    stage_dir = job_dir / stage
    inputs, input_hashes = _gather_inputs(job_dir, spec, config)
    fingerprint = {
        "stage": stage,
        "config_hash": config.stage_hash(stage),  # type: ignore[arg-type]
        "input_hashes": input_hashes,
        "code_version": code_version(),
    }
    if _manifest_matches(read_manifest(stage_dir), fingerprint, stage_dir):
        log.info("[%s] skipped: outputs are up to date", stage)
        sink.log(stage, "skipped: outputs are up to date")
        sink.stage_finished(stage, True, 0.0)
        return stage_dir

    stage_dir.mkdir(parents=True, exist_ok=True)
    (stage_dir / MANIFEST_NAME).unlink(missing_ok=True)  # stale done-marker goes first
    ctx = StageContext(stage, stage_dir, sink, should_stop, fingerprint=fingerprint)
    resumed = ctx.resumed_from_step
    if resumed:
        ctx.log(f"resumed from step {resumed}")
    sink.stage_started(stage, resumed)
    cuda = _cuda_in_use()
    if cuda is not None:
        cuda.reset_peak_memory_stats()
    try:
        spec.run(config, ctx, inputs)
    except tuple(LAYER_ERRORS) as exc:
        code = next(c for t, c in LAYER_ERRORS.items() if isinstance(exc, t))
        raise StageFailed(stage, str(exc), code) from exc
    seconds = ctx.elapsed_s  # includes the time spent before a resume
    manifest: dict[str, Any] = dict(fingerprint)
    manifest.update(
        {
            "seconds": round(seconds, 3),
            **peak_memory(),
            "finished_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "artifacts": _artifact_hashes(stage_dir),
            "section": getattr(config, stage).model_dump(mode="json"),
        }
    )
    _write_json(stage_dir / MANIFEST_NAME, manifest)
    ctx.clear_checkpoint()
    sink.stage_finished(stage, False, seconds)
    return stage_dir


def _cuda_in_use() -> Any:
    """``torch.cuda`` when this process has initialised CUDA, else None (the runner never
    initialises CUDA itself: a forking worker's parent must not)."""
    torch = sys.modules.get("torch")
    if torch is None or not torch.cuda.is_available() or not torch.cuda.is_initialized():
        return None
    return torch.cuda


def peak_memory() -> dict[str, float | None]:
    """``peak_rss_mb`` (this process's peak resident set so far) and ``peak_cuda_mb`` (the
    peak CUDA allocation since the last reset; None when CUDA is not in use), in MiB."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    rss_mb = rss / (1 << 20) if sys.platform == "darwin" else rss / 1024
    cuda = _cuda_in_use()
    cuda_mb = None if cuda is None else cuda.max_memory_allocated() / (1 << 20)
    return {
        "peak_rss_mb": round(rss_mb, 1),
        "peak_cuda_mb": None if cuda_mb is None else round(cuda_mb, 1),
    }


def run_pipeline(
    input_path: Path | None,
    job_dir: Path,
    config: PipelineConfig,
    *,
    until: str | None = None,
    sink: ProgressSink | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> None:
    """Copy/link the input into <job_dir>/input/ (once), then run_stage for each stage in
    order up to `until` (inclusive); without `until`, the stages of ``DEFAULT_STAGES``
    (every stage but the optional ``evaluate``)."""
    if not isinstance(config, PipelineConfig):
        raise TypeError(f"config must be a PipelineConfig, got {type(config).__name__}")
    if until is not None and until not in STAGES:
        raise ValueError(f"until must be one of {STAGES} or None, got {until!r}")
    job_dir = Path(job_dir)
    job_dir.mkdir(parents=True, exist_ok=True)
    if input_path is not None:
        import_input(Path(input_path), job_dir)
    else:
        job_input_path(job_dir)  # must already be there
    save_config(config, job_dir)
    sink = sink if sink is not None else NullSink()
    order = STAGES[: STAGES.index(until) + 1] if until is not None else DEFAULT_STAGES  # type: ignore[arg-type]
    for stage in order:
        if until is None and stage not in STAGE_FUNCS:
            msg = f"stage {stage!r} is not available in this build; stopping before it"
            log.warning(msg)
            sink.log(stage, msg)
            return
        run_stage(job_dir, stage, config, sink=sink, should_stop=should_stop)


def save_config(config: PipelineConfig, job_dir: Path) -> Path:
    path = Path(job_dir) / "config.json"
    _write_json(path, config.model_dump(mode="json"))
    return path


def load_config(job_dir: Path) -> PipelineConfig:
    return PipelineConfig.model_validate_json((Path(job_dir) / "config.json").read_text())

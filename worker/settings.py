"""Worker and reaper settings (environment variables, prefix ``DM4D_``; ``REDIS_URL``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import AliasChoices, Field, field_validator
from pydantic_settings import SettingsConfigDict

from api_schema.blobstore import StoreSettings
from api_schema.chain import CAPABILITIES, batch_queue_name, model_queue_name, queue_name
from api_schema.jobs import model_registry, model_registry_names

# DM4D_METRIC_MODELS name -> the evaluate stage's setting that takes its folder
METRIC_MODELS: dict[str, str] = {
    "lpips": "evaluate.lpips_path",
    "clip": "evaluate.clip_path",
    "fvd": "evaluate.fvd_path",
}


class WorkerSettings(StoreSettings):
    model_config = SettingsConfigDict(
        env_prefix="DM4D_", extra="ignore", frozen=True, populate_by_name=True
    )

    redis_url: str = Field(
        default="redis://localhost:6379/0",
        validation_alias=AliasChoices("REDIS_URL", "DM4D_REDIS_URL"),
    )
    data_dir: Path = Path("dm4d-data")
    matting_models: str = Field(
        default="",
        description="'name=/path/model.onnx,...': matting models a job may pick by name",
    )
    models: str = Field(
        default="",
        description="'name=/models/folder,...': the guidance models (Zero123-family "
        "diffusers folders) this worker holds; a worker serving gpu also takes the stages "
        "that need one of them (queue <queue>-gpu-<name>), and maps the name to the folder",
    )
    queue: str = Field(default="dm4d", pattern=r"^[A-Za-z0-9_.-]+$")
    serves: str = Field(
        default="gpu,cpu",
        pattern=r"^(cpu|gpu)(,(cpu|gpu))?$",
        description="the stage queues this worker takes work from, in order of preference: "
        "'cpu' on a CPU-only host, 'gpu,cpu' (the default) on a GPU host or alone",
    )
    checkpoint_sync_s: float = Field(
        default=2.0,
        gt=0.0,
        description="with a remote artifact store: how often a running stage's new "
        "checkpoint is looked for and uploaded",
    )
    metric_models: str = Field(
        default="",
        description="'lpips=/models/lpips,clip=/models/clip,fvd=/models/i3d': local weight "
        "folders of the learned metrics of the evaluate stage (names lpips, clip, fvd); a "
        "metric without one is reported absent, never downloaded",
    )
    report_writer: str = Field(
        default="worker.report:write_report",
        pattern=r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$",
        description="the 'module:function' that writes a batch's report files",
    )
    key_prefix: str = Field(default="dm4d", pattern=r"^[A-Za-z0-9_.-]+$")
    stage_runner: str = Field(
        default="pipeline",
        pattern=r"^(pipeline|[A-Za-z_][\w.]*:[A-Za-z_]\w*)$",
        description="'pipeline', or the 'package.module:attribute' of a runner object "
        "(worker.runner; tests load their stand-in this way)",
    )
    heartbeat_s: int = Field(
        default=2,
        ge=1,
        description="RQ job monitoring interval: how often a busy worker heartbeats",
    )
    heartbeat_grace_s: int = Field(
        default=4,
        ge=1,
        description="a started stage is abandoned this long after its last heartbeat",
    )
    worker_ttl: int = Field(default=20, ge=2, description="an idle worker's key expires after this")
    lease_ttl_s: float = Field(default=8.0, gt=0.5, description="per-job execution lease")
    progress_interval_s: float = Field(
        default=0.5, ge=0.0, description="min seconds between progress events"
    )
    stop_poll_s: float = Field(
        default=0.25, ge=0.0, description="min seconds between cancel-flag reads"
    )
    reaper_interval_s: float = Field(default=2.0, gt=0.0)
    redis_retry_max_s: float = Field(
        default=5.0,
        gt=0.0,
        description="a worker that lost Redis retries with exponential backoff up to this",
    )
    cancel_grace_s: float = Field(
        default=20.0, gt=0.0, description="the reaper kills a stage that ignores a cancel this long"
    )

    @field_validator("models")
    @classmethod
    def _model_registry(cls, v: str) -> str:
        model_registry(v, strict=True)  # DM4D_MODELS must be name=path items
        return v

    @field_validator("metric_models")
    @classmethod
    def _metric_registry(cls, v: str) -> str:
        unknown = [n for n in model_registry(v, strict=True) if n not in METRIC_MODELS]
        if unknown:
            raise ValueError(
                f"DM4D_METRIC_MODELS: unknown metric {unknown[0]!r} (known: "
                f"{', '.join(METRIC_MODELS)})"
            )
        return v

    @property
    def jobs_dir(self) -> Path:
        return self.data_dir / "jobs"

    @property
    def batches_dir(self) -> Path:
        """Batch folders (reports): ``<data_dir>/batches/<id>``."""
        return self.data_dir / "batches"

    @property
    def model_queues(self) -> list[str]:
        """The queues of the guidance models in ``models`` (``<queue>-gpu-<name>``)."""
        return [model_queue_name(self.queue, m) for m in model_registry_names(self.models)]

    @property
    def queues(self) -> list[str]:
        """The RQ queues of ``serves``, preferred first; serving gpu, the queues of the
        models it holds come right before the gpu queue (that work only it can do)."""
        caps = [c for c in self.serves.split(",") if c in CAPABILITIES]
        out = []
        for c in dict.fromkeys(caps):
            if c == "gpu":
                out += self.model_queues
            out.append(queue_name(self.queue, c))
        return out

    @property
    def all_queues(self) -> list[str]:
        """Every capability's queue and those of ``models`` (the reaper looks after all of
        them: give it the same DM4D_MODELS as the API)."""
        return [queue_name(self.queue, c) for c in CAPABILITIES] + self.model_queues

    @property
    def batch_queues(self) -> list[str]:
        """The batch twins of ``queues`` (``<queue>-batch``), in the same order."""
        return [batch_queue_name(q) for q in self.queues]

    @property
    def listen_queues(self) -> list[str]:
        """What the worker takes work from, in order: every queue of ``queues`` before any
        batch queue, so a batch's items never hold up a single job by more than the stage
        running when it came."""
        return self.queues + self.batch_queues

    @property
    def reaped_queues(self) -> list[str]:
        """``all_queues`` and their batch twins (the reaper's and the scheduler's)."""
        return self.all_queues + [batch_queue_name(q) for q in self.all_queues]

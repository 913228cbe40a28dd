"""Service settings (environment variables, prefix ``DM4D_``; ``REDIS_URL`` as is).

Outside development mode the settings refuse insecure defaults: no API keys, CORS open to
every origin, or short plain-text keys.
"""

from __future__ import annotations

import hashlib
import ipaddress
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple

from pydantic import AliasChoices, Field, field_validator, model_validator
from pydantic_settings import NoDecode, SettingsConfigDict

from api_schema import STAGE_NAMES
from api_schema.blobstore import StoreSettings
from api_schema.chain import Capability
from api_schema.jobs import model_registry, model_registry_names

DEFAULT_STAGE_TIMEOUTS: dict[str, int] = {
    "preprocess": 900,
    "coarse": 1800,
    "refine": 4 * 3600,
    "tracks": 1800,
    "dynamic": 8 * 3600,
    "export": 1800,
    "evaluate": 1800,
}
# what a batch item runs after the server's stages (never in a plain job's default list)
EVALUATE_STAGE = "evaluate"
_NAME_RE = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
_HEX64_RE = re.compile(r"^[0-9a-f]{64}$")
MIN_KEY_LENGTH = 16


class SettingsError(ValueError):
    """The settings are unsafe or inconsistent."""


@dataclass(frozen=True)
class ApiKey:
    """An API key as held in memory: its owner name and the sha256 of the secret."""

    owner: str
    sha256: str
    plain_length: int | None  # None when configured as a hash


def hash_key(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def parse_api_key(entry: str) -> ApiKey:
    """``owner:secret``, ``owner:sha256:<hex>`` or a bare ``secret``."""
    entry = entry.strip()
    parts = entry.split(":")
    if len(parts) == 3 and parts[1] == "sha256":
        owner, _, digest = parts
        if not _HEX64_RE.match(digest):
            raise SettingsError(f"api key for {owner!r}: sha256 must be 64 lowercase hex digits")
        key = ApiKey(owner, digest, None)
    elif len(parts) >= 2 and _NAME_RE.match(parts[0]):
        secret = entry.split(":", 1)[1]
        key = ApiKey(parts[0], hash_key(secret), len(secret))
    else:
        digest = hash_key(entry)
        key = ApiKey(f"key-{digest[:8]}", digest, len(entry))
    if not _NAME_RE.match(key.owner):
        raise SettingsError(f"api key owner must match {_NAME_RE.pattern}, got {key.owner!r}")
    if key.plain_length == 0:
        raise SettingsError(f"api key for {key.owner!r} is empty")
    return key


class InputLimits(NamedTuple):
    """The largest input of one preset."""

    frames: int
    seconds: float
    pixels: int  # width x height of one frame


class ServiceSettings(StoreSettings):
    """Everything the API process reads from its environment."""

    model_config = SettingsConfigDict(
        env_prefix="DM4D_", extra="ignore", frozen=True, populate_by_name=True
    )

    mode: Literal["development", "production"] = Field(
        default="production", description="'development' relaxes the safety checks below"
    )
    redis_url: str = Field(
        default="redis://localhost:6379/0",
        validation_alias=AliasChoices("REDIS_URL", "DM4D_REDIS_URL"),
    )
    data_dir: Path = Field(
        default=Path("dm4d-data"), description="job folders live in <data_dir>/jobs"
    )
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="comma-separated 'owner:secret', 'owner:sha256:<hex>' or bare secrets",
    )
    max_upload_bytes: int = Field(default=512 * 1024 * 1024, ge=1)
    max_unpacked_bytes: int = Field(
        default=2 * 1024**3, ge=1, description="most bytes the frames of an archive unpack to"
    )
    max_unpack_ratio: float = Field(
        default=20.0, gt=0, description="an archive unpacks to at most this multiple of its size"
    )
    max_archive_members: int = Field(
        default=20_000, ge=1, description="most entries (frames or not) in an archive"
    )
    max_frames: int = Field(default=256, ge=1, description="largest n_frames a job may ask for")
    max_input_frames: int = Field(
        default=20_000, ge=1, description="longest accepted input, whatever the preset"
    )
    # per preset (JobOptions.preset): frames, seconds and width x height of the input
    max_input_frames_preview: int = Field(default=1800, ge=1)
    max_input_frames_paper: int = Field(default=7200, ge=1)
    max_input_seconds_preview: float = Field(default=120.0, gt=0)
    max_input_seconds_paper: float = Field(default=600.0, gt=0)
    max_input_pixels_preview: int = Field(default=1920 * 1080, ge=1)
    max_input_pixels_paper: int = Field(default=4096 * 2160, ge=1)
    max_active_jobs_per_key: int = Field(default=4, ge=1)
    max_disk_bytes_per_key: int = Field(
        default=20 * 1024**3,
        ge=1,
        description="what the job folders of one key (every state) may hold on disk",
    )
    auth_fail_limit: int = Field(
        default=20,
        ge=0,
        description="failed authentications one client address may make per window before "
        "it gets 429 (0: no limit)",
    )
    auth_fail_window_s: int = Field(default=60, ge=1, le=86400)
    matting_models: str = Field(
        default="",
        description="local matting models jobs may pick by name: 'name=/path/model.onnx,...' "
        "(the workers need the same setting; files are never downloaded)",
    )
    models: str = Field(
        default="",
        description="guidance models (Zero123-family diffusers folders) jobs may pick by "
        "name: 'zero123xl=/models/zero123-xl,...'; the API checks names only, the GPU "
        "workers that hold a model set the same name (docs/guidance.md)",
    )
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    queue: str = Field(default="dm4d", pattern=r"^[A-Za-z0-9_.-]+$")
    key_prefix: str = Field(default="dm4d", pattern=r"^[A-Za-z0-9_.-]+$")
    stages: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: [str(s) for s in STAGE_NAMES if s != EVALUATE_STAGE],
        description="the stages a job runs (a batch item runs them and then 'evaluate')",
    )
    gpu_presets: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["paper"],
        description="presets whose gpu_stages go to the gpu queue (the rest: cpu queue)",
    )
    gpu_stages: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["coarse", "refine", "dynamic"],
        description="the stages of a gpu preset's job that need a GPU worker",
    )
    require_gpu_worker: bool = Field(
        default=False,
        description="refuse (503 no_capable_worker) a job that needs a GPU while no worker "
        "serves the gpu queue; off: it waits in the queue until one comes",
    )
    download_redirect: bool = Field(
        default=False,
        description="with a remote artifact store: answer a download with a 307 to a "
        "presigned URL (valid download_url_ttl_s) instead of streaming it through the API",
    )
    download_url_ttl_s: int = Field(default=300, ge=1, le=7 * 86400)
    stage_timeouts: dict[str, int] = Field(default_factory=lambda: dict(DEFAULT_STAGE_TIMEOUTS))
    retry_max: int = Field(default=3, ge=1, le=20)
    retry_intervals: Annotated[list[int], NoDecode] = Field(default_factory=lambda: [2, 10, 30])
    events_keepalive_s: float = Field(default=15.0, gt=0)
    events_block_ms: int = Field(default=5000, ge=10)
    dashboard: bool = True
    public_url: str | None = Field(
        default=None,
        pattern=r"^https?://[^\s/]+(/[^\s]*)?$",
        description="absolute base URL of the API for outputs, signed URLs and webhook "
        "payloads (default: the one each request came in on)",
    )
    url_signing_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="comma-separated 'kid:secret' keys for signed output URLs; the first "
        "signs, all verify (drop one to revoke its URLs). Empty: a random key kept in Redis",
    )
    signed_url_ttl_s: int = Field(default=3600, ge=1, le=7 * 86400)
    webhook_allow_networks: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="comma-separated networks (CIDR) a webhook may reach even though they "
        "are private, loopback or link-local, e.g. '127.0.0.1/32'",
    )
    webhook_retry_s: Annotated[list[float], NoDecode] = Field(
        default_factory=lambda: [5.0, 30.0, 120.0, 600.0, 1800.0, 3600.0],
        description="waits before each retry of a failed webhook delivery (then it fails)",
    )
    webhook_timeout_s: float = Field(default=10.0, gt=0, le=60)
    webhook_poll_s: float = Field(default=0.25, gt=0, le=10)
    maintenance: bool = Field(
        default=True,
        description="this API process delivers webhooks and sweeps expired files (one "
        "process at a time does, under a Redis lock)",
    )
    retain_inputs_s: int | None = Field(default=None, ge=0, description="None: keep forever")
    retain_intermediates_s: int | None = Field(default=None, ge=0)
    retain_outputs_s: int | None = Field(default=None, ge=0)
    sweep_interval_s: float = Field(default=60.0, gt=0)
    too_many_jobs_retry_after_s: int = Field(
        default=30, ge=1, description="Retry-After of a 429 too_many_jobs"
    )
    max_prefer_wait_s: int = Field(default=60, ge=0, le=600, description="cap of Prefer: wait=N")
    max_batch_items: int = Field(
        default=500,
        ge=1,
        description="most items (dataset items x variants) one batch may have; each item "
        "also counts against DM4D_MAX_ACTIVE_JOBS_PER_KEY",
    )

    @field_validator(
        "api_keys",
        "cors_origins",
        "stages",
        "gpu_presets",
        "gpu_stages",
        "url_signing_keys",
        "webhook_allow_networks",
        mode="before",
    )
    @classmethod
    def _split_csv(cls, v: Any) -> Any:
        if isinstance(v, str):
            return [s.strip() for s in v.split(",") if s.strip()]
        return v

    @field_validator("retry_intervals", "webhook_retry_s", mode="before")
    @classmethod
    def _split_numbers(cls, v: Any) -> Any:
        if isinstance(v, str):
            return [s.strip() for s in v.split(",") if s.strip()]
        return v

    @field_validator("models")
    @classmethod
    def _model_registry(cls, v: str) -> str:
        model_registry(v, strict=True)  # DM4D_MODELS must be name=path items
        return v

    @field_validator("webhook_allow_networks")
    @classmethod
    def _networks(cls, v: list[str]) -> list[str]:
        for net in v:
            try:
                ipaddress.ip_network(net, strict=False)
            except ValueError:
                raise ValueError(f"not a network: {net!r} (want CIDR, e.g. 10.0.0.0/8)") from None
        return v

    @field_validator("url_signing_keys")
    @classmethod
    def _signing_keys(cls, v: list[str]) -> list[str]:
        for entry in v:
            kid, sep, secret = entry.partition(":")
            if not sep or not re.fullmatch(r"[A-Za-z0-9_-]{1,32}", kid) or len(secret) < 16:
                raise ValueError(
                    "url signing keys must be 'kid:secret' with a kid of [A-Za-z0-9_-] and a "
                    "secret of at least 16 characters"
                )
        return v

    @field_validator("stages", "gpu_stages")
    @classmethod
    def _known_stages(cls, v: list[str]) -> list[str]:
        unknown = [s for s in v if s not in STAGE_NAMES]
        if unknown or not v:
            raise ValueError(f"stages must be a non-empty subset of {STAGE_NAMES}, got {v}")
        return [s for s in STAGE_NAMES if s in v]

    @model_validator(mode="after")
    def _refuse_insecure(self) -> ServiceSettings:
        keys = [parse_api_key(k) for k in self.api_keys]  # raises on malformed entries
        if self.mode == "development":
            return self
        if not keys:
            raise SettingsError(
                "no API keys configured (DM4D_API_KEYS); refusing to start outside "
                "development mode (set DM4D_MODE=development for a local trial)"
            )
        short = [k.owner for k in keys if k.plain_length is not None and k.plain_length < 16]
        if short:
            raise SettingsError(
                f"API keys of {short} are shorter than {MIN_KEY_LENGTH} characters; "
                "use long random keys (or their sha256) outside development mode"
            )
        if "*" in self.cors_origins:
            raise SettingsError("CORS origin '*' is not allowed outside development mode")
        return self

    def parsed_keys(self) -> list[ApiKey]:
        return [parse_api_key(k) for k in self.api_keys]

    @property
    def jobs_dir(self) -> Path:
        return self.data_dir / "jobs"

    @property
    def batches_dir(self) -> Path:
        """Batch folders (the upload while it is unpacked, then the report)."""
        return self.data_dir / "batches"

    @property
    def batch_stages(self) -> list[str]:
        """The stages of a batch item: the server's, then ``evaluate``."""
        return [*(s for s in self.stages if s != EVALUATE_STAGE), EVALUATE_STAGE]

    def input_limits(self, preset: str) -> InputLimits:
        """What an input of a ``preset`` job may be (``max_input_frames`` caps both)."""
        paper = preset == "paper"
        return InputLimits(
            frames=min(
                self.max_input_frames,
                self.max_input_frames_paper if paper else self.max_input_frames_preview,
            ),
            seconds=self.max_input_seconds_paper if paper else self.max_input_seconds_preview,
            pixels=self.max_input_pixels_paper if paper else self.max_input_pixels_preview,
        )

    @property
    def model_names(self) -> list[str]:
        """The guidance models registered in ``DM4D_MODELS``, in order (names only)."""
        return model_registry_names(self.models)

    def capability(self, preset: str, stage: str) -> Capability:
        """Which workers run ``stage`` of a ``preset`` job (its RQ queue)."""
        return "gpu" if preset in self.gpu_presets and stage in self.gpu_stages else "cpu"

    def stage_timeout(self, stage: str) -> int:
        return int(self.stage_timeouts.get(stage, DEFAULT_STAGE_TIMEOUTS.get(stage, 3600)))

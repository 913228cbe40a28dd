"""The artifact store: where job files live, behind one interface for the API and workers.

Keys are ``<job id>/<path in the job folder>`` (``j.../input/clip.mp4``,
``j.../dynamic/checkpoint.pt``). Two backends:

- :class:`LocalStore`, a folder (``<data_dir>/jobs``, the embedded default): the job
  folder *is* the store, so a worker on the same disk syncs nothing;
- :class:`S3Store`, S3-compatible object storage (AWS S3, MinIO, Ceph RGW, R2) through
  boto3: AWS's own, maintained client; sync, which fits the forking RQ worker and the
  API's thread pool; its transfer manager does multipart uploads and ranged, parallel
  downloads with bounded memory; botocore's "standard" retry mode retries throttling and
  transient errors with exponential backoff and jitter; and presigned URLs come with it
  (obstore is faster but younger, async-first, and moto, the test server, is built
  around boto's wire behaviour). Every object carries its sha256 in its metadata
  (``x-amz-meta-sha256``); a download is checked against it before it replaces the
  local copy. botocore's newer default request checksums are switched to
  "when_required": several S3-compatible servers reject them, and the sha256 is ours.

``StoreSettings`` holds the knobs (environment, prefix ``DM4D_``); the service and worker
settings inherit it, so both read the same variables. Credentials are never settings:
boto3 reads them itself (``AWS_ACCESS_KEY_ID``/``AWS_SECRET_ACCESS_KEY``, a profile,
an instance role). boto3 is imported when an S3 store is opened, so importing this module
loads no client.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

log = logging.getLogger(__name__)
CHUNK = 256 * 1024
MiB = 1024 * 1024
T = TypeVar("T")


class StoreError(OSError):
    """The store could not do what was asked (after its retries)."""


class ChecksumMismatch(StoreError):
    """A downloaded object's bytes do not hash to the sha256 it was stored with."""


@dataclass(frozen=True)
class BlobInfo:
    key: str
    size: int
    sha256: str | None = None  # known when the object was stored with it (S3) or hashed
    etag: str | None = None  # changes with every write (S3 ETag, local size+mtime)


def check_key(key: str) -> str:
    """A key is a relative path of plain parts (no ``..``, ``.``, empty part or ``\\``)."""
    parts = key.split("/")
    if not key or key.startswith("/") or "\\" in key or any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"store key must be a plain relative path, got {key!r}")
    return key


def file_sha256(path: Path) -> str:
    with path.open("rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def _partial(dest: Path) -> Path:
    # ``.partial`` names are skipped by artifact listings (pipeline.fileio's convention)
    return dest.with_name(f"{dest.stem}.partial-{os.getpid()}{dest.suffix}")


class BlobStore(Protocol):
    """What the API and the workers need of an artifact store."""

    @property
    def remote(self) -> bool:
        """False when the store is a folder on this machine's disk."""
        ...

    def put_file(self, key: str, path: Path, sha256: str | None = None) -> BlobInfo:
        """Store the file at ``path`` (streamed; multipart when big) with its sha256."""
        ...

    def get_file(self, key: str, dest: Path) -> BlobInfo:
        """Download to ``dest`` atomically, checked against the stored sha256."""
        ...

    def stat(self, key: str) -> BlobInfo | None: ...

    def list_prefix(self, prefix: str) -> list[BlobInfo]:
        """Every object whose key starts with ``prefix`` (a job id plus ``/``, say)."""
        ...

    def read(self, key: str, start: int = 0, length: int | None = None) -> Iterator[bytes]:
        """The object's bytes from ``start`` (``length`` of them, or to the end), in
        chunks: memory stays flat whatever the size."""
        ...

    def delete(self, keys: Iterable[str]) -> None: ...

    def delete_prefix(self, prefix: str) -> int: ...

    def presign(self, key: str, ttl_s: int, disposition: str | None = None) -> str | None:
        """A URL a client can GET the object from without our API (None: not possible),
        answered with ``disposition`` as its Content-Disposition."""
        ...

    def local_path(self, key: str) -> Path | None:
        """The object's file, for a folder store (None for a remote one)."""
        ...


class LocalStore:
    """A folder: ``<root>/<key>``. Writes are atomic (temporary file, fsync, rename)."""

    remote = False

    def __init__(self, root: Path) -> None:
        self.root = root

    def _path(self, key: str) -> Path:
        return self.root / check_key(key)

    def local_path(self, key: str) -> Path | None:
        return self._path(key)

    def put_file(self, key: str, path: Path, sha256: str | None = None) -> BlobInfo:
        target = self._path(key)
        digest = sha256 or file_sha256(path)
        if target.resolve() != path.resolve():
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = _partial(target)
            with path.open("rb") as src, tmp.open("wb") as dst:
                shutil.copyfileobj(src, dst, CHUNK)
                dst.flush()
                os.fsync(dst.fileno())
            os.replace(tmp, target)
        st = target.stat()
        return BlobInfo(key, st.st_size, digest, f"{st.st_size:x}-{st.st_mtime_ns:x}")

    def get_file(self, key: str, dest: Path) -> BlobInfo:
        src = self._path(key)
        if not src.is_file():
            raise FileNotFoundError(f"no object {key!r}")
        if src.resolve() != dest.resolve():
            dest.parent.mkdir(parents=True, exist_ok=True)
            tmp = _partial(dest)
            shutil.copyfile(src, tmp)
            os.replace(tmp, dest)
        st = dest.stat()
        return BlobInfo(key, st.st_size, None, f"{st.st_size:x}-{st.st_mtime_ns:x}")

    def stat(self, key: str) -> BlobInfo | None:
        p = self._path(key)
        if not p.is_file():
            return None
        st = p.stat()
        return BlobInfo(key, st.st_size, None, f"{st.st_size:x}-{st.st_mtime_ns:x}")

    def list_prefix(self, prefix: str) -> list[BlobInfo]:
        head, _, _ = prefix.rpartition("/")
        base = self.root / head if head else self.root
        out: list[BlobInfo] = []
        if not base.is_dir():
            return out
        for p in sorted(base.rglob("*")):
            if p.is_file() and not p.is_symlink():
                key = p.relative_to(self.root).as_posix()
                if key.startswith(prefix):
                    st = p.stat()
                    out.append(
                        BlobInfo(key, st.st_size, None, f"{st.st_size:x}-{st.st_mtime_ns:x}")
                    )
        return out

    def read(self, key: str, start: int = 0, length: int | None = None) -> Iterator[bytes]:
        with self._path(key).open("rb") as fh:
            fh.seek(start)
            left = length if length is not None else -1
            while left != 0:
                chunk = fh.read(CHUNK if left < 0 else min(CHUNK, left))
                if not chunk:
                    return
                left -= len(chunk) if left > 0 else 0
                yield chunk

    def delete(self, keys: Iterable[str]) -> None:
        for key in keys:
            p = self._path(key)
            p.unlink(missing_ok=True)
            for parent in p.parents:  # empty folders go with their last file
                if parent == self.root or not parent.is_relative_to(self.root):
                    break
                try:
                    parent.rmdir()
                except OSError:
                    break

    def delete_prefix(self, prefix: str) -> int:
        found = self.list_prefix(prefix)
        self.delete(b.key for b in found)
        if prefix.endswith("/"):  # a whole job folder: hidden scratch too
            shutil.rmtree(self.root / check_key(prefix.rstrip("/")), ignore_errors=True)
        return len(found)

    def presign(self, key: str, ttl_s: int, disposition: str | None = None) -> str | None:
        return None


def _transient() -> tuple[type[BaseException], ...]:
    from botocore.exceptions import (
        ConnectionClosedError,
        ConnectTimeoutError,
        EndpointConnectionError,
        ReadTimeoutError,
        ResponseStreamingError,
    )

    return (
        ConnectionClosedError,
        ConnectTimeoutError,
        EndpointConnectionError,
        ReadTimeoutError,
        ResponseStreamingError,
        ChecksumMismatch,
        ConnectionError,
    )


class S3Store:
    """S3-compatible object storage: ``s3://<bucket>/<prefix>/<key>``."""

    remote = True

    def __init__(self, bucket: str, prefix: str, settings: StoreSettings) -> None:
        import boto3
        from boto3.s3.transfer import TransferConfig
        from botocore.config import Config

        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.retries = settings.s3_retries
        cfg = Config(
            region_name=settings.s3_region,
            signature_version="s3v4",
            retries={"max_attempts": settings.s3_retries, "mode": "standard"},
            connect_timeout=settings.s3_timeout_s,
            read_timeout=settings.s3_timeout_s,
            s3={"addressing_style": settings.s3_addressing_style},
            request_checksum_calculation="when_required",
            response_checksum_validation="when_required",
            max_pool_connections=max(10, settings.s3_concurrency * 2),
        )
        session = boto3.session.Session()
        self.client: Any = session.client("s3", endpoint_url=settings.s3_endpoint_url, config=cfg)
        public = settings.s3_public_endpoint_url
        self.presigner: Any = (
            session.client("s3", endpoint_url=public, config=cfg) if public else self.client
        )
        part = settings.s3_part_mb * MiB
        self.transfer = TransferConfig(
            multipart_threshold=part,
            multipart_chunksize=part,
            max_concurrency=settings.s3_concurrency,
            io_chunksize=CHUNK,
        )

    def _k(self, key: str) -> str:
        check_key(key)
        return f"{self.prefix}/{key}" if self.prefix else key

    def _unk(self, full: str) -> str:
        return full[len(self.prefix) + 1 :] if self.prefix else full

    def local_path(self, key: str) -> Path | None:
        return None

    def _retry(self, what: str, fn: Callable[[], T]) -> T:
        """Whole-transfer retries (botocore retries single requests; a transfer that
        lost its connection midway, or a download with the wrong bytes, starts over)."""
        transient = _transient()
        for attempt in range(self.retries):
            try:
                return fn()
            except transient as exc:
                if attempt + 1 >= self.retries:
                    raise StoreError(f"{what} failed after {self.retries} tries: {exc}") from exc
                delay = min(0.2 * 2**attempt, 5.0)
                log.warning("%s failed (%s); retrying in %.1f s", what, exc, delay)
                time.sleep(delay)
        raise AssertionError("unreachable")

    def put_file(self, key: str, path: Path, sha256: str | None = None) -> BlobInfo:
        digest = sha256 or file_sha256(path)
        extra = {"Metadata": {"sha256": digest}}
        self._retry(
            f"upload of {key}",
            lambda: self.client.upload_file(
                str(path), self.bucket, self._k(key), ExtraArgs=extra, Config=self.transfer
            ),
        )
        info = self.stat(key)
        if info is None or info.size != path.stat().st_size:
            raise StoreError(f"upload of {key} did not arrive whole")
        return info

    def get_file(self, key: str, dest: Path) -> BlobInfo:
        info = self.stat(key)
        if info is None:
            raise FileNotFoundError(f"no object {key!r}")
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = _partial(dest)

        def fetch() -> None:
            self.client.download_file(self.bucket, self._k(key), str(tmp), Config=self.transfer)
            if info.sha256 and file_sha256(tmp) != info.sha256:
                tmp.unlink(missing_ok=True)
                raise ChecksumMismatch(f"{key}: the downloaded bytes do not match its sha256")

        try:
            self._retry(f"download of {key}", fetch)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        os.replace(tmp, dest)
        return info

    def stat(self, key: str) -> BlobInfo | None:
        from botocore.exceptions import ClientError

        try:
            head = self.client.head_object(Bucket=self.bucket, Key=self._k(key))
        except ClientError as exc:
            if exc.response.get("Error", {}).get("Code") in ("404", "NoSuchKey", "NotFound"):
                return None
            raise
        meta = head.get("Metadata") or {}
        return BlobInfo(key, int(head["ContentLength"]), meta.get("sha256"), head.get("ETag"))

    def list_prefix(self, prefix: str) -> list[BlobInfo]:
        full = f"{self.prefix}/{prefix}" if self.prefix else prefix
        out = []
        pages = self.client.get_paginator("list_objects_v2").paginate(
            Bucket=self.bucket, Prefix=full
        )
        for page in pages:
            for obj in page.get("Contents", []):
                out.append(BlobInfo(self._unk(obj["Key"]), int(obj["Size"]), None, obj["ETag"]))
        return sorted(out, key=lambda b: b.key)

    def read(self, key: str, start: int = 0, length: int | None = None) -> Iterator[bytes]:
        args: dict[str, Any] = {"Bucket": self.bucket, "Key": self._k(key)}
        if start or length is not None:
            end = "" if length is None else str(start + length - 1)
            args["Range"] = f"bytes={start}-{end}"
        body = self.client.get_object(**args)["Body"]
        try:
            yield from body.iter_chunks(CHUNK)
        finally:
            body.close()

    def delete(self, keys: Iterable[str]) -> None:
        batch: list[dict[str, str]] = []
        for key in keys:
            batch.append({"Key": self._k(key)})
            if len(batch) == 1000:  # the most one DeleteObjects takes
                self._delete_batch(batch)
                batch = []
        if batch:
            self._delete_batch(batch)

    def _delete_batch(self, batch: list[dict[str, str]]) -> None:
        res = self.client.delete_objects(
            Bucket=self.bucket, Delete={"Objects": batch, "Quiet": True}
        )
        if res.get("Errors"):
            raise StoreError(f"could not delete {len(res['Errors'])} objects: {res['Errors'][:3]}")

    def delete_prefix(self, prefix: str) -> int:
        found = self.list_prefix(prefix)
        self.delete(b.key for b in found)
        return len(found)

    def presign(self, key: str, ttl_s: int, disposition: str | None = None) -> str | None:
        params: dict[str, str] = {"Bucket": self.bucket, "Key": self._k(key)}
        if disposition:
            params["ResponseContentDisposition"] = disposition
        url: str = self.presigner.generate_presigned_url(
            "get_object", Params=params, ExpiresIn=ttl_s
        )
        return url


class StoreSettings(BaseSettings):
    """Where artifacts live (``DM4D_ARTIFACT_STORE``) and how the S3 client behaves."""

    model_config = SettingsConfigDict(
        env_prefix="DM4D_", extra="ignore", frozen=True, populate_by_name=True
    )

    artifact_store: str = Field(
        default="",
        pattern=r"^(|local|s3://[a-z0-9][a-z0-9.-]{1,61}[a-z0-9](/[A-Za-z0-9._/-]*)?)$",
        description="'' or 'local': the folder <data_dir>/jobs (every process shares one "
        "disk); 's3://bucket/prefix': S3-compatible object storage (no shared disk)",
    )
    s3_endpoint_url: str | None = Field(
        default=None, description="S3 API endpoint (MinIO, Ceph, R2); unset: AWS"
    )
    s3_public_endpoint_url: str | None = Field(
        default=None,
        description="endpoint presigned download URLs name, when clients reach the store "
        "by another address than the API does",
    )
    s3_region: str | None = Field(default=None, description="unset: boto3's default chain")
    s3_addressing_style: str = Field(default="path", pattern=r"^(path|virtual|auto)$")
    s3_part_mb: int = Field(
        default=16, ge=5, le=5120, description="multipart threshold and part size (MiB)"
    )
    s3_concurrency: int = Field(default=4, ge=1, le=64, description="parallel parts")
    s3_retries: int = Field(default=5, ge=1, le=20, description="tries per request/transfer")
    s3_timeout_s: float = Field(default=30.0, gt=0)

    @field_validator("s3_endpoint_url", "s3_public_endpoint_url", "s3_region", mode="before")
    @classmethod
    def _empty_is_unset(cls, v: object) -> object:
        return None if v == "" else v  # compose passes unset variables as ''

    def open_store(self, jobs_dir: Path) -> BlobStore:
        """The store these settings name (one per process: a forked child opens its own)."""
        key = (os.getpid(), self.model_dump_json(), str(jobs_dir))
        if key not in _OPEN:
            _OPEN[key] = self._open(jobs_dir)
        return _OPEN[key]

    def _open(self, jobs_dir: Path) -> BlobStore:
        if self.artifact_store in ("", "local"):
            return LocalStore(jobs_dir)
        bucket, _, prefix = self.artifact_store.removeprefix("s3://").partition("/")
        return S3Store(bucket, prefix, self)


_OPEN: dict[tuple[int, str, str], BlobStore] = {}

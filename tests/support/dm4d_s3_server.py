"""A real S3 API server for tests and the bench: moto's standalone server (``moto_server``,
from ``moto[server]`` in the dev extra) as a subprocess on 127.0.0.1, with a bucket.

The processes under test reach it over HTTP like any S3-compatible endpoint; nothing is
patched in-process. Test-only (tests/support); it ships in no package.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

# what every process that talks to the server gets (moto accepts any credentials)
S3_ENV = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing-secret",
    "AWS_DEFAULT_REGION": "us-east-1",
    "AWS_EC2_METADATA_DISABLED": "true",
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def moto_command() -> list[str] | None:
    exe = Path(sys.executable).with_name("moto_server")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("moto_server")
    return [found] if found else None


class S3Server:
    """``moto_server`` on a free port; ``url`` is its endpoint."""

    def __init__(self, log_path: Path) -> None:
        cmd = moto_command()
        if cmd is None:
            raise RuntimeError("moto_server not found: pip install 'moto[server]'")
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._log = log_path.open("ab")
        self.proc = subprocess.Popen(
            [*cmd, "-H", "127.0.0.1", "-p", str(self.port)],
            env={**os.environ, **S3_ENV},
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 30
        while True:
            try:
                httpx.get(f"{self.url}/moto-api/", timeout=1)
                break
            except httpx.HTTPError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"moto_server did not start (log: {log_path})") from None
                time.sleep(0.1)

    def client(self) -> object:
        import boto3

        return boto3.client(
            "s3",
            endpoint_url=self.url,
            aws_access_key_id=S3_ENV["AWS_ACCESS_KEY_ID"],
            aws_secret_access_key=S3_ENV["AWS_SECRET_ACCESS_KEY"],
            region_name=S3_ENV["AWS_DEFAULT_REGION"],
        )

    def make_bucket(self, name: str) -> str:
        self.client().create_bucket(Bucket=name)  # type: ignore[attr-defined]
        return name

    def env(self, bucket: str, prefix: str = "dm4d") -> dict[str, str]:
        """The environment that points a dm4d process at ``s3://bucket/prefix`` here."""
        return {
            **S3_ENV,
            "DM4D_ARTIFACT_STORE": f"s3://{bucket}/{prefix}",
            "DM4D_S3_ENDPOINT_URL": self.url,
        }

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        self._log.close()

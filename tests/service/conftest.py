"""Fixtures for the service tests: a real redis-server on a free port, a stack (API +
worker/reaper subprocesses) per test, small generated videos."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.embedded import RedisServer, find_redis_server, free_port

# The suite runs with --import-mode=importlib; the test modules here share helpers from
# svc_stack.py, so this folder goes on sys.path (conftest loads before the modules).
sys.path.insert(0, str(Path(__file__).parent))
from svc_stack import Stack, write_video  # noqa: E402


@pytest.fixture(scope="session")
def videos(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("videos")
    good = write_video(d / "clip.mp4")
    data = good.read_bytes()
    (d / "truncated.mp4").write_bytes(data[: len(data) // 2])
    (d / "empty.mp4").write_bytes(b"")
    (d / "notes.mp4").write_text("this is a text file, not a video\n" * 20)
    (d / "big.mp4").write_bytes(data + os.urandom(400_000))
    return {
        "good": good,
        "truncated": d / "truncated.mp4",
        "empty": d / "empty.mp4",
        "text": d / "notes.mp4",
        "big": d / "big.mp4",
    }


@pytest.fixture(scope="session")
def redis_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RedisServer]:
    if find_redis_server() is None:
        pytest.skip("needs a redis-server binary")
    srv = RedisServer(tmp_path_factory.mktemp("redis"), port=free_port()).start()
    yield srv
    srv.stop()


@pytest.fixture
def redis_url(redis_server: RedisServer) -> str:
    import redis

    r = redis.Redis.from_url(redis_server.url)
    r.flushall()
    r.close()
    return redis_server.url


@pytest.fixture
def stack(redis_url: str, tmp_path: Path) -> Iterator[Stack]:
    s = Stack(redis_url, tmp_path / "data")
    yield s
    s.close()


@pytest.fixture(scope="session")
def s3_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    """A real S3 API (moto's standalone server) on 127.0.0.1 for the whole session."""
    from dm4d_s3_server import S3_ENV, S3Server, moto_command

    if moto_command() is None:
        pytest.skip("needs moto_server (pip install 'moto[server]')")
    srv = S3Server(tmp_path_factory.mktemp("s3") / "moto.log")
    saved = {k: os.environ.get(k) for k in S3_ENV}
    os.environ.update(S3_ENV)  # boto3 in this process (the API under test) reads them
    yield srv
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    srv.stop()

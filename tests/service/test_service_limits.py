"""What an upload may cost: archive bombs (unpacked size, entries, lying headers), pixel
and frame limits per preset read from headers before anything is decoded, the per-key
disk quota over every job folder, owner-only file modes, and that a rejected or broken
off upload leaves no file behind. Real files, kept tiny on disk: zips of zeros, PNGs
whose header claims a huge size, a 2048x2048 two-frame video."""

from __future__ import annotations

import io
import json
import os
import stat
import struct
import time
import zipfile
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis
from svc_stack import BOB, Stack, write_video

from api_schema import JobState
from api_schema.store import JobRecord, Keys
from service.disk import Quota
from service.errors import ApiError
from service.probe import ProbeLimits, _count_members, probe_upload, unpack_frames
from worker.store import WorkerStore

needs_redis = pytest.mark.redis


def post(
    c: httpx.Client, data: bytes, name: str, options: dict[str, Any] | None = None
) -> httpx.Response:
    return c.post(
        "/v1/jobs",
        files={"video": (name, data, "application/octet-stream")},
        data={"options": json.dumps(options or {})},
    )


def assert_error(r: httpx.Response, status: int, code: str) -> dict[str, Any]:
    assert r.status_code == status, (r.status_code, r.text)
    body = r.json()
    assert set(body) == {"code", "message", "detail"} and body["code"] == code, body
    return body


def files_under(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*")) if path.exists() else []


def png(width: int = 6, height: int = 4) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (width, height), (200, 60, 40)).save(buf, "PNG")
    return buf.getvalue()


def png_claiming(width: int, height: int) -> bytes:
    """A 4x4 PNG whose IHDR says ``width`` x ``height`` (CRC fixed): 70 bytes on disk."""
    data = bytearray(png(4, 4))
    assert data[12:16] == b"IHDR"
    struct.pack_into(">II", data, 16, width, height)
    struct.pack_into(">I", data, 29, zlib.crc32(bytes(data[12:29])))
    return bytes(data)


def make_zip(members: dict[str, bytes], method: int = zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def lie_about_size(archive: bytes, member: str, claimed: int) -> bytes:
    """The archive with ``member``'s uncompressed size in the central directory (what
    zipfile reads) and in its local header replaced by ``claimed``."""
    data = bytearray(archive)
    name = member.encode()
    for sig, name_at, size_at in ((b"PK\x01\x02", 46, 24), (b"PK\x03\x04", 30, 22)):
        pos = data.index(sig)
        while data[pos + name_at : pos + name_at + len(name)] != name:
            pos = data.index(sig, pos + 4)
        struct.pack_into("<L", data, pos + size_at, claimed)
    return bytes(data)


@pytest.fixture
def limited(redis_url: str, tmp_path: Path) -> Iterator[Stack]:
    """A stack with small per-preset limits: preview takes at most 10 frames, paper at
    most 0.5 s; the good clip has 12 frames at 12 fps (1 s)."""
    s = Stack(
        redis_url,
        tmp_path / "data",
        max_input_frames_preview=10,
        max_input_seconds_paper=0.5,
        max_archive_members=5,
    )
    yield s
    s.close()


@needs_redis
def test_zip_bombs_are_refused_from_their_headers(stack: Stack) -> None:
    """1 MiB of zeros deflates to ~1 KB: the old limit (4 x the upload limit) let it
    through and wrote it to disk; now an archive unpacks to at most 20 x its own size."""
    bomb = make_zip({"a0.png": png(), "b1.png": bytes(1 << 20)})
    assert len(bomb) < 3000
    jobs = stack.data_dir / "jobs"
    with stack.client() as c:
        body = assert_error(post(c, bomb, "frames.zip"), 413, "archive_too_large")
        assert body["detail"]["unpacked_bytes"] == (1 << 20) + len(png())
        assert body["detail"]["max_bytes"] == 20 * len(bomb)
        assert files_under(jobs) == []
        # a header that understates a member's size gets no further: extraction reads
        # what the header says, the checksum fails, nothing stays on disk
        liar = lie_about_size(bomb, "b1.png", 100)
        body = assert_error(post(c, liar, "frames.zip"), 422, "truncated_video")
        assert "CRC" in body["detail"]["reason"], body
        assert files_under(jobs) == []
        ok = post(c, make_zip({"a0.png": png(), "b1.png": png()}), "frames.zip")
        assert ok.status_code == 201, ok.text
        metrics = c.get("/metrics").text
    assert 'dm4d_uploads_rejected_total{code="archive_too_large"} 1' in metrics
    jid = ok.json()["id"]
    frames = f"{jid}/input/frames"
    assert files_under(jobs) == [
        jid,
        f"{jid}/input",
        frames,
        f"{frames}/000000.png",
        f"{frames}/000001.png",
    ]


@needs_redis
def test_absolute_unpack_cap(redis_url: str, tmp_path: Path) -> None:
    s = Stack(redis_url, tmp_path / "data", max_unpacked_bytes=50_000, max_unpack_ratio=1e6)
    try:
        with s.client() as c:
            archive = make_zip({"a0.png": png(), "b1.png": bytes(60_000)})
            body = assert_error(post(c, archive, "f.zip"), 413, "archive_too_large")
            assert body["detail"]["max_bytes"] == 50_000
    finally:
        s.close()
    assert files_under(tmp_path / "data" / "jobs") == []


@needs_redis
def test_archive_entry_count_is_capped_before_the_directory_is_read(limited: Stack) -> None:
    six = make_zip({f"f{i}.png": png() for i in range(5)} | {"readme.txt": b"hi"})
    with limited.client() as c:
        body = assert_error(post(c, six, "f.zip"), 413, "archive_too_many_members")
        assert body["detail"] == {"members": 6, "max_members": 5}
        # an end record that claims 1 entry does not hide the other 5
        lying = bytearray(six)
        end = lying.rindex(b"PK\x05\x06")
        struct.pack_into("<2H", lying, end + 8, 1, 1)
        body = assert_error(post(c, bytes(lying), "f.zip"), 413, "archive_too_many_members")
        assert body["detail"]["members"] == 6
        five = make_zip({f"f{i}.png": png() for i in range(5)})
        assert post(c, five, "f.zip").status_code == 201
    assert len(os.listdir(limited.data_dir / "jobs")) == 1


@needs_redis
def test_frame_pixels_are_checked_from_headers_before_decoding(stack: Stack) -> None:
    """A 20000x20000 PNG is 70 bytes here (its header says so); PIL's bomb limit and our
    per-preset pixel limit refuse it before a pixel is decoded (a real one, 390 KB, took
    the API from 165 MB to 926 MB)."""
    from PIL import Image

    jobs = stack.data_dir / "jobs"
    with stack.client() as c:
        # over the preview limit (1920x1080) but under PIL's own: our check names the size
        body = assert_error(
            post(c, make_zip({"a.png": png_claiming(3000, 3000)}), "f.zip"), 422, "frame_too_large"
        )
        assert body["detail"] == {
            "width": 3000,
            "height": 3000,
            "pixels": 9_000_000,
            "max_pixels": 1920 * 1080,
            "preset": "preview",
        }
        # far over every limit: PIL's MAX_IMAGE_PIXELS refuses it while parsing the header
        huge = png_claiming(20000, 20000)
        body = assert_error(post(c, make_zip({"a.png": huge}), "f.zip"), 422, "frame_too_large")
        assert body["detail"]["max_pixels"] == 1920 * 1080 and "reason" in body["detail"]
        assert Image.MAX_IMAGE_PIXELS == 4096 * 2160  # set explicitly: the largest preset
        # a single image is a one-frame video: its header is checked before PyAV decodes it
        assert_error(post(c, huge, "big.png"), 422, "frame_too_large")
        # every frame of an archive, not only the first, is checked as it is extracted
        later = make_zip({"a.png": png(), "b.png": png(), "c.png": png_claiming(2000, 2000)})
        body = assert_error(post(c, later, "f.zip"), 422, "frame_too_large")
        assert (body["detail"]["width"], body["detail"]["height"]) == (2000, 2000)
        assert files_under(jobs) == []
        # paper accepts up to 4096x2160 (stored: a flat PNG deflates again 50x)
        flat = make_zip({"a.png": png(3000, 2000)}, zipfile.ZIP_STORED)
        ok = post(c, flat, "f.zip", {"preset": "paper"})
        assert ok.status_code == 201, ok.text
        assert (ok.json()["input"]["width"], ok.json()["input"]["height"]) == (3000, 2000)


@needs_redis
def test_video_limits_per_preset_from_stream_headers(
    limited: Stack, videos: dict[str, Path], tmp_path: Path
) -> None:
    big = write_video(tmp_path / "big.mp4", n=2, w=2048, h=2048)
    assert big.stat().st_size < 100_000
    good = videos["good"].read_bytes()
    with limited.client() as c:
        body = assert_error(post(c, big.read_bytes(), "big.mp4"), 422, "frame_too_large")
        assert body["detail"] == {
            "width": 2048,
            "height": 2048,
            "pixels": 2048 * 2048,
            "max_pixels": 1920 * 1080,
            "preset": "preview",
        }
        body = assert_error(post(c, good, "clip.mp4"), 422, "video_too_long")
        assert body["detail"] == {"frames": 12, "max_frames": 10, "preset": "preview"}
        body = assert_error(post(c, good, "clip.mp4", {"preset": "paper"}), 422, "video_too_long")
        assert body["detail"] == {"seconds": 1.0, "max_seconds": 0.5, "preset": "paper"}
        assert files_under(limited.data_dir / "jobs") == []
        ok = post(c, big.read_bytes(), "big.mp4", {"preset": "paper"})
        assert ok.status_code == 201, ok.text
        assert ok.json()["input"]["width"] == 2048 and ok.json()["input"]["frames"] == 2


@needs_redis
def test_disk_quota_counts_every_job_folder_of_a_key(
    redis_url: str, tmp_path: Path, videos: dict[str, Path]
) -> None:
    """Failed and canceled jobs leave the active-job limit but keep their folders: they
    still count against the key's disk quota until they are deleted."""
    clip = videos["good"].read_bytes()
    s = Stack(redis_url, tmp_path / "data", max_disk_bytes_per_key=int(2.5 * len(clip)))
    jobs = s.data_dir / "jobs"
    ws = WorkerStore(redis.Redis.from_url(redis_url, decode_responses=True), Keys())
    try:
        with s.client() as c:
            a, b = (post(c, clip, "clip.mp4").json()["id"] for _ in range(2))
            assert c.post(f"/v1/jobs/{a}/cancel").json()["state"] == "canceled"
            rec = JobRecord.from_hash(ws.r.hgetall(f"dm4d:job:{b}"))  # type: ignore[arg-type]
            assert ws.finish(rec, JobState.failed, "preprocess")
            assert c.get(f"/v1/jobs/{b}").json()["state"] == "failed"
            # no active job left, but 2 clips on disk: a third does not fit
            body = assert_error(post(c, clip, "clip.mp4"), 413, "disk_quota_exceeded")
            assert body["detail"] == {
                "used_bytes": 2 * len(clip),
                "max_bytes": int(2.5 * len(clip)),
            }
            assert sorted(os.listdir(jobs)) == sorted([a, b])
            assert files_under(jobs / a) == ["input", "input/clip.mp4"]
            # stage outputs count too; a full key cannot retry either
            (jobs / b / "coarse").mkdir()
            (jobs / b / "coarse" / "out.bin").write_bytes(bytes(len(clip)))
            assert_error(c.post(f"/v1/jobs/{b}/retry"), 413, "disk_quota_exceeded")
            assert c.delete(f"/v1/jobs/{a}").status_code == 204
            assert post(c, clip, "clip.mp4").status_code == 413  # b alone holds 2 clips
            assert c.delete(f"/v1/jobs/{b}").status_code == 204
            assert post(c, clip, "clip.mp4").status_code == 201
        with s.client(BOB) as c:  # per key
            assert post(c, clip, "clip.mp4").status_code == 201
    finally:
        s.close()
    assert s.api.app.state.dm4d.uploads == {}


@needs_redis
def test_service_files_are_owner_only_whatever_the_umask(
    stack: Stack, videos: dict[str, Path]
) -> None:
    def mode(p: Path) -> int:
        return stat.S_IMODE(p.stat().st_mode)

    jobs = stack.data_dir / "jobs"
    old = os.umask(0)
    try:
        with stack.client() as c:
            vid = post(c, videos["good"].read_bytes(), "clip.mp4").json()["id"]
            frames = post(c, make_zip({"a.png": png(), "b.png": png()}), "f.zip").json()["id"]
    finally:
        os.umask(old)
    assert mode(stack.data_dir) == 0o700 and mode(jobs) == 0o700  # created by the API
    for jid in (vid, frames):
        for p in [jobs / jid, *(jobs / jid).rglob("*")]:
            assert mode(p) == (0o700 if p.is_dir() else 0o600), (p, oct(mode(p)))
    assert (jobs / vid / "input" / "clip.mp4").is_file()
    assert len(list((jobs / frames / "input" / "frames").iterdir())) == 2


@needs_redis
def test_a_broken_off_upload_leaves_nothing(stack: Stack) -> None:
    jobs = stack.data_dir / "jobs"
    boundary = "dm4d-test-boundary"
    head = (
        f"--{boundary}\r\nContent-Disposition: form-data; name=video; filename=clip.mp4\r\n"
        "Content-Type: video/mp4\r\n\r\n"
    ).encode()

    def body() -> Iterator[bytes]:
        yield head + bytes(50_000)
        deadline = time.monotonic() + 10
        while not any(jobs.glob("*/.upload/upload.bin")):  # the server is writing it
            assert time.monotonic() < deadline
            time.sleep(0.02)
        raise RuntimeError("the client gives up")

    with stack.client() as c, pytest.raises(RuntimeError, match="gives up"):
        c.post(
            "/v1/jobs",
            content=body(),
            headers={"Content-Type": f"multipart/form-data; boundary={boundary}"},
        )
    deadline = time.monotonic() + 10
    while files_under(jobs) or stack.api.app.state.dm4d.uploads:
        assert time.monotonic() < deadline, files_under(jobs)
        time.sleep(0.05)


# -- the probe and the extraction on their own (no Redis) --------------------------------
def test_extraction_counts_bytes_whatever_the_headers_say(tmp_path: Path) -> None:
    """unpack_frames enforces the limits on the bytes it writes, not on the headers (the
    probe checks those first); the caller removes the folder on an error."""
    archive = tmp_path / "f.zip"
    archive.write_bytes(make_zip({"a.png": png(), "b.png": png(), "c.png": png()}))
    one = len(png())
    with pytest.raises(ApiError) as exc:
        unpack_frames(archive, tmp_path / "out", ProbeLimits(max_unpacked_bytes=2 * one + 1))
    assert exc.value.code.value == "archive_too_large"
    assert exc.value.detail == {"unpacked_bytes": 3 * one, "max_bytes": 2 * one + 1}
    assert sorted(os.listdir(tmp_path / "out")) == ["000000.png", "000001.png", "000002.png"]
    with pytest.raises(ApiError) as exc:
        unpack_frames(archive, tmp_path / "out2", ProbeLimits(), Quota(10 * one, 8 * one))
    assert exc.value.code.value == "disk_quota_exceeded"
    assert unpack_frames(archive, tmp_path / "out3", ProbeLimits()) == 3


def test_member_count_stops_early_and_agrees_with_zipfile(tmp_path: Path) -> None:
    archive = tmp_path / "many.zip"
    archive.write_bytes(make_zip({f"{i}.png": b"" for i in range(300)}))
    assert _count_members(archive, 1000) == 300 == len(zipfile.ZipFile(archive).infolist())
    assert _count_members(archive, 10) == 300  # the end record's count: nothing walked
    prefixed = tmp_path / "prefixed.zip"  # data before the archive, as zipfile allows
    prefixed.write_bytes(b"#!/bin/sh\n" * 10 + archive.read_bytes())
    assert _count_members(prefixed, 1000) == 300
    with pytest.raises(ApiError) as exc:
        probe_upload(archive, ProbeLimits(max_members=100))
    assert exc.value.code.value == "archive_too_many_members"

"""One contract for the artifact store (api_schema.blobstore), run against both backends:
the local folder and S3 (a real moto server on 127.0.0.1)."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import httpx
import pytest

from api_schema.blobstore import BlobStore, ChecksumMismatch, StoreSettings


@pytest.fixture(params=["local", "s3"])
def blobs(request: pytest.FixtureRequest, tmp_path: Path) -> BlobStore:
    if request.param == "local":
        return StoreSettings(artifact_store="").open_store(tmp_path / "store")
    s3 = request.getfixturevalue("s3_server")
    bucket = s3.make_bucket(f"contract-{os.urandom(4).hex()}")
    settings = StoreSettings(
        artifact_store=f"s3://{bucket}/pre/fix", s3_endpoint_url=s3.url, s3_part_mb=5
    )
    return settings.open_store(tmp_path / "unused")


def _file(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def test_put_get_roundtrip_with_checksum(blobs: BlobStore, tmp_path: Path) -> None:
    data = os.urandom(70_000)
    src = _file(tmp_path / "src" / "a.bin", data)
    info = blobs.put_file("j1/coarse/a.bin", src)
    assert info.size == len(data)
    assert info.sha256 == hashlib.sha256(data).hexdigest()
    got = blobs.get_file("j1/coarse/a.bin", tmp_path / "dst" / "a.bin")
    assert (tmp_path / "dst" / "a.bin").read_bytes() == data
    assert got.size == len(data)
    st = blobs.stat("j1/coarse/a.bin")
    assert st is not None and st.size == len(data)
    assert blobs.stat("j1/coarse/none.bin") is None
    with pytest.raises(FileNotFoundError):
        blobs.get_file("j1/none", tmp_path / "x")


def test_overwrite_changes_etag(blobs: BlobStore, tmp_path: Path) -> None:
    blobs.put_file("j1/dynamic/checkpoint.json", _file(tmp_path / "c1", b'{"step": 10}'))
    first = blobs.stat("j1/dynamic/checkpoint.json")
    os.utime(tmp_path / "c1", ns=(1, 1))  # same size, another write
    blobs.put_file("j1/dynamic/checkpoint.json", _file(tmp_path / "c2", b'{"step": 20}'))
    second = blobs.stat("j1/dynamic/checkpoint.json")
    assert first is not None and second is not None and first.etag != second.etag
    blobs.get_file("j1/dynamic/checkpoint.json", tmp_path / "back")
    assert (tmp_path / "back").read_bytes() == b'{"step": 20}'


def test_list_read_ranges_and_delete(blobs: BlobStore, tmp_path: Path) -> None:
    data = bytes(range(256)) * 2000  # 512 000 bytes: several read chunks
    for key in ("j1/input/clip.mp4", "j1/export/result.usdc", "j10/input/x", "j2/input/y"):
        blobs.put_file(key, _file(tmp_path / "f", data))
    assert [b.key for b in blobs.list_prefix("j1/")] == [
        "j1/export/result.usdc",
        "j1/input/clip.mp4",
    ]
    assert all(b.size == len(data) for b in blobs.list_prefix("j1/"))
    assert b"".join(blobs.read("j1/input/clip.mp4")) == data
    assert b"".join(blobs.read("j1/input/clip.mp4", 1000, 300_001)) == data[1000:301_001]
    assert b"".join(blobs.read("j1/input/clip.mp4", len(data) - 5)) == data[-5:]
    blobs.delete(["j1/input/clip.mp4"])
    assert [b.key for b in blobs.list_prefix("j1/")] == ["j1/export/result.usdc"]
    assert blobs.delete_prefix("j1/") == 1
    assert blobs.list_prefix("j1/") == []
    assert [b.key for b in blobs.list_prefix("j")] == ["j10/input/x", "j2/input/y"]


def test_keys_must_be_plain_relative_paths(blobs: BlobStore, tmp_path: Path) -> None:
    src = _file(tmp_path / "f", b"x")
    for bad in ("../etc/passwd", "/abs", "j1//a", "j1/./a", "j1\\a", ""):
        with pytest.raises(ValueError):
            blobs.put_file(bad, src)


def test_multipart_upload_of_a_big_file(blobs: BlobStore, tmp_path: Path) -> None:
    data = os.urandom(12 * 1024 * 1024 + 123)  # > 2 parts of 5 MiB
    info = blobs.put_file("j1/big.bin", _file(tmp_path / "big", data))
    assert info.sha256 == hashlib.sha256(data).hexdigest()
    blobs.get_file("j1/big.bin", tmp_path / "big-back")
    assert (tmp_path / "big-back").read_bytes() == data


def test_presigned_url_or_local_path(blobs: BlobStore, tmp_path: Path) -> None:
    blobs.put_file("j1/export/preview.mp4", _file(tmp_path / "p", b"video-bytes"))
    url = blobs.presign("j1/export/preview.mp4", 60, 'attachment; filename="p.mp4"')
    if blobs.remote:
        assert url is not None and blobs.local_path("j1/export/preview.mp4") is None
        r = httpx.get(url)
        assert r.status_code == 200 and r.content == b"video-bytes"
        assert r.headers["content-disposition"] == 'attachment; filename="p.mp4"'
    else:
        assert url is None
        path = blobs.local_path("j1/export/preview.mp4")
        assert path is not None and path.read_bytes() == b"video-bytes"


def test_s3_download_is_checked_against_the_stored_sha256(
    s3_server: object, tmp_path: Path
) -> None:
    s3: object = s3_server
    bucket = s3.make_bucket(f"tamper-{os.urandom(4).hex()}")  # type: ignore[attr-defined]
    settings = StoreSettings(
        artifact_store=f"s3://{bucket}",
        s3_endpoint_url=s3.url,  # type: ignore[attr-defined]
        s3_retries=2,
    )
    blobs = settings.open_store(tmp_path)
    blobs.put_file("j1/a.bin", _file(tmp_path / "a", b"good bytes"))
    s3.client().put_object(  # type: ignore[attr-defined]
        Bucket=bucket, Key="j1/a.bin", Body=b"evil bytes", Metadata={"sha256": "0" * 64}
    )
    with pytest.raises(OSError) as exc:
        blobs.get_file("j1/a.bin", tmp_path / "out")
    assert isinstance(exc.value.__cause__, ChecksumMismatch)
    assert not (tmp_path / "out").exists()

"""The service's atomic JSON writer (service.disk.write_json_atomic)."""

from __future__ import annotations

import json
import stat

import pytest

from service.disk import write_json_atomic


def test_write_json_atomic_replaces_whole_or_not_at_all(tmp_path) -> None:
    path = tmp_path / "status.json"
    write_json_atomic(path, {"a": 1})
    assert json.loads(path.read_text()) == {"a": 1}
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    with pytest.raises(TypeError):
        write_json_atomic(path, {"a": object()})  # fails half-way through the dump
    assert json.loads(path.read_text()) == {"a": 1}  # the old file, whole
    assert [p.name for p in tmp_path.iterdir()] == ["status.json"]  # no temporary left

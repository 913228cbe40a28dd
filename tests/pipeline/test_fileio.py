"""pipeline.fileio: the one atomic-write helper (fsync + rename), killed mid-write for real."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from pipeline import fileio


def test_writes_replace_the_file_and_leave_no_partial(tmp_path: Path) -> None:
    p = tmp_path / "sub" / "result.json"
    assert fileio.atomic_write_text(p, "one") == p and p.read_text() == "one"
    fileio.atomic_write_bytes(p, b"two")
    assert p.read_bytes() == b"two"
    assert sorted(x.name for x in p.parent.iterdir()) == ["result.json"]
    assert fileio.partial_path(p).name == "result.partial.json"  # the suffix is kept


def test_an_error_keeps_the_old_file(tmp_path: Path) -> None:
    p = tmp_path / "a.bin"
    p.write_bytes(b"old")

    def boom(fh):
        fh.write(b"half")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        fileio.atomic_write(p, boom)
    assert p.read_bytes() == b"old" and not fileio.partial_path(p).exists()
    with pytest.raises(ValueError), fileio.atomic_path(p, keep_on_error=True) as tmp:
        tmp.write_bytes(b"for inspection")
        raise ValueError("failed validation")
    assert p.read_bytes() == b"old" and fileio.partial_path(p).read_bytes() == b"for inspection"
    fileio.atomic_write_bytes(p, b"new")  # a stale partial is replaced, then renamed away
    assert p.read_bytes() == b"new" and not fileio.partial_path(p).exists()


def test_a_writer_killed_mid_write_leaves_the_previous_file(tmp_path: Path) -> None:
    p = tmp_path / "checkpoint.pt"
    p.write_bytes(b"previous checkpoint")
    code = textwrap.dedent(
        f"""
        import sys, time
        from pipeline import fileio

        def slow(fh):
            for i in range(1000):
                fh.write(b"x" * 65536)
                fh.flush()
                if i == 3:
                    print("writing", flush=True)
                time.sleep(0.01)

        fileio.atomic_write({str(p)!r}, slow)
        """
    )
    root = Path(__file__).parents[2]
    env = {**os.environ, "PYTHONPATH": str(root)}
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, env=env)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == b"writing"
        assert fileio.partial_path(p).stat().st_size >= 4 * 65536  # mid-write, for real
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
    assert p.read_bytes() == b"previous checkpoint"
    fileio.atomic_write_bytes(p, b"next checkpoint")
    assert p.read_bytes() == b"next checkpoint" and not fileio.partial_path(p).exists()

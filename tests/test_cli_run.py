"""``dm4d run``: help, config printing, one-line errors, and a SIGKILL crash + resume."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.cli.run import PRESET_NAMES, STAGE_NAMES
from pipeline.config import STAGES

CLI = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())"]
SMALL = [
    "--set", "preprocess.n_frames=2",
    "--set", "preprocess.resolution=64",
    "--set", "coarse.grid=40",
    "--set", "coarse.target_faces=400",
]  # fmt: skip


def _stage_inputs():
    path = Path(__file__).parent / "pipeline" / "stages" / "stage_inputs.py"
    spec = importlib.util.spec_from_file_location("dm4d_cli_stage_inputs", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    si = _stage_inputs()
    imgs, _ = si.frames(6, 96, 120)
    return si.write_cv2_video(tmp_path_factory.mktemp("v") / "clip.avi", imgs, "MJPG")


def test_literal_names_match_the_config():
    from pipeline.config import PresetName

    assert STAGE_NAMES == STAGES
    assert PRESET_NAMES == PresetName.__args__


def test_help_documents_every_option(capsys):
    with pytest.raises(SystemExit) as e:
        main(["run", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for opt in ("INPUT", "--out", "--preset", "--until", "--set", "--print-config", "--quiet"):
        assert opt in out
    for word in ("manifest.json", "checkpoint", "exit codes", "preview", "paper"):
        assert word in out


def test_print_config_is_json_with_overrides(capsys):
    assert main(["run", "--out", "x", "--preset", "paper", "--set", "refine.steps=7",
                 "--print-config"]) == 0  # fmt: skip
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["preset"] == "paper" and cfg["refine"]["steps"] == 7
    assert cfg["preprocess"]["resolution"] == 512


@pytest.mark.parametrize(
    "args,code",
    [
        (["--set", "refine.nope=1"], "bad_config"),
        (["--set", "refine.steps=-3"], "bad_config"),
        (["--set", "missing-equals"], "bad_config"),
    ],
)
def test_bad_settings_are_one_line_errors(tmp_path, capsys, video, args, code):
    assert main(["run", str(video), "--out", str(tmp_path / "j"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"dm4d run: error [{code}]")


def test_bad_inputs_exit_2_with_their_code(tmp_path, capsys):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00" * 200)
    assert main(["run", str(bad), "--out", str(tmp_path / "j"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("dm4d run: error [unreadable_input]: cannot decode video")
    assert main(["run", str(tmp_path / "none.mp4"), "--out", str(tmp_path / "j2")]) == 2
    assert "[unreadable_input]" in capsys.readouterr().err
    assert main(["run", "--out", str(tmp_path / "empty_job")]) == 2
    assert "[bad_job_folder]" in capsys.readouterr().err


def test_a_truncated_video_is_one_coded_line_without_decoder_chatter(tmp_path, video):
    """FFmpeg inside OpenCV prints ``moov atom not found`` straight to fd 2 (no Python
    capture sees it), so this runs the CLI as a process and reads its real stderr."""
    src = tmp_path / "clip.mp4"
    si = _stage_inputs()
    imgs, _ = si.frames(6, 96, 120)
    whole = si.write_cv2_video(src, imgs, "mp4v").read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(whole[: len(whole) // 2])  # the moov atom is at the end: lost
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_FFMPEG_LOGLEVEL"}
    res = subprocess.run(
        [*CLI, "run", str(cut), "--out", str(tmp_path / "j"), "--quiet"],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert res.returncode == 2
    assert "[unreadable_input]" in res.stderr
    assert "moov atom" not in res.stderr and "@ 0x" not in res.stderr, res.stderr


def test_until_coarse_writes_the_job_folder(tmp_path, capsys, video):
    out = tmp_path / "job"
    assert main(["run", str(video), "--out", str(out), "--until", "coarse", *SMALL]) == 0
    assert json.loads((out / "config.json").read_text())["preprocess"]["resolution"] == 64
    assert (out / "input" / "clip.avi").exists()
    for stage in ("preprocess", "coarse"):
        assert json.loads((out / stage / "manifest.json").read_text())["stage"] == stage
    assert not (out / "refine").exists()
    captured = capsys.readouterr()
    assert "[coarse] done in" in captured.err and "job folder:" in captured.out


def _manifest_bytes(out: Path) -> dict[str, bytes]:
    return {s: (out / s / "manifest.json").read_bytes() for s in ("preprocess", "coarse")}


def test_sigkill_during_refine_then_resume(tmp_path, video):
    out = tmp_path / "job"
    cmd = [*CLI, "run", str(video), "--out", str(out), "--until", "refine", *SMALL,
           "--set", "refine.steps=150", "--set", "checkpoint_every=10"]  # fmt: skip
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_WAIT_POLICY="PASSIVE")
    with open(tmp_path / "first.log", "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        ckpt = out / "refine" / "checkpoint.pt"
        deadline = time.monotonic() + 240
        while not ckpt.exists():
            assert proc.poll() is None, (tmp_path / "first.log").read_text()
            assert time.monotonic() < deadline, "no refine checkpoint appeared"
            time.sleep(0.05)
        time.sleep(0.3)  # let it pass a few more steps
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "refine" / "manifest.json").exists()
    import torch

    step_at_kill = int(torch.load(ckpt, weights_only=True)["step"])
    assert 0 < step_at_kill < 150
    before = _manifest_bytes(out)

    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 0, again.stderr
    log = again.stderr
    assert "[preprocess] skipped (up to date)" in log
    assert "[coarse] skipped (up to date)" in log
    assert f"[refine] resumed from step {step_at_kill}" in log
    assert f"[refine] started (resumed from step {step_at_kill})" in log
    assert _manifest_bytes(out) == before
    metrics = json.loads((out / "refine" / "metrics.json").read_text())
    assert metrics["resumed_from_step"] == step_at_kill and metrics["steps"] == 150
    assert metrics["ref_psnr"] > metrics["initial"]["ref_psnr"] + 3
    assert json.loads((out / "refine" / "manifest.json").read_text())["stage"] == "refine"
    assert not ckpt.exists()
    assert "ref PSNR" in again.stdout

"""`dm4d submit`: one option vocabulary with `dm4d run --set` (the pipeline's dotted keys),
"did you mean" for unknown keys, one-line errors (server down, bad key, a 4xx body), and
DM4D_SERVER / DM4D_API_KEY documented and used."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import pytest
from svc_stack import ALICE, Stack

from service.cli import register_submit
from service.embedded import free_port


def submit(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="dm4d")
    register_submit(p.add_subparsers())
    args = p.parse_args(["submit", *argv])
    return int(args.func(args))


def one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("dm4d submit: "), err
    return err.strip()


def test_help_documents_the_environment_and_the_keys(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit):
        submit(["--help"])
    out = capsys.readouterr().out
    for text in ("DM4D_SERVER", "DM4D_API_KEY", "refine.steps", "(refine_steps)", "webhook="):
        assert text in out, text


def test_unknown_keys_and_refused_settings_fail_before_any_upload(
    videos: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    down = f"http://127.0.0.1:{free_port()}"  # never contacted: the check comes first
    base = [str(videos["good"]), "--server", down, "--api-key", "k"]
    assert submit([*base, "--set", "refine.step=3"]) == 2
    assert one_line(capsys) == (
        "dm4d submit: unknown option 'refine.step'; did you mean 'refine.steps'?"
    )
    assert submit([*base, "--set", "n_frame=3"]) == 2
    assert "did you mean 'n_frames'?" in one_line(capsys)
    # any pipeline setting a job may set goes to `settings`; a local path never
    assert submit([*base, "--set", "preprocess.matting_model_path=/etc/x.onnx"]) == 2
    assert "'preprocess.matting_model_path' cannot be set by a job" in one_line(capsys)
    assert submit([*base, "--set", "coarse.grid=5000"]) == 2
    assert "setting 'coarse.grid' must lie in" in one_line(capsys)
    assert submit([*base, "--set", "refine.steps=-4"]) == 2
    assert one_line(capsys).startswith("dm4d submit: refine_steps: Input should be greater")


def test_server_down_is_one_line(videos: dict[str, Path], capsys: pytest.CaptureFixture[str]):
    port = free_port()
    rc = submit([str(videos["good"]), "--server", f"http://127.0.0.1:{port}", "--api-key", "k"])
    assert rc == 1
    line = one_line(capsys)
    assert f"cannot reach the dm4d server at http://127.0.0.1:{port}" in line
    assert "DM4D_SERVER" in line


@pytest.mark.redis
def test_bad_key_and_4xx_bodies_are_one_line(
    stack: Stack, videos: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    url = stack.api.url
    assert submit([str(videos["good"]), "--server", url, "--api-key", "wrong-key"]) == 1
    assert one_line(capsys) == (
        "dm4d submit: the server refused: 401 unauthorized: missing or invalid API key "
        "(check --api-key or DM4D_API_KEY)"
    )
    assert submit([str(videos["truncated"]), "--server", url, "--api-key", ALICE]) == 1
    assert one_line(capsys).startswith("dm4d submit: the server refused: 422 truncated_video: ")
    rc = submit(
        [str(videos["good"]), "--server", url, "--api-key", ALICE, "--set", "box=1,1,900,9"]
    )
    assert rc == 1
    line = one_line(capsys)
    assert "422 prompt_outside_frame" in line and "(box: outside the 64x48 frame)" in line


@pytest.mark.redis
def test_dotted_keys_reach_the_server_and_the_environment_is_used(
    stack: Stack,
    videos: dict[str, Path],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("DM4D_SERVER", stack.api.url)
    monkeypatch.setenv("DM4D_API_KEY", ALICE)
    rc = submit([str(videos["good"]), "--set", "refine.steps=3", "--set", "preprocess.n_frames=8"])
    assert rc == 0, capsys.readouterr().err
    with stack.client() as c:
        (job,) = c.get("/v1/jobs").json()["items"]
    assert job["options"]["refine_steps"] == 3 and job["options"]["n_frames"] == 8


@pytest.mark.redis
def test_the_service_takes_dotted_keys_and_suggests_names(
    stack: Stack, videos: dict[str, Path]
) -> None:
    import json

    def post(options: dict[str, Any]) -> Any:
        with stack.client() as c:
            return c.post(
                "/v1/jobs",
                files={"video": ("clip.mp4", videos["good"].read_bytes(), "video/mp4")},
                data={"options": json.dumps(options)},
            )

    r = post({"dynamic.steps": 5, "seed": 3})
    assert r.status_code == 201 and r.json()["options"]["dynamic_steps"] == 5
    r = post({"dynamic.stps": 5})
    assert r.status_code == 422 and r.json()["code"] == "invalid_options"
    (err,) = r.json()["detail"]["errors"]
    assert err["loc"] == ["dynamic.stps"] and err["suggestion"] == "dynamic.steps"
    assert err["msg"] == "unknown option; did you mean 'dynamic.steps'?"
    r = post({"dynamic.steps": 5, "dynamic_steps": 6})
    assert r.status_code == 422 and r.json()["code"] == "invalid_options"

"""``dm4d render``: the result file really holds the model (reference view == the dynamic
stage's own renders), frame lists, the mesh view, help and one-line errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.cli.render import CliError, parse_frames


@pytest.fixture(scope="session")
def job(export_job) -> Path:
    return export_job


def _rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img[..., :3][..., ::-1].astype(np.float64) / 255.0


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a - b) ** 2))
    return float("inf") if mse == 0 else -10 * np.log10(mse)


def test_help_documents_every_option(capsys):
    with pytest.raises(SystemExit) as e:
        main(["render", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    words = ["RESULT", "--azimuth", "--elevation", "--frames", "--res", "--mesh", "--out"]
    words += ["--backend", "0-10", "frame_0000.png", "mesh_0000.png", "exit codes", "+Z"]
    words += ["--input-view", "--alpha", "input camera"]
    for opt in words:
        assert opt in out


def test_reference_view_matches_the_dynamic_stage_renders(
    job, tmp_path, capsys, export_job_helpers
):
    """The file really holds the model: rendering result.usdc from the reference camera
    gives the dynamic stage's own reference-view renders (PSNR >= 40 dB)."""
    out = tmp_path / "ref"
    res = export_job_helpers.RES
    assert main(["render", str(job), "--azimuth", "0", "--elevation", "0", "--res", str(res),
                 "--out", str(out)]) == 0  # fmt: skip
    assert "wrote 4 PNGs" in capsys.readouterr().out
    T = export_job_helpers.N_FRAMES
    assert sorted(p.name for p in out.iterdir()) == [f"frame_{t:04d}.png" for t in range(T)]
    ref_dir = job / "dynamic" / "ref_render"
    name = "frame_{:04d}.png".format
    scores = [_psnr(_rgb(out / name(t)), _rgb(ref_dir / name(t))) for t in range(T)]
    assert min(scores) >= 40.0, scores
    # and the object is there (not two blank images agreeing)
    assert (_rgb(out / "frame_0000.png").min(-1) < 0.8).mean() > 0.05


def test_frames_other_views_and_the_mesh(job, tmp_path):
    from pipeline.conventions import orbit_camera
    from pipeline.stages import dynamic
    from pipeline.synthetic.raster import composite_on_white, render_mesh

    out = tmp_path / "side"
    assert main(["render", str(job / "export" / "result.usdc"), "--azimuth", "90",
                 "--elevation", "15", "--frames", "1,3", "--res", "48", "--mesh",
                 "--out", str(out)]) == 0  # fmt: skip
    names = sorted(p.name for p in out.iterdir())
    assert names == ["frame_0001.png", "frame_0003.png", "mesh_0001.png", "mesh_0003.png"]
    dyn = dynamic.load(job / "dynamic")
    cam = orbit_camera(90.0, 15.0, resolution=48)
    colors = dyn.rest_mesh.vert_colors.numpy()
    for t in (1, 3):
        want = composite_on_white(render_mesh(dyn.verts[t], dyn.rest_mesh.faces, colors, cam))
        assert _psnr(_rgb(out / f"mesh_{t:04d}.png"), np.clip(want, 0, 1)) > 40
    # a side view is not the reference view
    front = tmp_path / "front"
    assert main(["render", str(job), "--frames", "1", "--res", "48", "--out", str(front)]) == 0
    assert _psnr(_rgb(front / "frame_0001.png"), _rgb(out / "frame_0001.png")) < 25


def test_parse_frames():
    assert parse_frames("all", 5) == [0, 1, 2, 3, 4]
    assert parse_frames("0,3,1", 5) == [0, 3, 1]
    assert parse_frames("1-3", 5) == [1, 2, 3]
    assert parse_frames("0-1,4,1", 5) == [0, 1, 4]
    assert parse_frames("3-", 5) == [3, 4]
    for bad, needle in (("5", "out of range"), ("-1", "out of range"), ("3-1", "backwards"),
                        ("a", "must look like"), ("1,,2", "must look like")):  # fmt: skip
        with pytest.raises(CliError, match=needle):
            parse_frames(bad, 5)


@pytest.mark.parametrize(
    "args,code",
    [
        (["nowhere.usdc"], "missing_result"),
        (["EMPTY_DIR"], "missing_result"),
        (["GARBAGE"], "invalid_result"),
        (["NOT_USD"], "invalid_result"),
        (["JOB", "--frames", "7"], "bad_frames"),
    ],
)
def test_errors_are_one_line_exit_2(job, tmp_path, capsys, args, code):
    garbage = tmp_path / "broken.usdc"
    garbage.write_bytes(b"PXR-USDC" + b"\0" * 40)
    (tmp_path / "empty").mkdir()
    (tmp_path / "x.txt").write_text("hi")
    subst = {"EMPTY_DIR": str(tmp_path / "empty"), "GARBAGE": str(garbage),
             "NOT_USD": str(tmp_path / "x.txt"), "JOB": str(job)}  # fmt: skip
    argv = ["render", *(subst.get(a, a) for a in args), "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"dm4d render: error [{code}]:"), err


def test_bad_options_are_usage_errors(capsys):
    for argv in (["render", "x", "--out", "o", "--elevation", "95"],
                 ["render", "x", "--out", "o", "--res", "3"],
                 ["render", "x"]):  # fmt: skip
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2


@pytest.mark.slow
def test_preview_preset_job_reference_view(tmp_path):
    """The full-size preview preset (16 frames at 256 px, as `make demo`): minutes on CPU."""
    from pipeline.config import preset
    from pipeline.runner import run_pipeline
    from pipeline.synthetic import get_scene, write_dataset

    write_dataset(get_scene("twist"), tmp_path / "scene", n_frames=16, resolution=256)
    job = tmp_path / "job"
    run_pipeline(tmp_path / "scene" / "ref.mp4", job, preset("preview"))
    out = tmp_path / "ref"
    assert main(["render", str(job), "--res", "256", "--out", str(out)]) == 0
    ref_dir = job / "dynamic" / "ref_render"
    name = "frame_{:04d}.png".format
    scores = [_psnr(_rgb(out / name(t)), _rgb(ref_dir / name(t))) for t in range(16)]
    assert min(scores) >= 40.0, scores

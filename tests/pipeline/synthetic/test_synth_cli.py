"""``dm4d synth``: the documented files, their contents, and byte-identical reruns."""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pytest
from PIL import Image

from pipeline.cli import main
from pipeline.conventions import orbit_camera
from pipeline.synthetic import TEST_VIEWS, get_scene, render_mesh
from pipeline.synthetic.files import to_uint8, write_npz

T, RES = 4, 64
VIEW_FOLDERS = ["ref_rgba"] + [f"views/{v}" for v in TEST_VIEWS]


def _expected_files() -> list[str]:
    files = ["ref.mp4", "gt_meshes.npz", "cameras.json"]
    for folder in VIEW_FOLDERS:
        files += [f"{folder}/frame_{i:04d}.png" for i in range(T)]
    return sorted(files)


def _listing(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("synth")
    a, b = base / "a", base / "b"
    for d in (a, b):
        args = ["synth", "twist", "--out", str(d), "--frames", str(T), "--res", str(RES)]
        assert main(args) == 0
    return a, b


def test_writes_every_documented_file(runs):
    a, _ = runs
    assert sorted(_listing(a)) == _expected_files()
    assert set(TEST_VIEWS) == {"az090_el00", "az180_el00", "az270_el00", "az045_el30"}


def test_second_run_is_byte_identical(runs):
    a, b = runs
    la, lb = _listing(a), _listing(b)
    assert sorted(la) == sorted(lb)
    for name in la:
        assert la[name] == lb[name], name


def test_rerun_in_place_with_fewer_frames_leaves_no_stale_frames(tmp_path):
    out = tmp_path / "d"
    assert main(["synth", "limb", "--out", str(out), "--frames", "3", "--res", "32"]) == 0
    assert main(["synth", "limb", "--out", str(out), "--frames", "2", "--res", "32"]) == 0
    assert sorted(p.name for p in (out / "ref_rgba").iterdir()) == [
        "frame_0000.png",
        "frame_0001.png",
    ]
    assert np.load(out / "gt_meshes.npz")["verts"].shape[0] == 2


def test_different_seed_changes_the_images(tmp_path):
    out = tmp_path / "s1"
    args = ["synth", "twist", "--out", str(out), "--frames", "2", "--res", "32", "--seed", "1"]
    assert main(args) == 0
    ref0 = get_scene("twist", 0).rest_mesh.vert_colors
    ref1 = get_scene("twist", 1).rest_mesh.vert_colors
    assert not np.array_equal(ref0.numpy(), ref1.numpy())
    saved = np.load(out / "gt_meshes.npz")["vert_colors"]
    np.testing.assert_array_equal(saved, ref1.numpy())


def test_ground_truth_meshes_match_the_scene(runs):
    a, _ = runs
    scene = get_scene("twist", seed=0)
    with np.load(a / "gt_meshes.npz") as z:
        assert sorted(z.files) == ["faces", "times", "vert_colors", "verts"]
        assert z["verts"].dtype == np.float32 and z["verts"].shape == (T, scene.n_verts, 3)
        np.testing.assert_array_equal(z["verts"], scene.frames(T).numpy())
        np.testing.assert_array_equal(z["faces"], scene.rest_mesh.faces.numpy())
        np.testing.assert_array_equal(z["vert_colors"], scene.rest_mesh.vert_colors.numpy())
        np.testing.assert_allclose(z["times"], [0, 1 / 3, 2 / 3, 1], atol=1e-7)


def test_pngs_are_the_renders(runs):
    a, _ = runs
    scene = get_scene("twist", seed=0)
    m = scene.rest_mesh
    cams = json.loads((a / "cameras.json").read_text())
    for name, (az, el) in [("ref", (0.0, 0.0)), *TEST_VIEWS.items()]:
        view = cams["views"][name]
        cam = orbit_camera(az, el, resolution=RES)
        assert view["azimuth_deg"] == az and view["elevation_deg"] == el
        assert view["width"] == view["height"] == RES
        np.testing.assert_allclose(view["viewmat"], cam.viewmat, atol=1e-12)
        np.testing.assert_allclose(view["K"], cam.K, atol=1e-12)
        png = Image.open(a / view["folder"] / "frame_0002.png")
        assert png.mode == "RGBA" and png.size == (RES, RES)
        expect = to_uint8(render_mesh(scene.verts_at(2 / 3), m.faces, m.vert_colors, cam))
        np.testing.assert_array_equal(np.asarray(png), expect)
        assert 0.02 < np.asarray(png)[..., 3].mean() / 255 < 0.6  # the object is in view
    assert cams["scene"] == "twist" and cams["seed"] == 0 and cams["n_frames"] == T
    assert cams["views"]["ref"]["video"] == "ref.mp4"


def test_reference_video_decodes(runs):
    a, _ = runs
    with av.open(str(a / "ref.mp4")) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264"
        assert stream.average_rate == 12
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
    assert len(frames) == T
    assert frames[0].shape == (RES, RES, 3)
    # the video shows the reference PNG composited on white (lossy, so only close)
    rgba = np.asarray(Image.open(a / "ref_rgba/frame_0003.png")).astype(np.float64) / 255
    white = rgba[..., :3] * rgba[..., 3:] + 1 - rgba[..., 3:]
    assert np.abs(frames[3] / 255.0 - white).mean() < 0.03


def test_npz_writer_is_deterministic_and_loadable(tmp_path):
    arrays = {"x": np.arange(6, dtype=np.float32).reshape(2, 3), "f": np.eye(3, dtype=np.int64)}
    write_npz(tmp_path / "a.npz", arrays)
    write_npz(tmp_path / "b.npz", arrays)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    with np.load(tmp_path / "a.npz") as z:
        np.testing.assert_array_equal(z["x"], arrays["x"])
        np.testing.assert_array_equal(z["f"], arrays["f"])


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["nope"],
            "invalid choice: 'nope' (choose from 'bend', 'limb', 'twist', 'touching', "
            "'swing', 'turn', 'htwist', 'wave')",
        ),
        (["twist", "--frames", "0"], "argument --frames: expected a positive integer, got 0"),
        (["twist", "--res", "63"], "argument --res: expected an even side length"),
        (["twist", "--fps", "-1"], "argument --fps: expected a number in (0, 1000]"),
        (["twist", "--seed", "x"], "argument --seed: expected a non-negative integer"),
    ],
)
def test_bad_arguments_explain_themselves(args, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["synth", *args, "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_help_explains_options_and_layout(capsys):
    with pytest.raises(SystemExit):
        main(["synth", "--help"])
    text = capsys.readouterr().out
    for word in [
        "--frames",
        "--res",
        "--seed",
        "--fps",
        "--out",
        "ref.mp4",
        "ref_rgba/",
        "views/az045_el30",
        "gt_meshes.npz",
        "cameras.json",
        "touching",
        "swing",
        "turn",
        "htwist",
    ]:
        assert word in text

"""The truth loader (pipeline.stages.truth) on folders placed by api_schema.datasets.

Acceptance (issue 17): a generated Consistent4D-layout fixture is read with the right
cameras: the known mesh rendered through ``load_truth``'s cameras and the fixture's own
frames (drawn through an independent look-at, tests/support/dm4d_c4d_fixture.py) agree,
and a wrong convention does not.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from dm4d_c4d_fixture import FIXTURE_CAMERAS, known_mesh, render, write_consistent4d
from PIL import Image

from api_schema import datasets
from pipeline.conventions.cameras import DEFAULT_DISTANCE, DEFAULT_FOV_Y_DEG, OrbitCamera
from pipeline.losses.image import mask_iou
from pipeline.stages.dynamic_eval import GroundTruth
from pipeline.stages.truth import TruthError, load_truth

FRAMES = 2
RES = 64


def placed(root: Path, dest: Path):
    ds = datasets.scan_dataset(root)
    datasets.place_truth(ds.items[0], dest)
    return load_truth(dest)


@pytest.fixture(scope="module")
def fixture_truth(tmp_path_factory):
    root = tmp_path_factory.mktemp("c4d")
    write_consistent4d(root, n_frames=FRAMES, resolution=RES, cameras=FIXTURE_CAMERAS)
    return placed(root, root.parent / (root.name + "_truth"))


@pytest.fixture(scope="module")
def default_truth(tmp_path_factory):
    root = tmp_path_factory.mktemp("c4d_defaults")
    write_consistent4d(root, n_frames=FRAMES, resolution=RES, camera_file=None)
    return placed(root, root.parent / (root.name + "_truth"))


@pytest.fixture(scope="module")
def mesh():
    return known_mesh(FRAMES)


def agreement(view, camera: OrbitCamera, mesh) -> tuple[float, float]:
    """(worst mask IoU, worst mean |colour difference| on white) over the frames of the
    mesh rendered through ``camera`` against the view's stored frames."""
    verts, faces, colors = mesh
    ious, diffs = [], []
    for i in range(view.n_frames):
        rgba = render(verts[i], faces, colors, camera)
        a = rgba[..., 3:]
        ious.append(mask_iou(rgba[..., 3], view.alpha(i)))
        diffs.append(float(np.abs(rgba[..., :3] * a + (1 - a) - view.rgb_on_white(i)).mean()))
    return min(ious), max(diffs)


def wrong(camera: OrbitCamera, convention: str) -> OrbitCamera:
    match convention:
        case "azimuth negated":  # azimuth growing towards -X
            return dataclasses.replace(camera, azimuth_deg=-camera.azimuth_deg)
        case "elevation negated":  # elevation growing downwards
            return dataclasses.replace(camera, elevation_deg=-camera.elevation_deg)
        case "azimuth from +X":  # azimuth 0 on +X instead of +Z
            return dataclasses.replace(camera, azimuth_deg=camera.azimuth_deg + 90.0)
    raise AssertionError(convention)


@pytest.mark.parametrize("view", list(FIXTURE_CAMERAS))
def test_fixture_is_read_with_the_right_cameras(fixture_truth, mesh, view):
    tv = fixture_truth.views[view]
    cam = FIXTURE_CAMERAS[view]
    assert (tv.camera.azimuth_deg, tv.camera.elevation_deg) == (cam["azimuth"], cam["elevation"])
    assert (tv.camera.distance, tv.camera.fov_y_deg) == (cam["distance"], cam["fov"])
    assert (tv.camera.width, tv.camera.height) == (RES, RES) and tv.n_frames == FRAMES
    iou, diff = agreement(tv, tv.camera, mesh)
    assert iou > 0.98 and diff < 0.01, (view, iou, diff)
    # every view of the fixture is off the symmetric angles: a mirrored azimuth or an azimuth
    # counted from +X fails in each; a flipped elevation where the elevation is large
    for convention in ("azimuth negated", "azimuth from +X"):
        bad_iou, bad_diff = agreement(tv, wrong(tv.camera, convention), mesh)
        assert bad_iou < 0.9 and bad_diff > 0.01, (view, convention, bad_iou, bad_diff)
    if abs(cam["elevation"]) >= 15:
        bad_iou, _ = agreement(tv, wrong(tv.camera, "elevation negated"), mesh)
        assert bad_iou < 0.9, (view, "elevation negated", bad_iou)


def test_reference_view_and_defaults(default_truth, mesh):
    truth = default_truth
    assert truth.layout == "consistent4d" and truth.item == "tube" and truth.fps is None
    assert truth.meshes is None and truth.n_frames == FRAMES
    ref = truth.ref
    assert ref is not None and ref.has_alpha
    assert (ref.camera.azimuth_deg, ref.camera.elevation_deg) == (0.0, 0.0)
    assert agreement(ref, ref.camera, mesh)[0] > 0.98
    for k, (name, view) in enumerate(truth.views.items()):
        assert name == f"eval_{k}"
        assert (view.camera.azimuth_deg, view.camera.elevation_deg) == (90.0 * k, 0.0)
        assert agreement(view, view.camera, mesh)[0] > 0.98
    # on the default angles a mirrored azimuth only shows at 90 and 270 degrees
    for name in ("eval_1", "eval_3"):
        view = truth.views[name]
        assert agreement(view, wrong(view.camera, "azimuth negated"), mesh)[0] < 0.9


def test_default_cameras_are_the_reference_orbit():
    assert datasets.REFERENCE_DISTANCE == DEFAULT_DISTANCE
    assert datasets.REFERENCE_FOV_DEG == DEFAULT_FOV_Y_DEG
    for cam in datasets.CONSISTENT4D_DEFAULT_CAMERAS.values():
        assert (cam["distance"], cam["fov"]) == (DEFAULT_DISTANCE, DEFAULT_FOV_Y_DEG)


def test_truth_is_not_a_stage():
    from pipeline.config import STAGES
    from pipeline.runner.core import STAGE_FUNCS

    assert "truth" not in STAGES and "truth" not in STAGE_FUNCS


def test_synth_truth_reuses_the_ground_truth_loader(tmp_path):
    from pipeline.synthetic import get_scene, write_dataset

    src = tmp_path / "twist"
    write_dataset(get_scene("twist"), src, n_frames=2, resolution=16, supersample=1)
    truth = placed(src, tmp_path / "truth")
    assert truth.layout == "synth" and truth.fps == 12.0 and truth.item == "twist"
    assert isinstance(truth.meshes, GroundTruth) and truth.meshes.verts.shape[0] == 2
    original = GroundTruth.load(src)
    np.testing.assert_array_equal(truth.meshes.verts, original.verts)
    assert set(truth.views) == {"az090_el00", "az180_el00", "az270_el00", "az045_el30"}
    for name, view in truth.views.items():
        assert view.camera == original.camera(name) == truth.meshes.camera(name)
        for i in range(2):
            np.testing.assert_array_equal(view.alpha(i), original.view_alpha(name, i))
            np.testing.assert_array_equal(truth.meshes.view_alpha(name, i), view.alpha(i))
    assert truth.ref is not None and truth.ref.camera == original.camera("ref")


def test_rgb_truth_frames(tmp_path):
    root = tmp_path / "ds" / "obj"
    for i in range(2):
        for v in ("input", *datasets.EVAL_VIEWS):
            (root / v).mkdir(parents=True, exist_ok=True)
            img = np.full((8, 8, 3), 255, np.uint8)
            img[2:5, 3:6] = (200, 10, 10)
            Image.fromarray(img).save(root / v / f"{i}.png")
    truth = placed(tmp_path / "ds", tmp_path / "truth")
    view = truth.views["eval_0"]
    assert not view.has_alpha
    assert view.alpha(1).sum() == 9 and view.alpha(1)[3, 4] == 1.0
    np.testing.assert_allclose(view.rgb_on_white(1)[3, 4], [200 / 255, 10 / 255, 10 / 255])
    assert view.rgb_on_white(1)[0, 0].tolist() == [1.0, 1.0, 1.0]


@pytest.fixture
def truth_dir(tmp_path, fixture_truth) -> Path:
    return Path(shutil.copytree(fixture_truth.folder, tmp_path / "truth"))


def edit(folder: Path, change) -> None:
    data = json.loads((folder / "truth.json").read_text())
    change(data)
    (folder / "truth.json").write_text(json.dumps(data))


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        (lambda d: d.update(layout="videos"), "layout must be one of"),
        (lambda d: d.update(views={}), "views must be a non-empty object"),
        (lambda d: d.update(fps=-1), "fps must be a positive number"),
        (lambda d: d["views"]["eval_0"].pop("azimuth"), "view eval_0: azimuth must be a number"),
        (lambda d: d["views"]["eval_1"].update(elevation=95), "elevation_deg must be in"),
        (lambda d: d["views"]["eval_1"].update(width=0), "width must be a positive integer"),
        (lambda d: d["views"]["eval_2"].update(folder="../x"), "must be a relative path"),
        (lambda d: d["views"]["eval_2"]["frames"].pop(), "the views differ in frame count"),
        (lambda d: d["views"]["eval_2"]["frames"].append("frame_0009.png"), "is missing"),
        (lambda d: d["views"]["eval_3"]["frames"].__setitem__(0, "../x.png"), "a file name"),
        (lambda d: d["views"].update({"../v": {}}), "bad view name"),
        (lambda d: d.update(meshes="gt_meshes.npz"), "is not a file in the truth folder"),
    ],
)
def test_broken_truth_folders(truth_dir, change, expected):
    edit(truth_dir, change)
    with pytest.raises(TruthError, match=expected) as info:
        load_truth(truth_dir)
    assert info.value.code == "invalid_truth"


def test_missing_or_unreadable_truth(tmp_path, truth_dir):
    with pytest.raises(TruthError, match="no truth.json"):
        load_truth(tmp_path / "nowhere")
    (truth_dir / "views" / "eval_0" / "frame_0001.png").write_bytes(b"junk")
    view = load_truth(truth_dir).views["eval_0"]
    with pytest.raises(TruthError, match="does not decode"):
        view.alpha(1)
    with pytest.raises(TruthError, match="no frame 5"):
        view.alpha(5)
    edit(truth_dir, lambda d: d["views"]["eval_1"].update(width=32))
    with pytest.raises(TruthError, match="is 64x64, truth.json says 32x64"):
        load_truth(truth_dir).views["eval_1"].alpha(0)
    (truth_dir / "truth.json").write_text("{")
    with pytest.raises(TruthError, match="not valid JSON"):
        load_truth(truth_dir)

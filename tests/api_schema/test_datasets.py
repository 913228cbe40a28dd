"""Dataset layouts (api_schema.datasets): detection, validation errors, placing the truth,
and safe zip extraction. The camera agreement through rendering is
tests/pipeline/stages/test_truth.py."""

from __future__ import annotations

import json
import os
import stat
import zipfile
from pathlib import Path

import pytest
from PIL import Image

from api_schema.datasets import (
    CONSISTENT4D_DEFAULT_CAMERAS,
    EVAL_VIEWS,
    DatasetError,
    extract_dataset_zip,
    mp4_video_info,
    place_truth,
    scan_dataset,
)
from api_schema.errors import ErrorCode


def png(path: Path, size: tuple[int, int] = (8, 8), mode: str = "RGBA") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new(mode, size, (10, 20, 30, 255)[: len(mode)]).save(path)


def c4d_object(root: Path, name: str = "obj", frames: int = 2, size=(8, 8)) -> Path:
    obj = root / name
    for i in range(frames):
        png(obj / "input" / f"{i}.png", size)
        for v in EVAL_VIEWS:
            png(obj / v / f"{i}.png", size)
    return obj


def cams(**over) -> dict:
    out = {v: {"azimuth": 10.0 * k, "elevation": 5.0} for k, v in enumerate(EVAL_VIEWS)}
    out.update(over)
    return out


def error(root: Path, **kw) -> DatasetError:
    with pytest.raises(DatasetError) as info:
        scan_dataset(root, **kw)
    err = info.value
    assert str(root) not in str(err)  # never a server path
    assert str(err) == (f"item {err.item!r}: {err.problem}" if err.item else err.problem)
    return err


def write_video(path: Path, frames: int = 3, fps: float = 12.0) -> None:
    import numpy as np

    from pipeline.synthetic.files import write_mp4

    write_mp4(path, [np.full((16, 16, 3), 0.5, np.float32)] * frames, fps)


# --- the three layouts ------------------------------------------------------------------


def test_consistent4d_with_cameras_from_the_generated_fixture(tmp_path):
    from dm4d_c4d_fixture import FIXTURE_CAMERAS, write_consistent4d

    write_consistent4d(tmp_path, ("b", "a"), n_frames=2, resolution=32, cameras=FIXTURE_CAMERAS)
    ds = scan_dataset(tmp_path)
    assert ds.layout == "consistent4d"
    assert [it.name for it in ds.items] == ["a", "b"]
    item = ds.items[0]
    assert item.input == (tmp_path / "a" / "input").resolve() and item.input_frames == 2
    assert item.truth is not None and item.truth.ref is not None
    for v, cam in FIXTURE_CAMERAS.items():
        got = item.truth.views[v]
        assert (got.azimuth, got.elevation, got.distance, got.fov) == (
            cam["azimuth"],
            cam["elevation"],
            cam["distance"],
            cam["fov"],
        )
        assert (got.width, got.height) == (32, 32)
        assert [p.name for p in got.frames] == ["0.png", "1.png"]


def test_consistent4d_defaults_without_a_camera_file(tmp_path):
    c4d_object(tmp_path)
    ds = scan_dataset(tmp_path)
    views = ds.items[0].truth.views
    assert CONSISTENT4D_DEFAULT_CAMERAS["eval_1"] == {
        "azimuth": 90.0,
        "elevation": 0.0,
        "distance": 3.8,
        "fov": 20.0,
    }
    for v, cam in CONSISTENT4D_DEFAULT_CAMERAS.items():
        got = views[v]
        assert (got.azimuth, got.elevation, got.distance, got.fov) == tuple(cam.values())


def test_root_cameras_apply_and_an_objects_own_file_wins(tmp_path):
    c4d_object(tmp_path, "a")
    c4d_object(tmp_path, "b")
    (tmp_path / "cameras.json").write_text(json.dumps(cams()))
    own = cams(eval_2={"azimuth": -45, "elevation": 30, "distance": 5, "fov": 30})
    (tmp_path / "b" / "cameras.json").write_text(json.dumps(own))
    a, b = scan_dataset(tmp_path).items
    assert a.truth.views["eval_2"].azimuth == 20.0 and a.truth.views["eval_2"].fov == 20.0
    assert (b.truth.views["eval_2"].azimuth, b.truth.views["eval_2"].distance) == (-45.0, 5.0)


def test_a_single_object_folder_is_a_one_item_dataset(tmp_path):
    obj = c4d_object(tmp_path, "rose")
    ds = scan_dataset(obj)
    assert ds.layout == "consistent4d" and [it.name for it in ds.items] == ["rose"]


def test_consistent4d_input_video_frames_are_counted(tmp_path):
    from dm4d_c4d_fixture import write_consistent4d

    write_consistent4d(tmp_path, n_frames=3, resolution=16, input_video=True, camera_file=None)
    item = scan_dataset(tmp_path).items[0]
    assert item.input.name == "input.mp4" and item.input_frames == 3
    assert item.truth.ref is None and item.truth.fps == pytest.approx(12.0)
    (tmp_path / "tube" / "eval_0" / "2.png").unlink()
    for v in EVAL_VIEWS[1:]:
        (tmp_path / "tube" / v / "2.png").unlink()
    assert "eval_0 has 2 frames but the input has 3" in error(tmp_path).problem


def test_videos_layout(tmp_path):
    write_video(tmp_path / "walk.mp4", frames=4)
    (tmp_path / "jump.webm").write_bytes(b"\x1a\x45\xdf\xa3 not really")
    (tmp_path / ".DS_Store").write_bytes(b"x")
    ds = scan_dataset(tmp_path)
    assert ds.layout == "videos"
    assert [(it.name, it.truth, it.input_frames) for it in ds.items] == [
        ("jump", None, None),
        ("walk", None, 4),
    ]
    with pytest.raises(DatasetError, match="no ground truth"):
        place_truth(ds.items[0], tmp_path / "truth")


def test_mp4_video_info_reads_the_sample_table(tmp_path):
    write_video(tmp_path / "v.mp4", frames=7, fps=24.0)
    frames, fps = mp4_video_info(tmp_path / "v.mp4")
    assert frames == 7 and fps == pytest.approx(24.0)
    (tmp_path / "x.mp4").write_bytes(b"\x00" * 64)
    assert mp4_video_info(tmp_path / "x.mp4") is None


@pytest.fixture(scope="module")
def synth_folder(tmp_path_factory) -> Path:
    from pipeline.synthetic import get_scene, write_dataset

    out = tmp_path_factory.mktemp("synth") / "twist"
    write_dataset(get_scene("twist"), out, n_frames=2, resolution=16, supersample=1)
    return out


def copy_tree(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_synth_folder_and_folder_of_synth_folders(synth_folder, tmp_path):
    ds = scan_dataset(synth_folder)
    assert ds.layout == "synth" and [it.name for it in ds.items] == ["twist"]
    item = ds.items[0]
    assert item.input.name == "ref.mp4" and item.input_frames == 2
    cam_file = json.loads((synth_folder / "cameras.json").read_text())
    assert set(item.truth.views) == set(cam_file["views"]) - {"ref"}
    for name, view in item.truth.views.items():
        c = cam_file["views"][name]
        assert (view.azimuth, view.elevation, view.distance, view.fov) == (
            c["azimuth_deg"],
            c["elevation_deg"],
            c["distance"],
            c["fov_y_deg"],
        )
        assert (view.width, view.height) == (c["width"], c["height"]) == (16, 16)
    assert item.truth.ref is not None and item.truth.fps == 12.0
    copy_tree(synth_folder, tmp_path / "many" / "b")
    copy_tree(synth_folder, tmp_path / "many" / "a")
    ds = scan_dataset(tmp_path / "many")
    assert ds.layout == "synth" and [it.name for it in ds.items] == ["a", "b"]

    dest = tmp_path / "job" / "truth"
    place_truth(ds.items[0], dest)
    truth = json.loads((dest / "truth.json").read_text())
    assert truth["layout"] == "synth" and truth["meshes"] == "gt_meshes.npz"
    assert truth["views"]["az090_el00"]["frames"] == ["frame_0000.png", "frame_0001.png"]
    assert truth["ref"]["folder"] == "ref" and (dest / "ref" / "frame_0001.png").is_file()
    rewritten = json.loads((dest / "cameras.json").read_text())
    assert rewritten["views"]["az090_el00"]["folder"] == "views/az090_el00"
    assert (dest / "gt_meshes.npz").read_bytes() == (synth_folder / "gt_meshes.npz").read_bytes()


def test_place_truth_orders_frames_numerically(tmp_path):
    obj = c4d_object(tmp_path / "ds", frames=12)
    for i in range(12):  # frame i is marked by its red value
        Image.new("RGBA", (8, 8), (i, 0, 0, 255)).save(obj / "eval_3" / f"{i}.png")
    item = scan_dataset(tmp_path / "ds").items[0]
    assert [p.name for p in item.input_files] == [f"{i}.png" for i in range(12)]
    dest = tmp_path / "truth"
    place_truth(item, dest)
    truth = json.loads((dest / "truth.json").read_text())
    assert truth["views"]["eval_3"]["frames"][10] == "frame_0010.png"
    assert truth["views"]["eval_3"]["azimuth"] == 270.0 and truth["fps"] is None
    for i in (2, 10, 11):
        with Image.open(dest / "views" / "eval_3" / f"frame_{i:04d}.png") as im:
            assert im.getpixel((0, 0))[0] == i
    place_truth(item, dest)  # again: replaces, never duplicates
    assert len(list((dest / "views" / "eval_3").iterdir())) == 12


# --- errors: one clear message naming the item and the problem -------------------------


def test_empty_and_unknown_layouts(tmp_path):
    assert error(tmp_path).problem == "the dataset folder is empty"
    (tmp_path / "notes.txt").write_text("x")
    assert "unknown layout: 'notes.txt' is not a video" in error(tmp_path).problem
    (tmp_path / "notes.txt").unlink()
    (tmp_path / "stuff").mkdir()
    err = error(tmp_path)
    assert err.item == "stuff" and "not a Consistent4D object" in err.problem
    with pytest.raises(DatasetError, match="not a folder"):
        scan_dataset(tmp_path / "nope")


def test_mixed_layouts(tmp_path, synth_folder):
    c4d_object(tmp_path, "obj")
    copy_tree(synth_folder, tmp_path / "scene")
    assert "mixes a dm4d synth folder ('scene') and a Consistent4D object ('obj')" in (
        error(tmp_path).problem
    )
    root = tmp_path / "v"
    c4d_object(root, "obj")
    write_video(root / "clip.mp4")
    assert "video 'clip.mp4' beside item folders" in error(root).problem
    (root / "clip.mp4").unlink()
    (root / "README.md").write_text("ignored")
    (root / "extra.json").write_text("{}")
    assert "unexpected file 'extra.json'" in error(root).problem


@pytest.mark.parametrize(
    ("breakage", "expected"),
    [
        (lambda o: __import__("shutil").rmtree(o / "eval_2"), "has no eval_2/"),
        (lambda o: (o / "eval_1" / "1.png").unlink(), "eval_1 has 1 frames but the input has 2"),
        (lambda o: png(o / "eval_0" / "a.png"), "obj/eval_0/a.png: frames must be named by"),
        (lambda o: png(o / "eval_0" / "frame_2.png"), "frames must be named by their number"),
        (lambda o: png(o / "eval_0" / "01.png"), "are both frame 1"),
        (lambda o: os.rename(o / "eval_0" / "1.png", o / "eval_0" / "2.png"), "1 is missing"),
        (lambda o: [p.unlink() for p in (o / "eval_3").iterdir()], "obj/eval_3 is empty"),
        (lambda o: [p.unlink() for p in (o / "input").iterdir()], "obj/input is empty"),
        (lambda o: __import__("shutil").rmtree(o / "input"), "has no input"),
        (lambda o: (o / "input.mp4").write_bytes(b"x"), "has both input/ and input.mp4"),
        (lambda o: (o / "mask").mkdir(), "unexpected 'mask' in the object folder"),
        (lambda o: (o / "eval_1" / "1.png").write_bytes(b"GIF89a"), "eval_1/1.png: not a PNG"),
        (lambda o: png(o / "eval_1" / "1.png", (9, 8)), "eval_1/1.png is 9x8 but the first"),
        (lambda o: (o / "eval_0" / "sub").mkdir(), "is a folder inside a frame folder"),
        (lambda o: png(o / "input" / "2.jpg", mode="RGB"), "mixes frame formats"),
    ],
)
def test_consistent4d_errors(tmp_path, breakage, expected):
    obj = c4d_object(tmp_path)
    breakage(obj)
    err = error(tmp_path)
    assert err.item == "obj" and expected in err.problem, str(err)


def test_an_input_video_that_is_not_an_mp4(tmp_path):
    obj = c4d_object(tmp_path)
    __import__("shutil").rmtree(obj / "input")
    (obj / "input.mp4").write_bytes(b"not a video at all")
    assert "input.mp4 has no readable MP4 video track" in error(tmp_path).problem


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ("{not json", "obj/cameras.json is not valid JSON"),
        ("[1, 2]", "must be an object of views"),
        (cams(eval_1={"elevation": 0}), "eval_1.azimuth: Field required"),
        (cams(eval_1={"azimuth": "90", "elevation": 0}), "eval_1.azimuth: Input should be"),
        (cams(eval_1={"azimuth": True, "elevation": 0}), "eval_1.azimuth: Input should be"),
        (cams(eval_1={"azimuth": 0, "elevation": 0, "fovy": 20}), "eval_1.fovy: Extra inputs"),
        (cams(eval_2={"azimuth": 400, "elevation": 0}), "eval_2.azimuth: Input should be less"),
        (cams(eval_2={"azimuth": 0, "elevation": 90}), "eval_2.elevation: Input should be less"),
        (cams(eval_2={"azimuth": 0, "elevation": -95}), "eval_2.elevation: Input should be gr"),
        (cams(eval_3={"azimuth": 0, "elevation": 0, "fov": 0}), "eval_3.fov: Input should be"),
        (cams(eval_3={"azimuth": 0, "elevation": 0, "distance": -1}), "eval_3.distance: Input"),
        (cams(eval_0=[0, 0]), "eval_0 must be an object"),
        (cams(eval_7={"azimuth": 0, "elevation": 0}), "unknown view 'eval_7'"),
        ({"eval_0": {"azimuth": 0, "elevation": 0}}, "has no camera for eval_1, eval_2, eval_3"),
    ],
)
def test_camera_file_errors(tmp_path, content, expected):
    obj = c4d_object(tmp_path)
    text = content if isinstance(content, str) else json.dumps(content)
    (obj / "cameras.json").write_text(text)
    err = error(tmp_path)
    assert err.item == "obj" and expected in err.problem, str(err)


def test_a_root_camera_file_error_names_no_item(tmp_path):
    c4d_object(tmp_path)
    (tmp_path / "cameras.json").write_text(json.dumps(cams(eval_0={"azimuth": 0})))
    err = error(tmp_path)
    assert err.item is None and err.problem.startswith("cameras.json: eval_0.elevation")


def test_duplicate_item_names_and_too_many_items(tmp_path):
    write_video(tmp_path / "a.mp4")
    (tmp_path / "A.mov").write_bytes(b"\x00\x00\x00\x08wide")
    err = error(tmp_path)
    assert err.item in ("a", "A") and "duplicate item name" in err.problem
    (tmp_path / "A.mov").unlink()
    write_video(tmp_path / "b.mp4")
    write_video(tmp_path / "c.mp4")
    assert error(tmp_path, max_items=2).problem == (
        "the dataset has 3 items; at most 2 are accepted"
    )
    assert len(scan_dataset(tmp_path, max_items=3).items) == 3
    (tmp_path / "d.mp4").write_bytes(b"")
    err = error(tmp_path)
    assert err.item == "d" and "d.mp4 is empty" in err.problem


def test_symlinks_that_leave_the_dataset_are_refused(tmp_path):
    outside = c4d_object(tmp_path / "outside", "elsewhere")
    root = tmp_path / "ds"
    obj = c4d_object(root)
    # inside the dataset a link is fine
    (obj / "eval_0" / "1.png").unlink()
    (obj / "eval_0" / "1.png").symlink_to(obj / "eval_1" / "1.png")
    assert scan_dataset(root).items[0].truth.views["eval_0"].frames[1].name == "1.png"
    (obj / "eval_2" / "0.png").unlink()
    (obj / "eval_2" / "0.png").symlink_to(outside / "eval_2" / "0.png")
    err = error(root)
    assert err.item == "obj" and "obj/eval_2/0.png is a link that leads out" in err.problem
    (obj / "eval_2" / "0.png").unlink()
    png(obj / "eval_2" / "0.png")
    __import__("shutil").rmtree(obj / "eval_3")
    (obj / "eval_3").symlink_to(outside / "eval_3")
    assert "eval_3 is a link that leads out of the dataset" in error(root).problem
    (obj / "eval_3").unlink()
    c4d_object(root, "obj")
    (root / "linked").symlink_to(outside)
    err = error(root)
    assert err.item == "linked" and "leads out of the dataset" in err.problem


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda c: c["views"]["az090_el00"].pop("width"), "views.az090_el00.width must be"),
        (lambda c: c["views"]["az180_el00"].update(elevation_deg=91), "elevation_deg must be"),
        (lambda c: c["views"]["az180_el00"].update(azimuth_deg="x"), "azimuth_deg must be"),
        (lambda c: c.update(n_frames=3), "ref.mp4 has 2 frames but cameras.json says n_frames 3"),
        (lambda c: c.update(fps=0), "fps must be a number"),
        (lambda c: c["views"]["az270_el00"].update(folder="../x"), "must be a relative path"),
        (lambda c: c["views"].update({"../evil": {}}), "bad view name '../evil'"),
        (lambda c: c["views"]["az045_el30"].update(width=32), "frames are 16x16 but"),
        (lambda c: c.pop("views"), "views must hold 'ref'"),
    ],
)
def test_synth_errors(tmp_path, synth_folder, edit, expected):
    folder = copy_tree(synth_folder, tmp_path / "scene")
    data = json.loads((folder / "cameras.json").read_text())
    edit(data)
    (folder / "cameras.json").write_text(json.dumps(data))
    err = error(folder)
    assert err.item == "scene" and expected in err.problem, str(err)


def test_synth_missing_frames_and_arrays(tmp_path, synth_folder):
    folder = copy_tree(synth_folder, tmp_path / "scene")
    (folder / "views" / "az180_el00" / "frame_0001.png").unlink()
    assert "views/az180_el00 has 1 frames but cameras.json says n_frames 2" in (
        error(folder).problem
    )
    folder = copy_tree(synth_folder, tmp_path / "scene2")
    with zipfile.ZipFile(folder / "gt_meshes.npz", "w") as zf:
        zf.writestr("faces.npy", b"")
    assert "gt_meshes.npz has no 'verts' array" in error(folder).problem
    (folder / "gt_meshes.npz").write_bytes(b"nope")
    assert "gt_meshes.npz is not an npz archive" in error(folder).problem


# --- zip extraction ----------------------------------------------------------------------


def make_zip(path: Path, members: dict[str, bytes], links: dict[str, str] | None = None) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
        for name, target in (links or {}).items():
            info = zipfile.ZipInfo(name)
            info.external_attr = (stat.S_IFLNK | 0o777) << 16
            zf.writestr(info, target)
    return path


def zip_dataset(src: Path, path: Path, prefix: str = "") -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for p in sorted(src.rglob("*")):
            if p.is_file():
                zf.write(p, prefix + p.relative_to(src).as_posix())
    return path


def test_extract_strips_a_single_top_folder_and_scans(tmp_path):
    src = tmp_path / "src"
    c4d_object(src, "a")
    c4d_object(src, "b")
    root = extract_dataset_zip(zip_dataset(src, tmp_path / "w.zip", "mydata/"), tmp_path / "x1")
    assert root == tmp_path / "x1" / "mydata"
    assert [it.name for it in scan_dataset(root).items] == ["a", "b"]
    root = extract_dataset_zip(zip_dataset(src, tmp_path / "n.zip"), tmp_path / "x2")
    assert root == tmp_path / "x2"
    assert [it.name for it in scan_dataset(root).items] == ["a", "b"]
    # one object zipped by itself: the wrapper is the item
    root = extract_dataset_zip(zip_dataset(src / "a", tmp_path / "o.zip", "a/"), tmp_path / "x3")
    ds = scan_dataset(root)
    assert ds.layout == "consistent4d" and [it.name for it in ds.items] == ["a"]


def test_extract_skips_macos_metadata(tmp_path):
    z = make_zip(tmp_path / "m.zip", {"d/a.mp4": b"x", "__MACOSX/d/._a.mp4": b"y", "d/.x": b"z"})
    root = extract_dataset_zip(z, tmp_path / "out")
    assert [p.name for p in root.iterdir()] == ["a.mp4"]
    assert not (tmp_path / "out" / "__MACOSX").exists()


@pytest.mark.parametrize(
    ("members", "expected"),
    [
        ({"../evil.png": b"x"}, "'..' in the path"),
        ({"ok/../../evil.png": b"x"}, "'..' in the path"),
        ({"/etc/evil": b"x"}, "an absolute path"),
        ({"C:/evil": b"x"}, "an absolute path"),
        ({"a\\..\\evil": b"x"}, "backslashes"),
        ({"a/b": b"x", "a/b/c": b"y"}, "a file and a folder"),
    ],
)
def test_extract_refuses_paths_that_escape(tmp_path, members, expected):
    z = make_zip(tmp_path / "bad.zip", members)
    dest = tmp_path / "deep" / "out"
    with pytest.raises(DatasetError, match=expected.replace("\\", "\\\\")) as info:
        extract_dataset_zip(z, dest)
    assert info.value.item is None and info.value.code == "invalid_dataset"
    assert not (tmp_path / "evil.png").exists() and not (tmp_path / "deep" / "evil.png").exists()
    assert not dest.exists()  # refused before anything is written


def test_extract_refuses_symlink_members(tmp_path):
    z = make_zip(tmp_path / "l.zip", {"d/a.mp4": b"x"}, links={"d/b.mp4": "/etc/passwd"})
    with pytest.raises(DatasetError, match="'d/b.mp4': a symbolic link"):
        extract_dataset_zip(z, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_extract_duplicates_and_limits(tmp_path):
    z = tmp_path / "dup.zip"
    with zipfile.ZipFile(z, "w") as zf, pytest.warns(UserWarning, match="Duplicate name"):
        zf.writestr("a.mp4", b"1")
        zf.writestr("a.mp4", b"2")
    with pytest.raises(DatasetError, match="a duplicate name"):
        extract_dataset_zip(z, tmp_path / "o1")

    many = make_zip(tmp_path / "many.zip", {f"v{i}.mp4": b"x" for i in range(5)})
    with pytest.raises(DatasetError, match="has 5 entries; at most 4") as info:
        extract_dataset_zip(many, tmp_path / "o2", max_members=4)
    assert info.value.code == ErrorCode.archive_too_many_members.value
    assert len(list(extract_dataset_zip(many, tmp_path / "o3", max_members=5).iterdir())) == 5

    big = tmp_path / "big.zip"
    with zipfile.ZipFile(big, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("v.mp4", b"\x00" * 100_000)  # a few hundred bytes packed
    assert big.stat().st_size < 1000
    with pytest.raises(DatasetError, match="unpacks to more than 50000 bytes") as info:
        extract_dataset_zip(big, tmp_path / "o4", max_bytes=50_000)
    assert info.value.code == ErrorCode.archive_too_large.value
    assert not (tmp_path / "o4").exists()


def test_extract_refuses_a_member_whose_header_lies_about_its_size(tmp_path):
    big = tmp_path / "liar.zip"
    with zipfile.ZipFile(big, "w", compression=zipfile.ZIP_STORED) as zf:
        zf.writestr("v.mp4", b"\x01" * 5000)
    # make the central directory claim 10 bytes (the local header keeps the truth)
    data = bytearray(big.read_bytes())
    cd = data.rfind(b"PK\x01\x02")
    data[cd + 24 : cd + 28] = (10).to_bytes(4, "little")  # uncompressed size
    big.write_bytes(bytes(data))
    with pytest.raises(DatasetError):
        extract_dataset_zip(big, tmp_path / "o", max_bytes=1000)


def test_extract_refuses_junk_and_a_used_folder(tmp_path):
    (tmp_path / "junk.zip").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(DatasetError, match="not a readable zip"):
        extract_dataset_zip(tmp_path / "junk.zip", tmp_path / "o1")
    z = make_zip(tmp_path / "ok.zip", {"a.mp4": b"x"})
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "f").write_text("x")
    with pytest.raises(DatasetError, match="not empty"):
        extract_dataset_zip(z, tmp_path / "used")
    empty = make_zip(tmp_path / "empty.zip", {"d/": b""})
    with pytest.raises(DatasetError, match="holds no files"):
        extract_dataset_zip(empty, tmp_path / "o2")

"""``dm4d render --input-view``: a result rendered through its input camera lines up with
the input video's own frames, pixel for pixel, without any registration.

Two jobs: the shared tiny job (centred crop, working frames upsampled 64/56) for the quick
checks, and (slow) a clip whose object sits off-centre in a wider, non-square frame, at the
working scale, trained long enough for the issue's acceptance numbers (mask IoU >= 0.97
against the true alpha, PSNR within 1 dB of the dynamic stage's reference PSNR).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from pipeline.cli import main

CANVAS_PAD = (40, 16)  # the off-centre clip: (extra width, extra height) around the scene
OFFSET = (30, 6)  # where the scene's frames sit in it (x, y)


def _png(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path), dtype=np.float64) / 255.0


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(-10 * np.log10(max(1e-12, float(np.mean((a - b) ** 2)))))


def _input_frames(video: Path, n: int) -> np.ndarray:
    from pipeline.stages.video_io import read_frames

    return np.stack(read_frames(video, n).frames)[..., :3].astype(np.float64) / 255.0


def _render_input_view(job: Path, out: Path) -> list[np.ndarray]:
    assert main(["render", str(job), "--input-view", "--alpha", "--out", str(out)]) == 0
    return [_png(p) for p in sorted(out.glob("frame_*.png"))]


def test_input_view_is_the_working_view_put_back(export_job, export_job_helpers, tmp_path):
    """On the shared job: the input-view render, cut at the crop and resized to the working
    resolution, is the dynamic stage's own reference render (alpha IoU, colour PSNR)."""
    from pipeline.stages import preprocess

    rec = preprocess.load(export_job / "preprocess").record
    frames = _render_input_view(export_job, tmp_path / "iv")
    src = _input_frames(export_job / "input" / "ref.mp4", export_job_helpers.N_FRAMES)
    assert len(frames) == export_job_helpers.N_FRAMES
    assert frames[0].shape == (rec.source_height, rec.source_width, 4)
    assert src.shape[1:3] == frames[0].shape[:2]
    R, x0, y0, side = rec.resolution, rec.crop_x0, rec.crop_y0, rec.crop_side
    assert 0 <= x0 and 0 <= y0 and x0 + side <= rec.source_width  # crop inside the frame
    for t, rgba in enumerate(frames):
        window = rgba[y0 : y0 + side, x0 : x0 + side].astype(np.float32)
        back = cv2.resize(window, (R, R), interpolation=cv2.INTER_LINEAR)
        ref = _png(export_job / "dynamic" / "ref_render" / f"frame_{t:04d}.png")
        assert _iou(back[..., 3] > 0.5, ref[..., 3] > 0.5) >= 0.97
        on_white = back[..., :3] * back[..., 3:] + 1 - back[..., 3:]
        assert _psnr(on_white, ref[..., :3]) >= 28.0
        # and the render is where the object is in the input video, not anywhere: tight at
        # frame 0 (the rest pose; measured 0.955), loose on the moved frames, whose twist the
        # 6-step fit does not follow (frame 2: 0.798 now, 0.801 before the session-12 preview)
        a = rgba[..., 3] > 0.5
        dark = src[t].min(-1) < 0.9
        assert _iou(a, dark) >= (0.9 if t == 0 else 0.75)


def test_input_view_mesh_is_the_reference_view_mesh_put_back(export_job, tmp_path):
    """--mesh through the input camera, cut at the crop and resized, is the mesh seen from
    the reference camera at the working resolution."""
    from pipeline.stages import preprocess

    rec = preprocess.load(export_job / "preprocess").record
    iv, ref = tmp_path / "iv", tmp_path / "ref"
    assert main(["render", str(export_job), "--input-view", "--mesh", "--alpha", "--frames", "2",
                 "--out", str(iv)]) == 0  # fmt: skip
    assert main(["render", str(export_job), "--mesh", "--alpha", "--frames", "2", "--res",
                 str(rec.resolution), "--out", str(ref)]) == 0  # fmt: skip
    mesh = _png(iv / "mesh_0002.png")
    assert mesh.shape == (rec.source_height, rec.source_width, 4)
    assert mesh[..., 3].min() == 0.0  # transparent background (--alpha)
    x0, y0, side, R = rec.crop_x0, rec.crop_y0, rec.crop_side, rec.resolution
    window = mesh[y0 : y0 + side, x0 : x0 + side, 3].astype(np.float32)
    back = cv2.resize(window, (R, R), interpolation=cv2.INTER_LINEAR)
    want = _png(ref / "mesh_0002.png")[..., 3]
    assert _iou(back > 0.5, want > 0.5) >= 0.97


def test_input_view_refuses_orbit_options_and_results_without_a_camera(
    export_job, tmp_path, capsys
):
    assert main(["render", str(export_job), "--input-view", "--res", "64",
                 "--out", str(tmp_path / "o")]) == 2  # fmt: skip
    assert "[bad_options]" in capsys.readouterr().err
    # a result written without an input camera
    import sys

    sys.path.insert(0, str(Path(__file__).parent / "support"))
    from dm4d_export_examples import synthetic_stream

    from pipeline.export import write_usd

    bare = write_usd(synthetic_stream(n_frames=2), tmp_path / "bare.usdc").path
    assert main(["render", str(bare), "--input-view", "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert "[no_input_camera]" in err and len(err.strip().splitlines()) == 1


def _offset_clip(base: Path, scene: str, resolution: int, n_frames: int) -> tuple[Path, list]:
    """The scene's reference frames placed at OFFSET in a wider, taller white frame:
    ``(clip.mp4, true alphas [H, W])``."""
    from pipeline.synthetic import get_scene, write_dataset
    from pipeline.synthetic.files import write_mp4

    write_dataset(get_scene(scene), base / "scene", n_frames=n_frames, resolution=resolution)
    W, H = resolution + CANVAS_PAD[0], resolution + CANVAS_PAD[1]
    X, Y = OFFSET
    frames, alphas = [], []
    for p in sorted((base / "scene" / "ref_rgba").glob("frame_*.png")):
        canvas = np.zeros((H, W, 4), np.float32)
        canvas[Y : Y + resolution, X : X + resolution] = _png(p)
        a = canvas[..., 3:]
        frames.append(canvas[..., :3] * a + 1 - a)
        alphas.append(canvas[..., 3])
    write_mp4(base / "clip.mp4", frames, 12.0)
    return base / "clip.mp4", alphas


@pytest.fixture(scope="module")
def offset_job(tmp_path_factory, export_job_helpers):
    """``(job, clip, true alphas)``: the twist scene at 128 px placed off-centre in a
    168 x 144 clip, run with working frames at the source's scale (crop side = working
    resolution) and long enough training for the acceptance numbers (~25 s)."""
    from pipeline.config import preset
    from pipeline.runner import run_pipeline
    from pipeline.stages import preprocess

    base = tmp_path_factory.mktemp("offset")
    video, alphas = _offset_clip(base, "twist", 128, N_OFFSET)
    tiny = export_job_helpers.TINY + [f"preprocess.n_frames={N_OFFSET}"]
    run_pipeline(video, base / "probe", preset("preview").with_overrides(tiny), until="preprocess")
    side = preprocess.load(base / "probe" / "preprocess").record.crop_side
    long = ["refine.steps=40", "dynamic.steps=150", "dynamic.frames_per_step=4"]
    res = [f"preprocess.resolution={side}", f"export.preview_resolution={side}"]
    run_pipeline(video, base / "job", preset("preview").with_overrides(tiny + long + res))
    return base / "job", video, alphas


N_OFFSET = 4


@pytest.mark.slow
def test_input_view_matches_the_input_video(offset_job, tmp_path):
    """The issue's acceptance: an off-centre object in a non-square 168x144 frame, working
    frames at the source's scale; rendering through the input camera gives mask IoU >= 0.97
    against the true alpha and a PSNR against the input video's frames (over the crop
    window the pipeline saw) within 1 dB of the dynamic stage's reference PSNR, frame by
    frame. (At 72 px the tiny job's own motion fit stays below 0.97 IoU on later frames.)"""
    from pipeline.stages import preprocess

    job, video, alphas = offset_job
    rec = preprocess.load(job / "preprocess").record
    assert rec.scale == 1.0 and rec.crop_x0 > 0  # off-centre, at the working scale
    dyn = json.loads((job / "export" / "metrics.json").read_text())["stages"]["dynamic"]
    frames = _render_input_view(job, tmp_path / "iv")
    src = _input_frames(video, N_OFFSET)
    x0, y0, s = rec.crop_x0, rec.crop_y0, rec.crop_side
    win = (slice(max(0, y0), y0 + s), slice(max(0, x0), x0 + s))
    scores = []
    for t, rgba in enumerate(frames):
        a = rgba[..., 3:]
        on_white = rgba[..., :3] * a + 1 - a
        iou = _iou(a[..., 0] > 0.5, alphas[t] > 0.5)
        p = _psnr(on_white[win], src[t][win])
        scores.append((round(iou, 4), round(p, 2), round(dyn["ref_psnr"][t], 2)))
    print("input view (IoU, PSNR, reference PSNR):", scores)
    assert all(iou >= 0.97 for iou, _, _ in scores), scores
    assert all(abs(p - ref) <= 1.0 for _, p, ref in scores), scores


@pytest.mark.slow
def test_blender_imports_material_and_camera(offset_job, tmp_path):
    """Blender 5 (the bpy wheel, DM4D_BPY_PYTHON) imports result.usdc with the material
    (Principled BSDF fed by the displayColor attribute), the animation and the input camera
    (lens and shift from the off-centre crop); Cycles through that camera draws the mesh
    where ``dm4d render --input-view --mesh`` does."""
    import subprocess

    exe = os.environ.get("DM4D_BPY_PYTHON")
    if not exe:
        pytest.skip("set DM4D_BPY_PYTHON to a Python with the bpy wheel (pip install bpy)")
    from pipeline.export import read_usd

    job = offset_job[0]
    usdc = job / "export" / "result.usdc"
    cam = read_usd(usdc).input_camera
    W, H = cam.width, cam.height
    script = Path(__file__).parents[1] / "bench" / "blender_import_check.py"
    png = tmp_path / "blender.png"
    run = subprocess.run(
        [exe, str(script), str(usdc), "--render", str(png), "--size", f"{W}x{H}"],
        capture_output=True, text=True, timeout=600, check=True,
    )  # fmt: skip
    line = next(x for x in run.stdout.splitlines() if x.startswith("dm4d-blender: "))
    report = json.loads(line.removeprefix("dm4d-blender: "))
    print("blender:", report)
    (mesh,) = report["meshes"]
    assert mesh["materials"] == ["VertexColor"] and "displayColor" in mesh["color_attributes"]
    assert {"ShaderNodeBsdfPrincipled", "ShaderNodeAttribute"} <= set(mesh["material_nodes"])
    assert "MESH_SEQUENCE_CACHE" in mesh["modifiers"]
    start, end = report["first_vertex_at_start_end"]
    assert start != end  # the animation plays
    (bcam,) = report["cameras"]
    side = max(W, H)  # Blender's sensor and shifts refer to the larger image side
    fx, cx, cy = cam.K[0, 0], cam.K[0, 2], cam.K[1, 2]
    assert bcam["lens_mm"] == pytest.approx(bcam["sensor_width_mm"] * fx / side, rel=1e-4)
    assert bcam["shift_x"] == pytest.approx((W / 2 - cx) / side, abs=1e-5)
    assert bcam["shift_y"] == pytest.approx((cy - H / 2) / side, abs=1e-5)
    assert abs(bcam["shift_x"]) > 0.01  # the crop really is off-centre
    ours = tmp_path / "ours"
    assert main(["render", str(job), "--input-view", "--mesh", "--alpha", "--frames", "0",
                 "--out", str(ours)]) == 0  # fmt: skip
    blender_alpha = _png(png)[..., 3] > 0.5
    ours_alpha = _png(ours / "mesh_0000.png")[..., 3] > 0.5
    iou = _iou(blender_alpha, ours_alpha)
    print("blender vs dm4d mesh silhouette IoU:", iou)
    assert iou >= 0.99

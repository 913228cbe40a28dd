"""Track accuracy against the analytic 2D motion of the synthetic scenes, flow methods compared.

For each scene: the synthetic dataset (``pipeline.synthetic``) at --res, preprocessed as a
user's video would be (``dm4d run --until preprocess``: crop, scale, masks); the tracker
(``pipeline.tracking.track_points``) runs on the working frames with each method; every
track is scored against the ground truth (``pipeline.synthetic.surface_tracks``: the
surface point seen at the track's seed pixel in its start frame, carried by the true mesh
and projected, with exact visibility), mapped between the source and working pixels by the
crop record.

Columns (JSON rows have all of them, per scene and method):

- ``epe_first4``: median endpoint error (working px) of reference-frame tracks over the first
  4 kept frames (the largest of the per-frame medians of frames 1-3), on points that both the
  tracker and the truth call visible;
- ``epe_clip``: median endpoint error over the whole clip, all tracks (re-seeded ones too),
  on points both call visible; ``epe_peak``: the largest per-frame median (the drift at peak
  motion);
- ``occl_flag``: of the (frame, track) pairs that are truly hidden (occluded, turned away or
  outside the image) after the track's start, the fraction the tracker flags not visible;
- ``kept``: of the truly visible pairs after a track's start, the fraction the tracker still
  follows (1 − what it gave up on);
- ``fast_end`` / ``fast_gain``: of the reference tracks both call visible at the last frame,
  the fastest tenth (by true displacement from frame 0): their median endpoint error there
  and the least-squares gain of their tracked displacement (1 = all of it; < 1 = they lag);
- ``tracks``, ``seconds`` (tracking time).

``--input`` picks the frames the tracker sees: ``video`` (default) the preprocessed frames
of the H.264 reference video, as a user's job has them; ``lossless`` the rendered RGBA
frames of the dataset (``ref_rgba/``) through the same crop and resize, with the same masks;
``lossless420`` those with their chroma halved and restored as yuv420p does, without the
codec. The difference between them is what the video's encoding costs the tracks (JSON rows
carry ``input``).

Targets (issue 20, 256²): epe_first4 <= 1 px, epe_clip <= 2.5 px and epe_peak <= 2.5 px,
occl_flag >= 0.9, for the default method on every scene.

    .venv/bin/python bench/tracks.py [--scenes bend,turn] [--methods default,dis_plain]
        [--res 256] [--frames 16] [--input video|lossless|lossless420] [--workdir DIR]
        [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# method name -> TrackParams overrides (the default is the tracks stage's default config)
METHODS: dict[str, dict] = {
    "default": {},
    "dis_plain": {
        "method": "dis_medium",
        "image": "gray",
        "anchor": False,
        "boundary": 0.0,
        "fill_background": False,
        "predict": False,
    },
    "dis_gray": {"image": "gray"},
    "chroma_pca": {"image": "chroma_pca"},
    "no_anchor": {"anchor": False},
    "dis_medium": {"method": "dis_medium"},
    "rlof": {"method": "rlof"},
    "deepflow": {"method": "deepflow"},
    "farneback": {"method": "farneback"},
    "no_revive": {"revive": False},
    "boundary_0.2": {"boundary": 0.2},
    "boundary_off": {"boundary": 0.0},
    # the default before 2026-12-22 (session 12): flow on the frames as they are, each step
    # from zero; and each of the two changes alone
    "unfilled": {"fill_background": False, "predict": False},
    "fill_only": {"predict": False},
    "predict_only": {"fill_background": False},
}
DEFAULT_METHODS = tuple(METHODS)


def _prepare(scene: str, work: Path, args) -> tuple:
    from pipeline.config import preset
    from pipeline.runner import run_pipeline
    from pipeline.stages.artifacts import load_preprocess
    from pipeline.synthetic import get_scene, write_dataset

    data = work / f"data_{scene}"
    if not (data / "gt_meshes.npz").exists():
        write_dataset(get_scene(scene), data, n_frames=args.frames, resolution=args.res)
    job = work / f"job_{scene}"
    cfg = preset("preview").with_overrides({"preprocess.resolution": args.res})
    run_pipeline(data / "ref.mp4", job, cfg, until="preprocess")
    return data, load_preprocess(job / "preprocess")


INPUTS = ("video", "lossless", "lossless420")


def lossless_frames(data: Path, pre, chroma420: bool = False) -> np.ndarray:
    """The dataset's rendered RGBA reference frames on white, through the job's crop and
    resize (``preprocess.crop_resize``): what the tracker would see without the video codec;
    ``chroma420``: the chroma halved (area) and restored (bilinear) as yuv420p does."""
    import cv2
    import imageio.v3 as iio

    from pipeline.stages.preprocess import crop_resize

    rec = pre.record
    out = []
    for i in rec.frame_indices:
        im = iio.imread(data / "ref_rgba" / f"frame_{i:04d}.png").astype(np.float32) / 255.0
        a = im[..., 3]
        prem = im[..., :3] * a[..., None]  # colour times alpha
        if chroma420:  # on white, as the video is, through 4:2:0 chroma, and back
            rgb = prem + (1.0 - a[..., None])
            h, w = a.shape
            u8 = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)
            ycc = cv2.cvtColor(u8, cv2.COLOR_RGB2YCrCb).astype(np.float32)
            for c in (1, 2):
                half = cv2.resize(ycc[..., c], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
                ycc[..., c] = cv2.resize(half, (w, h), interpolation=cv2.INTER_LINEAR)
            u8 = np.clip(ycc + 0.5, 0, 255).astype(np.uint8)
            rgb = cv2.cvtColor(u8, cv2.COLOR_YCrCb2RGB).astype(np.float32) / 255.0
            prem = np.clip(rgb - (1.0 - a[..., None]), 0.0, 1.0)
        box = (rec.crop_x0, rec.crop_y0, rec.crop_side)
        out.append(crop_resize(prem, a, box, rec.resolution)[0])
    return np.stack(out)


def _truth(data: Path, pre, tracks) -> tuple[np.ndarray, np.ndarray]:
    """True positions (working px) and visibility of each track, [T, M, 2] and [T, M]."""
    from pipeline.conventions.cameras import OrbitCamera
    from pipeline.synthetic import surface_tracks

    z = np.load(data / "gt_meshes.npz")
    cams = json.loads((data / "cameras.json").read_text())
    cam = OrbitCamera.from_dict(cams["views"]["ref"])
    rec = pre.record
    T, M = tracks.xy.shape[:2]
    xy = np.full((T, M, 2), np.nan)
    vis = np.zeros((T, M), bool)
    for s in np.unique(tracks.start):
        sel = np.nonzero(tracks.start == s)[0]
        seeds = rec.to_source(tracks.xy[s, sel].astype(np.float64))
        st = surface_tracks(z["verts"], z["faces"], cam, seeds, frames_to_seed=int(s))
        for t in range(int(s), T):
            xy[t, sel] = rec.to_working(st.xy[t])
            vis[t, sel] = st.visible[t]
    return xy, vis


def score(tracks, xy_true: np.ndarray, vis_true: np.ndarray) -> dict:
    T = tracks.xy.shape[0]
    after = np.arange(T)[:, None] >= tracks.start[None, :]
    both = tracks.visible & vis_true & after
    err = np.linalg.norm(tracks.xy - xy_true, axis=-1)
    ref = tracks.start == 0
    first = [np.median(err[t][both[t] & ref]) for t in range(1, min(4, T)) if (both[t] & ref).any()]
    per = [np.median(err[t][both[t]]) for t in range(1, T) if both[t].any()]
    hidden = after & ~vis_true & ~np.isnan(xy_true[..., 0])
    shown = after & vis_true
    # the fastest tenth of the reference tracks still followed at the last frame: their
    # median error there and the least-squares gain of their tracked displacement
    last = both[T - 1] & ref
    fast_err = fast_gain = float("nan")
    if last.sum() >= 10:
        d_true = xy_true[T - 1, last] - xy_true[0, last]
        d_trk = tracks.xy[T - 1, last] - tracks.xy[0, last]
        top = np.argsort(-np.linalg.norm(d_true, axis=-1))[: max(1, int(last.sum()) // 10)]
        fast_err = float(np.median(np.linalg.norm(d_trk[top] - d_true[top], axis=-1)))
        den = float((d_true[top] ** 2).sum())
        fast_gain = float((d_trk[top] * d_true[top]).sum()) / den if den > 0 else float("nan")
    return {
        "epe_first4": float(max(first)) if first else float("nan"),
        "epe_clip": float(np.median(err[both])) if both.any() else float("nan"),
        "epe_peak": float(max(per)) if per else float("nan"),
        "occl_flag": float((~tracks.visible[hidden]).mean()) if hidden.any() else None,
        "hidden_pairs": int(hidden.sum()),
        "kept": float(tracks.visible[shown].mean()) if shown.any() else float("nan"),
        "kept_ref": float(tracks.visible[shown & ref[None]].mean())
        if (shown & ref[None]).any()
        else float("nan"),
        "tracks": int(tracks.n_tracks),
        "fast_end": fast_err,
        "fast_gain": fast_gain,
        "epe_per_frame": [float(x) for x in per],
    }


HEADER = (
    f"{'scene':<9} {'method':<14} {'first4':>7} {'clip':>6} {'peak':>6} {'occl':>6} "
    f"{'kept':>6} {'kept0':>6} {'fast':>6} {'fgain':>6} {'tracks':>7} {'s':>6}"
)


def _fmt(r: dict) -> str:
    occ = "   n/a" if r["occl_flag"] is None else f"{r['occl_flag']:6.3f}"
    return (
        f"{r['scene']:<9} {r['method']:<14} {r['epe_first4']:7.3f} {r['epe_clip']:6.3f} "
        f"{r['epe_peak']:6.3f} {occ} {r['kept']:6.3f} {r['kept_ref']:6.3f} "
        f"{r['fast_end']:6.2f} {r['fast_gain']:6.3f} {r['tracks']:7d} "
        f"{r['seconds']:6.1f}"
    )


def main() -> int:
    from pipeline.config import TracksConfig
    from pipeline.stages.tracks import track_params
    from pipeline.synthetic import SCENES
    from pipeline.tracking import track_points

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--methods", default=",".join(DEFAULT_METHODS), help=f"of {', '.join(METHODS)}")
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--input", choices=INPUTS, default="video", help="the frames tracked")
    ap.add_argument("--workdir", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    methods = [m for m in args.methods.split(",") if m]
    bad = [m for m in methods if m not in METHODS]
    if bad:
        ap.error(f"unknown methods {bad}; choose from {', '.join(METHODS)}")
    work = args.workdir or Path(tempfile.mkdtemp(prefix="dm4d_bench_tracks_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"work folder: {work}")
    print(HEADER, flush=True)
    base = TracksConfig()
    rows = []
    for scene in args.scenes.split(","):
        data, pre = _prepare(scene, work, args)
        frames = pre.frames.rgb
        if args.input != "video":
            frames = lossless_frames(data, pre, chroma420=args.input == "lossless420")
        for m in methods:
            params = track_params(base.model_copy(update=METHODS[m]))
            t0 = time.perf_counter()
            tr = track_points(frames, pre.frames.masks, params)
            secs = time.perf_counter() - t0
            xy, vis = _truth(data, pre, tr)
            row = {"scene": scene, "method": m, **score(tr, xy, vis), "seconds": round(secs, 2)}
            row["params"] = METHODS[m]
            row["input"] = args.input
            rows.append(row)
            print(_fmt(row), flush=True)
            if args.json:
                args.json.parent.mkdir(parents=True, exist_ok=True)
                args.json.write_text(json.dumps(rows, indent=2) + "\n")
    dflt = [r for r in rows if r["method"] == "default"]
    ok = all(
        r["epe_first4"] <= 1.0
        and r["epe_clip"] <= 2.5
        and r["epe_peak"] <= 2.5
        and (r["occl_flag"] is None or r["occl_flag"] >= 0.9)
        for r in dflt
    )
    print(
        "targets for the default method (first4 <= 1 px, clip and peak <= 2.5 px, "
        f"occl >= 0.9): {'met' if ok else 'NOT met'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

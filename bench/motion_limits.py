"""What limits the motion fidelity of a scene: ceiling, observability, tracks, oracle tracks.

Runs on the job folders ``bench/dynamic.py --workdir W`` leaves (``W/job_<scene>`` with the
static stages, the tracks and a default dynamic result; ``W/data_<scene>`` the synthetic
truth) and prints, per scene (docs/tracks.md §6):

- ``result``: the motion fidelity of the job's dynamic result (as bench/dynamic.py scores it:
  a mean over the result's vertices) and ``area``: the same over 6000 points spread evenly
  over the result's surface (a mesh whose vertices crowd one part weighs that part more in
  ``result``; ``area`` does not depend on where the mesh puts its vertices);
- ``ceiling``: the fidelity of the **truth's own motion field** applied to the job's rest
  (refined) mesh — the best any learned motion can score with this rest mesh, since the
  metric ties each result vertex to its closest true surface point;
- ``seen0&t / new@t / hidden@t``: the shares of the truth's displacement (high-motion half
  of the frames) on true surface the reference view sees at frame 0 and at frame t (what a
  track can follow), sees at t only (a side frame 0 never showed) and sees at 0 only;
- ``track clip / fast@end``: the tracker's median endpoint error (working px, visible
  pairs) and the median error of the fastest-moving tenth of the reference tracks at the
  last frame (where a track lags, the result follows it);
- with ``--oracle-tracks``: the fidelity of a dynamic run whose tracks are replaced by their
  true positions (same tracked pairs, same visibility, same confidence): what a perfect
  tracker would give. Slow: one dynamic-stage run per scene (~2–4 min on 2 cores).

    .venv/bin/python bench/dynamic.py --scenes bend,turn --variants default --workdir W
    .venv/bin/python bench/motion_limits.py --workdir W --scenes bend,turn [--oracle-tracks]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import tracks as bench_tracks  # noqa: E402 - bench/tracks.py: the truth of each track
from dynamic import _score  # noqa: E402 - bench/dynamic.py: the result's scoring


def ceiling(scene: str, job: Path, data: Path, scene_seed: int) -> float:
    """Fidelity of the truth's motion field applied to the job's rest mesh."""
    from pipeline.stages.artifacts import load_preprocess, load_refine
    from pipeline.stages.dynamic_eval import GroundTruth, motion_fidelity
    from pipeline.synthetic import get_scene

    truth = GroundTruth.load(data)
    rec = load_preprocess(job / "preprocess").record
    wm = truth.world_map(rec)
    rest = wm.to_source(np.asarray(load_refine(job / "refine").mesh.verts, np.float64))
    sc = get_scene(scene, seed=scene_seed)
    n_src = len(truth.verts)
    moved = []
    for i in rec.frame_indices:
        R, t = sc.transform_at(rest, i / (n_src - 1))
        moved.append(np.einsum("mij,mj->mi", R.numpy().astype(np.float64), rest) + t.numpy())
    gt = truth.verts[np.asarray(rec.frame_indices)]
    return motion_fidelity(np.stack(moved), gt, truth.faces).fidelity


def area_weighted(job: Path, data: Path, n: int = 6000) -> float:
    """Motion fidelity over ``n`` points spread by area over the result's frame-0 surface
    (seeded), each carried by the result's per-frame vertices (its face and barycentrics)."""
    from pipeline.stages import dynamic
    from pipeline.stages.artifacts import load_preprocess
    from pipeline.stages.dynamic_eval import GroundTruth, motion_fidelity

    res = dynamic.load(job / "dynamic")
    rec = load_preprocess(job / "preprocess").record
    truth = GroundTruth.load(data)
    wm = truth.world_map(rec)
    src = np.stack([wm.to_source(v) for v in res.verts])
    f = res.rest_mesh.faces.numpy()
    v0 = src[0]
    area = np.linalg.norm(np.cross(v0[f[:, 1]] - v0[f[:, 0]], v0[f[:, 2]] - v0[f[:, 0]]), axis=1)
    rng = np.random.default_rng(0)
    face = rng.choice(len(f), n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], 1)
    pts = (src[:, f[face]] * bary[None, :, :, None]).sum(2)
    gt = truth.verts[np.asarray(rec.frame_indices)]
    return motion_fidelity(pts, gt, truth.faces).fidelity


def _visible(verts: np.ndarray, faces: np.ndarray, cam) -> np.ndarray:
    """Vertices the camera sees (z-buffer test with a small tolerance)."""
    from pipeline.synthetic.raster import rasterize

    frag = rasterize(verts, faces, cam, supersample=1)
    vm, K = np.asarray(cam.viewmat), np.asarray(cam.K)
    pc = verts @ vm[:3, :3].T + vm[:3, 3]
    uv = pc[:, :2] / pc[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    h, w = frag.depth.shape
    j = np.clip(np.floor(uv[:, 0]).astype(int), 0, w - 1)
    i = np.clip(np.floor(uv[:, 1]).astype(int), 0, h - 1)
    return pc[:, 2] <= frag.depth[i, j] + 0.01 * np.ptp(verts[:, 2])


def observability(data: Path) -> dict[str, float]:
    """Shares of the truth's displacement by what the reference view sees (module doc)."""
    from pipeline.stages.dynamic_eval import GroundTruth, high_motion_frames

    truth = GroundTruth.load(data)
    cam = truth.camera("ref")
    v = truth.verts
    seen0 = _visible(v[0], truth.faces, cam)
    parts = {"seen0&t": 0.0, "new@t": 0.0, "hidden@t": 0.0}
    total = 0.0
    for t in high_motion_frames(v, 0.5):
        d = np.linalg.norm(v[t] - v[0], axis=1)
        seen = _visible(v[t], truth.faces, cam)
        total += d.sum()
        parts["seen0&t"] += d[seen0 & seen].sum()
        parts["new@t"] += d[~seen0 & seen].sum()
        parts["hidden@t"] += d[seen0 & ~seen].sum()
    return {k: x / total for k, x in parts.items()}


def track_errors(job: Path, data: Path) -> tuple[dict[str, float], object, np.ndarray]:
    """Tracker errors against the truth, the loaded tracks and their true positions."""
    from pipeline.stages import tracks as tracks_stage
    from pipeline.stages.artifacts import load_preprocess

    tr = tracks_stage.load(job / "tracks")
    pre = load_preprocess(job / "preprocess")
    xy_true, vis_true = bench_tracks._truth(data, pre, tr)
    both = tr.visible & vis_true
    err = np.linalg.norm(tr.xy - xy_true, axis=-1)
    ref = tr.start == 0
    travel = np.nansum(np.linalg.norm(np.diff(xy_true, axis=0), axis=-1), axis=0)
    fast = ref & (travel >= np.nanquantile(travel[ref], 0.9))
    last = len(tr.xy) - 1
    sel = both[last] & fast
    out = {
        "track_clip_px": float(np.median(err[both])),
        "track_fast_end_px": float(np.median(err[last][sel])) if sel.any() else float("nan"),
    }
    return out, tr, np.where((tr.visible & vis_true)[..., None], xy_true, np.nan)


def oracle_tracks(job: Path, data: Path, tr, xy_true: np.ndarray, work: Path, res: int) -> float:
    """Fidelity of a dynamic run on a copy of ``job`` whose tracks are the true positions."""
    from pipeline.stages import tracks as tracks_stage

    copy = work / f"{job.name}_oracle_tracks"
    if copy.exists():
        shutil.rmtree(copy)
    shutil.copytree(job, copy, ignore=shutil.ignore_patterns("dynamic", "export"))
    keep = np.isfinite(xy_true[..., 0])
    fixed = tracks_stage.TracksResult(
        xy_true.astype(np.float32),
        keep,
        np.where(keep, tr.confidence, 0.0).astype(np.float32),
        tr.start,
        tr.face,
        tr.bary,
        tr.resolution,
        tr.metrics,
    )
    stage = copy / "tracks"
    tracks_stage.save(fixed, stage)
    manifest = json.loads((stage / "manifest.json").read_text())
    for name in manifest["artifacts"]:  # so the runner keeps these tracks
        manifest["artifacts"][name] = hashlib.sha256((stage / name).read_bytes()).hexdigest()
    (stage / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    cmd = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())",
           "run", "--out", str(copy), "--until", "dynamic", "--preset", "preview", "--quiet",
           "--set", f"preprocess.resolution={res}"]  # fmt: skip
    # cwd outside the checkout: the pipeline on PYTHONPATH (a worktree) wins over this one
    subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=work)
    if json.loads((stage / "manifest.json").read_text())["artifacts"] != manifest["artifacts"]:
        raise RuntimeError("the runner re-ran the tracks stage: not an oracle run")
    return float(_score(copy, data)["motion_fidelity"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--workdir", type=Path, required=True, help="bench/dynamic.py's --workdir")
    ap.add_argument("--scenes", default="bend,limb,touching,swing,turn,twist,htwist")
    ap.add_argument("--scene-seed", type=int, default=0, help="as given to bench/dynamic.py")
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--oracle-tracks", action="store_true", help="also run the oracle (slow)")
    ap.add_argument("--json", type=Path, help="write the rows here")
    args = ap.parse_args()
    rows = []
    head = f"{'scene':9} {'result':>7} {'area':>6} {'ceiling':>7} {'seen0&t':>8} {'new@t':>6}"
    head += f" {'hidden@t':>8}"
    print(head + f" {'trk clip':>8} {'fast@end':>8}" + (" oracle" if args.oracle_tracks else ""))
    for scene in [s.strip() for s in args.scenes.split(",") if s.strip()]:
        job, data = args.workdir / f"job_{scene}", args.workdir / f"data_{scene}"
        if not (job / "dynamic" / "manifest.json").exists():
            print(f"{scene}: no dynamic result in {job} (run bench/dynamic.py first)")
            continue
        row: dict = {"scene": scene, "result": float(_score(job, data)["motion_fidelity"])}
        row["area"] = area_weighted(job, data)
        row["ceiling"] = ceiling(scene, job, data, args.scene_seed)
        row |= observability(data)
        errs, tr, xy_true = track_errors(job, data)
        row |= errs
        line = (
            f"{scene:9} {row['result']:7.3f} {row['area']:6.3f} {row['ceiling']:7.3f} "
            f"{row['seen0&t']:8.2f} "
            f"{row['new@t']:6.2f} {row['hidden@t']:8.2f} {row['track_clip_px']:8.2f} "
            f"{row['track_fast_end_px']:8.1f}"
        )
        if args.oracle_tracks:
            row["oracle_tracks"] = oracle_tracks(job, data, tr, xy_true, args.workdir, args.res)
            line += f" {row['oracle_tracks']:6.3f}"
        print(line, flush=True)
        rows.append(row)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

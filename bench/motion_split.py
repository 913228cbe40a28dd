"""Where a result's motion error lies on the surface: normal vs tangential, along the part's
axis, and by side.

Runs on a job folder that ``bench/dynamic.py --workdir W`` leaves (``W/job_<scene>`` with a
dynamic result, ``W/data_<scene>`` the synthetic truth). Each result vertex is tied at
frame 0 to its closest true surface point, as the motion-fidelity metric does
(``pipeline.stages.dynamic_eval.motion_fidelity``); its error at a frame is
e = (r_t − r_0) − (g_t − g_0). Printed for the last frame (docs/tracks.md §6, session 12):

- ``|e|``, ``|e·n|`` (along the true surface normal at the tie: a wrong shape) and
  ``|e − (e·n)n|`` (tangential: the surface sliding over itself, which the silhouette cannot
  see), means over the vertices;
- ``|e·a|``: along the part's axis a, the truth's rest-frame principal direction carried
  by its local motion (the displacement field's Jacobian fitted over a ball of
  ``--radius`` around each tie);
- a table by side (rest position across the axis: +, −, middle third of the width) and by
  end (along the axis: the two outer thirds of the length and the middle): vertex count,
  the mean signed error along a, and the mean |e|. A shear shows as opposite signs on the
  two sides of the same end; a part sliding along its axis as one sign on both.

    .venv/bin/python bench/motion_split.py --job W/job_bend --data W/data_bend [--json PATH]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def split(job: Path, data: Path, radius: float = 0.06, frame: int = -1) -> dict:
    """The error split of the job's result at ``frame`` (default the last); see the module
    docstring."""
    from scipy.spatial import cKDTree

    from pipeline.stages import dynamic
    from pipeline.stages.artifacts import load_preprocess
    from pipeline.stages.dynamic_eval import GroundTruth, closest_surface_point

    res = dynamic.load(job / "dynamic")
    rec = load_preprocess(job / "preprocess").record
    truth = GroundTruth.load(data)
    wm = truth.world_map(rec)
    r = np.stack([wm.to_source(v) for v in res.verts])
    g_all = truth.verts[np.asarray(rec.frame_indices)]
    tie = closest_surface_point(r[0], g_all[0], truth.faces)
    g = tie.at(g_all)
    t = frame % len(r)
    e = (r[t] - r[0]) - (g[t] - g[0])
    v, f = g_all[t], truth.faces
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = n[tie.face] / (np.linalg.norm(n[tie.face], axis=1, keepdims=True) + 1e-12)
    en = (e * n).sum(1)
    et = e - en[:, None] * n
    p0 = g[0]
    c0 = p0 - p0.mean(0)
    _, _, vt = np.linalg.svd(c0, full_matrices=False)
    axis0, across0 = vt[0], vt[1]
    tree = cKDTree(p0)
    ax = np.empty_like(p0)
    for i, p in enumerate(p0):
        idx = tree.query_ball_point(p, radius)
        A = np.c_[p0[idx] - p, np.ones(len(idx))]
        coef, *_ = np.linalg.lstsq(A, g[t][idx], rcond=None)
        a = coef[:3].T @ axis0  # the rest axis carried by the local motion
        ax[i] = a / (np.linalg.norm(a) + 1e-12)
    ea = (e * ax).sum(1)
    s_along, s_across = c0 @ axis0, c0 @ across0
    lo_a, hi_a = np.quantile(s_along, [1 / 3, 2 / 3])
    w = np.abs(s_across).max()
    rows = []
    for side, ms in (("+", s_across > w / 3), ("-", s_across < -w / 3)):
        for end, me in (
            ("end+", s_along > hi_a),
            ("middle", (s_along >= lo_a) & (s_along <= hi_a)),
            ("end-", s_along < lo_a),
        ):
            m = ms & me
            if m.any():
                rows.append(
                    (
                        side,
                        end,
                        int(m.sum()),
                        float(ea[m].mean()),
                        float(np.linalg.norm(e[m], axis=1).mean()),
                    )
                )
    return {
        "frame": t,
        "err": float(np.linalg.norm(e, axis=1).mean()),
        "normal": float(np.abs(en).mean()),
        "tangential": float(np.linalg.norm(et, axis=1).mean()),
        "along_axis": float(np.abs(ea).mean()),
        "rows": rows,
    }


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--job", type=Path, required=True, help="job folder with a dynamic result")
    ap.add_argument("--data", type=Path, required=True, help="the scene's dm4d synth folder")
    ap.add_argument(
        "--radius", type=float, default=0.06, help="ball for the local axis (truth units)"
    )
    ap.add_argument("--frame", type=int, default=-1, help="result frame (default the last)")
    ap.add_argument("--json", type=Path, help="write the split here as JSON")
    args = ap.parse_args()
    out = split(args.job, args.data, args.radius, args.frame)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    print(
        f"frame {out['frame']}: |e| {out['err']:.4f}  normal {out['normal']:.4f}  "
        f"tangential {out['tangential']:.4f}  along the axis {out['along_axis']:.4f}"
    )
    print(f"{'side':<5} {'part':<7} {'n':>5} {'e·a':>8} {'|e|':>7}")
    for side, end, n, ea, e in out["rows"]:
        print(f"{side:<5} {end:<7} {n:5d} {ea:+8.4f} {e:7.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

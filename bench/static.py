"""Static-stage benchmark: `dm4d run` up to refine on each synthetic scene.

For each scene the synthetic dataset is written (``pipeline.synthetic``, reference video on
white at --res), then ``dm4d run <scene>/ref.mp4 --out <job> --until refine`` runs as a
subprocess with the chosen preset, exactly as a user would run it. Prints a table and,
with --json, writes rows ``{scene, ref_psnr, ref_mask_iou, seconds, ...}`` where
``seconds`` is the wall time of the whole command (process start, decoding, coarse mesh,
refinement) and the stage times come from the manifests.

Targets (issue 4, preview preset, 256²): ref_psnr >= 30 dB, ref_mask_iou >= 0.97 against
the preprocessed frame 0, and seconds <= 180 on a 2-core machine (the time target for the
default ``inflate`` route only).

``--coarse inflate,gaussians`` runs each scene once per coarse method (``coarse.method``,
one job folder each) and adds ``visible_chamfer``: the Chamfer distance between the parts of
the coarse mesh and of the true frame-0 surface that the reference camera sees
(``pipeline.stages.static_eval``, source units). Targets of a ``coarse=gaussians`` row
(issue 19, no guidance): the Gaussians' reference mask IoU >= 0.95 and a visible Chamfer
within 1.5x the same scene's ``inflate`` row.

    .venv/bin/python bench/static.py [--scenes bend,limb] [--coarse inflate,gaussians]
        [--json out/static.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SCENES = ("bend", "limb", "twist", "touching")


def run_scene(scene: str, work: Path, args: argparse.Namespace, method: str = "inflate") -> dict:
    from pipeline.stages.static_eval import score_coarse
    from pipeline.synthetic import get_scene, write_dataset

    data = work / f"data_{scene}"
    if not (data / "ref.mp4").exists():
        write_dataset(get_scene(scene), data, n_frames=args.frames, resolution=args.res)
    job = work / (f"job_{scene}" if method == "inflate" else f"job_{scene}_{method}")
    if args.fresh and job.exists():
        import shutil

        shutil.rmtree(job)
    cmd = [
        sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())",
        "run", str(data / "ref.mp4"), "--out", str(job), "--until", "refine",
        "--preset", args.preset, "--quiet",
        "--set", f"preprocess.resolution={args.res}", "--set", f"coarse.method={method}",
    ]  # fmt: skip
    for s in args.set:
        cmd += ["--set", s]
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{scene}: dm4d run failed ({proc.returncode}):\n{proc.stderr}")
    refine = json.loads((job / "refine" / "metrics.json").read_text())
    coarse = json.loads((job / "coarse" / "metrics.json").read_text())
    stage_s = {
        s: json.loads((job / s / "manifest.json").read_text())["seconds"]
        for s in ("preprocess", "coarse", "refine")
    }
    gs = coarse["info"].get("gaussians", {}) if method == "gaussians" else {}
    return {
        "scene": scene,
        "coarse": method,
        **score_coarse(job, data),
        "gaussians_mask_iou": gs.get("ref_mask_iou"),
        "gaussians": gs.get("gaussians"),
        "ref_psnr": round(refine["ref_psnr"], 3),
        "ref_mask_iou": round(refine["ref_mask_iou"], 5),
        "seconds": round(seconds, 2),
        "stage_seconds": stage_s,
        "initial_psnr": round(refine["initial"]["ref_psnr"], 3),
        "initial_mask_iou": round(refine["initial"]["ref_mask_iou"], 5),
        "coarse_silhouette_iou": round(coarse["silhouette_iou"], 5),
        "coarse_seconds": round(coarse["seconds"], 3),
        "faces": refine["faces"],
        "refine_gaussians": refine["gaussians"],
        "steps": refine["steps"],
        "seconds_per_step": refine["seconds_per_step"],
        "preset": args.preset,
        "resolution": args.res,
        "overrides": list(args.set),
    }


def gaussians_targets(rows: list[dict]) -> bool | None:
    """Issue 19's targets over the ``coarse=gaussians`` rows that have an ``inflate`` row of
    the same scene (None when there are none)."""
    inflate = {r["scene"]: r for r in rows if r["coarse"] == "inflate"}
    pairs = [(r, inflate[r["scene"]]) for r in rows if r["coarse"] == "gaussians"
             and r["scene"] in inflate]  # fmt: skip
    if not pairs:
        return None
    return all(
        g["gaussians_mask_iou"] >= 0.95 and g["visible_chamfer"] <= 1.5 * i["visible_chamfer"]
        for g, i in pairs
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scene names")
    ap.add_argument("--res", type=int, default=256, help="dataset and working resolution")
    ap.add_argument("--frames", type=int, default=16, help="frames in the synthetic video")
    ap.add_argument("--preset", default="preview", choices=("preview", "paper"))
    ap.add_argument("--coarse", default="inflate", help="comma-separated coarse.method values")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--workdir", type=Path, help="keep datasets and jobs here (default: temp)")
    ap.add_argument("--fresh", action="store_true", help="delete existing jobs first")
    ap.add_argument("--json", type=Path, help="write the rows as JSON here")
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="dm4d_bench_static_"))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    print(f"{'scene':<9} {'coarse':<9} {'PSNR dB':>8} {'mask IoU':>8} {'total s':>8} {'pre':>5} "
          f"{'coarse':>6} {'refine':>7} {'s/step':>7} {'faces':>6} {'sil IoU':>7} {'vis CD':>7} "
          f"{'GS IoU':>7}")  # fmt: skip
    for scene in args.scenes.split(","):
        for method in args.coarse.split(","):
            r = run_scene(scene.strip(), work, args, method.strip())
            rows.append(r)
            st = r["stage_seconds"]
            gs_iou = r["gaussians_mask_iou"]
            print(
                f"{r['scene']:<9} {r['coarse']:<9} {r['ref_psnr']:8.2f} {r['ref_mask_iou']:8.4f} "
                f"{r['seconds']:8.1f} {st['preprocess']:5.1f} {st['coarse']:6.1f} "
                f"{st['refine']:7.1f} {r['seconds_per_step']:7.3f} {r['faces']:6d} "
                f"{r['coarse_silhouette_iou']:7.4f} {r['visible_chamfer']:7.4f} "
                f"{'-' if gs_iou is None else f'{gs_iou:.4f}':>7}",
                flush=True,
            )
    # issue 4's time target is the default route's; the gaussians route trains for minutes
    ok = all(
        r["ref_psnr"] >= 30
        and r["ref_mask_iou"] >= 0.97
        and (r["seconds"] <= 180 or r["coarse"] != "inflate")
        for r in rows
    )
    print(
        f"targets (PSNR >= 30 dB, IoU >= 0.97, <= 180 s with inflate): {'met' if ok else 'NOT met'}"
    )
    gs_ok = gaussians_targets(rows)
    if gs_ok is not None:
        print(
            "coarse=gaussians targets (Gaussians' mask IoU >= 0.95, visible Chamfer <= 1.5x "
            f"inflate's): {'met' if gs_ok else 'NOT met'}"
        )
        ok = ok and gs_ok
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

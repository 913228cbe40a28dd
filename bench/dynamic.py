"""Dynamic-stage benchmark and ablation table: `dm4d run` up to dynamic on each synthetic scene.

For each scene the synthetic dataset is written (``pipeline.synthetic``: reference video on
white at --res, four RGBA test views, ground-truth meshes), then, as a user would run it:

1. ``dm4d run <scene>/ref.mp4 --out <job> --until refine`` (static stages, once per scene);
2. per variant, ``dm4d run --out <job> --until dynamic --set dynamic.<...>`` in its own
   process: the static stages are skipped by their manifests (they do not depend on the
   dynamic settings), the dynamic stage reruns with the variant's settings.

After each variant the result is scored against the ground truth
(``pipeline.stages.dynamic_eval``; the synthetic world is mapped into the pipeline's
normalised world from the preprocess crop record):

- ``ref_psnr``: reference-view PSNR, mean over all frames (the stage's own metric);
- ``test_mask_iou``: mask IoU in the four test views (az090/180/270 el0, az045 el30), the
  learned Gaussians rendered from the stored cameras, alpha > 0.5 vs the RGBA alpha > 0.5;
- ``chamfer_learned_hi`` / ``chamfer_static_hi``: Chamfer distance (ground-truth units) to
  the ground-truth mesh, mean over the third of the frames with the most motion, for the
  learned result and for the unmoved rest (refined) mesh;
- ``seconds``: the dynamic stage's time from its manifest; ``cpu_s`` the process CPU time of
  its training loop (this machine is shared, so wall time is noisy); ``peak_mb``: peak
  resident memory (VmHWM) of the process that ran the dynamic stage.

Targets (issue 5, preview preset, 256²): ref_psnr >= 28 dB mean, chamfer_learned_hi <=
0.5 · chamfer_static_hi, seconds <= 600 per scene.

Variants: default (hybrid skinning, heat geodesics, ARAP + normal consistency, depth prior),
lbs, dqs, euclidean, arap_off, nc_off (Table 2 of the paper), depth_off (w_depth = 0).

    .venv/bin/python bench/dynamic.py [--json PATH] [--scenes bend,twist]
        [--variants default,lbs,dqs,euclidean,arap_off] [--ablation-scenes twist] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SCENES = ("bend", "limb", "twist", "touching")
VARIANTS: dict[str, list[str]] = {
    "default": [],
    "lbs": ["dynamic.skinning=lbs"],
    "dqs": ["dynamic.skinning=dqs"],
    "euclidean": ["dynamic.graph=euclidean"],
    "arap_off": ["dynamic.arap=off"],
    "nc_off": ["dynamic.normal_consistency=off"],
    "depth_off": ["dynamic.w_depth=0"],  # without the depth prior (not in the paper)
}
DEFAULT_VARIANTS = ("default", "lbs", "dqs", "euclidean", "arap_off")
QUICK = ["dynamic.steps=60", "refine.steps=60", "coarse.target_faces=1500"]


def _cmd(args: argparse.Namespace, job: Path, until: str, extra: list[str], src=None) -> list:
    cmd = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())",
           "run"]  # fmt: skip
    if src is not None:
        cmd.append(str(src))
    cmd += ["--out", str(job), "--until", until, "--preset", args.preset, "--quiet"]
    sets = [f"preprocess.resolution={args.res}", *(QUICK if args.quick else []), *args.set]
    for s in sets + extra:
        cmd += ["--set", s]
    return cmd


def _run(cmd: list, what: str) -> tuple[float, float]:
    """Run ``cmd``; returns (wall seconds, peak RSS MB sampled from /proc/<pid>/status)."""
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # no spinning threads on a shared box
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    peak = 0.0
    while proc.poll() is None:
        try:
            for line in Path(f"/proc/{proc.pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    peak = max(peak, int(line.split()[1]) / 1024.0)
        except OSError:
            pass
        time.sleep(0.2)
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"{what}: dm4d run failed ({proc.returncode}):\n{err[-4000:]}")
    return time.perf_counter() - t0, peak


def _score(job: Path, data: Path) -> dict:
    from pipeline.stages import dynamic
    from pipeline.stages.artifacts import load_preprocess
    from pipeline.stages.dynamic_eval import GroundTruth, evaluate

    res = dynamic.load(job / "dynamic")
    pre = load_preprocess(job / "preprocess")
    truth = GroundTruth.load(data)
    gs = [res.frame_gaussians(i) for i in range(res.n_frames)]
    return evaluate(
        res.verts, res.rest_mesh.verts.numpy(), res.rest_mesh.faces.numpy(), gs, pre.record, truth
    ) | {"metrics": res.metrics}


def run_scene(scene: str, variants: list[str], work: Path, args: argparse.Namespace) -> list:
    from pipeline.synthetic import get_scene, write_dataset

    data = work / f"data_{scene}"
    if not (data / "gt_meshes.npz").exists():
        write_dataset(get_scene(scene), data, n_frames=args.frames, resolution=args.res)
    job = work / f"job_{scene}"
    if args.fresh and job.exists():
        shutil.rmtree(job)
    static_s, _ = _run(_cmd(args, job, "refine", [], data / "ref.mp4"), f"{scene} static")
    rows = []
    for variant in variants:
        wall, peak = _run(_cmd(args, job, "dynamic", VARIANTS[variant]), f"{scene}/{variant}")
        score = _score(job, data)
        m = score.pop("metrics")
        manifest = json.loads((job / "dynamic" / "manifest.json").read_text())
        keep = job / "variants" / variant
        if keep.exists():
            shutil.rmtree(keep)
        shutil.copytree(job / "dynamic", keep, ignore=shutil.ignore_patterns("*.npz", "*.pt"))
        (keep / "score.json").write_text(json.dumps(score, indent=2) + "\n")
        steps = m["steps"] - m["resumed_from_step"]
        row = {
            "scene": scene,
            "variant": variant,
            "ref_psnr": round(m["ref_psnr_mean"], 3),
            "test_mask_iou": round(score["test_mask_iou"], 4),
            "chamfer_learned_hi": round(score["chamfer_learned_hi"], 5),
            "chamfer_static_hi": round(score["chamfer_static_hi"], 5),
            "seconds": round(manifest["seconds"], 1),
            "peak_mb": round(peak, 1),
            "cpu_s": round((m["cpu_seconds_per_step"] or 0) * steps, 1),
            "process_s": round(wall, 1),
            "static_process_s": round(static_s, 1),
            "rest_psnr": round(m["rest_psnr_mean"], 3),
            "ref_psnr_min": round(min(m["ref_psnr"]), 3),
            "ref_mask_iou": round(m["ref_mask_iou_mean"], 4),
            "chamfer_rest_frame0": round(score["chamfer_static"][0], 5),
            "chamfer_learned_mean": round(score["chamfer_learned_mean"], 5),
            "chamfer_static_mean": round(score["chamfer_static_mean"], 5),
            "test_mask_iou_per_view": score["test_mask_iou_per_view"],
            "steps": m["steps"],
            "seconds_per_step": m["seconds_per_step"],
            "load_avg": os.getloadavg()[0],
            "overrides": VARIANTS[variant] + list(args.set) + (QUICK if args.quick else []),
        }
        rows.append(row)
        _print_row(row)
    return rows


HEADER = (
    f"{'scene':<9} {'variant':<10} {'PSNR':>6} {'IoU4':>6} {'CD_hi':>7} {'CD_rest':>7} "
    f"{'ratio':>5} {'dyn s':>6} {'cpu s':>6} {'MB':>6}"
)


def _print_row(r: dict) -> None:
    ratio = r["chamfer_learned_hi"] / max(r["chamfer_static_hi"], 1e-12)
    print(
        f"{r['scene']:<9} {r['variant']:<10} {r['ref_psnr']:6.2f} {r['test_mask_iou']:6.3f} "
        f"{r['chamfer_learned_hi']:7.4f} {r['chamfer_static_hi']:7.4f} {ratio:5.2f} "
        f"{r['seconds']:6.0f} {r['cpu_s']:6.0f} {r['peak_mb']:6.0f}",
        flush=True,
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scene names")
    ap.add_argument(
        "--variants",
        default=",".join(DEFAULT_VARIANTS),
        help=f"comma-separated, of {', '.join(VARIANTS)}",
    )
    ap.add_argument(
        "--ablation-scenes",
        default=None,
        help="run the non-default variants only on these scenes (default: on every scene)",
    )
    ap.add_argument("--res", type=int, default=256, help="dataset and working resolution")
    ap.add_argument("--frames", type=int, default=16, help="frames in the synthetic video")
    ap.add_argument("--preset", default="preview", choices=("preview", "paper"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--workdir", type=Path, help="keep datasets and jobs here (default: temp)")
    ap.add_argument("--fresh", action="store_true", help="delete existing jobs first")
    ap.add_argument("--quick", action="store_true", help=f"smoke run: {' '.join(QUICK)}")
    ap.add_argument("--json", type=Path, help="write the rows as JSON here")
    args = ap.parse_args()
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; choose from {', '.join(VARIANTS)}")
    ablation = None if args.ablation_scenes is None else set(args.ablation_scenes.split(","))
    work = args.workdir or Path(tempfile.mkdtemp(prefix="dm4d_bench_dynamic_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"work folder: {work}")
    print(HEADER)
    rows: list[dict] = []
    for scene in (s.strip() for s in args.scenes.split(",")):
        vs = [v for v in variants if v == "default" or ablation is None or scene in ablation]
        rows += run_scene(scene, vs, work, args)
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(rows, indent=2) + "\n")
    default = [r for r in rows if r["variant"] == "default"]
    ok = all(
        r["ref_psnr"] >= 28
        and r["chamfer_learned_hi"] <= 0.5 * r["chamfer_static_hi"]
        and r["seconds"] <= 600
        for r in default
    )
    print(
        "targets for the default variant (PSNR >= 28 dB, CD_hi <= 0.5 CD_rest, <= 600 s): "
        f"{'met' if ok else 'NOT met'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

"""Dynamic-stage benchmark and ablation table: `dm4d run` up to dynamic on each synthetic scene.

For each scene the synthetic dataset is written (``pipeline.synthetic``: reference video on
white at --res, four RGBA test views, ground-truth meshes), then, as a user would run it:

1. ``dm4d run <scene>/ref.mp4 --out <job> --until refine`` (static stages, once per scene);
2. per variant, ``dm4d run --out <job> --until dynamic --set dynamic.<...>`` in its own
   process: the static stages are skipped by their manifests (they do not depend on the
   dynamic settings), the dynamic stage reruns with the variant's settings.

After each variant the result is scored against the ground truth
(``pipeline.stages.dynamic_eval``; the synthetic world is mapped into the pipeline's
normalised world from the preprocess crop record). JSON rows (``--json``), one per scene and
variant, and the printed table's columns:

- ``scene``, ``variant``;
- ``ref_psnr`` (PSNR): reference-view PSNR, mean over all frames (the stage's own metric);
- ``test_mask_iou`` (IoU4): mask IoU in the four test views (az090/180/270 el0, az045
  el30), the learned Gaussians rendered from the stored cameras, alpha > 0.5 vs the RGBA
  alpha > 0.5, mean over views and frames;
- ``chamfer_learned_hi`` / ``chamfer_static_hi`` (CD_hi / CD_rest): Chamfer distance
  (ground-truth units) to the ground-truth mesh, mean over the third of the frames with the
  most motion, for the learned result and for the unmoved rest (refined) mesh; ``ratio`` =
  CD_hi / CD_rest (printed only);
- ``motion_fidelity`` (motion): surface-motion fidelity, 1 − mean‖(r_t − r_0) − (g_t −
  g_0)‖ / mean‖g_t − g_0‖ over the higher-motion half of the frames, each result vertex
  tied at frame 0 to its closest point on the ground-truth surface and g_t that surface
  point carried by the truth (``dynamic_eval.motion_fidelity``): 1 = the truth's motion,
  0 = no better than the unmoved rest mesh, < 0 worse; ``motion_err_hi`` /
  ``motion_truth_hi`` its two means (ground-truth units); ``depth_gain`` / ``plane_gain``
  (zgain / xygain): the least-squares fraction of the truth's displacement recovered along
  the reference view axis / in the image plane over the same frames (1 = all, 0 = none,
  < 0 the wrong way), ``depth_sign`` the fraction of clearly depth-moving vertex-frames whose
  result moves the same way in depth (``dynamic_eval.MotionScore``);
- ``seconds`` (dyn s): the dynamic stage's time from its manifest; ``cpu_s`` (cpu s) the
  process CPU time of its training loop (this machine is shared, so wall time is noisy);
  ``peak_mb`` (MB): peak resident memory (VmHWM) of the process that ran the dynamic stage;
- JSON only: ``process_s`` / ``static_process_s`` (wall time of the variant's and of the
  static stages' ``dm4d run``), ``rest_psnr``, ``ref_psnr_min``, ``ref_mask_iou``,
  ``chamfer_rest_frame0``, ``chamfer_learned_mean`` / ``chamfer_static_mean`` (all frames),
  ``test_mask_iou_per_view``, ``steps``, ``seconds_per_step``, ``load_avg``, ``overrides``.

Targets (preview preset, 256²), printed as met / NOT met after the table; the exit code is
0 only when every printed target is met (1 otherwise; the run is still a report):

- issue 5, the default variant on every scene: ref_psnr >= 28 dB mean, chamfer_learned_hi
  <= 0.5 · chamfer_static_hi, seconds <= 600;
- motion fidelity of the default variant >= 0.8 on bend, limb, touching and >= 0.6 on
  twist, swing, turn, htwist;
- the compare summary, per scene that ran both default and tracks_off: default ref_psnr >=
  tracks_off ref_psnr − 0.5 dB; default test_mask_iou >= tracks_off's (not lower); time
  ratio default seconds / tracks_off seconds <= 1.3. The summary (motion fidelity of each,
  PSNR and IoU differences default − tracks_off, time ratio) is always printed at the end;
  ``--compare rows.json`` prints it again for rows written earlier, without running.

Variants: default (the preview preset: hybrid skinning, heat geodesics, ARAP + normal
consistency, track loss, edge strain (ARAP and strain robust, Cauchy at 0.3), depth anchor,
node rotations about the mesh centre),
pivot_node (each node's rotation about the node itself, the default before 2026-12-22,
dynamic.rotation_pivot=node), tracks_unfilled (the tracker before 2026-12-22: flow on the
frames as they are, each step started from zero), tracks_chroma_pca (the flow on the
video's own unclipped chroma axis, tracks.image=chroma_pca), mask_coarse (an extra mask L2 on alpha
and mask blurred at 2, 4, 8 px, dynamic.w_mask_coarse=500), track1e5 (half the track
weight), ref3000 (RGB weight 3000), tracks_off (dynamic.tracks=false),
strain_off (dynamic.w_strain=0), depth10 (a weak per-vertex depth-motion prior,
w_depth = 10), depth_mean_off (no depth anchor, w_depth_mean = 0), rest_depth (learn the
rest depth along the reference rays), arap5 (w_arap = 5), relift (re-seeded tracks lifted
through the current motion), rigidity_quadratic (ARAP and strain quadratic, the default
before 2026-12-22; the default's are Cauchy at scale 0.3), before_session12 (all three of
session 12's changes undone), volume_off (no
volume preservation, w_volume = 0), strain_ball / strain_ball6 (the strain averaged
over rest-space balls of 0.3 / 0.6 object radii, dynamic.strain_radius), lr1e-3 (the
learning rate before the preview's 2e-3), before_tracks (the preview preset
as it was before the track loss: no tracks, no strain, no anchor, depth prior 30, w_ref
5000, w_arap 5), lbs, dqs, euclidean, arap_off, nc_off (Table 2 of the paper), depth_off
(w_depth = 0).
Default variants: default, tracks_off.

    .venv/bin/python bench/dynamic.py [--json PATH] [--scenes bend,twist]
        [--variants default,tracks_off,strain_off,lbs,dqs,euclidean,arap_off]
        [--ablation-scenes twist] [--quick]
    .venv/bin/python bench/dynamic.py --compare PATH   # the summary of saved rows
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

SCENES = ("bend", "limb", "twist", "touching", "swing", "turn", "htwist")
VARIANTS: dict[str, list[str]] = {
    "default": [],
    "tracks_off": ["dynamic.tracks=false"],
    "strain_off": ["dynamic.w_strain=0"],
    "lbs": ["dynamic.skinning=lbs"],
    "dqs": ["dynamic.skinning=dqs"],
    "euclidean": ["dynamic.graph=euclidean"],
    "arap_off": ["dynamic.arap=off"],
    "nc_off": ["dynamic.normal_consistency=off"],
    "depth_off": ["dynamic.w_depth=0"],  # without the depth prior (not in the paper)
    "depth10": ["dynamic.w_depth=10"],  # a weak depth-motion prior with the tracks
    "rest_depth": ["dynamic.rest_depth=true"],  # learn the rest depth along the rays
    "arap5": ["dynamic.w_arap=5"],  # the paper's ARAP weight range instead of 50
    # the preview preset before tracks (issue 5's settings): no tracks, no strain, the
    # depth-motion prior at 30, the paper's RGB weight and ARAP 5
    "before_tracks": [
        "dynamic.tracks=false",
        "dynamic.w_strain=0",
        "dynamic.w_depth=30",
        "dynamic.w_ref=5000",
        "dynamic.w_arap=5",
        "dynamic.w_depth_mean=0",
        "dynamic.w_volume=0",
        "dynamic.rotation_pivot=node",
        "dynamic.rigidity_robust=0",
    ],
    "depth_mean_off": ["dynamic.w_depth_mean=0"],
    "relift": ["dynamic.relift=true"],  # re-seeded tracks lifted through the current motion
    "rigidity_quadratic": ["dynamic.rigidity_robust=0"],  # the default before 2026-12-22
    # the preview before session 12 (2026-12-22): node pivot, unfilled tracks, quadratic rigidity
    "before_session12": [
        "dynamic.rotation_pivot=node",
        "tracks.fill_background=false",
        "tracks.predict=false",
        "dynamic.rigidity_robust=0",
    ],
    "lr1e-3": ["dynamic.lr=1e-3"],  # the preview's learning rate before 2026-12-17 (session 5)
    "volume_off": ["dynamic.w_volume=0"],  # no volume preservation (the preview before 2026-12-21)
    # strain averaged over rest-space balls of 0.3 / 0.6 object radii (a bend's sides cancel)
    "strain_ball": ["dynamic.strain_radius=0.3"],
    "strain_ball6": ["dynamic.strain_radius=0.6"],
    # the tracker before 2026-12-22 (session 12): no backdrop fill, no constant-velocity start
    "tracks_unfilled": ["tracks.fill_background=false", "tracks.predict=false"],
    "tracks_chroma_pca": ["tracks.image=chroma_pca"],
    "track1e5": ["dynamic.w_track=1e5"],  # half the track weight
    "ref3000": ["dynamic.w_ref=3000"],  # RGB weight between the preview's 1000 and the paper's 5000
    "mask_coarse": ["dynamic.w_mask_coarse=500"],  # pooled-mask L2 over 3 halvings
    "pivot_node": ["dynamic.rotation_pivot=node"],  # the default before 2026-12-22 (session 12)
}
DEFAULT_VARIANTS = ("default", "tracks_off")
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
        scene_obj = get_scene(scene, seed=args.scene_seed)
        write_dataset(scene_obj, data, n_frames=args.frames, resolution=args.res)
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
            "motion_fidelity": round(score["motion_fidelity"], 4),
            "motion_err_hi": round(score["motion_err_hi"], 5),
            "motion_truth_hi": round(score["motion_truth_hi"], 5),
            "depth_gain": round(score["motion_depth_gain"], 3),
            "plane_gain": round(score["motion_plane_gain"], 3),
            "depth_sign": round(score["motion_depth_sign_agreement"], 3),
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
    f"{'ratio':>5} {'motion':>6} {'zgain':>5} {'xygain':>6} {'dyn s':>6} {'cpu s':>6} {'MB':>6}"
)


def _print_row(r: dict) -> None:
    ratio = r["chamfer_learned_hi"] / max(r["chamfer_static_hi"], 1e-12)
    print(
        f"{r['scene']:<9} {r['variant']:<10} {r['ref_psnr']:6.2f} {r['test_mask_iou']:6.3f} "
        f"{r['chamfer_learned_hi']:7.4f} {r['chamfer_static_hi']:7.4f} {ratio:5.2f} "
        f"{r['motion_fidelity']:6.3f} {r.get('depth_gain', float('nan')):5.2f} "
        f"{r.get('plane_gain', float('nan')):6.2f} {r['seconds']:6.0f} {r['cpu_s']:6.0f} "
        f"{r['peak_mb']:6.0f}",
        flush=True,
    )


MOTION_TARGETS = {"bend": 0.8, "limb": 0.8, "touching": 0.8, "twist": 0.6, "swing": 0.6,
                  "turn": 0.6, "htwist": 0.6}  # fmt: skip
PSNR_SLACK_DB = 0.5  # default ref PSNR >= tracks_off - this
TIME_RATIO_MAX = 1.3  # default seconds / tracks_off seconds


def _mark(ok: bool) -> str:
    return "met" if ok else "NOT met"


def summarize(rows: list[dict]) -> tuple[list[str], bool]:
    """The compare summary (default vs tracks_off per scene) and every target's verdict, as
    printed lines, and whether all the printed targets are met."""
    by: dict[str, dict[str, dict]] = {}
    for r in rows:
        by.setdefault(r["scene"], {})[r["variant"]] = r
    lines = [
        "",
        "compare: default vs tracks_off (d = default - tracks_off; time = default s / "
        "tracks_off s)",
        f"{'scene':<9} {'motion':>6} {'off':>6} {'target':>6} {'dPSNR':>6} {'dIoU4':>7} "
        f"{'time':>5}  failing",
    ]
    verdicts: dict[str, list[bool]] = {"old": [], "motion": [], "psnr": [], "iou": [], "time": []}
    for scene, vs in by.items():
        d, o = vs.get("default"), vs.get("tracks_off")
        if d is None:
            lines.append(f"{scene:<9} (no default row)")
            continue
        fail = []
        old = (
            d["ref_psnr"] >= 28
            and d["chamfer_learned_hi"] <= 0.5 * d["chamfer_static_hi"]
            and d["seconds"] <= 600
        )
        verdicts["old"].append(old)
        fail += [] if old else ["issue-5"]
        target = MOTION_TARGETS.get(scene)
        if target is not None:
            ok = d["motion_fidelity"] >= target
            verdicts["motion"].append(ok)
            fail += [] if ok else ["motion"]
        cells = f"{d['motion_fidelity']:6.3f} "
        if o is None:
            cells += f"{'-':>6} {'' if target is None else f'{target:.1f}':>6} " + " " * 21
            fail.append("(no tracks_off row)")
        else:
            dpsnr = d["ref_psnr"] - o["ref_psnr"]
            diou = d["test_mask_iou"] - o["test_mask_iou"]
            ratio = d["seconds"] / max(o["seconds"], 1e-9)
            for key, ok in (
                ("psnr", dpsnr >= -PSNR_SLACK_DB),
                ("iou", d["test_mask_iou"] >= o["test_mask_iou"]),
                ("time", ratio <= TIME_RATIO_MAX),
            ):
                verdicts[key].append(ok)
                fail += [] if ok else [key]
            cells += (
                f"{o['motion_fidelity']:6.3f} {'' if target is None else f'{target:.1f}':>6} "
                f"{dpsnr:+6.2f} {diou:+7.4f} {ratio:5.2f}"
            )
        lines.append(f"{scene:<9} {cells}  {' '.join(fail)}")
    checks = [
        ("old", "default: ref PSNR >= 28 dB, CD_hi <= 0.5 CD_rest, dynamic <= 600 s"),
        (
            "motion",
            "default motion fidelity >= 0.8 on bend, limb, touching; >= 0.6 on twist, "
            "swing, turn, htwist",
        ),  # fmt: skip
        ("psnr", f"default ref PSNR >= tracks_off - {PSNR_SLACK_DB} dB"),
        ("iou", "default test IoU >= tracks_off (not lower)"),
        ("time", f"dynamic time default / tracks_off <= {TIME_RATIO_MAX}"),
    ]
    lines.append("targets:")
    all_ok = True
    for key, text in checks:
        v = verdicts[key]
        if not v:
            lines.append(f"  {text}: n/a (no rows to check)")
            continue
        all_ok &= all(v)
        lines.append(f"  {text}: {_mark(all(v))} ({sum(v)}/{len(v)} scenes)")
    lines.append(f"all printed targets: {_mark(all_ok)}")
    return lines, all_ok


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
    ap.add_argument(
        "--scene-seed",
        type=int,
        default=0,
        help="seed of the synthetic scenes (colours and a +-5 %% motion amplitude); the "
        "tuning used 0, other seeds check that the numbers hold on unseen variations",
    )
    ap.add_argument("--preset", default="preview", choices=("preview", "paper"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--workdir", type=Path, help="keep datasets and jobs here (default: temp)")
    ap.add_argument("--fresh", action="store_true", help="delete existing jobs first")
    ap.add_argument("--quick", action="store_true", help=f"smoke run: {' '.join(QUICK)}")
    ap.add_argument("--json", type=Path, help="write the rows as JSON here")
    ap.add_argument(
        "--compare",
        type=Path,
        metavar="JSON",
        help="print the compare summary and targets of rows saved by --json; runs nothing",
    )
    args = ap.parse_args()
    if args.compare is not None:
        lines, ok = summarize(json.loads(args.compare.read_text()))
        print("\n".join(lines))
        return 0 if ok else 1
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
    lines, ok = summarize(rows)
    print("\n".join(lines), flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

"""The skinning ablation of issue 17 at full size, through ``dm4d eval`` (one command):
4 synthetic scenes (``dm4d synth``, 16 frames at 256 px by default) x
``dynamic.skinning`` = lbs, dqs, hybrid, the preview preset's defaults, on the embedded
service (private redis-server, API, real workers, the real pipeline). Prints the
ablation table (``dm4d eval``'s own), the wall time, and JSON with the per-variant means.

    .venv/bin/python bench/eval_ablation.py --out out/eval_ablation
    # a reduced size (what docs/evaluation.md reports on a 2-core CPU):
    .venv/bin/python bench/eval_ablation.py --out out/eval_ablation_small --workers 2 \\
        --set preprocess.n_frames=8 --set refine.steps=100 --set dynamic.steps=200

Any ``--set`` goes to every item as ``dm4d eval --set``; ``--scenes``, ``--frames``,
``--res`` size the dataset.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

DM4D = [
    sys.executable,
    "-c",
    "import sys; from pipeline.cli import main; sys.exit(main(sys.argv[1:]))",
]
SCENES = ("bend", "limb", "twist", "swing")
SKINNINGS = ("lbs", "dqs", "hybrid")
SHOWN = (
    "ref_psnr",
    "test_psnr",
    "test_mask_iou",
    "chamfer",
    "normal_consistency",
    "motion_fidelity",
    "temporal_smoothness",
    "seconds",
)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("out/eval_ablation"))
    p.add_argument("--scenes", default=",".join(SCENES), help="comma-separated dm4d synth scenes")
    p.add_argument("--skinning", default=",".join(SKINNINGS), help="the values to vary")
    p.add_argument("--frames", type=int, default=16, help="dm4d synth --frames (default 16)")
    p.add_argument("--res", type=int, default=256, help="dm4d synth --res (default 256)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--timeout", type=float, default=0.0, help="dm4d eval --timeout")
    args = p.parse_args(argv)

    scenes = [s for s in args.scenes.split(",") if s]
    data = args.out / "dataset"
    t0 = time.monotonic()
    for scene in scenes:
        if (data / scene / "gt_meshes.npz").exists():
            continue
        subprocess.run(
            [*DM4D, "synth", scene, "--out", str(data / scene), "--frames", str(args.frames),
             "--res", str(args.res)],
            check=True,
        )  # fmt: skip
    synth_s = time.monotonic() - t0
    sets = [x for kv in args.set for x in ("--set", kv)]
    cmd = [
        *DM4D,
        "eval",
        str(data),
        "--vary",
        f"skinning={args.skinning}",
        *sets,
        "--workers",
        str(args.workers),
        "--out",
        str(args.out / "report"),
        "--name",
        "skinning ablation (bench/eval_ablation.py)",
        "--timeout",
        str(args.timeout),
    ]
    print("$ dm4d " + " ".join(cmd[3:]), flush=True)
    t0 = time.monotonic()
    rc = subprocess.run(cmd).returncode
    eval_s = time.monotonic() - t0
    report_path = args.out / "report" / "report.json"
    if not report_path.exists():
        print(f"dm4d eval exited {rc} without a report", file=sys.stderr)
        return rc or 1
    report = json.loads(report_path.read_text())
    rows = []
    for row in report["ablation"]:
        rows.append(
            {
                "variant": row["label"],
                "items": row["items"],
                "succeeded": row["succeeded"],
                **{
                    k: {"mean": row["metrics"][k]["mean"], "std": row["metrics"][k]["std"]}
                    for k in SHOWN
                },
            }
        )
    print(
        f"\nsynth {synth_s:.1f} s; dm4d eval {eval_s:.1f} s wall for {len(report['items'])} items"
    )
    print("\n| variant | ok | " + " | ".join(SHOWN) + " |")
    print("|---|---|" + "---|" * len(SHOWN))
    for r in rows:
        cells = []
        for k in SHOWN:
            m, s = r[k]["mean"], r[k]["std"]
            cells.append("-" if m is None else f"{m:.4g}" + ("" if s is None else f" ± {s:.2g}"))
        print(f"| {r['variant']} | {r['succeeded']}/{r['items']} | " + " | ".join(cells) + " |")
    summary = {
        "scenes": scenes,
        "frames": args.frames,
        "res": args.res,
        "workers": args.workers,
        "sets": args.set,
        "synth_s": synth_s,
        "eval_wall_s": eval_s,
        "exit": rc,
        "rows": rows,
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print("\n" + json.dumps(summary))
    return rc


if __name__ == "__main__":
    sys.exit(main())

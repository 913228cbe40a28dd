"""``dm4d run INPUT --out DIR``: run the pipeline on a video, resumably, with a progress bar."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path
from typing import get_args

from pipeline.config import STAGES as STAGE_NAMES  # pydantic only: `dm4d --help` stays light
from pipeline.config import PresetName

PRESET_NAMES: tuple[str, ...] = get_args(PresetName)

_DESCRIPTION = """\
Turn a monocular video of one moving object into an animated 3D asset, stage by stage:
preprocess (frames + masks) -> coarse (mesh) -> refine (mesh + surface Gaussians) ->
dynamic (motion) -> export (USD/GLB). Every stage writes DIR/<stage>/manifest.json when it
finishes; running the same command again skips finished stages whose settings and inputs
are unchanged and resumes an unfinished stage from its last checkpoint (e.g. after a crash
or Ctrl-C).

INPUT is a video (mp4, mov, webm, avi, mkv, gif), a folder of PNG/JPG frames or a zip of
them. Masks (preprocess.mask=auto) come from the alpha channel when there is one, else from
a box prompt when given, else a local matting model when set, else a uniform backdrop, else
(camera still) a temporal background model; a moving camera without a prompt fails with
needs_prompt. Check DIR/preprocess/mask_preview.png early.
"""

_EPILOG = """\
job folder (DIR):
  input/<name>             a copy (hard link) of INPUT
  config.json              the full configuration of the latest run
  <stage>/manifest.json    done marker: config hash, input hashes, code version, seconds
  <stage>/checkpoint.pt    only while a stage is unfinished
  preprocess/              frames.npz, record.json (crop/scale/fps/frame indices, mask
                           method and why), frames/, mask_preview.png
  coarse/                  mesh.npz, mesh.ply, metrics.json
  refine/                  mesh.npz, mesh.ply, surface_gaussians.npz, reference.png,
                           metrics.json (ref_psnr, ref_mask_iou)
  tracks/                  tracks.npz (2D tracks, visibility, confidence, surface ties),
                           metrics.json, overlay.png (docs/tracks.md)
  dynamic/                 result.npz (per-frame vertices, rotations, Gaussians),
                           graph.npz (deformation graph), net.pt, metrics.json,
                           ref_render/frame_NNNN.png (reference view, every frame)
  export/                  result.usdc, result.usdz, result.glb, preview.mp4,
                           poster.png, result_thumbnail.png, metrics.json

settings (--set section.key=value, values parsed as JSON when they parse), e.g.:
  --set preprocess.n_frames=8 --set preprocess.resolution=128
  --set coarse.target_faces=2000 --set refine.steps=100 --set checkpoint_every=20
  --set dynamic.tracks=false (no track loss) --set tracks.stride=6
  --set preprocess.box=x0,y0,x1,y1 (prompt box, source pixels, on sampled frame
        preprocess.prompt_frame) --set "preprocess.fg_points=x,y;x,y"
        --set "preprocess.bg_points=x,y" --set preprocess.mask=temporal
  see all of them with --print-config.

exit codes: 0 done, 2 bad input or settings (one line on stderr: "error [code]: ..."),
130 interrupted (a checkpoint was written; run again to resume).

examples:
  dm4d run clip.mp4 --out jobs/clip --until refine
  dm4d run frames.zip --out jobs/z --preset paper --set refine.steps=500
  dm4d run --out jobs/clip            # resume/continue the job in jobs/clip
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run the pipeline on a video (resumable)",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "input",
        nargs="?",
        metavar="INPUT",
        help="video file, frame folder or zip; omit to continue the job already in DIR",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="job folder (created if needed)")
    p.add_argument(
        "--preset",
        choices=PRESET_NAMES,
        default="preview",
        help="preview: CPU-sized (default); paper: the paper's settings (GPU)",
    )
    p.add_argument(
        "--until",
        choices=STAGE_NAMES,
        metavar="STAGE",
        help=f"stop after this stage ({', '.join(STAGE_NAMES)}); default: all available",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one setting, e.g. refine.steps=100 (repeatable)",
    )
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the resolved configuration as JSON and exit without running",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar, only errors")
    p.set_defaults(func=_main)


def _fail(code: str, message: str) -> int:
    print(f"dm4d run: error [{code}]: {message}", file=sys.stderr)
    return 2


def _main(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from pipeline.config import preset
    from pipeline.runner import (
        NullSink,
        PipelineError,
        StageInterrupted,
        TerminalSink,
        read_manifest,
        run_pipeline,
    )

    try:
        config = preset(args.preset).with_overrides(args.overrides)
    except ValidationError as exc:
        errs = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors())
        return _fail("bad_config", errs)
    except ValueError as exc:
        return _fail("bad_config", str(exc))
    if args.print_config:
        print(json.dumps(config.model_dump(mode="json"), indent=2, sort_keys=True))
        return 0
    out = Path(args.out)
    if args.input is not None and not Path(args.input).exists():
        return _fail("unreadable_input", f"input {args.input!r} does not exist")
    if args.input is None and not (out / "input").is_dir():
        return _fail("bad_job_folder", f"no INPUT given and {out}/input does not exist")

    stop = {"requested": False}

    def _on_signal(signum, frame):  # first signal: checkpoint and stop; second: hard stop
        if stop["requested"]:
            raise KeyboardInterrupt
        stop["requested"] = True
        print(
            "\ndm4d run: stopping after the next step (a checkpoint will be written); "
            "press Ctrl-C again to abort",
            file=sys.stderr,
        )

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    sink = NullSink() if args.quiet else TerminalSink()
    try:
        run_pipeline(
            Path(args.input) if args.input is not None else None,
            out,
            config,
            until=args.until,
            sink=sink,
            should_stop=lambda: stop["requested"],
        )
    except PipelineError as exc:
        return _fail(exc.code, exc.message)
    except StageInterrupted as exc:
        print(f"dm4d run: {exc}; run the same command to resume", file=sys.stderr)
        return 130
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    logging.getLogger(__name__).debug("config saved to %s", out / "config.json")
    if not args.quiet:
        _summary(out, read_manifest)
    return 0


def _summary(out: Path, read_manifest) -> None:
    lines = [f"job folder: {out} (configuration in {out / 'config.json'})"]
    for stage in STAGE_NAMES:
        m = read_manifest(out / stage)
        if m is None:
            continue
        extra = ""
        metrics_path = out / stage / "metrics.json"
        if stage == "refine" and metrics_path.exists():
            met = json.loads(metrics_path.read_text())
            extra = f"  ref PSNR {met['ref_psnr']:.2f} dB, mask IoU {met['ref_mask_iou']:.4f}"
        lines.append(f"  {stage:<10} {m.get('seconds', 0):7.1f} s{extra}")
    print("\n".join(lines))

"""``dm4d export RESULT --format obj|ply|glb|usdz|usdz-arkit|splat-ply|spz --out DIR``:
convert a result file."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.cli.render import CliError, fail, parse_frames, resolve_result

FORMATS = ("obj", "ply", "glb", "usdz", "usdz-arkit", "splat-ply", "spz")

_DESCRIPTION = """\
Write a finished result (result.usdc) in another format, for tools that do not read USD or
do not play its animation:

  obj   DIR/frame_0000.obj ...  one OBJ per frame: positions + sRGB vertex colours
        ("v x y z r g b"), vertex normals, triangles (the same topology in every file)
  ply   DIR/frame_0000.ply ...  one binary PLY per frame: positions, normals, uchar colours
  glb   DIR/result.glb          the mesh animation as glTF morph targets with vertex colours
                                and the input camera (three.js, Blender, game engines); no
                                splats
  usdz  DIR/result.usdz         the usdc and its thumbnail packaged in one file
  usdz-arkit DIR/result_arkit.usdz  ARKit-safe package for Apple Quick Look: mesh,
                                material, animation, input camera; no splats
  splat-ply DIR/splats_0000.ply ...  the Gaussians of each frame as a 3DGS PLY (INRIA
                                layout: x y z, nx ny nz, f_dc_0..2, opacity as a logit,
                                scale_0..2 as logs, rot_0..3 a wxyz quaternion), for
                                SuperSplat, Spark, gsplat, nerfstudio, ...
  spz   DIR/splats_0000.spz ... the same as Niantic SPZ (compressed, ~4.5x smaller)

--frames (splat-ply, spz only) picks the frames: 0,3,5 or 0-10 or all (default).

The export stage of `dm4d run` already writes result.glb, result.usdz, result_arkit.usdz,
frame 0's splats (result_splats.ply, result_splats.spz) and, with
--set export.mesh_sequence=obj|ply, the mesh frames into the job's export/ folder.

RESULT is a result file (.usdc, .usd), a job folder (its export/result.usdc is used) or a
folder holding result.usdc. See docs/results.md for the layouts.
"""

_EPILOG = """\
exit codes: 0 done, 2 missing or invalid RESULT or options (one line on stderr).

examples:
  dm4d export jobs/clip --format obj --out jobs/clip/obj
  dm4d export out/result.usdc --format glb --out /tmp/web
  dm4d export jobs/clip --format splat-ply --frames 0,15 --out jobs/clip/splats
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="convert a result to OBJ/PLY frame sequences, GLB, USDZ or splat PLY/SPZ",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("result", metavar="RESULT", help="result.usdc, or a job folder")
    p.add_argument("--format", required=True, choices=FORMATS, help="what to write")
    p.add_argument(
        "--frames", default=None, metavar="LIST",
        help="splat-ply/spz: frames to write, 0,3,5 or 0-10 or all (default)",
    )  # fmt: skip
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    try:
        return _export(args)
    except CliError as err:
        return fail("export", err)


def _export(args: argparse.Namespace) -> int:
    from pipeline.export import (
        ExportError,
        open_usd,
        write_glb,
        write_mesh_sequence,
        write_splat_sequence,
        write_usdz,
        write_usdz_arkit,
    )

    if args.frames is not None and args.format not in ("splat-ply", "spz"):
        raise CliError("bad_options", f"--frames applies to splat-ply and spz, not {args.format}")
    path = resolve_result(args.result)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError("bad_out", f"--out {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    try:
        match args.format:
            case "obj" | "ply":
                files = write_mesh_sequence(open_usd(path), out, args.format)
                what = f"{len(files)} {args.format.upper()} files ({files[0].name} ...)"
            case "glb":
                glb = write_glb(open_usd(path), out / "result.glb")
                what = f"{glb.path.name} ({glb.n_frames} frames, {glb.size_bytes / 1e6:.2f} MB)"
            case "usdz" | "usdz-arkit":
                if path.suffix == ".usdz":
                    raise CliError("invalid_result", f"{path} is a usdz already")
                if args.format == "usdz":
                    usdz = write_usdz(path, out / f"{path.stem}.usdz")
                else:
                    usdz = write_usdz_arkit(path, out / f"{path.stem}_arkit.usdz")
                what = f"{usdz.name} ({usdz.stat().st_size / 1e6:.2f} MB)"
            case "splat-ply" | "spz":
                n = open_usd(path).n_frames or 0
                frames = parse_frames(args.frames or "all", n)
                fmt = "ply" if args.format == "splat-ply" else "spz"
                files = write_splat_sequence(open_usd(path, frames), out, fmt, frames=frames)
                size = sum(f.stat().st_size for f in files) / 1e6
                what = f"{len(files)} {fmt.upper()} files ({files[0].name} ..., {size:.2f} MB)"
    except ExportError as exc:
        raise CliError("invalid_result", str(exc)) from exc
    print(f"wrote {what} to {out} (from {path})")
    return 0

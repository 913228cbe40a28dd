"""``dm4d export RESULT --format obj|ply|glb|usdz --out DIR``: convert a result file."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.cli.render import CliError, fail, resolve_result

FORMATS = ("obj", "ply", "glb", "usdz")

_DESCRIPTION = """\
Write a finished result (result.usdc) in another format, for tools that do not read USD or
do not play its animation:

  obj   DIR/frame_0000.obj ...  one OBJ per frame: positions + sRGB vertex colours
        ("v x y z r g b"), vertex normals, triangles (the same topology in every file)
  ply   DIR/frame_0000.ply ...  one binary PLY per frame: positions, normals, uchar colours
  glb   DIR/result.glb          the mesh animation as glTF morph targets with vertex colours
                                (three.js, Blender, game engines); no splats
  usdz  DIR/result.usdz         the usdc and its thumbnail packaged in one file

The export stage of `dm4d run` already writes result.glb and result.usdz (and, with
--set export.mesh_sequence=obj|ply, the frames) into the job's export/ folder.

RESULT is a result file (.usdc, .usd), a job folder (its export/result.usdc is used) or a
folder holding result.usdc. See docs/results.md for the layouts.
"""

_EPILOG = """\
exit codes: 0 done, 2 missing or invalid RESULT or options (one line on stderr).

examples:
  dm4d export jobs/clip --format obj --out jobs/clip/obj
  dm4d export out/result.usdc --format glb --out /tmp/web
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="convert a result to OBJ/PLY frame sequences, GLB or USDZ",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("result", metavar="RESULT", help="result.usdc, or a job folder")
    p.add_argument("--format", required=True, choices=FORMATS, help="what to write")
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
        write_usdz,
    )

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
            case "usdz":
                if path.suffix == ".usdz":
                    raise CliError("invalid_result", f"{path} is a usdz already")
                usdz = write_usdz(path, out / f"{path.stem}.usdz")
                what = f"{usdz.name} ({usdz.stat().st_size / 1e6:.2f} MB)"
    except ExportError as exc:
        raise CliError("invalid_result", str(exc)) from exc
    print(f"wrote {what} to {out} (from {path})")
    return 0

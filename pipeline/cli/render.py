"""``dm4d render RESULT --azimuth A --elevation E --out DIR``: render a result file from any
orbit camera, or (``--input-view``) through the input video's camera, one PNG per frame.

Also home of the helpers the result commands share (``inspect``, ``export``): finding the
result file of RESULT and parsing frame lists.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

USD_SUFFIXES = (".usdc", ".usd", ".usdz")
BACKENDS = ("auto", "cpu", "reference", "cuda")  # literal: `dm4d --help` must not import torch

_DESCRIPTION = """\
Render the Gaussian splats of a dm4d result (and, with --mesh, its mesh) from an orbit
camera around the origin, on a white background, one PNG per frame. The camera follows the
dm4d conventions: distance 3.8, vertical field of view 20 deg, azimuth 0 on +Z looking at
the origin, azimuth growing towards +X, elevation towards +Y (Y up). The reference view of
the input video is azimuth 0, elevation 0; render it at the job's working resolution
(preprocess.resolution) to compare with the working frames of preprocess.

--input-view renders through the result's input camera (/Result/InputCamera, recorded
from the preprocess crop) instead: the input video's own framing, at its full resolution,
so the PNGs line up pixel for pixel with the input video's frames (no registration) and
can be compared with them or composited over them (--alpha).

RESULT is a result file (.usdc, .usd or .usdz), a job folder (its export/result.usdc is
used) or a folder holding result.usdc.
"""

_EPILOG = """\
frames (--frames): comma-separated time codes and inclusive ranges, e.g. 0,3,5 or 0-10 or
  0-3,8; 'all' (default) renders every frame. Frame i of T is USD time code i.

output (DIR, created if needed):
  frame_0000.png ...        the Gaussians of each chosen frame (RGB, white background;
                            with --alpha RGBA with straight alpha, transparent background)
  mesh_0000.png ...         with --mesh: the mesh with its baked vertex colours, Lambert-shaded
                            (light at the camera), composited on white (RGBA with --alpha)

exit codes: 0 done, 2 missing or invalid RESULT, bad frames or options (one line on stderr).

examples:
  dm4d render jobs/clip --azimuth 0 --elevation 0 --res 256 --out renders/ref
  dm4d render out/result.usdc --azimuth 90 --elevation 15 --frames 0-7 --mesh --out renders/side
  dm4d render jobs/clip --input-view --alpha --out renders/input   # overlay on the video
"""


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


def fail(command: str, err: CliError) -> int:
    message = " ".join(err.message.split())  # one line, whatever USD put in it
    if len(message) > 600:
        message = message[:597] + "..."
    print(f"dm4d {command}: error [{err.code}]: {message}", file=sys.stderr)
    return 2


def resolve_result(text: str) -> Path:
    """The result file named by RESULT: a USD file, a job folder (``export/result.usdc``)
    or a folder with ``result.usdc``."""
    p = Path(text)
    if p.is_dir():
        for cand in (p / "export" / "result.usdc", p / "result.usdc"):
            if cand.is_file():
                return cand
        raise CliError(
            "missing_result",
            f"{p} is a folder without export/result.usdc or result.usdc "
            "(has the job's export stage finished?)",
        )
    if not p.exists():
        raise CliError("missing_result", f"{p} does not exist")
    if p.suffix.lower() not in USD_SUFFIXES:
        raise CliError(
            "invalid_result", f"{p} is not a USD result file (expected {', '.join(USD_SUFFIXES)})"
        )
    return p


def parse_frames(spec: str, n_frames: int) -> list[int]:
    """``"0,3,5"``, ``"0-10"`` (inclusive), ``"2-"`` (to the end), ``"all"`` -> time codes,
    in the given order without repeats; each must lie in [0, n_frames)."""
    spec = spec.strip()
    if spec in ("", "all"):
        return list(range(n_frames))
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:
                a, b = part.split("-", 1)
                lo, hi = int(a), (int(b) if b.strip() else n_frames - 1)
                if hi < lo:
                    raise CliError("bad_frames", f"range {part!r} runs backwards")
                chosen = list(range(lo, hi + 1))
            else:
                chosen = [int(part)]
        except ValueError:
            raise CliError(
                "bad_frames", f"--frames must look like 0,3,5 or 0-10, got {spec!r}"
            ) from None
        for t in chosen:
            if not 0 <= t < n_frames:
                raise CliError(
                    "bad_frames",
                    f"frame {t} is out of range: the result has frames 0-{n_frames - 1}",
                )
            if t not in out:
                out.append(t)
    return out


def _resolution(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 8 <= value <= 4096:
        raise argparse.ArgumentTypeError(f"expected a side length in [8, 4096], got {value}")
    return value


def _angle(lo: float, hi: float):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected a number of degrees, got {text!r}"
            ) from None
        if not lo < value < hi:
            raise argparse.ArgumentTypeError(f"expected degrees in ({lo}, {hi}), got {value}")
        return value

    return parse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "render",
        help="render a result from any orbit camera (PNG per frame)",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("result", metavar="RESULT", help="result.usdc/.usdz, or a job folder")
    p.add_argument(
        "--azimuth", type=_angle(-1e6, 1e6), default=None, metavar="A",
        help="camera azimuth in degrees (default 0 = on +Z, the reference view; 90 = on +X)",
    )  # fmt: skip
    p.add_argument(
        "--elevation", type=_angle(-90, 90), default=None, metavar="E",
        help="camera elevation in degrees, in (-90, 90) (default 0; positive = from above)",
    )  # fmt: skip
    p.add_argument(
        "--input-view", action="store_true",
        help="render through the input video's camera at the input's resolution (not with "
        "--azimuth, --elevation or --res)",
    )  # fmt: skip
    p.add_argument(
        "--frames", default="all", metavar="LIST",
        help="frames to render: 0,3,5 or 0-10 or 0-3,8 or all (default)",
    )  # fmt: skip
    p.add_argument(
        "--res", type=_resolution, default=None, metavar="R",
        help="image side in pixels (square, default 512)",
    )  # fmt: skip
    p.add_argument("--mesh", action="store_true", help="also render the mesh (mesh_%%04d.png)")
    p.add_argument(
        "--alpha", action="store_true",
        help="write RGBA PNGs (straight alpha, transparent background) instead of RGB on white",
    )  # fmt: skip
    p.add_argument(
        "--backend", choices=BACKENDS, default="auto",
        help="Gaussian renderer: auto (cuda with gsplat, else the CPU rasterizer), cpu, "
        "reference (pure torch, slow), cuda",
    )  # fmt: skip
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    try:
        return _render(args)
    except CliError as err:
        return fail("render", err)


def _render(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from pipeline.conventions.cameras import DEFAULT_DISTANCE, DEFAULT_FOV_Y_DEG, OrbitCamera
    from pipeline.export import ExportError, frame_gaussians, open_usd, write_png
    from pipeline.render import RenderError, render
    from pipeline.structures import Gaussians

    orbit_args = [a for a in ("azimuth", "elevation", "res") if getattr(args, a) is not None]
    if args.input_view and orbit_args:
        raise CliError(
            "bad_options",
            f"--input-view takes the input camera; it cannot be combined with --{orbit_args[0]}",
        )
    path = resolve_result(args.result)
    try:
        n = open_usd(path).n_frames or 0
        frames = parse_frames(args.frames, n)
        stream = open_usd(path, frames)
    except ExportError as exc:
        raise CliError("invalid_result", str(exc)) from exc
    static = stream.static
    cam: Any
    if args.input_view:
        cam = static.input_camera
        if cam is None:
            raise CliError(
                "no_input_camera",
                f"{path} has no input camera (/Result/InputCamera); results exported before "
                "it existed need their export stage re-run",
            )
        view = f"input view {cam.width}x{cam.height}px"
    else:
        az, el, res = args.azimuth or 0.0, args.elevation or 0.0, args.res or 512
        cam = OrbitCamera(float(az), float(el), DEFAULT_DISTANCE, DEFAULT_FOV_Y_DEG, res, res)
        view = f"azimuth {az:g}, elevation {el:g}, {res}px"
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError("bad_out", f"--out {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    background = None if args.alpha else (1.0, 1.0, 1.0)
    written = 0
    try:
        for t, frame in zip(frames, stream.checked()):
            g = frame_gaussians(static, frame)
            if args.backend == "cuda":  # gsplat takes CUDA tensors
                g = Gaussians(*(getattr(g, f.name).cuda() for f in dataclasses.fields(g)))
            with torch.no_grad():
                o = render(g, cam, background=background, backend=args.backend)
            img = o.rgb.cpu().numpy()
            if args.alpha:  # premultiplied over nothing -> straight alpha
                a = o.alpha.cpu().numpy()
                img = np.dstack([img / np.maximum(a, 1e-8), a])
            write_png(np.clip(img, 0, 1), out / f"frame_{t:04d}.png")
            written += 1
            if args.mesh:
                from pipeline.synthetic.raster import composite_on_white, render_mesh

                rgba = render_mesh(frame.verts, static.faces, static.vert_colors, cam)
                mesh_img = rgba if args.alpha else composite_on_white(rgba)
                write_png(np.clip(mesh_img, 0, 1), out / f"mesh_{t:04d}.png")
                written += 1
    except ExportError as exc:
        raise CliError("invalid_result", str(exc)) from exc
    except (RenderError, RuntimeError) as exc:  # e.g. --backend cuda without CUDA
        raise CliError("render_failed", str(exc)) from exc
    print(f"wrote {written} PNGs of {len(frames)} frame(s) to {out} ({view}, from {path})")
    return 0

"""``dm4d synth NAME --out DIR``: render a synthetic 4D scene into a test dataset."""

from __future__ import annotations

import argparse
import logging

# Kept literal so that ``dm4d --help`` does not import torch; a test checks it equals
# pipeline.synthetic.SCENES.
SCENE_NAMES = ("bend", "limb", "twist", "touching", "swing", "turn", "htwist", "wave")

_DESCRIPTION = """\
Render one of the procedural 4D scenes (known geometry and motion) into a dataset folder:
a reference video, four test views, the ground-truth meshes of every frame and the cameras.

scenes:
  bend      a capsule bending smoothly into an arc (non-rigid, rotation varies along it)
  limb      two rigid segments with an elbow (articulated; blend zone at the joint)
  twist     a flat bar twisting 180 deg about its axis (linear blend skinning collapses)
  touching  a split ring whose tips are 0.02 apart in space but ~1.7 apart on the surface
            (Euclidean neighbours go wrong)
  swing     two legs hanging from a bridge swing towards / away from the camera in
            opposite phase; one passes in front of the other (occlusion)
  turn      an asymmetric bent tube turning rigidly +-60 deg about the vertical axis
            (sides hidden in the first frame come into view)
  htwist    a flat bar along X twisting 180 deg about the horizontal X axis (the faces
            turn away from the camera)
"""

_EPILOG = """\
output layout (DIR):
  ref.mp4                       reference view (azimuth 0, elevation 0) composited on
                                white, H.264 yuv420p at --fps
  ref_rgba/frame_0000.png ...   the reference frames as RGBA PNGs (straight alpha)
  views/az090_el00/frame_*.png  test views, RGBA PNGs (azimuth, elevation in degrees)
  views/az180_el00/frame_*.png
  views/az270_el00/frame_*.png
  views/az045_el30/frame_*.png
  gt_meshes.npz                 verts [T,V,3] float32, faces [F,3] int64,
                                vert_colors [V,3] float32, times [T] float32
  cameras.json                  scene, seed, fps, times, and per view: folder, azimuth,
                                elevation, distance, fov, width, height, viewmat, K

Frame i of T is at time tau = i / (T - 1). Every file is byte-identical for the same
arguments (same machine and library versions). See docs/synthetic.md.

example:
  dm4d synth twist --out out/twist --frames 16 --res 256
"""


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _frames(text: str) -> int:
    value = _positive_int(text)
    if value > 10000:
        raise argparse.ArgumentTypeError(f"expected at most 10000 frames, got {value}")
    return value


def _resolution(text: str) -> int:
    value = _positive_int(text)
    if not 16 <= value <= 4096 or value % 2:
        raise argparse.ArgumentTypeError(
            f"expected an even side length in [16, 4096] (H.264 needs even sizes), got {value}"
        )
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


def _fps(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not 0 < value <= 1000:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1000], got {text}")
    return value


def _supersample(text: str) -> int:
    value = _positive_int(text)
    if value > 8:
        raise argparse.ArgumentTypeError(f"expected 1..8 samples per pixel side, got {value}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "synth",
        help="render a synthetic 4D scene (known motion) into a test dataset",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("name", metavar="NAME", choices=SCENE_NAMES, help="scene: %(choices)s")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.add_argument(
        "--frames",
        type=_frames,
        default=16,
        metavar="T",
        help="number of frames T, at tau = i / (T - 1) (default: %(default)s)",
    )
    p.add_argument(
        "--res",
        type=_resolution,
        default=256,
        metavar="R",
        help="image side in pixels, even, 16..4096 (default: %(default)s)",
    )
    p.add_argument(
        "--seed",
        type=_seed,
        default=0,
        metavar="S",
        help="varies colours and the motion amplitude (+-5%%) only (default: %(default)s)",
    )
    p.add_argument(
        "--fps",
        type=_fps,
        default=12.0,
        metavar="F",
        help="frame rate of ref.mp4 (default: %(default)s)",
    )
    p.add_argument(
        "--supersample",
        type=_supersample,
        default=3,
        metavar="N",
        help="anti-aliasing: N x N samples per pixel (default: %(default)s)",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from pipeline.synthetic import get_scene, write_dataset

    log = logging.getLogger("dm4d.synth")
    scene = get_scene(args.name, seed=args.seed)
    log.info(
        "scene %s (seed %d): %d vertices, %d faces",
        args.name,
        args.seed,
        scene.rest_mesh.n_verts,
        scene.rest_mesh.n_faces,
    )
    result = write_dataset(
        scene,
        args.out,
        n_frames=args.frames,
        resolution=args.res,
        fps=args.fps,
        supersample=args.supersample,
    )
    print(
        f"{args.name}: {result.n_frames} frames x 5 views at {result.resolution}px, "
        f"{len(result.files)} files in {result.out_dir} ({result.seconds:.1f} s)"
    )
    return 0

"""``dm4d inspect RESULT [--json]``: what a result file holds, and whether it is valid."""

from __future__ import annotations

import argparse
import json
from typing import Any

from pipeline.cli.render import CliError, fail, resolve_result

_DESCRIPTION = """\
Print what a dm4d result holds: frames, fps and time range, vertex / face / Gaussian
counts, the bounding box over all frames, the material, the input camera (the input
video's framing: image size, focal lengths, principal point, position and viewing
direction), the provenance recorded when it was written (job
id, code version, input file and its sha256, the configuration) and the result of the
checks (OpenUSD's UsdValidation validators plus dm4d's own layout checks: array lengths at
every time sample, finite values, unit quaternions, Gaussians on their bound faces, ...).

RESULT is a result file (.usdc, .usd or .usdz), a job folder (its export/result.usdc is
used) or a folder holding result.usdc.
"""

_EPILOG = """\
--json prints one JSON object: path, size_bytes, frames, fps, start_time_code,
  end_time_code, duration_s, vertices, faces, gaussians, sh_degree, bounds [[min xyz],
  [max xyz]] (mesh), splat_bounds (centres +- 3 sigma), up_axis, meters_per_unit,
  format_version, face_frame, guide_points, thumbnail, material (bound material path or
  null), input_camera (null, or {width, height, fx, fy, cx, cy, fov_x_deg, fov_y_deg,
  position, forward, K, viewmat}), provenance, and validation
  {checked, valid, errors: [...], warnings: [...]}.

exit codes: 0 valid, 1 the checks found errors (listed), 2 RESULT missing, unreadable or
not a dm4d result (one line on stderr).

examples:
  dm4d inspect out/result.usdc
  dm4d inspect jobs/clip --json | jq .gaussians
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "inspect",
        help="print frames, counts, bounds, provenance and validity of a result",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("result", metavar="RESULT", help="result.usdc/.usdz, or a job folder")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument(
        "--no-validate", action="store_true",
        help="skip the checks (they read every frame; quick look at a big file)",
    )  # fmt: skip
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    try:
        return _inspect(args)
    except CliError as err:
        return fail("inspect", err)


def _inspect(args: argparse.Namespace) -> int:
    from pipeline.export import ExportError, describe_usd, validate_usd

    path = resolve_result(args.result)
    try:
        info = describe_usd(path)
    except ExportError as exc:
        raise CliError("invalid_result", str(exc)) from exc
    validation: dict[str, Any] = {"checked": not args.no_validate, "valid": None}
    if not args.no_validate:
        problems = validate_usd(path)
        errors = [str(p) for p in problems if p.severity == "error"]
        validation.update(
            valid=not errors,
            errors=errors,
            warnings=[str(p) for p in problems if p.severity == "warning"],
        )
    info["validation"] = validation
    if args.json:
        print(json.dumps(info, indent=2, sort_keys=True))
    else:
        print(format_info(info))
    return 1 if validation["valid"] is False else 0


def _box(b: list[list[float]] | None) -> str:
    if not b:
        return "-"
    lo, hi = b
    size = [h - lo_ for lo_, h in zip(lo, hi)]
    fmt = ", ".join
    return (
        f"[{fmt(f'{x:.4f}' for x in lo)}] .. [{fmt(f'{x:.4f}' for x in hi)}]"
        f"  (size {fmt(f'{x:.4f}' for x in size)})"
    )


def _camera(c: dict[str, Any] | None) -> str:
    if not c:
        return "none (no input camera recorded)"
    pos = ", ".join(f"{x:.4f}" for x in c["position"])
    fwd = ", ".join(f"{x:.4f}" for x in c["forward"])
    return (
        f"input view {c['width']}x{c['height']} px, f {c['fx']:.2f}/{c['fy']:.2f} px, "
        f"principal point ({c['cx']:.2f}, {c['cy']:.2f}), fov {c['fov_x_deg']:.2f} x "
        f"{c['fov_y_deg']:.2f} deg, at [{pos}] looking [{fwd}]"
    )


def format_info(info: dict[str, Any]) -> str:
    """The human-readable report of ``dm4d inspect``."""
    prov = info.get("provenance") or {}
    inp = prov.get("input") or {}
    val = info["validation"]
    lines = [
        f"result:      {info['path']} ({info['size_bytes'] / 1e6:.2f} MB)",
        f"frames:      {info['frames']} at {info['fps']:g} fps "
        f"(time codes {info['start_time_code']:g}-{info['end_time_code']:g}, "
        f"{info['duration_s']:.3f} s)",
        f"vertices:    {info['vertices']}",
        f"faces:       {info['faces']}",
        f"gaussians:   {info['gaussians']} (SH degree {info['sh_degree']})",
        f"bounds:      {_box(info['bounds'])}",
        f"splats:      {_box(info['splat_bounds'])}",
        f"stage:       up axis {info['up_axis']}, {info['meters_per_unit']:g} m per unit, "
        f"format version {info['format_version']}, thumbnail {info['thumbnail'] or 'none'}"
        + (", guide points" if info["guide_points"] else ""),
        f"face frame:  {info['face_frame']}",
        f"material:    {info.get('material') or 'none'}",
        f"camera:      {_camera(info.get('input_camera'))}",
        f"job id:      {prov.get('job_id', '-')}",
        f"code:        {prov.get('code_version', '-')}",
        f"input:       {inp.get('name', '-')} (sha256 {inp.get('sha256') or '-'})",
    ]
    cfg = prov.get("config")
    if isinstance(cfg, dict):
        lines.append(f"preset:      {cfg.get('preset', '-')} (seed {cfg.get('seed', '-')})")
    extra = sorted(k for k in prov if k not in ("job_id", "code_version", "input", "config"))
    if extra:
        lines.append(f"provenance:  also {', '.join(extra)} (see --json)")
    if not val["checked"]:
        lines.append("validation:  not checked (--no-validate)")
    elif val["valid"]:
        lines.append(f"validation:  valid (0 errors, {len(val['warnings'])} warnings)")
    else:
        lines.append(f"validation:  INVALID ({len(val['errors'])} errors)")
    for kind in ("errors", "warnings"):
        for msg in val.get(kind, [])[:20]:
            lines.append(f"  {msg}")
    return "\n".join(lines)

"""Validating OpenUSD result files: OpenUSD's own validators plus dm4d's layout checks
(:mod:`pipeline.export.usd.checks`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pipeline.export.errors import Problem
from pipeline.export.usd.checks import _check_stage, _Checks


def _usd_validators(path: Path, *, package: bool = False, stage: Any = None) -> list[Problem]:
    """Run OpenUSD's registered validators (UsdValidation) on the stage at ``path``."""
    from pxr import Usd, UsdValidation

    if stage is None:
        stage = Usd.Stage.Open(str(path))
    registry = UsdValidation.ValidationRegistry()
    validators = [
        v
        for v in registry.GetOrLoadAllValidators()
        if package or "UsdzValidators" not in v.GetMetadata().GetKeywords()
    ]
    out = []
    for err in UsdValidation.ValidationContext(validators).Validate(stage):
        kind = err.GetType()
        sev: Literal["error", "warning"]
        if kind == UsdValidation.ValidationErrorType.Error:
            sev = "error"
        elif kind == UsdValidation.ValidationErrorType.Warn:
            sev = "warning"
        else:
            continue
        sites = [
            str(s.GetProperty().GetPath() if s.IsProperty() else s.GetPrim().GetPath())
            for s in err.GetSites()
            if s.IsValid() and (s.IsProperty() or s.IsPrim())
        ]
        out.append(Problem(sev, err.GetName(), err.GetMessage(), ", ".join(sites), "usdValidation"))
    return out


def validate_usd(
    path: str | Path, *, usd_validators: bool = True, check_binding: bool = True
) -> list[Problem]:
    """Check a result file: OpenUSD's validators plus our layout checks.

    Ours: stage metadata (default prim, kind, Y up, metres, fps, time range), triangle
    topology, array lengths at every time sample (points == V, every splat array == N),
    finite values, unit quaternions, positive scales, time-sample counts == T at 0..T-1,
    extents that hold their points, per-face offsets/counts that match the binding, and
    (``check_binding``) Gaussian centres that equal the barycentric combination of the mesh
    points at every frame. Returns every problem found (empty = clean).
    """
    from pxr import Tf, Usd

    path = Path(path)
    c = _Checks()
    if not path.is_file():
        c.error("missing", f"no file at {path}")
        return c.problems
    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as exc:
        c.error("unreadable", f"USD could not open {path}: {str(exc).strip()[:500]}")
        return c.problems
    if stage is None:
        c.error("unreadable", f"USD could not open {path}")
        return c.problems
    try:
        _check_stage(stage, c, check_binding)
    except Tf.ErrorException as exc:  # e.g. a truncated file fails when values are read
        c.error("unreadable", f"reading values failed: {str(exc).strip()[:500]}")
    if usd_validators:
        c.problems.extend(_usd_validators(path, package=path.suffix == ".usdz", stage=stage))
    return c.problems

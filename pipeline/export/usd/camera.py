"""The input camera as a ``UsdGeom.Camera`` (``/Result/InputCamera``) and back.

A :class:`~pipeline.conventions.PinholeCamera` (OpenCV axes: x right, y down, z forward;
K in pixels) becomes a USD camera (x right, y up, looking down -Z) with

- ``xformOp:transform`` = camera-to-world with the y and z axes flipped;
- ``focalLength`` f and ``horizontalAperture = W f / fx``, ``verticalAperture = H f / fy``
  (so the film is the image: one pixel is ``horizontalAperture / W`` wide), with f chosen
  so that the film is :data:`FILM_WIDTH` wide (36 mm: USD's lens units are tenths of a
  scene unit, here decimetres);
- ``horizontalApertureOffset = (W/2 - cx) · horizontalAperture / W`` and
  ``verticalApertureOffset = (cy - H/2) · verticalAperture / H`` (USD's film offsets point
  along +x and +y up; the image's v grows downwards);
- the image size as ``dm4d:imageWidth`` / ``dm4d:imageHeight`` (ints; USD cameras have no
  pixel size), ``clippingRange`` (0.01, 100).

Projecting through USD's own frustum (``GfCamera``) gives the pixels of ``K``/``viewmat``
(tested to 1e-6 px).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.conventions.cameras import PinholeCamera
from pipeline.export.errors import ExportError
from pipeline.export.usd import layout

FILM_WIDTH = 0.36  # tenths of a metre: a 36 mm wide film at metersPerUnit = 1
CLIPPING_RANGE = (0.01, 100.0)


def write_input_camera(stage: Any, cam: PinholeCamera, path: str = layout.INPUT_CAMERA_PATH):
    """Define the ``UsdGeom.Camera`` of ``cam`` at ``path`` on ``stage``."""
    from pxr import Gf, Sdf, UsdGeom

    if not isinstance(cam, PinholeCamera):
        raise ExportError(f"cam must be a PinholeCamera, got {type(cam).__name__}")
    W, H = cam.width, cam.height
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    h_ap = FILM_WIDTH
    f = h_ap * fx / W
    v_ap = H * f / fy
    usd_cam = UsdGeom.Camera.Define(stage, path)
    usd_cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    usd_cam.CreateFocalLengthAttr(float(f))
    usd_cam.CreateHorizontalApertureAttr(float(h_ap))
    usd_cam.CreateVerticalApertureAttr(float(v_ap))
    usd_cam.CreateHorizontalApertureOffsetAttr(float((W / 2 - cx) * h_ap / W))
    usd_cam.CreateVerticalApertureOffsetAttr(float((cy - H / 2) * v_ap / H))
    usd_cam.CreateClippingRangeAttr(Gf.Vec2f(*CLIPPING_RANGE))
    # USD matrices act on row vectors: the transpose of ours
    usd_cam.AddTransformOp().Set(Gf.Matrix4d(cam.c2w_gl.T.tolist()))
    prim = usd_cam.GetPrim()
    for name, value in ((layout.ATTR_IMAGE_WIDTH, W), (layout.ATTR_IMAGE_HEIGHT, H)):
        attr = prim.CreateAttribute(name, Sdf.ValueTypeNames.Int, True, Sdf.VariabilityUniform)
        attr.Set(int(value))
    prim.GetAttribute(layout.ATTR_IMAGE_WIDTH).SetDocumentation(
        "width in pixels of the input video's frames this camera reproduces"
    )
    return usd_cam


def read_input_camera(stage: Any, path: str = layout.INPUT_CAMERA_PATH) -> PinholeCamera | None:
    """The camera written by :func:`write_input_camera`, or None when there is none."""
    from pxr import Usd, UsdGeom

    prim = stage.GetPrimAtPath(path)
    if not prim:
        return None
    if not prim.IsA(UsdGeom.Camera):
        raise ExportError(f"{path} must be a Camera, got type {prim.GetTypeName()!r}")
    cam = UsdGeom.Camera(prim)
    W = prim.GetAttribute(layout.ATTR_IMAGE_WIDTH).Get()
    H = prim.GetAttribute(layout.ATTR_IMAGE_HEIGHT).Get()
    if not (isinstance(W, int) and isinstance(H, int) and W > 0 and H > 0):
        raise ExportError(
            f"{path} needs positive int {layout.ATTR_IMAGE_WIDTH}/{layout.ATTR_IMAGE_HEIGHT}, "
            f"got {W!r}/{H!r}"
        )
    f = cam.GetFocalLengthAttr().Get()
    h_ap, v_ap = cam.GetHorizontalApertureAttr().Get(), cam.GetVerticalApertureAttr().Get()
    h_off = cam.GetHorizontalApertureOffsetAttr().Get()
    v_off = cam.GetVerticalApertureOffsetAttr().Get()
    if (
        not all(x is not None and np.isfinite(x) for x in (f, h_ap, v_ap, h_off, v_off))
        or min(f, h_ap, v_ap) <= 0
    ):
        raise ExportError(f"{path}: focalLength and apertures must be positive and finite")
    fx, fy = W * f / h_ap, H * f / v_ap
    cx, cy = W / 2 - h_off * W / h_ap, H / 2 + v_off * H / v_ap
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    xf = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    try:
        return PinholeCamera.from_c2w_gl(np.array(xf, dtype=np.float64).T, K, W, H)
    except ValueError as exc:
        raise ExportError(f"{path} is not a valid camera: {exc}") from exc

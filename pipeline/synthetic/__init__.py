"""Synthetic 4D scenes with known motion, a small mesh rasterizer and a dataset writer.

Owns: procedural scenes (``bend``, ``limb``, ``twist``, ``touching``) with fixed topology,
known per-frame vertices and an analytic local rigid deformation field (``scenes``); the
tube meshes and colours they are built from (``primitives``); an independent z-buffer
triangle rasterizer with Lambert + ambient shading and supersampling (``raster``, Numba fast
path + numpy reference twin); byte-deterministic PNG/mp4/npz/JSON writers (``files``); and
the ``dm4d synth`` dataset layout (``dataset``). See docs/synthetic.md.

Import direction: this package sits in the layer above ``geometry``; it imports
``pipeline.structures``, ``pipeline.conventions`` and ``pipeline.geometry`` only, never
``render``, ``deform`` or anything higher. Root exception: ``SyntheticError``.
"""

from pipeline.synthetic.dataset import TEST_VIEWS, DatasetResult, view_cameras, write_dataset
from pipeline.synthetic.errors import SyntheticError
from pipeline.synthetic.raster import (
    Fragments,
    composite_on_white,
    rasterize,
    rasterize_reference,
    render_mesh,
    shade,
)
from pipeline.synthetic.scenes import (
    SCENES,
    BendScene,
    LimbScene,
    SyntheticScene,
    TouchingScene,
    TwistScene,
    get_scene,
)

__all__ = [
    "SCENES",
    "TEST_VIEWS",
    "BendScene",
    "DatasetResult",
    "Fragments",
    "LimbScene",
    "SyntheticError",
    "SyntheticScene",
    "TouchingScene",
    "TwistScene",
    "composite_on_white",
    "get_scene",
    "rasterize",
    "rasterize_reference",
    "render_mesh",
    "shade",
    "view_cameras",
    "write_dataset",
]

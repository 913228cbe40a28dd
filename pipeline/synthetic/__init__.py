"""Synthetic 4D scenes with known motion, a small mesh rasterizer and a dataset writer.

Owns: procedural scenes (``bend``, ``limb``, ``twist``, ``touching``, ``swing``, ``turn``,
``htwist``) with fixed topology, known per-frame vertices and an analytic local rigid
deformation field (``scenes``); the tube meshes and colours they are built from
(``primitives``); an independent z-buffer triangle rasterizer with Lambert + ambient shading
and supersampling (``raster``, Numba fast path + numpy reference twin); ground-truth 2D
surface tracks with visibility (``tracks``); byte-deterministic PNG/mp4/npz/JSON writers
(``files``); and the ``dm4d synth`` dataset layout (``dataset``). See docs/synthetic.md.

Import direction: this package sits in the layer above ``geometry``; it imports
``pipeline.structures``, ``pipeline.conventions`` and ``pipeline.geometry`` only, never
``render``, ``deform`` or anything higher. Root exception: ``SyntheticError``.
"""

from pipeline.synthetic.composite import (
    BACKGROUND_CLIPS,
    CompositeClip,
    composite_clip,
    packaged_clip_path,
    read_clip,
)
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
    HTwistScene,
    LimbScene,
    SwingScene,
    SyntheticScene,
    TouchingScene,
    TurnScene,
    TwistScene,
    get_scene,
)
from pipeline.synthetic.tracks import SurfaceTracks, seed_grid, surface_tracks

__all__ = [
    "BACKGROUND_CLIPS",
    "SCENES",
    "TEST_VIEWS",
    "BendScene",
    "CompositeClip",
    "DatasetResult",
    "Fragments",
    "HTwistScene",
    "LimbScene",
    "SurfaceTracks",
    "SwingScene",
    "SyntheticError",
    "SyntheticScene",
    "TouchingScene",
    "TurnScene",
    "TwistScene",
    "composite_clip",
    "composite_on_white",
    "get_scene",
    "packaged_clip_path",
    "rasterize",
    "rasterize_reference",
    "read_clip",
    "render_mesh",
    "seed_grid",
    "shade",
    "surface_tracks",
    "view_cameras",
    "write_dataset",
]

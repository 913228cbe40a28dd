"""Import a dm4d ``result.usdc`` into Blender and report what arrived, as JSON.

Checks what docs/results.md promises Blender users: the mesh with its Mesh Sequence Cache
(the animation), the vertex-colour material (UsdPreviewSurface -> Principled BSDF with a
Color Attribute node) and the input camera (``/Result/InputCamera`` -> a camera object
with the input video's field of view and lens shift).

Run with Blender 5 (or the ``bpy`` wheel, ``pip install bpy``, 374 MB, Python 3.11)::

    blender -b -P bench/blender_import_check.py -- out/result.usdc [--render F.png --size WxH]
    python bench/blender_import_check.py out/result.usdc [...]    # with the bpy wheel

``--render`` also renders frame 0 through the imported camera with Cycles (CPU, 16
samples, transparent film) at ``--size`` (the input video's size: ``dm4d inspect``), for
comparing with ``dm4d render --input-view --mesh --alpha``. The report is printed as one
JSON line after the marker ``dm4d-blender:`` (Blender prints its own lines too).
``tests/test_cli_render_input_view.py::test_blender_imports_material_and_camera`` runs it
(slow; DM4D_BPY_PYTHON = a Python with the bpy wheel). Output: docs/results.md.
"""

from __future__ import annotations

import json
import sys


def main(path: str) -> dict:
    import bpy  # only inside Blender or with the bpy wheel

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=path, import_materials=True, import_cameras=True)
    scene = bpy.context.scene
    report: dict = {"frame_start": scene.frame_start, "frame_end": scene.frame_end}
    report["fps"] = scene.render.fps / scene.render.fps_base
    meshes = [o for o in scene.objects if o.type == "MESH"]
    cams = [o for o in scene.objects if o.type == "CAMERA"]
    report["meshes"] = [
        {
            "name": o.name,
            "vertices": len(o.data.vertices),
            "materials": [m.name for m in o.data.materials if m],
            "color_attributes": [a.name for a in o.data.color_attributes],
            "modifiers": [m.type for m in o.modifiers],
            "material_nodes": sorted(
                {
                    n.bl_idname
                    for m in o.data.materials
                    if m and m.use_nodes
                    for n in m.node_tree.nodes
                }  # fmt: skip
            ),
        }
        for o in meshes
    ]
    report["cameras"] = [
        {
            "name": o.name,
            "lens_mm": o.data.lens,
            "sensor_width_mm": o.data.sensor_width,
            "shift_x": o.data.shift_x,
            "shift_y": o.data.shift_y,
            "location": list(o.matrix_world.translation),
        }
        for o in cams
    ]
    if meshes:  # the animation plays: the first vertex moves between the first and last frame
        o = meshes[0]
        deps = bpy.context.evaluated_depsgraph_get()
        pos = []
        for f in (scene.frame_start, scene.frame_end):
            scene.frame_set(f)
            pos.append(list(o.evaluated_get(deps).data.vertices[0].co))
        report["first_vertex_at_start_end"] = pos
    return report


def render_frame0(png: str, width: int, height: int) -> None:
    """Frame 0 through the imported camera: Cycles on the CPU, alpha in the PNG."""
    import bpy

    scene = bpy.context.scene
    scene.camera = next(o for o in scene.objects if o.type == "CAMERA")
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 16
    scene.render.film_transparent = True
    scene.render.filter_size = 0.01  # no pixel filter: hard silhouettes, like ours
    scene.frame_set(scene.frame_start)
    scene.render.filepath = png
    bpy.ops.render.render(write_still=True)


if __name__ == "__main__":
    import argparse

    argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    ap = argparse.ArgumentParser(prog="blender_import_check.py")
    ap.add_argument("result")
    ap.add_argument("--render", metavar="PNG")
    ap.add_argument("--size", metavar="WxH")
    args = ap.parse_args(argv)
    report = main(args.result)
    if args.render:
        if not args.size:
            ap.error("--render needs --size WxH")
        w, h = (int(v) for v in args.size.lower().split("x"))
        render_frame0(args.render, w, h)
        report["render"] = args.render
    print("dm4d-blender: " + json.dumps(report))

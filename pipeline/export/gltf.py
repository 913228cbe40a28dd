"""glTF 2.0 binary (``.glb``) of the animated mesh, and per-frame OBJ/PLY sequences.

The GLB holds one node with one triangle mesh: frame 0 is the base (POSITION, NORMAL,
COLOR_0), frame k >= 1 is morph target k - 1 (POSITION and NORMAL deltas from frame 0),
and one animation drives the node's morph weights: at time k / fps the weights are the
one-hot vector of target k - 1 (all zero at frame 0). With LINEAR interpolation the
player blends neighbouring frames, i.e. lerps the vertices; STEP holds each frame. This
plays in three.js (GLTFLoader + AnimationMixer) and imports into Blender as shape keys
with an action. The material is unlit white (KHR_materials_unlit) times the vertex
colours, so the baked colours show as they are.

With an input camera (:attr:`ResultStatic.input_camera`) a second node ``InputCamera``
holds a perspective glTF camera at that pose (:func:`gltf_camera`). glTF cameras have no
principal-point offset, so the camera is widened to be symmetric about the principal point:
rendering it at ``extras.dm4d.renderSize`` and cutting the ``width`` x ``height`` window at
``extras.dm4d.cropOrigin`` gives the input frame exactly (the plain render is the input
frame only when the crop was centred); ``extras.dm4d`` also carries K and the image size.

Gaussians are not part of glTF core; the GLB carries the mesh only.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from pipeline import fileio
from pipeline.conventions.cameras import PinholeCamera
from pipeline.export.errors import ExportError
from pipeline.export.result import (
    AnimatedResult,
    FrameStream,
    ResultFrame,
    ResultStatic,
    as_frame_stream,
    bounds,
    srgb_to_linear,
)
from pipeline.geometry.mesh_ops import vertex_normals

log = logging.getLogger(__name__)


def _normals(verts: np.ndarray, faces_t: torch.Tensor) -> np.ndarray:
    return vertex_normals(torch.from_numpy(verts), faces_t).numpy().astype(np.float32)


class _Blob:
    """Binary chunk builder: one bufferView per array, 4-byte aligned."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.size = 0
        self.views: list[tuple[int, int, int | None]] = []  # offset, length, target

    def add(self, arr: np.ndarray, target: int | None = None) -> int:
        data = np.ascontiguousarray(arr).tobytes()
        self.views.append((self.size, len(data), target))
        self.parts.append(data)
        self.size += len(data)
        pad = (-self.size) % 4
        if pad:
            self.parts.append(b"\0" * pad)
            self.size += pad
        return len(self.views) - 1


CAMERA_ZNEAR, CAMERA_ZFAR = 0.01, 100.0


def gltf_camera(cam: PinholeCamera) -> tuple[dict, list[float], dict]:
    """``(perspective, node matrix, extras)`` of the glTF camera for ``cam``: the
    perspective (yfov, aspectRatio, znear, zfar) of the image widened to
    ``renderSize`` = (2 max(cx, W - cx), 2 max(cy, H - cy)) so the principal point is its
    centre, the column-major camera-to-world matrix (glTF camera axes), and the recipe."""
    if not isinstance(cam, PinholeCamera):
        raise ExportError(f"cam must be a PinholeCamera, got {type(cam).__name__}")
    W, H = cam.width, cam.height
    fx, fy, cx, cy = (float(v) for v in (cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]))
    rw, rh = 2 * max(cx, W - cx), 2 * max(cy, H - cy)
    persp = {
        "yfov": float(2 * np.arctan(0.5 * rh / fy)),
        "aspectRatio": float((rw / fx) / (rh / fy)),
        "znear": CAMERA_ZNEAR,
        "zfar": CAMERA_ZFAR,
    }
    matrix = [float(x) for x in cam.c2w_gl.flatten(order="F")]
    extras = {
        "width": W,
        "height": H,
        "K": cam.K.tolist(),
        "renderSize": [rw, rh],
        "cropOrigin": [rw / 2 - cx, rh / 2 - cy],
    }
    return persp, matrix, extras


@dataclass(frozen=True)
class WrittenGlb:
    path: Path
    n_frames: int
    n_targets: int
    size_bytes: int


def write_glb(
    source: AnimatedResult | FrameStream,
    path: str | Path,
    *,
    interpolation: Literal["LINEAR", "STEP"] = "LINEAR",
    unlit: bool = True,
) -> WrittenGlb:
    """Write the animated mesh as a morph-target GLB (see module docstring).

    Memory grows with the output (T x V x 24 bytes of deltas), not with the Gaussians.
    Written to ``<stem>.partial.glb`` and renamed once complete.
    """
    import pygltflib as g

    stream = as_frame_stream(source)
    path = Path(path)
    if path.suffix != ".glb":
        raise ExportError(f"path must end in .glb, got {path}")
    if interpolation not in ("LINEAR", "STEP"):
        raise ExportError(f"interpolation must be 'LINEAR' or 'STEP', got {interpolation!r}")
    static = stream.static
    faces_t = torch.from_numpy(static.faces)
    blob = _Blob()
    accessors: list[g.Accessor] = []

    def accessor(arr: np.ndarray, kind: str, ctype: int, target: int | None, minmax: bool):
        view = blob.add(arr, target)
        acc = g.Accessor(bufferView=view, componentType=ctype, count=len(arr), type=kind)
        if minmax:
            box = bounds(arr)
            acc.min = [float(x) for x in box[0]]
            acc.max = [float(x) for x in box[1]]
        accessors.append(acc)
        return len(accessors) - 1

    frames: Iterator[ResultFrame] = stream.checked()
    first = next(frames)
    v0 = first.verts
    n0 = _normals(v0, faces_t)
    idx = accessor(
        static.faces.astype(np.uint32).reshape(-1), g.SCALAR, g.UNSIGNED_INT,
        g.ELEMENT_ARRAY_BUFFER, False,
    )  # fmt: skip
    attrs = g.Attributes(
        POSITION=accessor(v0, g.VEC3, g.FLOAT, g.ARRAY_BUFFER, True),
        NORMAL=accessor(n0, g.VEC3, g.FLOAT, g.ARRAY_BUFFER, False),
        COLOR_0=accessor(
            srgb_to_linear(static.vert_colors), g.VEC3, g.FLOAT, g.ARRAY_BUFFER, False
        ),
    )
    targets = []
    for frame in frames:
        dv = (frame.verts - v0).astype(np.float32)
        dn = (_normals(frame.verts, faces_t) - n0).astype(np.float32)
        targets.append(
            g.Attributes(
                POSITION=accessor(dv, g.VEC3, g.FLOAT, g.ARRAY_BUFFER, True),
                NORMAL=accessor(dn, g.VEC3, g.FLOAT, g.ARRAY_BUFFER, False),
            )
        )
    n_targets = len(targets)
    T = n_targets + 1

    material = g.Material(
        name="vertexColor",
        pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0, roughnessFactor=1.0
        ),
        doubleSided=False,
    )
    if unlit:
        material.extensions = {"KHR_materials_unlit": {}}
    names = [f"frame_{k:04d}" for k in range(1, T)]
    mesh = g.Mesh(
        name="Result",
        primitives=[
            g.Primitive(
                attributes=attrs, indices=idx, material=0, mode=g.TRIANGLES, targets=targets
            )
        ],
        weights=[0.0] * n_targets if n_targets else None,
        extras={"targetNames": names} if n_targets else {},
    )
    animations = []
    if n_targets:
        times = (np.arange(T) / static.fps).astype(np.float32)
        weights = np.zeros((T, n_targets), np.float32)
        weights[np.arange(1, T), np.arange(n_targets)] = 1.0
        t_acc = accessor(times, g.SCALAR, g.FLOAT, None, True)
        w_acc = accessor(weights.reshape(-1), g.SCALAR, g.FLOAT, None, False)
        animations.append(
            g.Animation(
                name="deformation",
                samplers=[
                    g.AnimationSampler(input=t_acc, output=w_acc, interpolation=interpolation)
                ],
                channels=[
                    g.AnimationChannel(
                        sampler=0, target=g.AnimationChannelTarget(node=0, path="weights")
                    )
                ],
            )
        )
    nodes = [g.Node(name="Result", mesh=0)]
    cameras = []
    if static.input_camera is not None:
        persp, matrix, cam_extras = gltf_camera(static.input_camera)
        cameras.append(
            g.Camera(
                name="InputCamera",
                type="perspective",
                perspective=g.Perspective(**persp),
                extras={"dm4d": cam_extras},
            )
        )
        nodes.append(g.Node(name="InputCamera", camera=0, matrix=matrix))
    gltf = g.GLTF2(
        asset=g.Asset(version="2.0", generator="dm4d pipeline.export"),
        scene=0,
        scenes=[g.Scene(nodes=list(range(len(nodes))))],
        nodes=nodes,
        cameras=cameras,
        meshes=[mesh],
        materials=[material],
        accessors=accessors,
        bufferViews=[
            g.BufferView(buffer=0, byteOffset=o, byteLength=n, target=t) for o, n, t in blob.views
        ],
        buffers=[g.Buffer(byteLength=blob.size)],
        animations=animations,
        extensionsUsed=["KHR_materials_unlit"] if unlit else [],
        extras={"fps": static.fps, "frames": T, "provenance": static.provenance},
    )
    gltf.set_binary_blob(b"".join(blob.parts))
    path.parent.mkdir(parents=True, exist_ok=True)
    with fileio.atomic_path(path) as partial:
        gltf.save_binary(str(partial))
    log.info("wrote %s: %d frames, %.1f MB", path, T, path.stat().st_size / 1e6)
    return WrittenGlb(path, T, n_targets, path.stat().st_size)


def _key(attrs, name: str) -> int:
    return attrs[name] if isinstance(attrs, dict) else getattr(attrs, name)


def _accessor_array(gltf, blob: bytes, index: int) -> np.ndarray:
    import pygltflib as g

    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    dtype = {g.FLOAT: np.float32, g.UNSIGNED_INT: np.uint32, g.UNSIGNED_SHORT: np.uint16}[
        acc.componentType
    ]
    width = {g.SCALAR: 1, g.VEC2: 2, g.VEC3: 3, g.VEC4: 4}[acc.type]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    arr = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start)
    return arr.reshape(acc.count, width) if width > 1 else arr


@dataclass(frozen=True)
class GlbAnimation:
    """What :func:`read_glb` reconstructs: every frame's vertices from base + targets."""

    faces: np.ndarray  # [F, 3]
    verts: np.ndarray  # [T, V, 3]
    colors_linear: np.ndarray  # [V, 3]
    times: np.ndarray  # [T] seconds
    weights: np.ndarray  # [T, T - 1] morph weights at each key


def read_glb(path: str | Path) -> GlbAnimation:
    """Read a GLB written by :func:`write_glb`: frame k = base + sum_j w_kj * target_j."""
    import pygltflib as g

    gltf = g.GLTF2().load_binary(str(path))
    blob = gltf.binary_blob()
    prim = gltf.meshes[0].primitives[0]
    faces = _accessor_array(gltf, blob, prim.indices).reshape(-1, 3).astype(np.int64)
    base = _accessor_array(gltf, blob, prim.attributes.POSITION).astype(np.float64)
    colors = _accessor_array(gltf, blob, prim.attributes.COLOR_0)
    # pygltflib loads morph targets as plain dicts
    deltas = [_accessor_array(gltf, blob, _key(t, "POSITION")) for t in prim.targets or []]
    if gltf.animations:
        sampler = gltf.animations[0].samplers[0]
        times = _accessor_array(gltf, blob, sampler.input)
        weights = _accessor_array(gltf, blob, sampler.output).reshape(len(times), len(deltas))
    else:
        times, weights = np.zeros(1, np.float32), np.zeros((1, 0), np.float32)
    verts = np.stack(
        [base + sum(w * d for w, d in zip(wk, deltas) if w != 0) for wk in weights]
    ).astype(np.float32)
    return GlbAnimation(faces, verts, np.array(colors), np.array(times), np.array(weights))


# --------------------------------------------------------------------------- OBJ / PLY


def _write_obj(path: Path, verts: np.ndarray, normals: np.ndarray, colors: np.ndarray, faces):
    lines = [
        "# dm4d frame (vertex colours sRGB in [0, 1] after the position)",
    ]
    vc = np.concatenate([verts, colors], 1)
    body = [
        "\n".join(lines),
        "\n".join("v {:.9g} {:.9g} {:.9g} {:.5f} {:.5f} {:.5f}".format(*r) for r in vc.tolist()),
        "\n".join("vn {:.6f} {:.6f} {:.6f}".format(*r) for r in normals.tolist()),
        "\n".join("f {0}//{0} {1}//{1} {2}//{2}".format(*r) for r in (faces + 1).tolist()),
    ]
    path.write_text("\n".join(body) + "\n")


def _write_ply(path: Path, verts: np.ndarray, normals: np.ndarray, colors: np.ndarray, faces):
    V, F = len(verts), len(faces)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment dm4d frame\n"
        f"element vertex {V}\nproperty float x\nproperty float y\nproperty float z\n"
        "property float nx\nproperty float ny\nproperty float nz\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {F}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    vdt = np.dtype([("p", "<f4", 3), ("n", "<f4", 3), ("c", "u1", 3)])
    vrec = np.empty(V, vdt)
    vrec["p"], vrec["n"] = verts, normals
    vrec["c"] = np.round(np.clip(colors, 0, 1) * 255).astype(np.uint8)
    fdt = np.dtype([("k", "u1"), ("i", "<i4", 3)])
    frec = np.empty(F, fdt)
    frec["k"], frec["i"] = 3, faces
    path.write_bytes(header.encode() + vrec.tobytes() + frec.tobytes())


def write_mesh_sequence(
    source: AnimatedResult | FrameStream,
    directory: str | Path,
    fmt: Literal["obj", "ply"] = "obj",
    *,
    stem: str = "frame",
) -> list[Path]:
    """One mesh file per frame, ``<directory>/<stem>_0000.<fmt>`` ..., with vertex normals
    and (sRGB) vertex colours. Each file is written whole, then renamed into place."""
    stream = as_frame_stream(source)
    writer = {"obj": _write_obj, "ply": _write_ply}.get(fmt)
    if writer is None:
        raise ExportError(f"fmt must be 'obj' or 'ply', got {fmt!r}")
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    static: ResultStatic = stream.static
    faces_t = torch.from_numpy(static.faces)
    paths = []
    for t, frame in enumerate(stream.checked()):
        p = out / f"{stem}_{t:04d}.{fmt}"
        with fileio.atomic_path(p) as tmp:
            writer(
                tmp, frame.verts, _normals(frame.verts, faces_t), static.vert_colors, static.faces
            )
        paths.append(p)
    return paths

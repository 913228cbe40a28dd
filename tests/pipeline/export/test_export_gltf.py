"""GLB (morph-target animation) and per-frame OBJ/PLY sequences."""

from __future__ import annotations

import numpy as np
import pygltflib
import pytest
import torch
import trimesh
from dm4d_export_examples import synthetic_result, synthetic_stream

from pipeline.export import (
    ExportError,
    read_glb,
    read_usd,
    srgb_to_linear,
    write_glb,
    write_mesh_sequence,
    write_usd,
)
from pipeline.geometry.mesh_ops import vertex_normals

T = 5


@pytest.fixture(scope="module")
def result():
    return synthetic_result(n_frames=T, fps=10.0)


@pytest.fixture(scope="module")
def glb(result, tmp_path_factory):
    return write_glb(result, tmp_path_factory.mktemp("glb") / "result.glb")


def test_glb_structure(glb):
    g = pygltflib.GLTF2().load_binary(str(glb.path))
    assert g.asset.version == "2.0"
    prim = g.meshes[0].primitives[0]
    assert prim.mode == pygltflib.TRIANGLES and len(prim.targets) == T - 1
    assert g.meshes[0].extras["targetNames"][0] == "frame_0001"
    assert (
        g.accessors[prim.attributes.POSITION].min and g.accessors[prim.targets[0]["POSITION"]].max
    )
    ch = g.animations[0].channels[0]
    assert (ch.target.node, ch.target.path) == (0, "weights")
    assert g.animations[0].samplers[0].interpolation == "LINEAR"
    assert g.extras["fps"] == 10.0 and g.extras["frames"] == T
    assert "KHR_materials_unlit" in g.extensionsUsed
    assert glb.n_targets == T - 1 and glb.size_bytes == glb.path.stat().st_size


def test_glb_poses_match_the_mesh(glb, result):
    anim = read_glb(glb.path)
    np.testing.assert_array_equal(anim.faces, result.faces)
    np.testing.assert_allclose(anim.times, np.arange(T) / 10.0, atol=1e-7)
    np.testing.assert_array_equal(anim.weights[0], 0.0)
    np.testing.assert_array_equal(anim.weights[1:], np.eye(T - 1))
    assert anim.verts.shape == result.verts.shape
    assert np.abs(anim.verts - result.verts).max() < 1e-6
    np.testing.assert_allclose(anim.colors_linear, srgb_to_linear(result.vert_colors), atol=1e-7)


def test_glb_matches_the_usd_mesh(glb, result, tmp_path):
    usd = read_usd(write_usd(result, tmp_path / "r.usdc").path)
    assert np.abs(read_glb(glb.path).verts - usd.verts).max() < 1e-6


def test_glb_target_normals_are_deltas(glb, result):
    g = pygltflib.GLTF2().load_binary(str(glb.path))
    blob = g.binary_blob()
    prim = g.meshes[0].primitives[0]

    def arr(i):
        a = g.accessors[i]
        v = g.bufferViews[a.bufferView]
        return np.frombuffer(blob, np.float32, a.count * 3, v.byteOffset).reshape(-1, 3)

    faces = torch.from_numpy(result.faces)
    n = [vertex_normals(torch.from_numpy(result.verts[t]), faces).numpy() for t in range(T)]
    np.testing.assert_allclose(arr(prim.attributes.NORMAL), n[0], atol=1e-6)
    np.testing.assert_allclose(
        arr(prim.attributes.NORMAL) + arr(prim.targets[2]["NORMAL"]), n[3], atol=1e-6
    )


def test_glb_loads_in_trimesh(glb, result):
    scene = trimesh.load(str(glb.path), process=False)
    mesh = next(iter(scene.geometry.values()))
    assert len(mesh.vertices) == result.n_verts and len(mesh.faces) == result.n_faces
    np.testing.assert_allclose(mesh.vertices, result.verts[0], atol=1e-6)


def test_single_frame_glb_has_no_animation(tmp_path):
    r = synthetic_result(n_frames=1)
    w = write_glb(r, tmp_path / "one.glb")
    g = pygltflib.GLTF2().load_binary(str(w.path))
    assert not g.animations and not g.meshes[0].primitives[0].targets
    np.testing.assert_allclose(read_glb(w.path).verts[0], r.verts[0], atol=1e-7)


def test_glb_from_stream_and_step(tmp_path, result):
    w = write_glb(synthetic_stream(n_frames=T, fps=10.0), tmp_path / "s.glb", interpolation="STEP")
    g = pygltflib.GLTF2().load_binary(str(w.path))
    assert g.animations[0].samplers[0].interpolation == "STEP"
    assert np.abs(read_glb(w.path).verts - result.verts).max() < 1e-6
    with pytest.raises(ExportError, match="must end in .glb"):
        write_glb(result, tmp_path / "x.gltf")


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_mesh_sequence(result, tmp_path, fmt):
    paths = write_mesh_sequence(result, tmp_path / fmt, fmt)
    assert [p.name for p in paths] == [f"frame_{t:04d}.{fmt}" for t in range(T)]
    assert not list((tmp_path / fmt).glob("*.partial"))
    for t in (0, T - 1):
        m = trimesh.load(str(paths[t]), process=False)
        np.testing.assert_allclose(m.vertices, result.verts[t], atol=1e-6)
        np.testing.assert_array_equal(m.faces, result.faces)
        rgb = np.asarray(m.visual.vertex_colors)[:, :3]
        assert np.abs(rgb.astype(float) - result.vert_colors * 255).max() <= 1.0


def test_mesh_sequence_rejects_unknown_format(result, tmp_path):
    with pytest.raises(ExportError, match="fmt must be 'obj' or 'ply'"):
        write_mesh_sequence(result, tmp_path, "stl")

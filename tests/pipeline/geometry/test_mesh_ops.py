import numpy as np
import pytest
import torch
import trimesh

from pipeline.geometry.mesh_ops import (
    edge_face_adjacency,
    face_areas,
    face_normals,
    unique_edges,
    vertex_adjacency,
    vertex_normals,
)


def _sphere():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    return m, torch.tensor(m.vertices), torch.tensor(m.faces)


def test_areas_and_normals_of_a_sphere():
    m, v, f = _sphere()
    assert float(face_areas(v, f).sum()) == pytest.approx(m.area, rel=1e-12)
    # outward: on a sphere centred at the origin, vertex normals are the radial directions
    radial = v / v.norm(dim=-1, keepdim=True)
    assert float((vertex_normals(v, f) * radial).sum(-1).min()) > 0.995
    fc = v[f].mean(1)
    assert float((face_normals(v, f) * fc).sum(-1).min()) > 0


def test_batched_normals_match_per_frame():
    _, v, f = _sphere()
    vt = torch.stack([v, 2 * v + 1.0])
    n = vertex_normals(vt, f)
    torch.testing.assert_close(n[0], vertex_normals(v, f))
    torch.testing.assert_close(n[1], vertex_normals(v, f))  # scaling keeps directions


def test_edges_and_adjacency_match_trimesh():
    m, _, f = _sphere()
    e = unique_edges(f).numpy()
    np.testing.assert_array_equal(
        e,
        np.sort(m.edges_unique, axis=1)[
            np.lexsort(
                (np.sort(m.edges_unique, axis=1)[:, 1], np.sort(m.edges_unique, axis=1)[:, 0])
            )
        ],
    )
    edges, pairs = edge_face_adjacency(m.faces)
    assert len(edges) == len(m.edges_unique)  # closed mesh: every edge interior
    for (a, b), (f0, f1) in zip(edges[:50], pairs[:50]):
        assert {a, b} <= set(m.faces[f0]) and {a, b} <= set(m.faces[f1]) and f0 != f1
    adj = vertex_adjacency(m.faces, len(m.vertices))
    for i in range(0, len(m.vertices), 17):
        assert set(adj[i]) == set(m.vertex_neighbors[i])


def test_boundary_edges_are_left_out():
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    edges, pairs = edge_face_adjacency(faces)
    np.testing.assert_array_equal(edges, [[0, 2]])
    np.testing.assert_array_equal(np.sort(pairs, axis=1), [[0, 1]])

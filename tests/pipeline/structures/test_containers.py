import numpy as np
import pytest
import torch

from pipeline.structures import (
    BINDING_BARYCENTRICS,
    DeformationGraph,
    Gaussians,
    StructureError,
    SurfaceGaussians,
    TriMesh,
    VideoFrames,
)


def _tet() -> TriMesh:
    v = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float32)
    f = torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return TriMesh(v, f, torch.rand(4, 3))


def test_trimesh_valid_and_normals_point_out():
    m = _tet()
    n = m.face_normals()
    centroid = m.verts.mean(0)
    fc = m.verts[m.faces].mean(1)
    assert ((fc - centroid) * n).sum(-1).min() > 0


def test_trimesh_errors_name_the_field():
    v = torch.zeros(4, 3)
    with pytest.raises(StructureError, match=r"TriMesh.faces must have shape \(F, 3\)"):
        TriMesh(v, torch.zeros(2, 4, dtype=torch.int64))
    with pytest.raises(StructureError, match="TriMesh.faces indexes vertices outside"):
        TriMesh(v, torch.tensor([[0, 1, 9]]))
    with pytest.raises(StructureError, match="TriMesh.verts contains NaN"):
        TriMesh(torch.full((4, 3), float("nan")), torch.tensor([[0, 1, 2]]))
    with pytest.raises(StructureError, match="TriMesh.vert_colors must have shape"):
        TriMesh(v, torch.tensor([[0, 1, 2]]), torch.zeros(3, 3))
    with pytest.raises(StructureError, match="TriMesh.faces must be int32 or int64"):
        TriMesh(v, torch.tensor([[0.0, 1.0, 2.0]]))


def test_video_frames_defaults_times_and_validates():
    vf = VideoFrames(np.zeros((5, 8, 6, 3), np.float32), np.zeros((5, 8, 6), np.float32), 24.0)
    np.testing.assert_allclose(vf.times, [0, 0.25, 0.5, 0.75, 1])
    assert vf.resolution == (6, 8)
    with pytest.raises(StructureError, match="VideoFrames.masks shape"):
        VideoFrames(np.zeros((5, 8, 6, 3), np.float32), np.zeros((5, 8, 7), np.float32), 24.0)
    with pytest.raises(StructureError, match="VideoFrames.rgb must be float32"):
        VideoFrames(np.zeros((1, 2, 2, 3), np.uint8), np.zeros((1, 2, 2), np.float32), 24.0)
    with pytest.raises(StructureError, match="VideoFrames.fps"):
        VideoFrames(np.zeros((1, 2, 2, 3), np.float32), np.zeros((1, 2, 2), np.float32), 0.0)


def test_gaussians_sizes_must_agree():
    n = 5
    g = Gaussians(
        torch.zeros(n, 3), torch.zeros(n, 4), torch.ones(n, 3), torch.ones(n), torch.ones(n, 3)
    )
    assert g.n == 5
    with pytest.raises(StructureError, match="disagree on size N"):
        Gaussians(
            torch.zeros(n, 3),
            torch.zeros(n, 4),
            torch.ones(n, 3),
            torch.ones(n + 1),
            torch.ones(n, 3),
        )
    with pytest.raises(StructureError, match=r"Gaussians.quats_wxyz must have shape \(N, 4\)"):
        Gaussians(
            torch.zeros(n, 3), torch.zeros(n, 3), torch.ones(n, 3), torch.ones(n), torch.ones(n, 3)
        )
    with pytest.raises(StructureError, match="different dtypes"):
        Gaussians(
            torch.zeros(n, 3),
            torch.zeros(n, 4),
            torch.ones(n, 3),
            torch.ones(n),
            torch.ones(n, 3, dtype=torch.float64),
        )


def test_binding_barycentrics_are_valid():
    assert BINDING_BARYCENTRICS.shape == (6, 3)
    np.testing.assert_allclose(BINDING_BARYCENTRICS.sum(1), 1.0)
    assert len({tuple(r) for r in BINDING_BARYCENTRICS.round(6)}) == 6


def test_surface_gaussians_and_graph_validation():
    n = 12
    sg = SurfaceGaussians(
        torch.arange(n) // 6,
        torch.rand(n, 3),
        torch.zeros(n),
        torch.zeros(n, 2),
        torch.zeros(n),
        torch.rand(n, 3),
    )
    assert sg.n == n
    with pytest.raises(StructureError, match="SurfaceGaussians.thickness"):
        SurfaceGaussians(
            torch.arange(n) // 6,
            torch.rand(n, 3),
            torch.zeros(n),
            torch.zeros(n, 2),
            torch.zeros(n),
            torch.rand(n, 3),
            thickness=0.0,
        )
    w = torch.full((4, 2), 0.5)
    g = DeformationGraph(torch.zeros(3, 3), torch.tensor([0, 1, 2]), torch.tensor([[0, 1]] * 4), w)
    assert g.k == 2 and g.n_nodes == 3
    with pytest.raises(StructureError, match="weights must sum to 1"):
        DeformationGraph(
            torch.zeros(3, 3),
            torch.tensor([0, 1, 2]),
            torch.tensor([[0, 1]] * 4),
            torch.full((4, 2), 0.3),
        )
    with pytest.raises(StructureError, match="neighbors must index nodes"):
        DeformationGraph(torch.zeros(3, 3), torch.tensor([0, 1, 2]), torch.tensor([[0, 7]] * 4), w)

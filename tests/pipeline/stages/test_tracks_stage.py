"""The tracks stage through the runner on a tiny synthetic clip: artifacts, lifting (each
lifted seed's surface point projects back onto its seed pixel), reload, and the dynamic
stage's use of the tracks (track term on, and off with ``dynamic.tracks=false``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.config import preset
from pipeline.conventions.cameras import project_points
from pipeline.runner import read_manifest, run_pipeline, run_stage
from pipeline.stages import tracks as tracks_stage
from pipeline.stages.artifacts import load_preprocess, load_refine

T = 5
SMALL = [
    f"preprocess.n_frames={T}",
    "preprocess.resolution=96",
    "coarse.grid=40",
    "coarse.target_faces=600",
    "refine.steps=10",
    "tracks.stride=3",
    "dynamic.n_nodes=24",
    "dynamic.graph=dijkstra",
    "dynamic.width=32",
    "dynamic.depth=2",
    "dynamic.skips=[1]",
    "dynamic.pos_freqs=2",
    "dynamic.time_freqs=2",
    "dynamic.frames_per_step=2",
    "dynamic.steps=6",
]


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    from pipeline.synthetic import get_scene, write_dataset

    data = tmp_path_factory.mktemp("limb")
    write_dataset(get_scene("limb"), data, n_frames=T, resolution=96, supersample=1)
    job = tmp_path_factory.mktemp("job")
    run_pipeline(data / "ref_rgba", job, preset().with_overrides(SMALL), until="dynamic")
    return job


def test_artifacts_and_manifest(job):
    d = job / "tracks"
    assert read_manifest(d) is not None
    for name in ("tracks.npz", "metrics.json", "overlay.png"):
        assert (d / name).is_file(), name
    tr = tracks_stage.load(d)
    M = tr.n_tracks
    assert tr.xy.shape == (T, M, 2) and tr.visible.shape == (T, M) and tr.bary.shape == (M, 3)
    assert tr.resolution == 96 and tr.metrics["tracks"] == M
    assert np.all(tr.confidence[~tr.visible] == 0)
    ref = tr.start == 0
    assert tr.lifted[ref].mean() > 0.9  # seeds inside the mask hit the refined mesh
    assert not tr.lifted[~ref].any()  # re-seeded: lifted by the dynamic stage (dynamic.relift)
    np.testing.assert_allclose(tr.bary[tr.lifted].sum(-1), 1.0, atol=1e-5)
    assert (tr.bary[tr.lifted] >= -1e-6).all()


def test_lifted_points_project_onto_their_seed_pixels(job):
    tr = tracks_stage.load(job / "tracks")
    ref = load_refine(job / "refine")
    cam = load_preprocess(job / "preprocess").camera
    keep = np.nonzero(tr.lifted)[0]
    tri = ref.mesh.faces.numpy()[tr.face[keep]]
    v = ref.mesh.verts.double().numpy()
    pts = (v[tri] * tr.bary[keep].astype(np.float64)[..., None]).sum(-2)
    uv, z = project_points(torch.from_numpy(pts), cam.viewmat, cam.K)
    err = np.linalg.norm(uv.numpy() - tr.xy[0, keep], axis=-1)
    assert err.max() < 1e-3, err.max()
    assert (z.numpy() > 0).all()


def test_the_dynamic_stage_uses_the_tracks_and_can_switch_them_off(job, tmp_path):
    import json

    m = json.loads((job / "dynamic" / "metrics.json").read_text())
    assert "track" in m["final_losses"]
    assert len(m["track_error_px"]) == T and all(0 <= e < 5 for e in m["track_error_px"])
    run_stage(job, "dynamic", preset().with_overrides([*SMALL, "dynamic.tracks=false"]))
    m_off = json.loads((job / "dynamic" / "metrics.json").read_text())
    assert "track" not in m_off["final_losses"]


def test_pick_surface_equals_the_rasteriser(job):
    """The dynamic stage's torch picker returns the rasteriser's faces and surface points."""
    tr = tracks_stage.load(job / "tracks")
    ref = load_refine(job / "refine")
    cam = load_preprocess(job / "preprocess").camera
    seeds = tr.xy[0, tr.start == 0].astype(np.float64)
    v, f = ref.mesh.verts, ref.mesh.faces.long()
    fa, ba = tracks_stage.lift_seeds(v.double().numpy(), f.numpy(), cam, seeds)
    fb, bb = tracks_stage.pick_surface(v, f, cam.viewmat, cam.K, seeds)
    assert (fa == fb).mean() > 0.99  # ties on shared edges may pick the neighbour
    vn = v.double().numpy()
    pa = (vn[f.numpy()[fa[fa >= 0]]] * ba[fa >= 0, :, None]).sum(1)
    pb = (vn[f.numpy()[fb[fb >= 0]]] * bb[fb >= 0, :, None]).sum(1)
    assert np.array_equal(fa >= 0, fb >= 0)
    assert np.abs(pa - pb).max() < 1e-5
    # off the mesh: no face
    far = np.array([[0.5, 0.5], [95.5, 0.5]])
    assert (tracks_stage.pick_surface(v, f, cam.viewmat, cam.K, far)[0] == -1).all()


def test_relift_puts_reseeded_tracks_on_the_posed_surface_at_their_start(job):
    """Re-seeded tracks lifted through a pose land on the surface point that the pose shows
    at their start pixel; the state round-trips (what the checkpoint stores)."""
    from pipeline.stages import dynamic

    tr = tracks_stage.load(job / "tracks")
    ref = load_refine(job / "refine")
    cfg = preset().with_overrides(SMALL).dynamic
    graph, _ = dynamic.build_or_load_graph(
        ref.mesh, dynamic.graph_config(cfg, 0), job / "dynamic" / "graph.npz"
    )
    rest = dynamic.RestModel(ref, graph, cfg, torch.device("cpu"))
    tt = dynamic.TrackTargets(tr, rest, tr.resolution, torch.device("cpu"))
    n0 = tt.n
    assert n0 == int(tr.lifted.sum())
    starts = sorted(int(s) for s in np.unique(tr.start) if s > 0)
    assert starts, "the tiny clip re-seeds no track"
    shift = torch.tensor([0.03, -0.02, 0.0])
    posed = {s: rest.verts + s * shift for s in starts}  # a known motion per frame
    tt.relift(posed)
    assert tt.n > n0 and tt.n_relifted > 0
    cam = load_preprocess(job / "preprocess").camera
    for s in starts:
        ids = np.nonzero((tr.start == s) & (tt.face >= 0))[0]
        if len(ids) == 0:
            continue
        tri = rest.faces.numpy()[tt.face[ids]]
        pts = (posed[s].double().numpy()[tri] * tt.bary[ids, :, None]).sum(1)
        uv, _ = project_points(torch.from_numpy(pts), cam.viewmat, cam.K)
        assert np.abs(uv.numpy() - tr.xy[s, ids]).max() < 1e-3
    st = tt.state()
    other = dynamic.TrackTargets(tr, rest, tr.resolution, torch.device("cpu"))
    other.load_state(st)
    assert other.n == tt.n and torch.equal(other.tri, tt.tri)
    assert dynamic.relift_steps(cfg) == []  # off unless asked for
    on = preset().with_overrides([*SMALL, "dynamic.relift=true", "dynamic.steps=100"]).dynamic
    assert dynamic.relift_steps(on) == [35, 60, 85]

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
    assert not tr.lifted[~ref].any()  # re-seeded tracks start later: not lifted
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

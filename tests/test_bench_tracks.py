"""bench/tracks.py's lossless input: the rendered RGBA frames through the job's own crop
land on the preprocessed video frames (the codec's difference only)."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def bench(bench_script):
    return bench_script("tracks")


def test_lossless_frames_match_the_preprocessed_video(bench, tmp_path):
    from pipeline.config import preset
    from pipeline.runner import run_pipeline
    from pipeline.stages.artifacts import load_preprocess
    from pipeline.synthetic import get_scene, write_dataset

    data = tmp_path / "data"
    write_dataset(get_scene("bend"), data, n_frames=3, resolution=96)
    cfg = preset("preview").with_overrides({"preprocess.resolution": 64})
    run_pipeline(data / "ref.mp4", tmp_path / "job", cfg, until="preprocess")
    pre = load_preprocess(tmp_path / "job" / "preprocess")
    assert bench.INPUTS == ("video", "lossless", "lossless420")
    video = pre.frames.rgb
    made = {c: bench.lossless_frames(data, pre, chroma420=c) for c in (False, True)}
    for frames in made.values():
        assert frames.shape == video.shape and frames.dtype == np.float32
        diff = np.abs(frames - video)
        # the same pixels: only the codec's error (a 1-px shift of the crop would leave
        # errors of the checker's contrast along every edge)
        assert diff.mean() < 0.01, diff.mean()
        # the object (not the white backdrop) covers the same pixels in both
        a, b = frames.min(-1) < 0.9, video.min(-1) < 0.9
        iou = (a & b).sum() / (a | b).sum()
        assert iou > 0.95, iou
    shifted = np.roll(made[False], 1, axis=2)
    assert np.abs(shifted - video).mean() > 2 * np.abs(made[True] - video).mean()

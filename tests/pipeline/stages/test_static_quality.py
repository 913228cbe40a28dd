"""Full-quality static stage on the synthetic scenes (slow: ~1 min per scene on 2 cores).

The issue's targets, preview preset at 256²: the refined model's reference render reaches
PSNR >= 30 dB and mask IoU >= 0.97 against the preprocessed frame 0. bench/static.py
reports the same numbers with timings.
"""

from __future__ import annotations

import pytest

from pipeline.config import preset
from pipeline.runner import run_pipeline
from pipeline.stages import refine
from pipeline.synthetic import SCENES, get_scene, write_dataset


@pytest.mark.slow
@pytest.mark.parametrize("scene", SCENES)
def test_preview_preset_meets_the_reference_targets(tmp_path, scene):
    data = tmp_path / "data"
    write_dataset(get_scene(scene), data, n_frames=16, resolution=256)
    run_pipeline(data / "ref.mp4", tmp_path / "job", preset("preview"), until="refine")
    m = refine.load(tmp_path / "job" / "refine").metrics
    assert m["ref_psnr"] >= 30.0, m
    assert m["ref_mask_iou"] >= 0.97, m

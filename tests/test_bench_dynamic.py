"""bench/dynamic.py without running it: the variants, scenes and the compare summary's
targets and exit status."""

from __future__ import annotations

import json
import sys

import pytest


@pytest.fixture(scope="module")
def bench(bench_script):
    return bench_script("dynamic")


def _row(scene: str, variant: str, **kw) -> dict:
    base = dict(
        scene=scene, variant=variant, ref_psnr=30.0, test_mask_iou=0.9, chamfer_learned_hi=0.01,
        chamfer_static_hi=0.04, seconds=100.0, motion_fidelity=0.85,
    )  # fmt: skip
    return base | kw


def test_variants_and_scenes(bench):
    from pipeline.synthetic import SCENES

    assert bench.DEFAULT_VARIANTS == ("default", "tracks_off")
    assert bench.VARIANTS["tracks_off"] == ["dynamic.tracks=false"]
    assert bench.VARIANTS["strain_off"] == ["dynamic.w_strain=0"]
    assert bench.VARIANTS["strain_ball"] == ["dynamic.strain_radius=0.3"]
    assert bench.VARIANTS["pivot_node"] == ["dynamic.rotation_pivot=node"]
    assert bench.VARIANTS["mask_coarse"] == ["dynamic.w_mask_coarse=500"]
    assert bench.VARIANTS["tracks_unfilled"] == [
        "tracks.fill_background=false",
        "tracks.predict=false",
    ]
    for old in ("lbs", "dqs", "euclidean", "arap_off", "nc_off", "depth_off"):
        assert old in bench.VARIANTS
    assert bench.SCENES == ("bend", "limb", "twist", "touching", "swing", "turn", "htwist")
    assert set(bench.SCENES) <= set(SCENES)
    assert set(bench.MOTION_TARGETS) == set(bench.SCENES)


def test_summary_targets(bench):
    good = [_row("bend", "default"), _row("bend", "tracks_off", motion_fidelity=0.5)]
    lines, ok = bench.summarize(good)
    assert ok and lines[-1] == "all printed targets: met"
    # each comparison target fails on its own
    for off in (
        dict(ref_psnr=30.6),  # default more than 0.5 dB below
        dict(test_mask_iou=0.9001),  # default IoU lower
        dict(seconds=76.0),  # time ratio 1.32
    ):
        lines, ok = bench.summarize([good[0], _row("bend", "tracks_off", **off)])
        assert not ok and lines[-1] == "all printed targets: NOT met", off
    assert bench.summarize([good[0], _row("bend", "tracks_off", ref_psnr=30.5)])[1]
    assert bench.summarize([good[0], _row("bend", "tracks_off", seconds=100 / 1.3)])[1]
    # motion: 0.8 on bend, 0.6 on twist; the old issue-5 targets still count
    assert not bench.summarize([_row("bend", "default", motion_fidelity=0.79)])[1]
    assert bench.summarize([_row("twist", "default", motion_fidelity=0.6)])[1]
    assert not bench.summarize([_row("twist", "default", motion_fidelity=0.59)])[1]
    assert not bench.summarize([_row("bend", "default", ref_psnr=27.9)])[1]
    assert not bench.summarize([_row("bend", "default", chamfer_learned_hi=0.021)])[1]
    lines, _ = bench.summarize([_row("limb", "default")])
    assert any("no tracks_off row" in line for line in lines)


def test_compare_reads_saved_rows(bench, tmp_path, monkeypatch, capsys):
    path = tmp_path / "rows.json"
    path.write_text(json.dumps([_row("turn", "default"), _row("turn", "tracks_off")]))
    monkeypatch.setattr(sys, "argv", ["dynamic.py", "--compare", str(path)])
    assert bench.main() == 0
    out = capsys.readouterr().out
    assert "compare: default vs tracks_off" in out and "turn" in out
    path.write_text(json.dumps([_row("turn", "default", motion_fidelity=0.2)]))
    assert bench.main() == 1
